"""The UR5e embodiment (entry point ``ravla.embodiments: ur5e``): one spec, two backends.

Action, float32 (7,), at 10 Hz (the paper's real-arm rate), in the task frame (the UR base frame
turned by pi about z: x from the robot into the workspace, z up; ``robot.BASE_TO_TASK``):

    dx, dy, dz        TCP translation per step, m (clipped to +-0.05)
    drx, dry, drz     TCP rotation per step, axis-angle in the task frame, rad (norm clipped to 0.5)
    gripper           -1 open (85 mm) ... +1 closed at full force, linear between

State, float32 (13,): q_shoulder_pan ... q_wrist_3 (rad), tcp_x, tcp_y, tcp_z (m), tcp_rx, tcp_ry,
tcp_rz (axis-angle of the TCP rotation relative to the tool-down frame ``robot.TOOL_DOWN``, rad),
gripper_width (m, 0..0.085).

Observation: ``{"images": {"agentview": (H, W, 3) uint8, "wrist": ...}, "state": (13,), "instruction"}``.

Backends: ``sim`` is the MuJoCo twin (``ravla_ur5e.env``); ``rtde`` is the real arm through
ur_rtde, implemented in ``ravla_ur5e.rtde``.
"""

from __future__ import annotations

import importlib
from typing import Any, Literal

from pydantic import Field, field_validator

from ravla.embodiment import EmbodimentSpec, Env, Expert, TaskInfo
from ravla.errors import RavlaError
from ravla.registry import Options as PluginOptions

CAMERAS = ("agentview", "wrist")


class UR5e:
    # what demonstrations and rollouts depend on beyond the options (ravla.embodiment.data_version):
    # 1 the first twin (10-35-step experts); 2 experts at teleoperation pace, wider layouts and start poses;
    # 3 contact tasks that chance does not solve (held final states, damped drawers, the pedal pressed
    # by the gripper, longer budgets)
    data_version = "3"

    class Options(PluginOptions):
        backend: Literal["sim", "rtde"] = "sim"
        image_size: int = Field(96, ge=16, le=512)  # square images; 96 keeps the twin >= 100 steps/s on one core
        cameras: list[str] = Field(default_factory=lambda: list(CAMERAS))  # third-person "agentview", "wrist"
        # the twin's options (ignored by the rtde backend)
        init_joint_noise: float = Field(0.06, ge=0, le=0.3)  # rad, std of the per-seed start-pose perturbation
        # the box the start TCP is drawn from (m, task frame) and the tool's yaw half-range (rad)
        init_tcp_low: tuple[float, float, float] = (0.30, -0.20, 0.22)
        init_tcp_high: tuple[float, float, float] = (0.50, 0.20, 0.40)
        init_yaw: float = Field(0.5, ge=0, le=1.5)
        # the real arm's options are read by ravla_ur5e.rtde (robot address etc.)
        rtde: dict[str, Any] = Field(default_factory=dict)

        @field_validator("cameras")
        @classmethod
        def _known(cls, v: list[str]) -> list[str]:
            bad = [c for c in v if c not in CAMERAS]
            if bad or not v:
                raise ValueError(f"unknown camera(s) {bad or v}; cameras: {', '.join(CAMERAS)}")
            return v

    # robots `ravla run --robot` can drive besides the twin ("sim"), and how each one's options are made
    robots = {"ur5e-rtde": "a UR5e (or a controller speaking RTDE) at --host, through ur_rtde"}

    @classmethod
    def robot_options(cls, options: UR5e.Options, robot: str, host: str | None) -> UR5e.Options:
        """The spec's options, re-validated, for driving ``robot`` (a key of ``robots``)."""
        if not host:
            raise RavlaError(f"--robot {robot} needs --host (the controller's address)", where="--host")
        data = options.model_dump()
        data.update(backend="rtde", rtde={**data["rtde"], "host": host})
        return cls.Options.model_validate(data)

    def __init__(self, options: UR5e.Options | None = None, **context: Any):
        self.options = options or UR5e.Options()

    def spec(self) -> EmbodimentSpec:
        from ravla_ur5e.env import ACTION_NAMES, ACTION_RANGE, STATE_NAMES
        from ravla_ur5e.scene import CONTROL_HZ

        s = self.options.image_size
        return EmbodimentSpec(
            ACTION_NAMES,
            STATE_NAMES,
            tuple(self.options.cameras),
            (s, s),
            CONTROL_HZ,
            action_range=ACTION_RANGE,
            binary_actions=(ACTION_NAMES.index("gripper"),),
        )

    def tasks(self) -> dict[str, TaskInfo]:
        from ravla_ur5e.tasks import TASKS

        return {k: t.info for k, t in TASKS.items()}

    def groups(self) -> dict[str, list[str]]:
        from ravla_ur5e.tasks import groups

        return groups()

    def make_env(self, task: str, seed: int, *, render: bool = True) -> Env:
        if self.options.backend == "rtde":
            try:
                rtde = importlib.import_module("ravla_ur5e.rtde")
            except ImportError as exc:
                raise RavlaError(
                    f"the rtde backend lives in ravla_ur5e.rtde, which failed to import: {exc}",
                    where="embodiment.backend",
                ) from None
            make = getattr(rtde, "make_env", None)
            if make is None:
                raise RavlaError(
                    "the rtde backend is provided by ravla_ur5e.rtde (make_env), not installed here",
                    where="embodiment.backend",
                )
            return make(self, task, seed, render=render)
        from ravla_ur5e import env as sim_env
        from ravla_ur5e.tasks import TASKS

        if task not in TASKS:
            raise RavlaError(f"unknown ur5e task '{task}'; tasks: {', '.join(TASKS)}", where="tasks")
        o = self.options
        e = sim_env.SimEnv(
            TASKS[task],
            seed,
            image_size=self.options.image_size,
            cameras=tuple(self.options.cameras),
            render=render,
            init_joint_noise=self.options.init_joint_noise,
            init_tcp=(o.init_tcp_low, o.init_tcp_high, o.init_yaw),
        )
        return e

    def expert(self, env: Env) -> Expert:
        from ravla_ur5e.env import SimEnv
        from ravla_ur5e.expert import PhaseExpert

        if not isinstance(env, SimEnv):
            raise RavlaError("scripted experts need the sim backend's privileged state", where="embodiment.backend")
        return PhaseExpert(env, env.taskdef.plan(env), retries=env.taskdef.retries)
