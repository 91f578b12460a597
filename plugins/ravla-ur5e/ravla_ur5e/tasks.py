"""The twin's tasks: the paper's four real-world tasks (table 2) and training tasks of the same motions.

Paper tasks, each with the sub-goal table 2 reports:

    stack-box      pick the small box (sub-goal), place it on the large box
    throw-trash    pick the trash (sub-goal), drop it into the red bin
    close-drawer   touch the drawer (sub-goal), push it closed
    press-pedal    touch the pedal (sub-goal), press it so the trash can's lid opens

Training tasks reuse those motions (pick, place, drop, push, press, pull) on other objects and goals,
so a held-out paper task is unseen while its motions are not.

Every task instance is fixed by its seed: object placement and yaw, 1-3 distractor objects, often
one distractor fixture (a bin, a drawer cabinet or a pedal can not used by the task), and the
arm's start pose (``SimEnv._start_pose``: a TCP drawn from a box, a tool yaw, joint noise). Layout:
free objects in the front area (x 0.33-0.56 m), fixtures in two back slots (x 0.56-0.74 m,
|y| 0.10-0.28 m, on either side). The ranges are wide enough that another seed's demonstration,
replayed open-loop, mostly misses (``ravla bench env``'s replay reference); ``focus`` names the
bodies whose poses make an instance (``SimEnv.layout``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ravla.embodiment import TaskInfo
from ravla_ur5e.env import SimEnv
from ravla_ur5e.expert import (
    CONTACT,
    GRASP_HOLD,
    LIFT,
    NEAR,
    RELEASE_HOLD,
    STILL,
    Phase,
    at,
    box_yaw,
    current_yaw,
    pick,
    place,
)
from ravla_ur5e.scene import DRAWER_FRONT_X, DRAWER_HALF, HANDLE_Z, Scene

Build = Callable[[Scene, np.random.Generator], dict]
Predicate = Callable[[SimEnv], bool]
Plan = Callable[[SimEnv], list[Phase]]


@dataclass(frozen=True)
class TaskDef:
    info: TaskInfo
    build: Build  # adds the task's objects to the scene; returns their layout
    success: Predicate
    subgoal: Predicate
    plan: Plan  # the scripted expert's phases
    paper: bool = False  # one of the paper's four (table 2)
    retries: int = 2  # times the expert may start its plan again (a lost grasp, a block off the line)
    focus: tuple[str, ...] = ()  # bodies whose start poses make the instance (SimEnv.layout)
    # control steps in a row the success predicate must hold before the episode succeeds: a final
    # state that stays (a drawer closed and let go), not one a passing bump touches for a moment
    hold: int = 1


# -- layout ---------------------------------------------------------------------------------------
FRONT = ((0.33, 0.56), (-0.26, 0.26))  # x, y ranges of free objects, m
SLOTS = ((0.10, 0.28), (-0.28, -0.10))  # y ranges of the two back fixture slots
CLEARANCE = 0.035  # m kept free around a free object for the open fingers
HOLD = 10  # control steps (1 s) a contact task's final state must hold, the arm clear of the fixture
# close-drawer: how far the drawer starts open (m), how closed counts (m), its runners' damping (N s/m),
# where the cabinet stands (x, m)
CLOSE_OPENING = (0.10, 0.18)
DRAWER_CLOSED = 0.005
DRAWER_DAMPING = 3000.0
DRAWER_X = (0.60, 0.72)
OPEN_DAMPING = 600.0  # open-drawer's runners, N s/m: pulled through a grasp, so softer than close-drawer's


class Layout:
    """Rejection sampling of non-overlapping axis-aligned footprints."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.taken: list[tuple[float, float, float, float]] = []  # xmin, xmax, ymin, ymax

    def reserve(self, x0: float, x1: float, y0: float, y1: float) -> None:
        self.taken.append((x0, x1, y0, y1))

    def free(self, x0: float, x1: float, y0: float, y1: float) -> bool:
        return all(x1 < a or x0 > b or y1 < c or y0 > d for a, b, c, d in self.taken)

    def place(self, half: float, region=FRONT, clearance: float = CLEARANCE) -> tuple[float, float]:
        (xa, xb), (ya, yb) = region
        r = half + clearance
        for _ in range(200):
            x, y = self.rng.uniform(xa, xb), self.rng.uniform(ya, yb)
            if self.free(x - r, x + r, y - r, y + r):
                self.reserve(x - r, x + r, y - r, y + r)
                return float(x), float(y)
        raise RuntimeError("no free spot on the table")  # a bug in a task's layout, not a user mistake

    def slots(self) -> list[tuple[float, float]]:
        """The two back slots in random order, as y ranges."""
        return [SLOTS[i] for i in self.rng.permutation(2)]


