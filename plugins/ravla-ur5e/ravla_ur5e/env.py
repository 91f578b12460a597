"""One task instance of the MuJoCo twin: reset, a 10 Hz end-effector-delta step, predicates.

Action, float32 (7,), in the task frame (``robot.BASE_TO_TASK``; x from the robot into the workspace,
z up, table top at z = 0):

    [dx, dy, dz]      TCP translation, m, clipped to +-MAX_DPOS per axis per step
    [drx, dry, drz]   TCP rotation as axis-angle, rad, applied on the left (R' = exp(dr) R),
                      norm clipped to MAX_DROT per step
    gripper           -1 fully open (85 mm) ... +1 closed with full force; linear in between

State, float32 (13,): 6 joint angles (rad), TCP position (3, m, task frame), TCP rotation as
axis-angle relative to the tool-down frame, rotvec(TOOL_DOWN^T R) (3, rad; zero when the gripper
points straight down with fingers closing along y), gripper pad gap (1, m, 0..0.085).

A step: target pose = last target pose + action (or measured pose + action when the TCP is more
than ``TRACK_TOL`` from the last target, e.g. held back by a contact, so forces stay bounded),
joint targets from IK (mink), then ``SUBSTEPS`` physics steps with the servo set-points ramped
linearly to the targets over the whole step (continuous motion, as servoL streaming gives).
"""

from __future__ import annotations

import hashlib
import logging
from typing import TYPE_CHECKING, Any

import numpy as np

from ravla.embodiment import TaskInfo
from ravla.errors import RavlaError
from ravla_ur5e import gl, robot
from ravla_ur5e.scene import SUBSTEPS, Scene

# mujoco only after ravla_ur5e.scene has chosen MUJOCO_GL: keep this order
# isort: off
import mujoco  # noqa: E402

from ravla_ur5e.ik import TcpIK  # noqa: E402
from ravla_ur5e.rotation import mat_to_rotvec, rotvec_to_mat, yaw_mat  # noqa: E402
# isort: on

if TYPE_CHECKING:
    from ravla_ur5e.tasks import TaskDef

log = logging.getLogger(__name__)

MAX_DPOS = 0.05  # m per step (0.5 m/s at 10 Hz, inside the UR5e's 1 m/s tool speed limit)
MAX_DROT = 0.5  # rad per step
FINGER_SPEED = 0.1  # m/s per finger set-point (the 2F-85 closes at 20-150 mm/s)
FINGER_STEP = FINGER_SPEED / 10.0  # m per 10 Hz control step
TRACK_TOL = 0.01  # m: within this of the last target, the next delta adds to that target
# where a seed's episode starts: TCP box low, high (m, task frame) and the tool's yaw half-range (rad),
# wide enough that one demonstration's actions replayed from another start miss (bench env's replay)
INIT_TCP = ((0.30, -0.20, 0.22), (0.50, 0.20, 0.40), 0.5)
# TCP target box, m (task frame); the lowest TCP puts the fingertips on the table
WORKSPACE = np.array([[0.15, -0.55, 0.015], [0.9, 0.55, 0.6]])
STATE_NAMES = (
    *(f"q_{j}" for j in robot.JOINT_NAMES),
    "tcp_x",
    "tcp_y",
    "tcp_z",
    "tcp_rx",
    "tcp_ry",
    "tcp_rz",
    "gripper_width",
)
ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")
# per dimension, where an action is taken unclipped: translation up to MAX_DPOS per axis, rotation in
# the largest cube inside the MAX_DROT ball, the gripper open ... closed (what the random reference draws)
ACTION_RANGE = (
    *((-MAX_DPOS, MAX_DPOS),) * 3,
    *((-MAX_DROT / 3**0.5, MAX_DROT / 3**0.5),) * 3,
    (-1.0, 1.0),
)


