"""ravla export → ravla serve BUNDLE → the real openpi-client 0.1.2 (PyPI, in its own virtualenv) gets
the chunk the bundle gives in-process."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "serve"))
import artifact_world as aw  # noqa: E402
from clean_venv import make_venv, venv_run  # noqa: E402

import ravla  # noqa: E402
from ravla.policy import bundle  # noqa: E402

torch.set_num_threads(1)
pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]
TOKEN = "bundle-key-123"

OPENPI = """
import json, sys
import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

port, token, obs_path, out_path = sys.argv[1:]
z = np.load(obs_path)
obs = {"images": {k[len("image."):]: z[k] for k in z.files if k.startswith("image.")}, "state": z["state"],
       "prompt": str(z["instruction"])}
policy = WebsocketClientPolicy("127.0.0.1", int(port), api_key=token)
meta = policy.get_server_metadata()
out = policy.infer(obs)
np.savez(out_path, actions=out["actions"])
print(json.dumps({"method": meta["method"], "numpy": np.__version__}))
"""


def test_the_real_openpi_client_gets_a_chunk_from_a_served_bundle(tmp_path):
    store = aw.make_store(tmp_path / "stores")
    aw.run(store, aw.spec())
    d = bundle.export_bundle(store, "ra-vla", tmp_path / "bundle")
    obs = aw.obs_of(store)
    want = ravla.load_policy(d).infer(obs)["actions"]
    np.savez(
        tmp_path / "obs.npz",
        state=obs["state"],
        instruction=obs["instruction"],
        **{f"image.{c}": img for c, img in obs["images"].items()},
    )
    python = make_venv(tmp_path / "venv", "openpi-client==0.1.2", "typing_extensions")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "ravla.cli", "serve", str(d), "--port", str(port)],
        env={**os.environ, "OMP_NUM_THREADS": "1", "RAVLA_TOKEN": TOKEN},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, proc.stderr.read()
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1):
                    break
            except OSError:
                assert time.monotonic() < deadline, "server did not come up"
                time.sleep(0.2)
        r = venv_run(python, "-c", OPENPI, str(port), TOKEN, str(tmp_path / "obs.npz"), str(tmp_path / "out.npz"))
        assert r.returncode == 0, r.stderr[-3000:]
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    got = json.loads(r.stdout)
    assert got["method"] == "ra-vla" and got["numpy"].startswith("1.")
    out = np.load(tmp_path / "out.npz")["actions"]
    assert out.shape == (16, 3)
    np.testing.assert_allclose(out, want, atol=1e-5)  # the bundle's chunk, through openpi's client
