"""The UR5e arm and its 85 mm parallel gripper, as MJCF written from the published kinematics.

Kinematics: Universal Robots' standard DH parameters for the UR5e (d1 = 0.1625, a2 = -0.425,
a3 = -0.3922, d4 = 0.1333, d5 = 0.0997, d6 = 0.0996 m; alpha = pi/2, 0, 0, pi/2, -pi/2, 0). Each
DH row becomes one body: joint i turns about the local z axis of body i, and body i+1 sits at
``(a_i, 0, d_i)`` rotated by ``alpha_i`` about x. Geometry is primitive (capsules, cylinders,
boxes) because mesh models render 10-20x slower on CPU (measured with llvmpipe). Link masses are the
UR5e's published ones (base 4.0, shoulder 3.761, upper arm 8.058, forearm 2.846, wrists 1.37,
1.3, 0.365 kg).

The gripper stands in for the Robotiq 2F-85: two fingers on slide joints, 0-42.5 mm each, so the
pad gap runs 0-85 mm, squeezed by position servos whose force saturates at ``FINGER_FORCE``.

Only the wrist, hand and fingers collide (with the world, not each other): the upper arm and
forearm never reach the objects in these tasks, and fewer collision pairs keep physics fast.
Their geoms have margin = gap = 3 mm: contacts within 3 mm are reported but exert no force, so
"touching" predicates see a push that ended a moment before the control step did.
"""

from __future__ import annotations

import numpy as np

DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)  # m, UR5e datasheet
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)  # m
DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)  # rad
LINK_MASS = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)  # kg, links 1-6 (UR5e datasheet)
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
JOINT_LIMIT = (2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi)  # +- rad; elbow +-pi
# Tool pointing down (TOOL_DOWN), elbow up, TCP at (0.45, 0, 0.25) m in the task frame (solved by IK).
HOME = (-0.3007, -1.6927, 1.9236, -1.8017, -1.5708, 1.27)  # rad
# The task frame (MuJoCo's world; table top at z = 0) is the UR base frame turned by pi about z, so
# that x points from the robot into the workspace: p_task = BASE_TO_TASK @ p_base.
BASE_TO_TASK = np.diag([-1.0, -1.0, 1.0])
# The reference tool orientation (columns: tool x, y, z in the task frame): tool z at the table,
# fingers closing along y. The state's rotation is rotvec(TOOL_DOWN.T @ R_tcp): zero when straight down.
TOOL_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])

FINGER_STROKE = 0.0425  # m per finger; pad gap 0..85 mm like the 2F-85
FINGER_FORCE = (
    10.0  # N per finger at full squeeze (the 2F-85 grips with 20-235 N; softer contacts of light objects here)
)
FINGER_SQUEEZE = 0.012  # m past closed the servo aims at when fully closed, so force saturates
TCP_OFFSET = 0.115  # m from the flange to the grasp point, 15 mm above the fingertips

# soft enough that the pads close gently (3000 squirted 11 of 18 cylinders out of the grasp)
_FINGER_KP = 1000.0  # N / m
_ARM_KP = (40000.0, 40000.0, 28000.0, 3000.0, 3000.0, 3000.0)  # N m / rad: stiff, so a step lags < 2 mm
_ARM_FORCE = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # N m, UR5e joint torque limits


def _quat_x(angle: float) -> str:
    return f"{np.cos(angle / 2):.9f} {np.sin(angle / 2):.9f} 0 0"