class SimEnv:
    """One (task, seed): the scene, objects and arm perturbation are fixed by the seed."""

    def __init__(
        self,
        task: TaskDef,
        seed: int,
        *,
        image_size: int,
        cameras: tuple[str, ...],
        render: bool = True,
        init_joint_noise: float = 0.06,
        init_tcp: tuple[tuple[float, float, float], tuple[float, float, float], float] = INIT_TCP,
    ):
        self.taskdef = task
        self.task: TaskInfo = task.info
        self.seed = seed
        self.cameras = tuple(cameras)
        self.image_size = image_size
        rng = np.random.default_rng([seed, _task_number(task.info.id)])
        self.scene = Scene()
        self.built: dict[str, Any] = task.build(self.scene, rng)  # what the task's build returned
        self.ik = TcpIK()
        self.q_init = self._start_pose(rng, init_tcp, init_joint_noise)
        self.model = self.scene.compile(image_size)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._arm_q = np.array([m.joint(j).qposadr[0] for j in robot.JOINT_NAMES])
        self._arm_v = np.array([m.joint(j).dofadr[0] for j in robot.JOINT_NAMES])
        self._finger_q = np.array([m.joint(f"finger_{s}").qposadr[0] for s in "lr"])
        self._arm_act = np.array([m.actuator(j).id for j in robot.JOINT_NAMES])
        self._finger_act = np.array([m.actuator(f"finger_{s}").id for s in "lr"])
        self._tcp = m.site("tcp").id
        self.robot_geoms = frozenset(
            g
            for g in range(m.ngeom)
            if m.body(m.geom_bodyid[g]).name in ("link4", "link5", "link6", "hand", "finger_l", "finger_r")
        )
        self.gripper_geoms = frozenset(
            g for g in self.robot_geoms if m.body(m.geom_bodyid[g]).name in ("hand", "finger_l", "finger_r")
        )
        self.pad_geoms = (m.geom("pad_l").id, m.geom("pad_r").id)
        self._renderer = None
        if render:
            missing = [c for c in self.cameras if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0]
            if missing:
                raise RavlaError(
                    f"unknown camera(s) {', '.join(missing)}; cameras: agentview, wrist", where="embodiment.cameras"
                )
            gl.require()
            self._renderer = mujoco.Renderer(m, image_size, image_size)
        self.render_enabled = render
        self.steps = 0
        self._subgoal_reached = False
        self._held = 0  # steps in a row the task's success predicate has held
        self._gripper_cmd = -1.0
        self._target: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # last (pos, rot, joints)
        self._geom_cache: dict[str, frozenset[int]] = {}

        self._reset_state()  # predicates are meaningful before the first reset too

    def _start_pose(self, rng: np.random.Generator, init_tcp, noise: float) -> np.ndarray:
        """Joint angles (6,) of this seed's start: the tool down at a TCP position drawn from the box
        ``init_tcp[:2]`` turned by a yaw within +-``init_tcp[2]``, then every joint perturbed by
        N(0, ``noise``) (which also tilts the tool a little)."""
        low, high, yaw = init_tcp
        pos = rng.uniform(low, high)
        rot = yaw_mat(float(rng.uniform(-yaw, yaw))) @ robot.TOOL_DOWN
        q = np.asarray(robot.HOME, dtype=float)
        for _ in range(10):  # differential IK: a few calls converge from home across the start box
            q = self.ik.solve(q, pos, rot)
        return q + rng.normal(0.0, noise, 6)

    # -- the Env protocol ------------------------------------------------------------------------
    def reset(self) -> dict[str, Any]:
        self._reset_state()
        return self.observe()

    def _reset_state(self) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self._arm_q] = self.q_init
        d.qpos[self._finger_q] = robot.FINGER_STROKE
        for joint, value in self.scene.init.items():
            d.qpos[m.joint(joint).qposadr[0]] = value
        d.ctrl[self._arm_act] = self.q_init
        d.ctrl[self._finger_act] = robot.FINGER_STROKE
        mujoco.mj_forward(m, d)
        for _ in range(SUBSTEPS):  # let objects settle on the table
            mujoco.mj_step(m, d)
        self.steps = 0
        self._subgoal_reached = False
        self._held = 0
        self._gripper_cmd = -1.0
        self._target: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # last (pos, rot, joints)

    def step(self, action: np.ndarray) -> dict[str, Any]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.isfinite(a).all():
            raise RavlaError(f"action must be 7 finite numbers [dx,dy,dz,drx,dry,drz,gripper], got {a.shape}")
        m, d = self.model, self.data
        dpos = np.clip(a[:3], -MAX_DPOS, MAX_DPOS)
        drot = a[3:6]
        n = float(np.linalg.norm(drot))
        if n > MAX_DROT:
            drot = drot * (MAX_DROT / n)
        grip = float(np.clip(a[6], -1.0, 1.0))
        pos, rot = self.tcp_pose()
        q = d.qpos[self._arm_q].copy()
        if self._target is not None and np.linalg.norm(self._target[0] - pos) < TRACK_TOL:
            base_pos, base_rot, q_start = self._target  # tracking: deltas add to the last target
        else:
            base_pos, base_rot, q_start = pos, rot, q  # first step, or held back by a contact
        target_pos = np.clip(base_pos + dpos, WORKSPACE[0], WORKSPACE[1])
        target_rot = rotvec_to_mat(drot) @ base_rot
        q1 = self.ik.solve(q_start, target_pos, target_rot)
        q0 = d.ctrl[self._arm_act].copy()
        self._target = (target_pos, target_rot, q1)
        # -1 → fully open; +1 → aim past closed so that the servo force saturates on the object
        finger = robot.FINGER_STROKE * (1 - grip) / 2 - robot.FINGER_SQUEEZE * (1 + grip) / 2
        self._gripper_cmd = grip
        f0 = float(d.ctrl[self._finger_act[0]])
        # the fingers' set-point moves at most FINGER_SPEED: fast pads tunnel into light objects
        f_step = np.clip(finger - f0, -FINGER_STEP, FINGER_STEP) / SUBSTEPS
        for k in range(SUBSTEPS):  # set-points ramp over the whole step: motion without stop-and-go
            alpha = (k + 1) / SUBSTEPS
            d.ctrl[self._arm_act] = q0 + alpha * (q1 - q0)
            d.ctrl[self._finger_act] = f0 + (k + 1) * f_step
            mujoco.mj_step(m, d)
        self.steps += 1
        if not self._subgoal_reached and self.taskdef.subgoal(self):
            self._subgoal_reached = True
        self._held = self._held + 1 if self.taskdef.success(self) else 0
        return self.observe()

    def success(self) -> bool:
        """Whether the task's success predicate has held for its last ``hold`` control steps."""
        return self._held >= self.taskdef.hold

    def subgoal(self) -> bool:
        """Whether the sub-goal was reached at any step so far (the paper's table 2 counts it so)."""
        return self._subgoal_reached or bool(self.taskdef.subgoal(self))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- observation -----------------------------------------------------------------------------
    def observe(self) -> dict[str, Any]:
        images = {c: self.render(c) for c in self.cameras} if self.render_enabled else {}
        return {"images": images, "state": self.state(), "instruction": self.task.instruction}

    def render(self, camera: str) -> np.ndarray:
        """uint8 (H, W, 3) from ``camera``."""
        if self._renderer is None:
            raise RavlaError("this environment was made with render=False")
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render().copy()

    def state(self) -> np.ndarray:
        """float32 (13,): joints (6), TCP position (3), TCP rotation vs tool-down (3), gripper gap (1)."""
        pos, rot = self.tcp_pose()
        r = mat_to_rotvec(robot.TOOL_DOWN.T @ rot)
        return np.concatenate([self.data.qpos[self._arm_q], pos, r, [self.gripper_width()]]).astype(np.float32)

    # -- privileged state, for predicates and experts ---------------------------------------------
    def layout(self) -> np.ndarray:
        """float (4 per focus body): x, y, z and yaw of each body that makes this task instance (the
        object and its goal, the drawer, the pedal can), as they are now; after ``reset`` the
        instance's start. ``ravla bench env`` finds the nearest other demonstration by it."""
        return np.array([v for b in self.taskdef.focus for v in (*self.body_pos(b), self.body_yaw(b))])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.data
        return d.site_xpos[self._tcp].copy(), d.site_xmat[self._tcp].reshape(3, 3).copy()

    def gripper_width(self) -> float:
        return float(np.clip(self.data.qpos[self._finger_q], 0.0, robot.FINGER_STROKE).sum())

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def body_yaw(self, name: str) -> float:
        x = self.data.body(name).xmat.reshape(3, 3)[:, 0]
        return float(np.arctan2(x[1], x[0]))

    def joint(self, name: str) -> float:
        return float(self.data.joint(name).qpos[0])

    def contacts(self) -> list[tuple[int, int]]:
        c = self.data.contact
        n = self.data.ncon
        return list(zip(c.geom1[:n].tolist(), c.geom2[:n].tolist(), strict=True))

    def geoms_of(self, body: str) -> frozenset[int]:
        """Geom ids of ``body`` and its descendants."""
        if body in self._geom_cache:
            return self._geom_cache[body]
        m = self.model
        root = m.body(body).id
        ids = set()
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            while b not in (0, root):
                b = int(m.body_parentid[b])
            if b == root:
                ids.add(g)
        self._geom_cache[body] = frozenset(ids)
        return self._geom_cache[body]

    def touching(self, geoms: frozenset[int], by: frozenset[int] | None = None) -> bool:
        """Whether any robot geom (any of ``by``: e.g. ``gripper_geoms``) touches any of ``geoms``."""
        rg = self.robot_geoms if by is None else by
        return any((a in rg and b in geoms) or (b in rg and a in geoms) for a, b in self.contacts())

    def held(self, body: str) -> bool:
        """Both finger pads touch ``body`` and the gripper is commanded closed."""
        geoms = self.geoms_of(body)
        pads = set()
        for a, b in self.contacts():
            if a in self.pad_geoms and b in geoms:
                pads.add(a)
            elif b in self.pad_geoms and a in geoms:
                pads.add(b)
        return len(pads) == 2 and self._gripper_cmd > 0


def _task_number(task_id: str) -> int:
    """A stable integer of the task id, so two tasks with one seed get different layouts."""
    return int.from_bytes(hashlib.sha256(task_id.encode()).digest()[:4], "little")
