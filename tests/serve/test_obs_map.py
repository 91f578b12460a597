"""The server's observation map over real websockets: openpi-form frames named as the robot names
things (openpi's LIBERO example: ``observation/image``, ``observation/wrist_image``,
``observation/state``, ``prompt``) reach the policy as ravla's observation; the chunk goes out under
the map's name; a frame missing a key is told which, listing only the keys it sent. (The real
openpi-client against a LIBERO-shaped policy is in test_openpi_client.py.)"""

from __future__ import annotations

import numpy as np
import pytest
from nearest_policy import ACTION_DIM, STATE_DIM, H, NearestPolicy
from websockets.sync.client import connect

from ravla.errors import RavlaError
from ravla.serve import obs_map, protocol
from ravla.serve.client import PolicyClient
from ravla.serve.server import PolicyServer

pytestmark = pytest.mark.timeout(60)
LIBERO_CAMS = ("agentview", "wrist")


def _ask(server: PolicyServer, frame: dict):
    with connect(server.url) as ws:
        ws.recv(timeout=5)
        ws.send(protocol.pack(frame))
        answer = ws.recv(timeout=5)
    return answer if isinstance(answer, str) else protocol.unpack(answer)


def _libero_frame(side: int = 224, state: np.ndarray | None = None) -> dict:
    """What openpi's examples/libero/main.py sends (its images resize_with_pad'ed to 224)."""
    rng = np.random.default_rng(0)
    return {
        "observation/image": rng.integers(0, 256, (side, side, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (side, side, 3), dtype=np.uint8),
        "observation/state": np.zeros(STATE_DIM, np.float32) if state is None else state,
        "prompt": "put the bowl on the plate",
    }


class Recording(NearestPolicy):
    def infer(self, obs: dict) -> dict:
        self.seen = obs
        return super().infer(obs)


def test_the_openpi_libero_preset_maps_the_example_clients_keys_and_resizes_its_frames():
    policy = Recording(cameras=LIBERO_CAMS, image_size=(16, 16))
    frame = _libero_frame()
    with PolicyServer(policy, port=0, obs_map="openpi-libero") as s:
        assert s.max_infer_bytes > 2 * 224 * 224 * 3  # the limits are sized to the frames it will get
        out = _ask(s, frame)
        assert out["actions"].shape == (H, ACTION_DIM)
        seen = policy.seen
        assert set(seen["images"]) == set(LIBERO_CAMS) and seen["instruction"] == "put the bowl on the plate"
        assert all(img.shape == (16, 16, 3) and img.dtype == np.uint8 for img in seen["images"].values())
        # the resize keeps the picture: a frame of one colour stays that colour
        red = {**frame, "observation/image": np.full((224, 224, 3), (200, 10, 10), np.uint8)}
        _ask(s, red)
        assert (policy.seen["images"]["agentview"] == (200, 10, 10)).all()
        # and a frame of another aspect is padded, not stretched (openpi's resize_with_pad)
        wide = {**frame, "observation/wrist_image": np.full((112, 224, 3), 255, np.uint8)}
        _ask(s, wide)
        w = policy.seen["images"]["wrist"]
        assert (w[:4] == 0).all() and (w[-4:] == 0).all() and (w[4:12] == 255).all()
        # ravla's own client, on the same mapped server, still speaks ravla's form
        with PolicyClient(s.url) as c:
            images = {cam: np.zeros((16, 16, 3), np.uint8) for cam in LIBERO_CAMS}
            got = c.infer({"images": images, "state": np.zeros(STATE_DIM, np.float32), "instruction": "x"})
            assert got["actions"].shape == (H, ACTION_DIM)
            assert c.metadata()["server"]["obs_map"]["name"] == "openpi-libero"


def test_a_frame_without_images_is_told_only_the_keys_it_sent():
    """Before, openpi's LIBERO frame on the default server was answered "observation has no 'images'
    (keys: observation/image, observation/wrist_image, observation/state, prompt, instruction)": the
    server had copied prompt to an instruction key the client never sent."""
    with PolicyServer(NearestPolicy(cameras=LIBERO_CAMS), port=0) as s:
        answer = _ask(s, _libero_frame(8))
    assert isinstance(answer, str) and "observation has no 'images'" in answer, answer
    assert "observation/image, observation/wrist_image, observation/state, prompt" in answer
    assert "instruction" not in answer


def test_a_mapped_frame_missing_a_key_names_it_and_the_map():
    with PolicyServer(NearestPolicy(cameras=LIBERO_CAMS), port=0, obs_map="openpi-libero") as s:
        frame = _libero_frame()
        del frame["observation/wrist_image"]
        answer = _ask(s, frame)
        assert answer == (
            "observation has no 'observation/wrist_image' (observation map 'openpi-libero'); "
            "keys sent: observation/image, observation/state, prompt"
        )
        answer = _ask(s, {**_libero_frame(), "observation/image": np.zeros((224, 224, 3), np.float32)})
        assert "observation/image must be uint8 (H, W, 3), got float32" in answer


def test_the_actions_key_on_the_way_out_and_key_value_maps():
    m = obs_map.parse("image.front=cam/high, image.wrist=cam/wrist, state=qpos, instruction=task, actions=action")
    assert m.images == {"front": "cam/high", "wrist": "cam/wrist"} and m.instruction == ["task"]
    with PolicyServer(NearestPolicy(), port=0, obs_map=m) as s:
        img = np.zeros((8, 8, 3), np.uint8)
        frame = {"cam/high": img, "cam/wrist": img, "qpos": np.zeros(STATE_DIM, np.float32), "task": "go"}
        out = _ask(s, frame)
    assert "actions" not in out and out["action"].shape == (H, ACTION_DIM)


def test_a_yaml_map_and_bad_maps_are_one_line_naming_the_choices(tmp_path):
    f = tmp_path / "aloha.yaml"
    f.write_text("images: {front: cam_high, wrist: cam_left_wrist}\nstate: qpos\ninstruction: prompt\n")
    assert obs_map.parse(str(f)).images == {"front": "cam_high", "wrist": "cam_left_wrist"}
    with pytest.raises(RavlaError, match="unknown observation map 'openpi-droid'; presets: openpi-libero"):
        obs_map.parse("openpi-droid")
    with pytest.raises(RavlaError, match="observation map: colour: Extra inputs are not permitted"):
        obs_map.parse("colour=red")
    with pytest.raises(RavlaError, match="names cameras agentview, wrist; the policy has front, wrist"):
        PolicyServer(NearestPolicy(), port=0, obs_map="openpi-libero")
