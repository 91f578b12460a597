"""packages/ravla-client installs on its own into a clean virtualenv: numpy, msgpack and websockets,
no torch, ``pip check`` clean, and the installed client talks to a real server."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from clean_venv import make_venv, venv_run
from nearest_policy import ACTION_DIM, H

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
CLIENT = Path(__file__).parents[2] / "packages" / "ravla-client"

TALK = """
import json, sys
import numpy as np
import ravla_client
from ravla_client import PolicyClient
try:
    import ravla
    has_ravla = True
except ImportError:
    has_ravla = False
with PolicyClient(sys.argv[1]) as c:
    m = c.metadata()
    obs = {"images": {cam: np.zeros((*m["image_size"], 3), np.uint8) for cam in m["cameras"]},
           "state": np.zeros(m["state_dim"], np.float32), "instruction": "stack the box"}
    out = c.infer(obs)
    c.reset()
print(json.dumps({"shape": list(out["actions"].shape), "dtype": str(out["actions"].dtype),
                  "has_ravla": has_ravla,
                  "modules": sorted(k for k in ("torch", "zarr", "pydantic") if k in sys.modules),
                  "file": ravla_client.__file__}))
"""


def test_ravla_client_installs_alone_without_torch_and_talks_to_a_server(tmp_path, server, policy):
    python = make_venv(tmp_path / "venv", str(CLIENT))
    check = venv_run(python, "-m", "pip", "check")
    assert check.returncode == 0, check.stdout + check.stderr
    listed = venv_run(python, "-m", "pip", "list", "--format=json")
    names = {p["name"].lower() for p in json.loads(listed.stdout)}
    assert "torch" not in names and "ravla" not in names
    assert names - {"pip", "setuptools", "wheel"} == {"ravla-client", "numpy", "msgpack", "websockets"}, names
    r = venv_run(python, "-c", TALK, server.url)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["shape"] == [H, ACTION_DIM] and got["dtype"] == "float32"
    assert got["has_ravla"] is False and got["modules"] == []
    assert got["file"].startswith(str(tmp_path / "venv"))  # the installed copy, not the checkout's
    assert policy.calls == 1 and policy.resets == 1
