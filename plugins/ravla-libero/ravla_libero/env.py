"""One LIBERO task instance (task, seed) behind ravla's ``Env`` protocol.

Which initial state a seed gets:
- eval seeds (``seed >= SEED_BASE["eval"]``): upstream's fixed init state number
  ``(seed - SEED_BASE["eval"]) % 50``, set exactly as upstream's evaluation does (seed, reset,
  ``set_init_state``), so trial i of an evaluation is LIBERO's trial i;
- train and context seeds: a fresh placement drawn by the task's own bddl samplers (``env.seed(seed)``
  then a *hard* ``reset``), the same distribution upstream drew its init states from, so a context
  demonstration never starts where an evaluation episode starts.

Upstream's traps handled here: ``env.sim`` is replaced on every hard reset, so it is never cached.
We build with ``hard_reset=False`` (one sim per env, resets 3× faster), which is right for eval
seeds — ``set_init_state`` then sets every body — but a soft reset samples objects that start on a
fixture (a bowl on the stove or on a cabinet) from stale fixture poses: they appear at the robot's
base, 1 m up. Sampled placements therefore always take a hard reset.
images are turned right side up (rotated 180°) in :mod:`ravla_libero.observation`.
"""

from __future__ import annotations

import atexit
import gc
import logging
import weakref
from collections.abc import Callable
from typing import Any

import numpy as np

from ravla.embodiment import SEED_BASE, Observation, TaskInfo
from ravla_libero.observation import CAMERAS, observation
from ravla_libero.suites import LiberoTask

log = logging.getLogger(__name__)

NOOP = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)  # hold still, gripper open
# a frame darker than this is a failed render, not a scene: the lost-framebuffer frames measured
# 0.0-0.1, LIBERO's scenes 100-125 (agentview) and the wrist camera's close-ups far above 1
BLACK = 1.0


def build_control_env(task: LiberoTask, *, cameras: tuple[str, ...], image_size: int, render: bool) -> Any:
    """LIBERO's ``ControlEnv`` for a task: Panda, OSC_POSE, 20 Hz (upstream's defaults)."""
    from libero.libero.envs.env_wrapper import ControlEnv

    kwargs: dict[str, Any] = dict(
        bddl_file_name=str(task.bddl),
        hard_reset=False,
        has_renderer=False,
        control_freq=20,
        horizon=10_000,
        ignore_done=True,  # ravla counts steps itself (TaskInfo.max_steps)
    )
    if render and cameras:
        kwargs.update(
            has_offscreen_renderer=True,
            use_camera_obs=True,
            camera_names=[CAMERAS[c] for c in cameras],
            camera_heights=image_size,
            camera_widths=image_size,
        )
    else:
        kwargs.update(has_offscreen_renderer=False, use_camera_obs=False, camera_names=[])
    if render and cameras:
        render_in_own_context()
    control = ControlEnv(**kwargs)
    if render and cameras:
        _track_gl(control)
    return control


def render_in_own_context() -> None:
    """Make robosuite's offscreen render contexts current before they render or read pixels.

    robosuite's ``MjRenderContext.render`` / ``read_pixels`` run in whatever GL context is current
    (MuJoCo's own ``mujoco.Renderer`` makes its context current first), and the current one changes
    behind an env's back: building another env makes the new context current, and a context
    garbage-collected or freed anywhere in the process calls ``eglReleaseThread``, which leaves
    none current. An env rendering then drew black frames, or the previous camera's image (the
    wrist view in the agentview image), for the rest of its rollout (tests/test_render_contexts.py).
    Freeing a context has the same trap: its ``MjrContext.free`` deletes GL objects by name in the
    current context, so closing a kept env while another env's context was current destroyed that
    env's framebuffers, and it rendered black in every later trial. Freeing makes its own context
    current first. Patched once per process, on the class, for every env.
    """
    from robosuite.utils import binding_utils

    cls = binding_utils.MjRenderContext
    if getattr(cls, "_ravla_own_context", False):
        return
    render, read_pixels, free = cls.render, cls.read_pixels, cls.__del__

    def render_current(self: Any, *args: Any, **kwargs: Any) -> Any:
        self.gl_ctx.make_current()
        return render(self, *args, **kwargs)

    def read_pixels_current(self: Any, *args: Any, **kwargs: Any) -> Any:
        self.gl_ctx.make_current()
        return read_pixels(self, *args, **kwargs)

    def free_current(self: Any) -> None:
        # MjrContext.free deletes its framebuffers and textures by GL name in the *current* context:
        # with another env's context current, it deleted that env's (the same names), and the other
        # env rendered black from then on
        gl = getattr(self, "gl_ctx", None)
        if gl is not None and getattr(gl, "_context", True):
            gl.make_current()
        free(self)

    cls.render, cls.read_pixels, cls.__del__ = render_current, read_pixels_current, free_current
    cls._ravla_own_context = True


_RENDERING: weakref.WeakSet[Any] = weakref.WeakSet()  # built envs that hold an EGL/OSMesa context
_exit_hook = False


def _track_gl(control: Any) -> None:
    """Free the GL contexts of envs still alive at exit before robosuite terminates the EGL display.

    robosuite registers ``eglTerminate`` with ``atexit`` when it creates its first context; contexts
    garbage-collected after that (an unclosed env's sim and render context reference each other, so
    they wait for the cycle collector) print an ``EGL_NOT_INITIALIZED`` traceback each. atexit runs
    last-registered first, so a hook registered after robosuite's (after the first build) runs
    before it.
    """
    global _exit_hook
    _RENDERING.add(control)
    if not _exit_hook:
        atexit.register(_free_all_gl)
        _exit_hook = True


