"""LIBERO's raw observation dict → ravla's observation.

State, float32 (8,), the convention of openpi's and OpenVLA-OFT's LIBERO policies:

    eef_x, eef_y, eef_z          robot0_eef_pos, metres, world frame
    eef_ax, eef_ay, eef_az       robot0_eef_quat (x, y, z, w) as axis-angle, radians
    gripper_left, gripper_right  robot0_gripper_qpos, finger joint positions, metres

(The axis-angle of a gripper pointing straight down sits near |angle| = π, where it can flip sign;
upstream policies live with that, and ravla keeps their convention so imported demonstrations match.)

Images: robosuite renders with OpenGL's origin (bottom-left), so every frame arrives upside down.
We rotate both cameras by 180° (``img[::-1, ::-1]``), the convention of the LIBERO ecosystem:
upstream-derived training data (OpenVLA's and openpi's re-rendered LIBERO datasets, LeRobot's LIBERO
datasets) and their evaluation code use it, and so does ravla's ``libero-hdf5`` importer, so a policy
trained on any of them sees the same pixels here. Rows come out right side up (the table in the
lower half of agentview); columns are mirrored with respect to the raw camera.
"""

from __future__ import annotations

import numpy as np

from ravla.embodiment import Observation

# ravla camera name → robosuite camera name
CAMERAS = {"agentview": "agentview", "wrist": "robot0_eye_in_hand"}
STATE_NAMES = ("eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_left", "gripper_right")
# OSC_POSE deltas, each in [-1, 1]: position scaled to ±0.05 m and rotation to ±0.5 rad per 20 Hz
# step by robosuite's default OSC_POSE controller; gripper -1 open, +1 closed.
ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")


def quat_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion → axis-angle (3,), as robosuite's ``quat2axisangle``."""
    w = float(np.clip(quat[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    if den < 1e-9:
        return np.zeros(3)
    return quat[:3] * 2.0 * np.arccos(w) / den


def state(raw: dict[str, np.ndarray]) -> np.ndarray:
    """(8,) float32, see the module docstring."""
    return np.concatenate(
        [
            raw["robot0_eef_pos"],
            quat_to_axis_angle(np.asarray(raw["robot0_eef_quat"], dtype=np.float64)),
            raw["robot0_gripper_qpos"],
        ]
    ).astype(np.float32)


def observation(raw: dict[str, np.ndarray], cameras: tuple[str, ...], instruction: str) -> Observation:
    """ravla's observation; ``images`` is empty when the env renders nothing (physics only)."""
    images = {}
    for cam in cameras:
        img = raw.get(f"{CAMERAS[cam]}_image")
        if img is not None:
            images[cam] = np.ascontiguousarray(img[::-1, ::-1])  # (H, W, 3) uint8, rotated 180°
    return {"images": images, "state": state(raw), "instruction": instruction}
