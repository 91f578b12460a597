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


@pytest.fixture(scope="module")
def openpi_python(tmp_path_factory):
    """A virtualenv with the real openpi-client 0.1.2 from PyPI (shared by this module's tests)."""
    return make_venv(tmp_path_factory.mktemp("openpi") / "venv", "openpi-client==0.1.2", "typing_extensions")


def test_the_real_openpi_client_gets_a_chunk_from_the_default_server(tmp_path, trained, openpi_python):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
    import toy_world as tw

    from ravla.policy.load import load_policy

    python = openpi_python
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


# -- openpi's LIBERO example client, unchanged, against a LIBERO-shaped policy behind --obs-map openpi-libero --

# The observation as openpi's examples/libero/main.py builds it each step from LIBERO's raw
# observation (written here for a frame saved to disk): both frames rotated 180° and resized with
# padding to 224 by openpi-client's image_tools, the state eef_pos + axis-angle(eef_quat) +
# gripper_qpos, the task's description as the prompt; it reads result["actions"] and executes the
# first replan_steps (5) of them.
OPENPI_LIBERO = """
import json, math, sys
import numpy as np
from openpi_client import image_tools
from openpi_client import websocket_client_policy as _websocket_client_policy

host, port, raw_path, out_path = sys.argv[1:]
raw = np.load(raw_path)


def quat2axisangle(quat):  # robosuite's, (x, y, z, w)
    quat = quat.copy()
    quat[3] = min(max(quat[3], -1.0), 1.0)
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * math.acos(quat[3])) / den


client = _websocket_client_policy.WebsocketClientPolicy(host, int(port))
img = np.ascontiguousarray(raw["agentview_image"][::-1, ::-1])
wrist_img = np.ascontiguousarray(raw["robot0_eye_in_hand_image"][::-1, ::-1])
img = image_tools.convert_to_uint8(image_tools.resize_with_pad(img, 224, 224))
wrist_img = image_tools.convert_to_uint8(image_tools.resize_with_pad(wrist_img, 224, 224))
element = {
    "observation/image": img,
    "observation/wrist_image": wrist_img,
    "observation/state": np.concatenate(
        (raw["robot0_eef_pos"], quat2axisangle(raw["robot0_eef_quat"]), raw["robot0_gripper_qpos"])
    ),
    "prompt": str(raw["task_description"]),
}
action_chunk = client.infer(element)["actions"]
assert len(action_chunk) >= 5, len(action_chunk)  # main.py: replan_steps
np.savez(out_path, actions=action_chunk, **{k.replace("/", "."): v for k, v in element.items()})
summary = {"dtype": str(action_chunk.dtype), "shape": list(action_chunk.shape), "first": action_chunk[0].tolist()}
print(json.dumps(summary))
"""