def _free_all_gl() -> None:
    # envs dropped unclosed leave a sim <-> render-context cycle: collect it while EGL is still up
    gc.collect()
    for control in list(_RENDERING):
        sim = getattr(getattr(control, "env", None), "sim", None)
        ctx = getattr(sim, "_render_context_offscreen", None)
        gl = getattr(ctx, "gl_ctx", None)
        if gl is not None and hasattr(gl, "free"):
            try:
                gl.free()
            except Exception as e:  # noqa: BLE001 - exiting anyway; one line, not a traceback
                log.debug("freeing a GL context at exit: %s", e)
    _RENDERING.clear()


def init_index(seed: int) -> int | None:
    """Upstream init-state number for an eval seed, None for train/context seeds (sampled placement)."""
    return (seed - SEED_BASE["eval"]) % 50 if seed >= SEED_BASE["eval"] else None


def _blank(camera_name: str | None = None, width: int = 0, height: int = 0, depth: bool = False, **_: Any) -> Any:
    """``MjSim.render``'s result shape, all zeros: what a blind step's camera sensors get."""
    img = np.zeros((height, width, 3), np.uint8)
    return (img, np.zeros((height, width), np.float32)) if depth else img


def single_sample(sim: Any) -> None:
    """Re-create the offscreen context without multisampling (robosuite's default is 4 samples).

    On llvmpipe the 4x MSAA buffer costs about as much as the scene itself: a kitchen step with two
    128x128 cameras rendered 3.1 steps/s with it and 6.3 without (docs/embodiments/libero.md).
    """
    ctx = getattr(sim, "_render_context_offscreen", None)
    if ctx is None or ctx.con.offSamples == 0:
        return
    sim.model.vis.quality.offsamples = 0
    ctx.gl_ctx.make_current()
    ctx.con.free()
    ctx._set_mujoco_context_and_buffers()


class LiberoEnv:
    """Observation: ``{"images": {cam: (H, W, 3) uint8}, "state": (8,) float32, "instruction": str}``;
    action (7,) OSC_POSE deltas in [-1, 1] (see :mod:`ravla_libero.observation`)."""

    def __init__(
        self,
        task: LiberoTask,
        seed: int,
        control: Any,
        *,
        cameras: tuple[str, ...],
        init_state: np.ndarray | None,
        settle_steps: int,
        no_reflections: bool,
        release: Callable[[Any], None],
        multisampling: bool = False,
    ):
        self.libero_task = task
        self.task: TaskInfo = task.info
        self.seed = seed
        self._control = control
        self._cameras = cameras
        self._init_state = init_state
        self._settle_steps = settle_steps
        self._no_reflections = no_reflections
        self._multisampling = multisampling
        self._release = release
        self.raw: dict[str, np.ndarray] = {}  # LIBERO's last raw observation (privileged, for experts)

    @property
    def robosuite_env(self) -> Any:
        """The live robosuite env (its ``.sim`` may change on reset: read it through here, every time)."""
        if self._control is None:
            raise RuntimeError("LiberoEnv used after close()")
        return self._control.env

    def reset(self) -> Observation:
        c = self._control
        c.seed(self.seed)  # LIBERO seeds numpy's global RNG; fixtures are placed from it even for init states
        c.env.hard_reset = self._init_state is None  # a sampled placement needs the fresh model (module doc)
        raw = c.reset()
        if self._no_reflections:
            # Reflective materials cost a second render pass in the kitchen scenes (see docs).
            c.env.sim.model.mat_reflectance[:] = 0
        if not self._multisampling:
            single_sample(c.env.sim)
        if self._init_state is not None:
            raw = c.set_init_state(self._init_state)
        for _ in range(self._settle_steps):  # let objects settle, as upstream evaluations do
            raw, _, _, _ = c.step(NOOP)
        self.raw = raw
        return self._observed()

    def _advance(self, action: np.ndarray) -> None:
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(7), -1.0, 1.0)  # (7,)
        self.raw, _, _, _ = self._control.step(a)

    def step(self, action: np.ndarray) -> Observation:
        self._advance(action)
        return self._observed()

    def _observed(self) -> Observation:
        obs = observation(self.raw, self._cameras, self.task.instruction)
        for cam, img in obs["images"].items():
            if img.mean() < BLACK:
                # not a user mistake but a rendering bug: loud, instead of a rollout that runs blind
                raise RuntimeError(
                    f"LIBERO task {self.task.id}, seed {self.seed}: camera {cam} rendered a black frame (mean "
                    f"intensity {img.mean():.2f} of 255), a failed GL render (docs/embodiments/libero.md, traps)"
                )
        return obs

    def step_blind(self, action: np.ndarray) -> None:
        """A step whose observation nobody reads: physics and privileged state, no camera renders.

        robosuite renders a camera when its image observable samples, on its own clock; for this
        step ``sim.render`` hands back blank frames instead, so every observable keeps its clock
        and the next ``step`` renders exactly when and what an uninterrupted run would.
        """
        sim = self.robosuite_env.sim
        sim.render = _blank  # an instance attribute over MjSim.render, for this step only
        try:
            self._advance(action)
        finally:
            del sim.render

    def success(self) -> bool:
        return bool(self._control.check_success())  # LIBERO's own goal check

    def holds(self, predicate: tuple[str, ...]) -> bool:
        """Whether one bddl predicate, e.g. ``("open", "wooden_cabinet_1_middle_region")``, holds now."""
        return bool(self.robosuite_env._eval_predicate(list(predicate)))

    def subgoal(self) -> bool:
        """The first conjunct of a multi-part goal (libero_10); the whole goal otherwise."""
        goal = self.libero_task.goal
        return self.holds(goal[0]) if len(goal) > 1 else self.success()

    def close(self) -> None:
        if self._control is not None:
            self._release(self._control)
            self._control = None
