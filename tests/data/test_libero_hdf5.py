"""LIBERO / robomimic hdf5 import on files written in the real layout."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from ravla.data.libero_hdf5 import read_hdf5
from ravla.errors import RavlaError
from ravla.store.interchange import import_episodes
from ravla.store.zarr_store import ZarrStore


def write_libero(path, n_demos=2, T=12, *, drop=None, nan=False, short=None):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": "put the bowl on the plate"})
        for d in range(n_demos):
            g = data.create_group(f"demo_{d}")
            actions = np.random.default_rng(d).normal(size=(T, 7)).astype(np.float32)
            if nan and d == 1:
                actions[4, 0] = np.inf
            g["actions"] = actions
            obs = g.create_group("obs")
            img = np.zeros((T, 16, 16, 3), np.uint8)
            img[:, :4] = 200  # the top rows as LIBERO stores them (upside down)
            obs["agentview_rgb"] = img
            obs["eye_in_hand_rgb"] = img
            obs["ee_states"] = np.zeros((T if short != "ee_states" else T - 2, 6), np.float32)
            obs["gripper_states"] = np.zeros((T, 2), np.float32)
            if drop:
                del obs[drop]


def test_reads_demos_with_task_instruction_and_flipped_images(tmp_path):
    p = tmp_path / "KITCHEN_SCENE3_put_the_bowl_on_the_plate_demo.hdf5"
    write_libero(p)
    eps = list(read_hdf5(p))
    assert len(eps) == 2
    ep = eps[0]
    assert ep.meta.task == "KITCHEN_SCENE3_put_the_bowl_on_the_plate"
    assert ep.meta.instruction == "put the bowl on the plate"
    assert ep.data["state"].shape == (12, 8) and ep.data["action"].shape == (12, 7)
    assert ep.image("agentview")[0, -1, 0, 0] == 200 and ep.image("agentview")[0, 0, 0, 0] == 0  # now at the bottom


@pytest.mark.parametrize(
    "drop,match", [("agentview_rgb", "missing camera 'agentview'"), ("gripper_states", "missing state keys")]
)
def test_missing_keys_are_named_with_the_demo(tmp_path, drop, match):
    p = tmp_path / "task_demo.hdf5"
    write_libero(p, drop=drop)
    with pytest.raises(RavlaError, match=f"task_demo.hdf5:data/demo_0/obs: {match}"):
        list(read_hdf5(p))


def test_ragged_and_nonfinite_demos_are_refused_without_touching_the_store(tmp_path):
    p = tmp_path / "task_demo.hdf5"
    write_libero(p, nan=True)
    with pytest.raises(RavlaError, match="demo_1: 'action' has NaN/inf at step 4"):
        import_episodes(p, tmp_path / "st", format="libero-hdf5")
    assert not (tmp_path / "st" / "episodes.zarr").exists()
    write_libero(p, short="ee_states")
    with pytest.raises(RavlaError, match="'obs/ee_states' has 10 steps but 'actions' has 12"):
        list(read_hdf5(p))


def test_import_into_a_store(tmp_path):
    p = tmp_path / "task_demo.hdf5"
    write_libero(p, n_demos=3)
    assert import_episodes(p, tmp_path / "st", format="libero-hdf5", split="context").imported == 3
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st")
    assert [m.split for m in st.episodes.metas()] == ["context"] * 3 and st.verify() == []


def test_robomimic_layout_gives_the_same_8d_state_as_libero(tmp_path):
    p = tmp_path / "lift_demo.hdf5"
    T = 5
    angles = 0.3 * np.arange(T)  # rotations about z
    rotvec = np.stack([np.zeros(T), np.zeros(T), angles], 1)
    quat = np.stack([np.zeros(T), np.zeros(T), np.sin(angles / 2), np.cos(angles / 2)], 1)  # (x, y, z, w)
    with h5py.File(p, "w") as f:
        g = f.create_group("data").create_group("demo_0")
        g["actions"] = np.zeros((T, 7), np.float32)
        obs = g.create_group("obs")
        obs["agentview_image"] = np.zeros((T, 8, 8, 3), np.uint8)
        obs["robot0_eye_in_hand_image"] = np.zeros((T, 8, 8, 3), np.uint8)
        obs["robot0_eef_pos"] = np.ones((T, 3), np.float32)
        obs["robot0_eef_quat"] = -quat.astype(np.float32)  # the same rotations, the other sign
        obs["robot0_gripper_qpos"] = np.zeros((T, 2), np.float32)
    ep = next(read_hdf5(p))
    assert ep.data["state"].shape == (T, 8)
    np.testing.assert_allclose(ep.data["state"][:, 3:6], rotvec, atol=1e-5)


def _float_images(path, scale: float = 1.0):
    """The file's camera frames rewritten as float32 in [0, scale] (as some LIBERO conversions store them)."""
    with h5py.File(path, "r+") as f:
        for d in f["data"]:
            obs = f["data"][d]["obs"]
            for key in ("agentview_rgb", "eye_in_hand_rgb"):
                img = np.asarray(obs[key]).astype(np.float32) / 255.0 * scale
                del obs[key]
                obs[key] = img


def test_float_images_in_0_1_are_scaled_to_uint8_not_stored_black(tmp_path):
    p = tmp_path / "task_demo.hdf5"
    write_libero(p)
    want = [ep.image("agentview") for ep in read_hdf5(p)]
    _float_images(p)
    assert import_episodes(p, tmp_path / "st", format="libero-hdf5").imported == 2
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st")
    got = st.episodes.get(0).image("agentview")
    assert got.dtype == np.uint8 and got.max() == 200  # the bright rows survive, not all-black frames
    np.testing.assert_array_equal(got, want[0])


def test_float_images_outside_0_1_are_refused_naming_the_file_and_key(tmp_path):
    p = tmp_path / "task_demo.hdf5"
    write_libero(p)
    _float_images(p, scale=255.0)
    match = r"task_demo.hdf5:data/demo_0/obs/agentview_rgb: images are float32 in \[0, 200\]"
    with pytest.raises(RavlaError, match=match):
        import_episodes(p, tmp_path / "st", format="libero-hdf5")
    assert not (tmp_path / "st").exists()
