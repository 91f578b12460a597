"""Scripted LIBERO experts with privileged state: a plan of skills built from the task's bddl goal.

Each goal conjunct becomes a skill, in execution order (:func:`ravla_libero.suites.execution_order`):

    On(obj, target) / In(obj, region)   pick-and-place (rim grasp for bowls, mugs and other wide
                                        objects; a push for "push the plate ...")
    Open(region) / Close(region)        pull or push a drawer by its handle, swing a microwave door
    TurnOn(stove)                       turn the stove's knob

Skills are generators that yield one action (7,) per control step and read the scene live each step,
so the expert reacts to where things really are. When the plan is done it holds still.
"""

from __future__ import annotations

import logging
from collections.abc import Generator, Iterator
from typing import Any

import numpy as np

from ravla.embodiment import Observation
from ravla_libero.scene import Joint, Scene

log = logging.getLogger(__name__)

Actions = Generator[np.ndarray, None, bool]  # a skill: yields actions, returns whether it got there

POS_SCALE = 0.05  # m per unit action: robosuite's OSC_POSE output_max for position
ROT_SCALE = 0.5  # rad per unit action
OPEN, CLOSE = -1.0, 1.0
MAX_WIDTH = 0.075  # widest object the Panda's fingers close across (its stroke is 0.08 m)
DOWN = np.array([0.0, 0.0, -1.0])
CLOSE_TILT = np.radians(45)  # fingers pointing into the cabinet and this far down, to push a drawer shut
GRASP_TRIES = 2
DRAWER_GAP = 0.012  # m between a dropped object and a drawer's front wall
WRIST_MARGIN = 0.05  # rad kept from the wrist joint's limits
WRIST_SLACK = 0.3  # rad: a smaller turn against the limit is a correction, not worth turning the hand round