def _link_geoms(i: int) -> str:
    """Visual/collision primitives of link ``i`` (0-based), in that link's body frame."""
    grey, blue = 'rgba="0.72 0.74 0.76 1"', 'rgba="0.25 0.45 0.75 1"'
    nc = 'contype="0" conaffinity="0"'
    if i == 0:  # shoulder: vertical column up to the shoulder-lift axis
        return (
            f'<geom type="cylinder" size="0.06 0.08" pos="0 0 0.08" {grey} {nc}/>'
            f'<geom type="cylinder" size="0.06 0.07" pos="0 0 0.1625" euler="1.5708 0 0" {blue} {nc}/>'
        )
    if i == 1:  # upper arm along -x of its frame
        return (
            f'<geom type="capsule" size="0.054" fromto="0 0 0.07 -0.425 0 0.07" {grey} {nc}/>'
            f'<geom type="cylinder" size="0.06 0.06" pos="-0.425 0 0.02" {blue} {nc}/>'
        )
    if i == 2:  # forearm
        return (
            f'<geom type="capsule" size="0.04" fromto="0 0 0.02 -0.3922 0 0.02" {grey} {nc}/>'
            f'<geom type="cylinder" size="0.045 0.05" pos="-0.3922 0 0.08" {blue} {nc}/>'
        )
    if i == 3:  # wrist 1
        return f'<geom type="cylinder" size="0.045 0.055" pos="0 -0.02 0" euler="1.5708 0 0" {grey} contype="2" conaffinity="1" margin="0.003" gap="0.003"/>'
    if i == 4:  # wrist 2
        return f'<geom type="cylinder" size="0.045 0.05" pos="0 0.02 0" euler="1.5708 0 0" {blue} contype="2" conaffinity="1" margin="0.003" gap="0.003"/>'
    return f'<geom type="cylinder" size="0.04 0.02" pos="0 0 0.075" {grey} contype="2" conaffinity="1" margin="0.003" gap="0.003"/>'


def _inertial(i: int) -> str:
    m = LINK_MASS[i]
    pos = {1: "-0.2125 0 0.07", 2: "-0.196 0 0.02"}.get(i, "0 0 0.03")
    r = 0.05 if i < 3 else 0.04
    length = {1: 0.425, 2: 0.392}.get(i, 0.1)
    # a solid cylinder along the link: I_long = m r^2 / 2, I_across = m (3 r^2 + l^2) / 12
    ia = m * (3 * r * r + length * length) / 12
    il = m * r * r / 2
    diag = f"{il:.5f} {ia:.5f} {ia:.5f}" if i in (1, 2) else f"{ia:.5f} {ia:.5f} {il:.5f}"
    return f'<inertial pos="{pos}" mass="{m}" diaginertia="{diag}"/>'


def hand_xml(wrist_camera: bool = True, fingers: bool = True) -> str:
    """The gripper body tree, attached to the flange; its z axis is the approach direction."""
    pad = 'type="box" size="0.011 0.006 0.03" rgba="0.35 0.35 0.38 1" friction="1.5 0.02 0.002" condim="4" contype="2" conaffinity="1" margin="0.003" gap="0.003" solref="0.01 1" solimp="0.95 0.99 0.001"'
    cam = ""
    if wrist_camera:
        # beside the palm, looking past the fingertips at the grasp point
        eye, look = np.array([0.07, 0.0, 0.05]), np.array([-0.01, 0.0, 0.25])
        z = -(look - eye) / np.linalg.norm(look - eye)
        x = np.array([0.0, 1.0, 0.0])
        y = np.cross(z, x)
        cam = (
            f'<camera name="wrist" pos="{eye[0]} {eye[1]} {eye[2]}" '
            f'xyaxes="{x[0]:.6f} {x[1]:.6f} {x[2]:.6f} {y[0]:.6f} {y[1]:.6f} {y[2]:.6f}" fovy="65"/>'
        )
    hand = f"""
<body name="hand" pos="0 0 0" gravcomp="1">
  <inertial pos="0 0 0.04" mass="0.6" diaginertia="0.0008 0.0008 0.0005"/>
  <geom type="cylinder" size="0.038 0.012" pos="0 0 0.012" rgba="0.2 0.2 0.2 1" contype="2" conaffinity="1" margin="0.003" gap="0.003"/>
  <geom name="palm" type="box" size="0.025 0.06 0.022" pos="0 0 0.046" rgba="0.45 0.45 0.48 1" contype="2" conaffinity="1" margin="0.003" gap="0.003"/>
  <site name="tcp" pos="0 0 {TCP_OFFSET}" size="0.004" rgba="1 0 0 0" group="5"/>
  {cam}
  {{fingers}}
</body>"""
    finger_bodies = f"""
  <body name="finger_l" pos="0 0 0.068" gravcomp="1">
    <inertial pos="0 0.006 0.03" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
    <joint name="finger_l" type="slide" axis="0 1 0" range="0 {FINGER_STROKE}" damping="2" armature="0.05"/>
    <geom name="pad_l" pos="0 0.006 0.032" {pad}/>
  </body>
  <body name="finger_r" pos="0 0 0.068" gravcomp="1">
    <inertial pos="0 -0.006 0.03" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
    <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {FINGER_STROKE}" damping="2" armature="0.05"/>
    <geom name="pad_r" pos="0 -0.006 0.032" {pad}/>
  </body>"""
    return hand.replace("{fingers}", finger_bodies if fingers else "")