def _fixture_drawer(
    scene: Scene,
    lay: Layout,
    name: str,
    yr,
    opening: float,
    base: float = 0.0,
    damping: float = 8.0,
    x_range=(0.60, 0.72),
) -> dict:
    x, y = lay.rng.uniform(*x_range), lay.rng.uniform(*yr)
    hd, hw, _ = DRAWER_HALF
    scene.drawer(name, (x, y), opening, base=base, damping=damping)
    lay.reserve(x - hd - opening - 0.09, x + hd, y - hw - 0.02, y + hw + 0.02)
    return {"pos": (x, y)}


def _fixture_can(scene: Scene, lay: Layout, name: str, yr) -> dict:
    x, y = lay.rng.uniform(0.60, 0.74), lay.rng.uniform(*yr)
    scene.pedal_can(name, (x, y))
    lay.reserve(x - 0.24, x + 0.09, y - 0.09, y + 0.09)
    return {"pos": (x, y)}


def _fixture_bin(scene: Scene, lay: Layout, name: str, yr, colour: str) -> dict:
    x, y = lay.rng.uniform(0.56, 0.72), lay.rng.uniform(*yr)
    scene.bin(name, (x, y), 0.08, 0.1, colour)
    lay.reserve(x - 0.1, x + 0.1, y - 0.1, y + 0.1)
    return {"pos": (x, y)}


DISTRACTORS = (  # (kind, colour): small free objects
    ("box", "purple"),
    ("cyl", "yellow"),
    ("box", "cyan"),
    ("cyl", "orange"),
    ("box", "pink"),
    ("cyl", "green"),
)


def _distractor_fixture(scene: Scene, lay: Layout, fixtures: set[str], slot) -> None:
    """Maybe (60 %) one fixture the task does not use, in the free back slot; placed before objects."""
    rng = lay.rng
    if rng.random() < 0.6:
        choice = [f for f in ("bin", "drawer", "can") if f not in fixtures]
        kind = choice[rng.integers(len(choice))]
        if kind == "bin":
            _fixture_bin(scene, lay, "other_bin", slot, "grey")
        elif kind == "drawer":
            _fixture_drawer(scene, lay, "other_drawer", slot, 0.0)
        else:
            _fixture_can(scene, lay, "other_can", slot)


def _distractors(scene: Scene, lay: Layout, avoid: set[str]) -> None:
    """1-3 small objects whose colours are not the task's."""
    rng = lay.rng
    pool = [d for d in DISTRACTORS if d[1] not in avoid]
    for i in rng.permutation(len(pool))[: rng.integers(1, 4)]:
        kind, colour = pool[i]
        half = float(rng.uniform(0.018, 0.024))
        try:
            x, y = lay.place(half)
        except RuntimeError:
            continue  # a crowded table just gets fewer distractors
        if kind == "box":
            scene.box(f"distractor_{colour}", (x, y), (half, half, half), colour, yaw=float(rng.uniform(-0.8, 0.8)))
        else:
            scene.cylinder(f"distractor_{colour}", (x, y), half, half * 1.4, colour)


# -- predicates -------------------------------------------------------------------------------
def lifted(body: str, rest_z: float, by: float = 0.03) -> Predicate:
    return lambda env: env.held(body) and env.body_pos(body)[2] > rest_z + by


def released(env: SimEnv, body: str) -> bool:
    return not env.touching(env.geoms_of(body))


