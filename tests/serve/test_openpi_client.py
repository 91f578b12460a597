"""The real openpi-client 0.1.2 from PyPI, in its own virtualenv (it pins numpy < 2 and imports
typing_extensions without declaring it), against the default server around the real policy: its
``WebsocketClientPolicy(host, port, api_key=...)`` gets the metadata and a chunk of the right shape,
an error as its RuntimeError, and the ravla client still works beside it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from clean_venv import make_venv, venv_run

from ravla.serve.client import PolicyClient
from ravla.serve.server import PolicyServer

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
TOKEN = "openpi-key-123"

OPENPI = """
import json, sys
import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

host, port, token, obs_path, out_path = sys.argv[1:]
z = np.load(obs_path)
obs = {"images": {k[len("image."):]: z[k] for k in z.files if k.startswith("image.")}, "state": z["state"],
       "prompt": str(z["instruction"])}  # openpi's name for the instruction
policy = WebsocketClientPolicy(host, int(port), api_key=token)
meta = policy.get_server_metadata()
out = policy.infer(obs)
try:
    policy.infer({**obs, "state": np.zeros(5, np.float32)})
    error = None
except RuntimeError as exc:
    error = str(exc)
again = policy.infer(obs)  # the connection goes on after an error
try:
    WebsocketClientPolicy(host, int(port), api_key="wrong-key-456")
    refused = None
except Exception as exc:
    refused = f"{type(exc).__name__}: {exc}"
np.savez(out_path, actions=out["actions"], again=again["actions"])
print(json.dumps({"numpy": np.__version__, "method": meta["method"], "horizon": meta["horizon"],
                  "action_dim": meta["action_dim"], "dtype": str(out["actions"].dtype),
                  "timing": sorted(out["server_timing"]), "error": error, "refused": refused}))
"""


def test_the_real_openpi_client_gets_a_chunk_from_the_default_server(tmp_path, trained):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
    import toy_world as tw

    from ravla.policy.load import load_policy

    python = make_venv(tmp_path / "venv", "openpi-client==0.1.2", "typing_extensions")
    policy = load_policy(trained, "ra-vla")
    demo = tw.demo("visit-two", 10_000)
    obs = {
        "images": {c: demo.image(c)[0] for c in demo.cameras},
        "state": demo.data["state"][0].copy(),
        "instruction": demo.meta.instruction,
    }
    want = policy.infer(obs)["actions"]
    policy.reset()
    np.savez(
        tmp_path / "obs.npz",
        state=obs["state"],
        instruction=obs["instruction"],
        **{f"image.{c}": img for c, img in obs["images"].items()},
    )
    meta = policy.metadata()
    with PolicyServer(policy, port=0, token=TOKEN, warmup=True) as s:  # what `ravla serve` builds
        r = venv_run(
            python, "-c", OPENPI, "127.0.0.1", str(s.port), TOKEN, str(tmp_path / "obs.npz"), str(tmp_path / "out.npz")
        )
        assert r.returncode == 0, r.stderr[-3000:]
        with PolicyClient(s.url, token=TOKEN) as c:  # and ravla's own client, on the same server
            c.reset()
            mine = c.infer(obs)
            assert mine["server_timing"]["model_s"] > 0
    got = json.loads(r.stdout)
    assert got["numpy"].startswith("1.")  # openpi-client's numpy < 2 decodes what numpy 2 encoded
    assert (got["method"], got["horizon"], got["action_dim"]) == ("ra-vla", meta["horizon"], meta["action_dim"])
    out = np.load(tmp_path / "out.npz")
    assert out["actions"].shape == (meta["horizon"], meta["action_dim"]) and got["dtype"] == "float32"
    np.testing.assert_allclose(out["actions"], want, atol=1e-5)  # the same chunk as in-process
    assert out["again"].shape == out["actions"].shape and np.isfinite(out["again"]).all()
    assert "infer_ms" in got["timing"]
    assert got["error"] is not None and "obs.state has shape (5,), the policy expects (3,)" in got["error"]
    assert got["refused"] is not None and "401" in got["refused"]
    np.testing.assert_allclose(mine["actions"], want, atol=1e-5)