@pytest.fixture(scope="module")
def libero_shaped():
    """ra-vla trained 2 steps per stage on toy demonstrations given LIBERO's observation and action
    spec (ravla-libero's cameras agentview and wrist, its 8 state and 7 action names, 20 Hz): the
    shapes a LIBERO policy has, without a simulator."""
    import sys
    from pathlib import Path

    import torch

    sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
    import toy_world as tw

    import ravla.stages.encode as encode
    import ravla.stages.fit_policy as fit_policy
    import ravla.stages.fit_retriever as fit_retriever
    import ravla.stages.pretrain as pretrain
    from ravla.data.episode import Episode
    from ravla.data.normalize import compute_stats
    from ravla.embodiment import EmbodimentSpec
    from ravla.stages.context import StageContext
    from ravla.store.memory import MemoryStore
    from ravla_libero.observation import ACTION_NAMES, STATE_NAMES

    class LiberoShaped(tw.ToyEmbodiment):
        def spec(self) -> EmbodimentSpec:
            return EmbodimentSpec(ACTION_NAMES, STATE_NAMES, ("agentview", "wrist"), (tw.SIZE, tw.SIZE), 20.0)

    def reshaped(ep):
        s, a = ep.data["state"], ep.data["action"]  # (T, 3): x, y, grip
        state = np.stack(
            [
                s[:, 0],
                s[:, 1],
                0.1 * s[:, 0] + 1.0,
                0.2 * s[:, 1],
                3.1 - 0.1 * s[:, 0],
                0.1 * s[:, 1],
                0.04 * (1 - s[:, 2]),
                -0.04 * (1 - s[:, 2]),
            ],
            1,
        ).astype(np.float32)
        action = np.stack(
            [a[:, 0], a[:, 1], 0.5 * a[:, 0], 0.1 * a[:, 1], -0.1 * a[:, 0], 0.2 * a[:, 1], 2 * a[:, 2] - 1], 1
        ).astype(np.float32)
        data = {
            "state": state,
            "action": action,
            "image.agentview": ep.data["image.front"],
            "image.wrist": ep.data["image.wrist"],
        }
        return Episode(data, ep.meta)

    torch.set_num_threads(1)
    train, held = ["reach-left", "reach-right"], ["visit-two"]
    store = MemoryStore(MemoryStore.Options())
    for t in train:
        for i in range(2):
            store.episodes.append(reshaped(tw.demo(t, i)))
    for i in range(2):
        store.episodes.append(reshaped(tw.demo(held[0], 10_000 + i, split="context")))
    store.update_manifest(normalization=compute_stats(store.episodes, store.episodes.select(split="train")))
    spec = tw.make_spec(
        train, held, steps=(2, 2, 2), methods=[{"name": "ra-vla", "grounding": {"kind": "pairwise", "k": 1}}]
    )
    for name, mod in (
        ("pretrain", pretrain),
        ("encode", encode),
        ("fit-retriever", fit_retriever),
        ("fit-policy", fit_policy),
    ):
        mod.run(StageContext(spec, store, name, _embodiment=LiberoShaped()))
    return store


def test_openpis_libero_example_client_works_unchanged_against_a_libero_policy(tmp_path, libero_shaped, openpi_python):
    """openpi-client 0.1.2 sends exactly what openpi's LIBERO example sends (observation/image,
    observation/wrist_image, observation/state, prompt; 224x224 frames) and reads "actions": with
    the openpi-libero observation map the server answers the chunk the policy gives in-process for
    that observation. Before, it was refused: "observation has no 'images' (keys: …, instruction)"."""
    from ravla.policy.load import load_policy
    from ravla.serve.obs_map import PRESETS

    policy = load_policy(libero_shaped, "ra-vla")
    meta = policy.metadata()
    assert meta["cameras"] == ["agentview", "wrist"] and (meta["state_dim"], meta["action_dim"]) == (8, 7)
    ep = libero_shaped.episodes.get(libero_shaped.episodes.select(split="context")[0])
    t = 3
    big = lambda img: np.kron(img, np.ones((8, 8, 1), np.uint8))[::-1, ::-1]  # noqa: E731  (256x256, as LIBERO renders)
    np.savez(
        tmp_path / "raw.npz",
        agentview_image=big(ep.image("agentview")[t]),
        robot0_eye_in_hand_image=big(ep.image("wrist")[t]),
        robot0_eef_pos=ep.data["state"][t, :3].astype(np.float64),
        robot0_eef_quat=np.array([0.0, 0.9999, 0.0, 0.0141], np.float64),
        robot0_gripper_qpos=ep.data["state"][t, 6:].astype(np.float64),
        task_description=ep.meta.instruction,
    )
    with PolicyServer(policy, port=0, warmup=True, obs_map="openpi-libero") as s:  # ravla serve --obs-map openpi-libero
        r = venv_run(
            openpi_python,
            "-c",
            OPENPI_LIBERO,
            "127.0.0.1",
            str(s.port),
            str(tmp_path / "raw.npz"),
            str(tmp_path / "out.npz"),
        )
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout)
    assert got["dtype"] == "float32" and got["shape"] == [meta["horizon"], 7]
    out = np.load(tmp_path / "out.npz")
    sent = {k.replace(".", "/", 1) if k.startswith("observation.") else k: out[k] for k in out.files if k != "actions"}
    assert sorted(sent) == ["observation/image", "observation/state", "observation/wrist_image", "prompt"]
    assert sent["observation/image"].shape == (224, 224, 3) and sent["observation/state"].shape == (8,)
    policy.reset()
    want = policy.infer(PRESETS["openpi-libero"].apply({**sent, "prompt": str(sent["prompt"])}, meta))["actions"]
    np.testing.assert_allclose(out["actions"], want, atol=1e-5)  # the chunk in-process for what it sent