def on_top(body: str, base: str, base_half: tuple[float, float, float], body_half_z: float) -> Predicate:
    """``body`` rests on ``base``'s top face, inside its footprint, and the gripper let go."""

    def pred(env: SimEnv) -> bool:
        p, b = env.body_pos(body), env.body_pos(base)
        c, s = np.cos(env.body_yaw(base)), np.sin(env.body_yaw(base))
        dx, dy = p[0] - b[0], p[1] - b[1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        top = b[2] + base_half[2]
        return (
            abs(lx) < base_half[0]
            and abs(ly) < base_half[1]
            and abs(p[2] - (top + body_half_z)) < 0.012
            and released(env, body)
        )

    return pred


def in_bin(body: str, bin_name: str, half: float = 0.08, height: float = 0.1) -> Predicate:
    def pred(env: SimEnv) -> bool:
        p, b = env.body_pos(body), env.body_pos(bin_name)
        return abs(p[0] - b[0]) < half and abs(p[1] - b[1]) < half and p[2] < height and released(env, body)

    return pred


# -- tasks --------------------------------------------------------------------------------------
def _pick_place_task(
    tid: str,
    instruction: str,
    *,
    obj: tuple,
    goal: tuple,
    paper: bool = False,
    max_steps: int = 300,
    subgoal: str = "pick",
) -> TaskDef:
    """Pick ``obj`` and put it on / into ``goal``.

    obj: (name, kind "box"|"cyl", colour, half (box half edge or cylinder radius), half height)
    goal: ("box", name, colour, (hx, hy, hz)) | ("bin", name, colour) | ("plate", name, colour, radius)
    """
    oname, okind, ocolour, ohalf, ohz = obj
    gkind, gname, gcolour = goal[:3]

    def build(scene: Scene, rng: np.random.Generator) -> dict:
        lay = Layout(rng)
        slots = lay.slots()
        fixtures = set()
        if gkind == "bin":
            _fixture_bin(scene, lay, gname, slots[0], gcolour)
            fixtures.add("bin")
        _distractor_fixture(scene, lay, fixtures, slots[1])
        if gkind == "bin":
            pass
        elif gkind == "box":
            hx, hy, hz = goal[3]
            x, y = lay.place(max(hx, hy) * 1.2, clearance=0.02)
            scene.box(gname, (x, y), (hx, hy, hz), gcolour, yaw=float(rng.uniform(-0.4, 0.4)), mass=0.8)
        else:
            x, y = lay.place(goal[3], clearance=0.01)
            scene.plate(gname, (x, y), goal[3], gcolour)
        x, y = lay.place(ohalf)
        if okind == "box":
            scene.box(oname, (x, y), (ohalf, ohalf, ohz), ocolour, yaw=float(rng.uniform(-0.7, 0.7)))
        else:
            scene.cylinder(oname, (x, y), ohalf, ohz, ocolour)
        _distractors(scene, lay, {ocolour, gcolour})
        return {}

    yaw = (lambda env: box_yaw(env, oname)) if okind == "box" else (lambda env: 0.0)
    grasp_z = max(ohz, 0.018)
    if gkind == "bin":
        success = in_bin(oname, gname)
        goal_pos = lambda env: env.body_pos(gname) * [1, 1, 0] + [0, 0, 0.1 + ohz + 0.04]  # noqa: E731
        lower = 0.0
    elif gkind == "box":
        hx, hy, hz = goal[3]
        success = on_top(oname, gname, (hx, hy, hz), ohz)
        goal_pos = lambda env: env.body_pos(gname) + [0, 0, hz + ohz + 0.006]  # noqa: E731
        lower = 0.0
    else:
        r = goal[3]

        def success(env):
            return (
                np.linalg.norm(env.body_pos(oname)[:2] - env.body_pos(gname)[:2]) < r * 0.75
                and abs(env.body_pos(oname)[2] - (0.008 + ohz)) < 0.01
                and released(env, oname)
            )

        goal_pos = lambda env: env.body_pos(gname) * [1, 1, 0] + [0, 0, 0.008 + ohz + 0.006]  # noqa: E731
        lower = 0.0

    def plan(env: SimEnv) -> list[Phase]:
        carry = 0.06 if gkind == "bin" else 0.1
        return pick(oname, grasp_z, yaw) + place(oname, goal_pos, carry_z=carry, lower=lower)

    info = TaskInfo(tid, instruction, max_steps, subgoal=f"{subgoal} {oname.replace('_', ' ')}")
    return TaskDef(info, build, success, lifted(oname, ohz), plan, paper, focus=(oname, gname))


def _drawer_task(tid: str, instruction: str, *, close: bool, paper: bool = False) -> TaskDef:
    name = "drawer"

    def build(scene: Scene, rng: np.random.Generator) -> dict:
        lay = Layout(rng)
        slots = lay.slots()
        opening = float(rng.uniform(*CLOSE_OPENING)) if close else float(rng.uniform(0.0, 0.01))
        # a plinth up to 8 cm: the front plate's height varies by more than the pads' margin on it
        _fixture_drawer(
            scene,
            lay,
            name,
            slots[0],
            opening,
            base=float(rng.uniform(0.0, 0.08)),
            damping=DRAWER_DAMPING if close else OPEN_DAMPING,
            x_range=DRAWER_X,
        )
        _distractor_fixture(scene, lay, {"drawer"}, slots[1])
        _distractors(scene, lay, set())
        return {}

    def front(env: SimEnv) -> np.ndarray:
        """The front plate's centre in the task frame (the drawer slides along x)."""
        c = env.body_pos(f"{name}_cabinet")
        return np.array([c[0] + DRAWER_FRONT_X - env.joint(name), c[1], c[2]])

    touching = lambda env: env.touching(env.geoms_of(name))  # noqa: E731
    if close:
        closed = lambda env: env.joint(name) < DRAWER_CLOSED  # noqa: E731
        success = lambda env: closed(env) and not touching(env)  # noqa: E731

        def plan(env: SimEnv) -> list[Phase]:
            z = 0.07  # pads across the front plate (0.012-0.108 m)
            start = lambda env: front(env) + [-0.06, 0, z]  # noqa: E731
            return [
                Phase("approach", at(lambda env: start(env) + [0, 0, 0.1]), 1.0, tol=0.015),
                Phase("descend", at(start), 1.0, speed=NEAR, tol=0.008, max_steps=80),
                Phase(
                    "push",
                    at(lambda env: front(env) + [0.04, 0, z]),
                    1.0,
                    speed=CONTACT,
                    tol=0.005,
                    until=closed,
                    max_steps=150,
                ),
                Phase(
                    "retreat",
                    at(lambda env: env.tcp_pose()[0] * [1, 1, 0] + [-0.08, 0, 0.2]),
                    -1.0,
                    speed=LIFT,
                    tol=0.02,
                    max_steps=30,
                ),
            ]

        sub = "touch drawer"
    else:
        pulled = lambda env: env.joint(name) > 0.1  # noqa: E731
        success = lambda env: pulled(env) and not touching(env)  # noqa: E731

        def plan(env: SimEnv) -> list[Phase]:
            grip = lambda env: front(env) + [0, 0, HANDLE_Z - 0.002]  # noqa: E731
            half_pi = np.pi / 2  # fingers close along x, across the handle bar
            return [
                Phase("approach", at(lambda env: grip(env) + [0, 0, 0.1], half_pi), -1.0, tol=0.015),
                Phase("descend", at(grip, half_pi), -1.0, speed=NEAR, tol=0.004, max_steps=80),
                Phase("close", at(grip, half_pi), 1.0, speed=STILL, tol=0.05, hold=GRASP_HOLD, max_steps=15),
                Phase(
                    "pull",
                    at(lambda env: grip(env) + [-0.05, 0, 0], half_pi),
                    1.0,
                    speed=CONTACT,
                    tol=0.005,
                    until=lambda env: env.joint(name) > 0.13,
                    max_steps=150,
                ),
                Phase("release", lambda env: (env.tcp_pose()[0], current_yaw(env)), -1.0, tol=1.0, hold=RELEASE_HOLD),
                Phase(
                    "retreat",
                    at(lambda env: env.tcp_pose()[0] * [1, 1, 0] + [-0.04, 0, HANDLE_Z + 0.1], half_pi),
                    -1.0,
                    speed=LIFT,
                    tol=0.02,
                    max_steps=30,
                ),
            ]

        sub = "touch drawer"
    return TaskDef(
        TaskInfo(tid, instruction, 300 if close else 330, subgoal=sub),
        build,
        success,
        touching,
        plan,
        paper,
        focus=(name,),
        hold=HOLD,
    )


def _pedal_task() -> TaskDef:
    name = "can"

    def build(scene: Scene, rng: np.random.Generator) -> dict:
        lay = Layout(rng)
        slots = lay.slots()
        _fixture_can(scene, lay, name, slots[0])
        _distractor_fixture(scene, lay, {"can"}, slots[1])
        _distractors(scene, lay, set())
        return {}

    touching = lambda env: env.touching(env.geoms_of(f"{name}_pedalbody"))  # noqa: E731

    def success(env: SimEnv) -> bool:
        """The gripper holds the pedal down (0.14 of its 0.25 rad) and the lid is open: a lid flung up by
        a knock on the pedal swings open for a while after the pedal sprang back, and an arm link
        falling across the pedal is no press."""
        return (
            env.joint(f"{name}_lid") > 0.6
            and env.joint(f"{name}_pedal") > 0.14
            and env.touching(env.geoms_of(f"{name}_pedalbody"), by=env.gripper_geoms)
        )

    def press_point(env: SimEnv) -> np.ndarray:
        c = env.body_pos(name)
        return np.array([c[0] - 0.075 - 0.005 - 0.095, c[1], 0.0])

    def plan(env: SimEnv) -> list[Phase]:
        return [
            Phase("approach", at(lambda env: press_point(env) + [0, 0, 0.2]), 1.0, tol=0.015),  # over the can's lid
            Phase(
                "descend",
                at(lambda env: press_point(env) + [0, 0, 0.09]),
                1.0,
                speed=NEAR,
                tol=0.006,
                hold=GRASP_HOLD,
                max_steps=80,
            ),  # a look that the fingers are over the pedal before pressing
            # gently (3/4 of the contact pace): the lid swings up with the pedal
            Phase(
                "press",
                at(lambda env: press_point(env) + [0, 0, 0.012]),
                1.0,
                speed=0.75 * CONTACT,
                tol=0.004,
                until=success,
                max_steps=150,
            ),
            # kept pressing until the lid has stood open for HOLD steps: a stop before then is a jump in speed
            Phase("hold", at(lambda env: press_point(env) + [0, 0, 0.012]), 1.0, speed=CONTACT, tol=1.0, hold=HOLD),
        ]

    info = TaskInfo("press-pedal", "press the pedal to open the trash can", 170, subgoal="touch pedal")
    return TaskDef(info, build, success, touching, plan, paper=True, focus=(name,), hold=HOLD)


def _button_task() -> TaskDef:
    name = "button"

    def build(scene: Scene, rng: np.random.Generator) -> dict:
        lay = Layout(rng)
        slots = lay.slots()
        _distractor_fixture(scene, lay, set(), slots[0])
        x, y = lay.place(0.045, clearance=0.03)
        scene.button(name, (x, y), "orange")
        _distractors(scene, lay, {"orange"})
        return {}

    success = lambda env: env.joint(name) < -0.01  # noqa: E731
    touching = lambda env: env.touching(env.geoms_of(name))  # noqa: E731
    top = lambda env: env.body_pos(name) * [1, 1, 0] + [0, 0, 0.064]  # noqa: E731

    def plan(env: SimEnv) -> list[Phase]:
        return [
            Phase("approach", at(lambda env: top(env) + [0, 0, 0.12]), 1.0, tol=0.015),
            Phase("descend", at(lambda env: top(env) + [0, 0, 0.03]), 1.0, speed=NEAR, tol=0.008, max_steps=80),
            Phase(
                "press",
                at(lambda env: top(env) - [0, 0, 0.02]),
                1.0,
                speed=CONTACT,
                tol=0.004,
                until=success,
                max_steps=120,
            ),
            Phase("hold", at(lambda env: top(env) - [0, 0, 0.02]), 1.0, tol=1.0, hold=1),
        ]

    return TaskDef(
        TaskInfo("press-button", "press the orange button", 150, subgoal="touch button"),
        build,
        success,
        touching,
        plan,
        focus=(name,),
        hold=HOLD,
    )


def _push_task() -> TaskDef:
    obj, mark, half = "block", "mark", 0.025

    def build(scene: Scene, rng: np.random.Generator) -> dict:
        lay = Layout(rng)
        slots = lay.slots()
        _distractor_fixture(scene, lay, set(), slots[0])
        for _ in range(100):
            x, y = rng.uniform(0.36, 0.52), rng.uniform(-0.2, 0.2)
            ang = rng.uniform(0, 2 * np.pi)
            dist = rng.uniform(0.12, 0.18)
            gx, gy = x + dist * np.cos(ang), y + dist * np.sin(ang)
            box = (min(x, gx) - 0.09, max(x, gx) + 0.09, min(y, gy) - 0.09, max(y, gy) + 0.09)
            if 0.33 < gx < 0.56 and -0.24 < gy < 0.24 and lay.free(*box):
                break
        scene.box(obj, (x, y), (half, half, half), "cyan", yaw=float(rng.uniform(-0.3, 0.3)))
        scene.mark(mark, (gx, gy), 0.03, "green")
        lay.reserve(*box)  # the block's path and the mark stay clear of distractors
        _distractors(scene, lay, {"cyan", "green"})
        return {}

    def dist(env: SimEnv) -> float:
        return float(np.linalg.norm(env.body_pos(obj)[:2] - env.body_pos(mark)[:2]))

    success = lambda env: dist(env) < 0.025  # noqa: E731
    touching = lambda env: env.touching(env.geoms_of(obj))  # noqa: E731

    def direction(env: SimEnv) -> np.ndarray:
        d = (env.body_pos(mark) - env.body_pos(obj)) * [1, 1, 0]
        return d / max(np.linalg.norm(d), 1e-6)

    def behind(env: SimEnv, back: float) -> np.ndarray:
        return env.body_pos(obj) * [1, 1, 0] - direction(env) * back + [0, 0, 0.022]

    def push_yaw(env: SimEnv) -> float:
        u = direction(env)  # fingers (closing axis y) across the push direction: a wide pusher
        return float((np.arctan2(u[1], u[0]) + np.pi / 2) % np.pi - np.pi / 2)

    yaw0 = {}

    def approach_yaw(env: SimEnv) -> float:
        yaw0["yaw"] = push_yaw(env)
        return yaw0["yaw"]

    def fixed_yaw(env: SimEnv) -> float:
        """The push yaw as chosen during the approach, held while descending and pushing."""
        return yaw0.get("yaw", push_yaw(env))

    def misaligned(env: SimEnv) -> bool:
        """The block slid off the pusher's line: lift and approach again."""
        v = (env.body_pos(obj) - env.tcp_pose()[0])[:2]
        return float(v @ direction(env)[:2]) < 0.85 * float(np.linalg.norm(v))

    def plan(env: SimEnv) -> list[Phase]:
        yaw0.clear()
        start = lambda env: behind(env, half + 0.045)  # noqa: E731
        # half-closed (gripper 0, 30 mm gap): the two pads press the face at two points
        return [
            Phase("approach", at(lambda env: start(env) + [0, 0, 0.1], approach_yaw), 0.0, tol=0.015),
            Phase("descend", at(start, fixed_yaw), 0.0, speed=NEAR, tol=0.006, max_steps=80),
            Phase(
                "push",
                at(lambda env: behind(env, half + 0.005) + direction(env) * 0.02, fixed_yaw),
                0.0,
                speed=CONTACT,
                tol=0.002,
                until=success,
                max_steps=200,
                abort=misaligned,
            ),
            Phase(
                "retreat",
                at(lambda env: env.tcp_pose()[0] - direction(env) * 0.03 * [1, 1, 0] + [0, 0, 0.03], fixed_yaw),
                0.0,
                speed=LIFT,
                tol=0.01,
                max_steps=10,
            ),
        ]

    return TaskDef(
        TaskInfo("push-to-mark", "push the cyan block to the green mark", 300, subgoal="touch block"),
        build,
        success,
        touching,
        plan,
        retries=4,
        focus=(obj, mark),
    )


def _lift_task() -> TaskDef:
    obj, half = "block", 0.025

    def build(scene: Scene, rng: np.random.Generator) -> dict:
        lay = Layout(rng)
        slots = lay.slots()
        _distractor_fixture(scene, lay, set(), slots[0])
        x, y = lay.place(half)
        scene.box(obj, (x, y), (half, half, half), "orange", yaw=float(rng.uniform(-0.7, 0.7)))
        _distractors(scene, lay, {"orange"})
        return {}

    success = lambda env: env.held(obj) and env.body_pos(obj)[2] > 0.12  # noqa: E731

    def plan(env: SimEnv) -> list[Phase]:
        yaw = lambda env: box_yaw(env, obj)  # noqa: E731
        return pick(obj, half, yaw, clear=0.15)

    return TaskDef(
        TaskInfo("lift-block", "pick up the orange block", 170, subgoal="grasp block"),
        build,
        success,
        lambda env: env.held(obj),
        plan,
        focus=(obj,),
    )


def all_tasks() -> dict[str, TaskDef]:
    tasks = [
        # the paper's four (table 2)
        _pick_place_task(
            "stack-box",
            "put the small box on the large box",
            paper=True,
            obj=("small_box", "box", "blue", 0.022, 0.022),
            goal=("box", "large_box", "brown", (0.05, 0.05, 0.035)),
        ),
        _pick_place_task(
            "throw-trash",
            "throw the trash into the red bin",
            paper=True,
            obj=("trash", "cyl", "white", 0.022, 0.03),
            goal=("bin", "red_bin", "red"),
        ),
        _drawer_task("close-drawer", "close the drawer", close=True, paper=True),
        _pedal_task(),
        # training tasks of the same motions
        _pick_place_task(
            "stack-cubes",
            "put the red cube on the green cube",
            obj=("red_cube", "box", "red", 0.022, 0.022),
            goal=("box", "green_cube", "green", (0.028, 0.028, 0.028)),
        ),
        _pick_place_task(
            "put-block-bin",
            "put the yellow block in the blue bin",
            obj=("yellow_block", "box", "yellow", 0.02, 0.03),
            goal=("bin", "blue_bin", "blue"),
        ),
        _pick_place_task(
            "cup-on-plate",
            "put the green cup on the plate",
            obj=("green_cup", "cyl", "green", 0.024, 0.04),
            goal=("plate", "plate", "pink", 0.07),
        ),
        _pick_place_task(
            "block-on-plate",
            "put the purple block on the plate",
            obj=("purple_block", "box", "purple", 0.022, 0.022),
            goal=("plate", "plate", "white", 0.07),
        ),
        _drawer_task("open-drawer", "open the drawer", close=False),
        _push_task(),
        _button_task(),
        _lift_task(),
    ]
    return {t.info.id: t for t in tasks}


TASKS = all_tasks()
PAPER_FOUR = tuple(t for t, d in TASKS.items() if d.paper)
TRAIN_EXTRA = tuple(t for t, d in TASKS.items() if not d.paper)


def groups() -> dict[str, list[str]]:
    """Named task groups (usable in a spec's ``tasks.train`` / ``tasks.held_out``).

    paper-four            the paper's four real-world tasks
    train-extra           the training tasks that are not among the four
    all                   every task
    loo-<task>-train      leave-one-out (paper sec. 4.1): the other three of the four + train-extra
    loo-<task>-heldout    the one held-out task
    heldout               the paper's four, to evaluate a policy trained on train-extra only
    """
    g: dict[str, list[str]] = {
        "paper-four": list(PAPER_FOUR),
        "train-extra": list(TRAIN_EXTRA),
        "all": list(TASKS),
        "heldout": list(PAPER_FOUR),
    }
    for t in PAPER_FOUR:
        g[f"loo-{t}-train"] = [o for o in PAPER_FOUR if o != t] + list(TRAIN_EXTRA)
        g[f"loo-{t}-heldout"] = [t]
    return g