def axis_angle(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → axis-angle (3,)."""
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    if np.pi - angle < 1e-4:  # 180°: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(R) + 1) / 2, 0))
        k = int(np.argmax(axis))
        axis[[i for i in range(3) if i != k]] *= np.sign(R[k, [i for i in range(3) if i != k]] + 1e-12)
        return axis / np.linalg.norm(axis) * angle
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return v / (2 * np.sin(angle)) * angle


def horizontal(v: np.ndarray) -> np.ndarray:
    h = np.array([v[0], v[1], 0.0])
    n = np.linalg.norm(h)
    return h / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


class Motion:
    """Closed-loop moves of the grip site: position + a top-down orientation with a finger axis."""

    def __init__(self, scene: Scene):
        self.s = scene
        self.grip = OPEN
        self.axis = horizontal(scene.eef_mat()[:, 0])  # fingers' closing axis to hold
        self.approach = DOWN.copy()  # where the fingers point; horizontal to grasp a drawer handle

    def action(self, target: np.ndarray, *, gain: float = 12.0, max_speed: float = 1.0) -> np.ndarray:
        a = np.zeros(7)
        a[:3] = np.clip((target - self.s.eef()) * gain, -max_speed, max_speed)
        R = self.s.eef_mat()
        a[3:6] = np.clip(axis_angle(self.target_rotation(R) @ R.T) / ROT_SCALE * 0.8, -1.0, 1.0)
        a[6] = self.grip
        return a

    def target_rotation(self, R: np.ndarray) -> np.ndarray:
        """The grip site's wanted frame: fingers along ``axis`` (either sign: they are symmetric),
        pointing along ``approach``."""
        z = self.approach / np.linalg.norm(self.approach)
        x = self.axis - (self.axis @ z) * z
        if np.linalg.norm(x) < 1e-3:  # finger axis along the approach: keep the fingers as they are
            x = R[:, 0] - (R[:, 0] @ z) * z
        x = x / np.linalg.norm(x)
        if float(x @ R[:, 0]) < 0:
            x = -x
        near, far = (np.column_stack([v, np.cross(z, v), z]) for v in (x, -x))
        # The fingers are symmetric, so the nearer of the two frames is wanted — unless reaching it
        # turns the wrist past its limit (the OSC then stalls there and drifts): then the other way.
        q, lo, hi = self.s.wrist()
        turn = float(axis_angle(near @ R.T) @ R[:, 2])  # ≈ the wrist joint's change
        past = q + turn > hi - WRIST_MARGIN if turn > 0 else q + turn < lo + WRIST_MARGIN
        return far if past and abs(turn) > WRIST_SLACK else near

    def rot_error(self) -> float:
        R = self.s.eef_mat()
        return float(np.linalg.norm(axis_angle(self.target_rotation(R) @ R.T)))

    def set_axis(self, axis: np.ndarray) -> None:
        self.axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)

    def go(
        self,
        target: np.ndarray,
        *,
        tol: float = 0.01,
        steps: int = 60,
        gain: float = 12.0,
        max_speed: float = 1.0,
        rot_tol: float = 0.1,
    ) -> Actions:
        target = np.asarray(target, dtype=float)
        for _ in range(steps):
            if np.linalg.norm(target - self.s.eef()) < tol and self.rot_error() < rot_tol:
                return True
            yield self.action(target, gain=gain, max_speed=max_speed)
        return False

    def set_grip(self, value: float, steps: int = 10) -> Actions:
        self.grip = value
        hold = self.s.eef()
        for _ in range(steps):
            yield self.action(hold)
        return True

    def wait_still(self, speed: float = 0.05, steps: int = 60) -> Actions:
        """Hold until no object moves faster than ``speed`` (m/s), so plans see where things rest."""
        hold = self.s.eef()
        for _ in range(steps):
            if self.s.fastest_object() < speed:
                return True
            yield self.action(hold)
        return False

    def wait(self, steps: int) -> Actions:
        hold = self.s.eef()
        for _ in range(steps):
            yield self.action(hold)
        return True


# -- skills ---------------------------------------------------------------------------------

# The Panda hand's collision box in the grip site's frame (x: finger axis, z: approach, down):
# measured from robosuite's panda_gripper.xml geoms, open fingers included.
HAND_LO, HAND_HI = np.array([-0.106, -0.033, -0.124]), np.array([0.106, 0.033, -0.02])
_HAND_POINTS = np.stack(
    np.meshgrid(np.linspace(0, 1, 9), np.linspace(0, 1, 3), np.linspace(0, 1, 4), indexing="ij"), -1
).reshape(-1, 3)


def hand_collisions(s: Scene, obj: str, grasp: np.ndarray, axis: np.ndarray) -> tuple[int, int]:
    """How many sample points of the hand, at ``grasp`` with fingers along ``axis``, fall inside the box
    of a geom of another object, and of a fixture (cabinets, drawers and handles, stoves)."""
    x = horizontal(axis)
    R = np.column_stack([x, np.cross(DOWN, x), DOWN])  # site frame in world
    pts = grasp + (HAND_LO + _HAND_POINTS * (HAND_HI - HAND_LO)) @ R.T  # (n, 3)
    hits = []
    for movable in (True, False):
        lo, hi = s.obstacle_boxes(exclude=obj, movable=movable)  # (g, 3) each
        inside = np.all((pts[None] >= lo[:, None]) & (pts[None] <= hi[:, None]), axis=2)  # (g, n)
        hits.append(int(inside.any(axis=0).sum()))
    return hits[0], hits[1]


def rotate_z(v: np.ndarray, angle: float) -> np.ndarray:
    c, si = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - si * v[1], si * v[0] + c * v[1], v[2]])


def grasp_plan(s: Scene, obj: str) -> tuple[np.ndarray, np.ndarray]:
    """Where the grip site goes to grasp ``obj`` (3,), and the fingers' closing axis (3,).

    Narrow objects are closed across their narrow side, 4.5 cm below their top (clear of lids and
    gables); the hand's yaw may turn up to 25° off that side to keep the palm clear of neighbours.
    Objects too wide to close across (bowls, plates, mugs) are pinched at the rim, on the clear side
    nearest the robot."""
    b = s.box(obj)
    ax, ay = horizontal(b.axes[:, 0]), horizontal(b.axes[:, 1])
    wx, wy = 2 * b.half[0], 2 * b.half[1]
    height = b.top - b.bottom
    candidates: list[tuple[float, np.ndarray, np.ndarray]] = []  # (preference, grasp, axis)
    if min(wx, wy) <= MAX_WIDTH:
        z = max(b.top - 0.045, b.bottom + min(0.01, height / 2))
        p = np.array([b.center[0], b.center[1], z])
        axes = (
            [(ax, wx, wy), (ay, wy, wx)] if max(wx, wy) <= MAX_WIDTH else [(ax, wx, wy) if wx <= wy else (ay, wy, wx)]
        )
        for axis, w_across, w_along in axes:
            for deg in range(-25, 26, 5):
                phi = np.radians(deg)
                if w_across * abs(np.cos(phi)) + w_along * abs(np.sin(phi)) > MAX_WIDTH:
                    continue
                candidates.append((abs(deg) / 25 + (w_across > min(wx, wy)) * 0.5, p, rotate_z(axis, phi)))
    elif "moka_pot" in obj:
        # Too wide across its body (8.2 cm): take the handle, the thin geom reaching furthest out.
        g, centre = s.handle_geom(obj)
        R = b.axes
        local = R.T @ (centre - s.pos(obj))
        thin = 0 if abs(local[0]) < abs(local[1]) else 1  # the handle sticks out along the other axis
        candidates.append((0.0, centre + np.array([0, 0, 0.01]), horizontal(R[:, thin])))
    else:
        u0 = horizontal(s.robot_base() - b.center)
        r = min(wx, wy) / 2
        for deg in range(-90, 91, 15):
            u = rotate_z(u0, np.radians(deg))
            q = b.center + u * (r - 0.012)
            candidates.append((abs(deg) / 90, np.array([q[0], q[1], b.top - 0.015]), u))
    hits = [hand_collisions(s, obj, g, a) for _, g, a in candidates]
    # Fixture boxes count only when some grasp avoids them: an object inside a drawer touches the
    # drawer's boxes from every side, and then the preferred side is the best guess.
    fixtures_matter = min(h[1] for h in hits) == 0
    scored = [
        (h[0], h[1] if fixtures_matter else 0, c[0], i) for i, (h, c) in enumerate(zip(hits, candidates, strict=True))
    ]
    best = min(scored)[-1]
    return candidates[best][1], candidates[best][2]


def place_target(
    s: Scene, obj: str, target: str, relation: str, slot: tuple[int, int] = (0, 1)
) -> tuple[np.ndarray, float]:
    """Where the held object's reference point (its body origin in xy) goes: (xy point (3,), release z of
    the object's bottom). ``slot`` (k, n): the goal puts n objects on this target and this is the k-th."""
    if s.is_body(target):
        b = s.box(target)
        return s.pos(target), b.top + 0.01
    p, half = s.pos(target), s.site_half(target)
    if relation == "on" and min(half[0], half[1]) > 0.05:
        p = side_by_side(s, obj, target, p, half, slot) if slot[1] > 1 else free_spot(s, target, p, half)
    if relation == "in":
        j = s.joint(target)
        if j is not None:  # a drawer's inside: just behind its front, dropped from 2.5 cm over its floor
            along, floor_top = s.drawer_inside(j)
            _, out = s.handle(j)
            r = float(max(s.box(obj).half[:2]))
            return p + out * (along - r - DRAWER_GAP - float(p @ out)), floor_top + 0.025
        return p, p[2] + half[2] + 0.02  # drop into the region from just above its top
    return p, p[2] + half[2] + 0.01


def side_by_side(
    s: Scene, obj: str, site: str, centre: np.ndarray, half: np.ndarray, slot: tuple[int, int]
) -> np.ndarray:
    """The k-th of n evenly spaced spots across a large region (both moka pots on one stove), along the
    region's axis nearest the held object's narrow side, so neighbours stand side by side."""
    k, n = slot
    R, b = s.site_mat(site), s.box(obj)
    narrow = horizontal(b.axes[:, int(np.argmin(b.half[:2]))])
    i = int(np.argmax(np.abs(R[:, :2].T @ narrow)))  # the region axis the objects line up along
    margin = min(0.025, half[i] / 2)
    t = (k / (n - 1) - 0.5) * 2 * (half[i] - margin)
    return centre + R[:, i] * t


def free_spot(s: Scene, site: str, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """The point of a large region (a stove's cook region) furthest from objects already on it; the
    centre when the region is empty."""
    R = s.site_mat(site)
    others = [
        s.pos(o)
        for o in s.rs.objects_dict
        if np.all(np.abs(R.T @ (s.pos(o) - centre))[:2] < half[:2]) and s.box(o).bottom < centre[2] + 0.1
    ]
    held = s.eef()
    others = [o for o in others if np.linalg.norm((o - held)[:2]) > 0.06]  # not the one in the hand
    if not others:
        return centre
    grid = np.linspace(-1, 1, 5)
    pts = [centre + R @ np.array([gx * (half[0] - 0.03), gy * (half[1] - 0.03), 0]) for gx in grid for gy in grid]
    return max(pts, key=lambda q: (min(np.linalg.norm((q - o)[:2]) for o in others), -np.linalg.norm(q - centre)))


def pick_place(s: Scene, mo: Motion, obj: str, target: str, relation: str, slot: tuple[int, int] = (0, 1)) -> Actions:
    start = s.box(obj)
    for attempt in range(GRASP_TRIES):  # a light bowl's rim can slip out from between the pads: again
        grasp, axis = grasp_plan(s, obj)
        mo.set_axis(axis)
        mo.approach = DOWN.copy()
        yield from mo.set_grip(OPEN, steps=2)
        above = grasp + np.array([0, 0, 0.10])
        transit = max(s.eef()[2], above[2])  # travel no lower than we are: clear of opened drawers
        yield from mo.go(np.array([*s.eef()[:2], transit]), tol=0.03, steps=30)
        yield from mo.go(np.array([*above[:2], transit]), tol=0.02, steps=80)
        yield from mo.go(above, tol=0.01, steps=40)
        yield from mo.go(grasp, tol=0.006, steps=40, gain=10.0, max_speed=0.5)
        yield from mo.set_grip(CLOSE, steps=12)
        goal_xy, release_bottom = place_target(s, obj, target, relation, slot)
        # Carry high enough that the object clears its start and the target by 5 cm.
        hang = s.eef()[2] - s.box(obj).bottom
        safe = max(start.top, release_bottom) + 0.05 + hang
        yield from mo.go(np.array([*s.eef()[:2], safe]), tol=0.02, steps=40, max_speed=0.6)
        if s.box(obj).bottom - start.bottom > 0.02 or attempt == GRASP_TRIES - 1:
            break
        log.info("%s did not come up with the hand (attempt %d): trying again", obj, attempt + 1)
        yield from mo.set_grip(OPEN, steps=8)
    j = s.joint(target) if relation == "in" else None
    if j is not None:  # into a drawer: carry the object over its walls
        safe = max(safe, s.box("", body=j.body).top + 0.03 + hang)
        yield from mo.go(np.array([*s.eef()[:2], safe]), tol=0.02, steps=20, max_speed=0.6)
    offset = s.eef() - s.pos(obj)  # keep the grasp's offset from the object's origin
    dest = np.array([goal_xy[0] + offset[0], goal_xy[1] + offset[1], safe])
    yield from mo.go(dest, tol=0.01, steps=100, max_speed=0.6)
    hang = s.eef()[2] - s.box(obj).bottom
    down = np.array([dest[0], dest[1], release_bottom + hang])
    yield from mo.go(down, tol=0.008, steps=60, gain=10.0, max_speed=0.4)
    yield from mo.set_grip(OPEN, steps=8)
    yield from mo.go(s.eef() + np.array([0, 0, 0.08]), tol=0.02, steps=25)
    return True


def open_close(s: Scene, mo: Motion, region: str, want_open: bool) -> Actions:
    """A drawer: grasp its handle from the front (fingers vertical) and pull, or push it shut.
    A door (the microwave's): push it shut from its open edge."""
    j = s.joint(region)
    if j is None:
        log.warning("no joint to open/close for %s", region)
        return False
    if j.kind != "slide":
        return (yield from swing_door(s, mo, region, j, want_open))
    handle, out = s.handle(j)  # handle centre, horizontal direction the drawer opens toward
    holds = (lambda: s.env.holds(("open", region))) if want_open else (lambda: s.env.holds(("close", region)))
    if want_open:
        mo.set_axis(np.array([0.0, 0.0, 1.0]))
        yield from mo.set_grip(OPEN, steps=2)
        pre = handle + out * 0.12
        yield from mo.go(np.array([*s.eef()[:2], max(s.eef()[2], pre[2] + 0.05)]), tol=0.03, steps=30)
        mo.approach = -out
        yield from mo.go(pre + np.array([0, 0, 0.05]), tol=0.02, steps=80, rot_tol=0.15)
        yield from mo.go(pre, tol=0.01, steps=40, rot_tol=0.1)
        yield from mo.go(handle + out * 0.004, tol=0.006, steps=40, max_speed=0.4)
        yield from mo.set_grip(CLOSE, steps=12)
        for _ in range(60):  # pull until open and 2 cm more
            if holds():
                break
            yield mo.action(s.eef() + out * 0.05, max_speed=0.4)
        yield from mo.go(s.eef() + out * 0.02, tol=0.006, steps=10, max_speed=0.4)
        yield from mo.set_grip(OPEN, steps=8)
        yield from mo.go(s.eef() + out * 0.08, tol=0.02, steps=25)
        mo.approach = DOWN.copy()
        mo.set_axis(out)  # the vertical finger axis turned down with the hand: the shortest rotation
        yield from mo.go(s.eef() + np.array([0, 0, 0.08]), tol=0.03, steps=40, rot_tol=0.2)
        return holds()
    # Close: fingers shut, spread along the face, pointing into the cabinet and 45° down at the handle's
    # height (straight down, the palm would catch the handle of the drawer above; level, the wrist
    # swings into what stands beside the cabinet — KITCHEN_SCENE4's wine rack).
    yield from mo.set_grip(CLOSE, steps=2)
    side = np.cross(out, [0, 0, 1.0])
    mo.set_axis(side)
    pre = handle + out * 0.07  # tilted, the fingertips reach the handle first: no need to start further out
    yield from mo.go(np.array([*s.eef()[:2], max(s.eef()[2], pre[2] + 0.08)]), tol=0.03, steps=30)
    yield from mo.go(pre + np.array([0, 0, 0.08]), tol=0.02, steps=60)
    mo.approach = -out + DOWN * np.tan(CLOSE_TILT)
    yield from mo.go(pre, tol=0.01, steps=60, rot_tol=0.1)
    for _ in range(80):
        if holds():
            break
        yield mo.action(np.array([*(s.eef() - out * 0.05)[:2], handle[2]]), max_speed=0.5)
    yield from mo.go(s.eef() - out * 0.01, tol=0.005, steps=8)
    yield from mo.go(s.eef() + out * 0.08, tol=0.02, steps=25)
    mo.approach = DOWN.copy()
    yield from mo.go(s.eef() + np.array([0, 0, 0.08]), tol=0.03, steps=40, rot_tol=0.2)
    return holds()


def swing_door(s: Scene, mo: Motion, region: str, j: Joint, want_open: bool) -> Actions:
    """Push a hinged door (the microwave's) shut: press its free edge around the hinge."""
    if want_open:
        log.warning("opening a hinged door is not scripted (%s)", region)
        return False
    yield from mo.set_grip(CLOSE, steps=2)
    for _ in range(4):
        if s.env.holds(("close", region)):
            return True
        edge, push = s.door_edge(j)  # a point on the door far from the hinge, and the closing direction there
        start = edge - push * 0.04
        yield from mo.go(np.array([*s.eef()[:2], max(s.eef()[2], start[2] + 0.08)]), tol=0.03, steps=30)
        yield from mo.go(start + np.array([0, 0, 0.08]), tol=0.02, steps=60)
        yield from mo.go(start, tol=0.01, steps=40)
        for _ in range(25):
            if s.env.holds(("close", region)):
                break
            edge, push = s.door_edge(j)
            yield mo.action(s.eef() + push * 0.05, max_speed=0.5)
    return s.env.holds(("close", region))


def turn_on(s: Scene, mo: Motion, name: str) -> Actions:
    """A stove: grasp the knob from above and turn it (positive about its vertical axis)."""
    j = s.joint(name)
    if j is None:
        log.warning("no knob joint for %s", name)
        return False
    b = s.box(name, body=j.body)
    ax, ay = horizontal(b.axes[:, 0]), horizontal(b.axes[:, 1])
    axis = ax if b.half[0] <= b.half[1] else ay
    grasp = np.array([b.center[0], b.center[1], b.top - 0.012])
    mo.set_axis(axis)
    yield from mo.set_grip(OPEN, steps=2)
    yield from mo.go(np.array([*s.eef()[:2], max(s.eef()[2], grasp[2] + 0.1)]), tol=0.03, steps=30)
    yield from mo.go(grasp + np.array([0, 0, 0.08]), tol=0.01, steps=80)
    yield from mo.go(grasp, tol=0.006, steps=40, max_speed=0.4)
    yield from mo.set_grip(CLOSE, steps=12)
    sign = np.sign(j.axis[2]) or 1.0
    for _ in range(40):
        if s.env.holds(("turnon", name)) and s.joint_qpos(name) > 0.7:
            break
        mo.axis = rotate_z(horizontal(s.eef_mat()[:, 0]), sign * 0.4)
        yield mo.action(grasp)
    yield from mo.set_grip(OPEN, steps=8)
    yield from mo.go(s.eef() + np.array([0, 0, 0.08]), tol=0.02, steps=25)
    return s.env.holds(("turnon", name))


def push(s: Scene, mo: Motion, obj: str, target: str) -> Actions:
    """Slide an object across the table into a region with the closed fingertips."""
    yield from mo.set_grip(CLOSE, steps=2)
    for _ in range(3):
        if s.env.holds(("on", obj, target)):
            return True
        b = s.box(obj)
        c, t = b.center.copy(), s.pos(target)
        d = horizontal(t - c)
        r = float(max(b.half[0], b.half[1]))
        z = b.bottom + 0.012
        start = np.array([*(c - d * (r + 0.03))[:2], z])
        mo.set_axis(np.cross(d, [0, 0, 1.0]))
        yield from mo.go(np.array([*s.eef()[:2], max(s.eef()[2], b.top + 0.08)]), tol=0.03, steps=30)
        yield from mo.go(np.array([*start[:2], b.top + 0.08]), tol=0.015, steps=80)
        yield from mo.go(start, tol=0.008, steps=40, max_speed=0.5)
        end = np.array([*(t - d * (r + 0.005))[:2], z])
        yield from mo.go(end, tol=0.008, steps=80, max_speed=0.35)
        yield from mo.go(s.eef() + np.array([0, 0, 0.08]), tol=0.02, steps=25)
    return s.env.holds(("on", obj, target))


class LiberoExpert:
    """``act(obs) -> (7,)`` for one :class:`~ravla_libero.env.LiberoEnv`; build after ``env.reset()``."""

    def __init__(self, env: Any):
        self.env = env
        self.scene = Scene(env)
        self._plan: Iterator[np.ndarray] | None = None
        self._motion: Motion | None = None

    def _skills(self) -> Generator[np.ndarray, None, None]:
        s = self.scene
        mo = self._motion = Motion(s)
        yield from mo.wait_still()
        goal = self.env.libero_task.goal
        for pred in goal:
            sharing = [p for p in goal if p[0] == pred[0] and len(p) == 3 and p[2] == pred[-1]]
            slot = (sharing.index(pred), len(sharing)) if pred in sharing else (0, 1)
            if self.env.holds(pred):
                continue
            name = pred[0]
            if name == "on" and "push" in self.env.task.instruction:
                yield from push(s, mo, pred[1], pred[2])
            elif name in ("on", "in"):
                if name == "in" and s.joint(pred[2]) is not None and not self.env.holds(("open", pred[2])):
                    yield from open_close(s, mo, pred[2], True)  # "open the top drawer and put the bowl inside"
                yield from pick_place(s, mo, pred[1], pred[2], name, slot)
            elif name in ("open", "close"):
                yield from open_close(s, mo, pred[1], name == "open")
            elif name == "turnon":
                yield from turn_on(s, mo, pred[1])
            else:
                log.warning("no scripted skill for %s", pred)
        while True:
            yield from mo.wait(1_000_000)

    def act(self, obs: Observation) -> np.ndarray:
        if self._plan is None:
            self._plan = self._skills()
        return next(self._plan).astype(np.float32)