def arm_xml(base_pos: str = "0 0 0", base_yaw: float = np.pi, wrist_camera: bool = True, fingers: bool = True) -> str:
    """The arm's body tree for ``<worldbody>``; the base is turned so the arm reaches toward +x."""
    q = f"{np.cos(base_yaw / 2):.9f} 0 0 {np.sin(base_yaw / 2):.9f}"
    body = hand_xml(wrist_camera, fingers)
    # innermost first: flange holds the hand; body i+1 sits at (a_i, 0, d_i), turned alpha_i about x
    body = f'<body name="flange" pos="0 0 {DH_D[5]}">{body}</body>'
    for i in range(5, -1, -1):
        j = (
            f'<joint name="{JOINT_NAMES[i]}" axis="0 0 1" range="{-JOINT_LIMIT[i]:.6f} {JOINT_LIMIT[i]:.6f}" '
            f'armature="0.1" damping="2"/>'
        )
        inner = f"{_inertial(i)}{j}{_link_geoms(i)}{body}"
        if i == 0:
            body = f'<body name="link1" pos="0 0 0" gravcomp="1">{inner}</body>'
        else:
            pos = f"{DH_A[i - 1]} 0 {DH_D[i - 1]}"
            body = f'<body name="link{i + 1}" pos="{pos}" quat="{_quat_x(DH_ALPHA[i - 1])}" gravcomp="1">{inner}</body>'
    base = (
        '<inertial pos="0 0 0.03" mass="4.0" diaginertia="0.0044 0.0044 0.0072"/>'
        '<geom type="cylinder" size="0.075 0.045" pos="0 0 0.045" rgba="0.25 0.45 0.75 1" contype="0" conaffinity="0"/>'
    )
    return f'<body name="base" pos="{base_pos}" quat="{q}">{base}{body}</body>'


def actuator_xml() -> str:
    """Position servos for the six joints and the two fingers (one command drives both)."""
    rows = []
    for name, kp, f in zip(JOINT_NAMES, _ARM_KP, _ARM_FORCE, strict=True):
        lim = JOINT_LIMIT[JOINT_NAMES.index(name)]
        rows.append(
            f'<position name="{name}" joint="{name}" kp="{kp}" dampratio="1" '
            f'ctrlrange="{-lim:.6f} {lim:.6f}" forcerange="{-f} {f}"/>'
        )
    for side in ("l", "r"):
        rows.append(
            f'<position name="finger_{side}" joint="finger_{side}" kp="{_FINGER_KP}" dampratio="1" '
            f'ctrlrange="{-FINGER_SQUEEZE} {FINGER_STROKE}" forcerange="{-FINGER_FORCE} {FINGER_FORCE}"/>'
        )
    return "<actuator>" + "".join(rows) + "</actuator>"


def contact_xml() -> str:
    return '<contact><exclude body1="finger_l" body2="finger_r"/></contact>'


def arm_only_xml() -> str:
    """The arm alone (no world objects, no camera): the model the IK solves on."""
    return (
        f'<mujoco model="ur5e-ik"><compiler angle="radian"/><worldbody>{arm_xml(wrist_camera=False, fingers=False)}'
        f"</worldbody></mujoco>"
    )
