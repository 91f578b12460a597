"""What a scripted expert may know about a LIBERO scene: privileged poses and extents, read live.

Everything is read from ``env.robosuite_env.sim`` on every call, never cached: LIBERO replaces the
sim on a hard reset, and objects move. Positions are world-frame metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import mujoco
import numpy as np

GRIP_SITE = "gripper0_grip_site"  # what robosuite's OSC controller moves
WRIST_JOINT = "robot0_joint7"
FINGER_PADS = ("gripper0_finger1_pad_collision", "gripper0_finger2_pad_collision")
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)  # box corners


@dataclass(frozen=True)
class Box:
    """An object's extent: world AABB, and the extent in the object's own frame."""

    lo: np.ndarray  # (3,) world
    hi: np.ndarray  # (3,) world
    center: np.ndarray  # (3,) world, centre of the local box
    half: np.ndarray  # (3,) half extents along the object's own axes
    axes: np.ndarray  # (3, 3) columns: the object's axes in world

    @property
    def top(self) -> float:
        return float(self.hi[2])

    @property
    def bottom(self) -> float:
        return float(self.lo[2])


@dataclass(frozen=True)
class Joint:
    """A drawer slide, door hinge or knob of an articulated fixture."""

    id: int
    kind: str  # "slide" | "hinge"
    body: int  # the moving body
    axis: np.ndarray  # (3,) world
    anchor: np.ndarray  # (3,) world
    open_sign: float  # +1 when increasing qpos opens (turns on), -1 when decreasing does


class Scene:
    def __init__(self, env: Any):
        self.env = env  # a LiberoEnv

    # -- live handles ------------------------------------------------------------------------
    @property
    def rs(self) -> Any:
        return self.env.robosuite_env

    @property
    def m(self) -> mujoco.MjModel:
        return self.rs.sim.model._model

    @property
    def d(self) -> mujoco.MjData:
        return self.rs.sim.data._data

    def _id(self, kind: mujoco.mjtObj, name: str) -> int:
        i = mujoco.mj_name2id(self.m, kind, name)
        if i < 0:
            raise KeyError(name)
        return i

    # -- the robot ---------------------------------------------------------------------------
    def eef(self) -> np.ndarray:
        return self.d.site_xpos[self._id(mujoco.mjtObj.mjOBJ_SITE, GRIP_SITE)].copy()

    def eef_mat(self) -> np.ndarray:
        """(3, 3): column 0 the fingers' closing axis, column 2 the approach axis."""
        return self.d.site_xmat[self._id(mujoco.mjtObj.mjOBJ_SITE, GRIP_SITE)].reshape(3, 3).copy()

    def gripper_width(self) -> float:
        q = self.env.raw["robot0_gripper_qpos"]
        return float(q[0] - q[1])

    def wrist(self) -> tuple[float, float, float]:
        """The last arm joint (it turns the hand about its approach axis): position, lower, upper limit."""
        j = self._id(mujoco.mjtObj.mjOBJ_JOINT, WRIST_JOINT)
        lo, hi = self.m.jnt_range[j]
        return float(self.d.qpos[self.m.jnt_qposadr[j]]), float(lo), float(hi)

    def robot_base(self) -> np.ndarray:
        return self.d.xpos[self._id(mujoco.mjtObj.mjOBJ_BODY, "robot0_base")].copy()

    def finger_contacts(self, name: str) -> bool:
        """Whether both finger pads touch the named object."""
        geoms = set(self.geoms(name))
        pads = [self._id(mujoco.mjtObj.mjOBJ_GEOM, g) for g in FINGER_PADS]
        touching = set()
        for c in self.d.contact[: self.d.ncon]:
            for a, b in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if a in pads and b in geoms:
                    touching.add(a)
        return len(touching) == 2

    # -- objects, fixtures and sites -----------------------------------------------------------
    def is_body(self, name: str) -> bool:
        return name in self.rs.obj_body_id

    def body_id(self, name: str) -> int:
        return self.rs.obj_body_id[name]

    def pos(self, name: str) -> np.ndarray:
        """A body's or a site's world position."""
        if self.is_body(name):
            return self.d.xpos[self.body_id(name)].copy()
        return self.d.site_xpos[self._id(mujoco.mjtObj.mjOBJ_SITE, name)].copy()

    def fastest_object(self) -> float:
        """The largest linear speed (m/s) of a free object: some upstream init states start objects
        inside one another, and they fly off before coming to rest."""
        m, d = self.m, self.d
        speed = 0.0
        for b in self.rs.obj_body_id.values():
            j = m.body_jntadr[b]
            if j >= 0 and m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                a = m.jnt_dofadr[j]
                speed = max(speed, float(np.linalg.norm(d.qvel[a : a + 3])))
        return speed

    def site_mat(self, name: str) -> np.ndarray:
        return self.d.site_xmat[self._id(mujoco.mjtObj.mjOBJ_SITE, name)].reshape(3, 3).copy()

    def site_half(self, name: str) -> np.ndarray:
        return np.asarray(self.rs.object_sites_dict[name].size, dtype=float)

    def parent(self, site: str) -> str | None:
        """The object a region site belongs to (``wooden_cabinet_1`` of ``wooden_cabinet_1_top_region``)."""
        return getattr(self.rs.object_sites_dict.get(site), "parent_name", None)

    @cached_property
    def _subtree(self) -> dict[int, list[int]]:
        m = self.m
        out: dict[int, list[int]] = {}
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            while b != 0:
                out.setdefault(b, []).append(g)
                b = int(m.body_parentid[b])
        return out

    def geoms(self, name: str) -> list[int]:
        return self._subtree.get(self.body_id(name), [])

    def box(self, name: str, *, body: int | None = None) -> Box:
        """Extent of an object's colliding geoms (visual-only geoms are ignored)."""
        d = self.d
        b = self.body_id(name) if body is None else body
        geoms = self._body_geoms(b)
        geoms = geoms or self._subtree.get(b, [])
        world = np.concatenate([self._corners(g) for g in geoms])  # (8 n, 3)
        R, p = d.xmat[b].reshape(3, 3), d.xpos[b]
        local = (world - p) @ R
        llo, lhi = local.min(0), local.max(0)
        return Box(world.min(0), world.max(0), p + R @ ((llo + lhi) / 2), (lhi - llo) / 2, R.copy())

    def joint(self, name: str) -> Joint | None:
        """The slide or hinge that ``name`` (a region site or an articulated object) moves, if any."""
        rs = self.rs
        if name in rs.object_sites_dict:
            joints, owner = rs.object_sites_dict[name].joints, self.parent(name)
        else:
            obj = rs.get_object(name)
            joints, owner = (getattr(obj, "joints", None) if obj is not None else None), name
        m, d = self.m, self.d
        for jname in joints or []:
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jname)
            kind = {int(mujoco.mjtJoint.mjJNT_SLIDE): "slide", int(mujoco.mjtJoint.mjJNT_HINGE): "hinge"}.get(
                int(m.jnt_type[jid])
            )
            if jid < 0 or kind is None:
                continue
            art = getattr(rs.get_object(owner), "object_properties", {}).get("articulation", {}) if owner else {}
            ranges = art.get("default_open_ranges") or art.get("default_turnon_ranges") or [1.0]
            return Joint(
                jid,
                kind,
                int(m.jnt_bodyid[jid]),
                d.xaxis[jid].copy(),
                d.xanchor[jid].copy(),
                1.0 if float(np.mean(ranges)) > 0 else -1.0,
            )
        return None

    def _corners(self, g: int) -> np.ndarray:
        """The 8 world corners (8, 3) of geom ``g``'s bounding box, in its own frame."""
        c, h = self.m.geom_aabb[g, :3], self.m.geom_aabb[g, 3:]
        return self.d.geom_xpos[g] + (c + _SIGNS * h) @ self.d.geom_xmat[g].reshape(3, 3).T

    def _body_geoms(self, body: int) -> list[int]:
        m = self.m
        return [g for g in self._subtree.get(body, []) if m.geom_contype[g] or m.geom_conaffinity[g]]

    def handle(self, j: Joint) -> tuple[np.ndarray, np.ndarray]:
        """A drawer's handle centre (3,) and the horizontal direction (3,) it opens toward: the handle is
        the drawer's geom that sticks out furthest that way."""
        out = j.open_sign * j.axis
        out = np.array([out[0], out[1], 0.0]) / (np.linalg.norm(out[:2]) + 1e-12)
        geoms = self._body_geoms(j.body)
        best = max(geoms, key=lambda g: float(self.d.geom_xpos[g] @ out))
        return self.d.geom_xpos[best].copy(), out

    def drawer_inside(self, j: Joint) -> tuple[float, float]:
        """A drawer's inside: its front wall's inner face as a coordinate along the direction the drawer
        opens toward, and the height of its floor's top. The floor is the drawer's flattest broad geom;
        the front wall, a thin geom taller than a handle standing at the floor's front edge."""
        _, out = self.handle(j)
        boxes = []
        for g in self._body_geoms(j.body):
            pts = self._corners(g)
            boxes.append((pts.min(0), pts.max(0), pts @ out))
        flat = max(boxes, key=lambda b: (b[1][0] - b[0][0]) * (b[1][1] - b[0][1]) / (b[1][2] - b[0][2] + 1e-3))
        floor_along = flat[2].max()
        # the front wall: thin along ``out``, taller than a handle, at the floor's front edge
        front = [
            b
            for b in boxes
            if np.ptp(b[2]) < 0.02
            and b[1][2] - b[0][2] > 0.03
            and b[2].min() - 0.01 <= floor_along <= b[2].max() + 0.01
        ]
        inner = min((b[2].min() for b in front), default=floor_along)
        return float(inner), float(flat[1][2])

    def handle_geom(self, name: str) -> tuple[int, np.ndarray]:
        """An object's handle: of its thin geoms (under 2 cm across one horizontal axis), the one whose
        centre is furthest from the object's origin. Returns the geom and its centre (3,)."""
        d = self.d
        b = self.body_id(name)
        R, p = d.xmat[b].reshape(3, 3), d.xpos[b]
        best, best_r, best_c = -1, -1.0, p
        for g in self._body_geoms(b):
            pts = (self._corners(g) - p) @ R  # local corners
            ext = pts.max(0) - pts.min(0)
            centre_local = (pts.max(0) + pts.min(0)) / 2
            r = float(np.linalg.norm(centre_local[:2]))
            if min(ext[0], ext[1]) < 0.02 and r > best_r:
                best, best_r, best_c = g, r, p + R @ centre_local
        return best, best_c

    def door_edge(self, j: Joint) -> tuple[np.ndarray, np.ndarray]:
        """A hinged door's free edge at mid height (3,) and the horizontal direction (3,) that closes it."""
        box = self.box("", body=j.body)
        corners = box.center + (_SIGNS * box.half) @ box.axes.T
        r = corners - j.anchor
        r_h = r - np.outer(r @ j.axis, j.axis)
        far = corners[int(np.argmax(np.linalg.norm(r_h, axis=1)))]
        edge = np.array([far[0], far[1], box.center[2]])
        v = -j.open_sign * np.cross(j.axis, edge - j.anchor)
        v = np.array([v[0], v[1], 0.0])
        return edge, v / (np.linalg.norm(v) + 1e-12)

    def obstacle_boxes(self, exclude: str, *, movable: bool) -> tuple[np.ndarray, np.ndarray]:
        """World AABBs (lo, hi), each (g, 3), of the colliding geoms of the movable objects
        (``movable``) or of everything else (fixtures, table), never the robot's, the floor's or
        ``exclude``'s."""
        m, d = self.m, self.d
        skip = set(self.geoms(exclude))
        objects = {g for o in self.rs.objects_dict for g in self.geoms(o)}
        keep = [
            g
            for g in range(m.ngeom)
            if (m.geom_contype[g] or m.geom_conaffinity[g])
            and g not in skip
            and (g in objects) == movable
            and m.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE
            and not self._is_robot(g)
        ]
        if not keep:
            return np.zeros((0, 3)), np.zeros((0, 3))
        c, h = m.geom_aabb[keep, :3], m.geom_aabb[keep, 3:]  # (g, 3)
        local = c[:, None] + _SIGNS[None] * h[:, None]  # (g, 8, 3)
        world = d.geom_xpos[keep][:, None] + np.einsum("gij,gkj->gki", d.geom_xmat[keep].reshape(-1, 3, 3), local)
        return world.min(1), world.max(1)

    def _is_robot(self, g: int) -> bool:
        name = mujoco.mj_id2name(self.m, mujoco.mjtObj.mjOBJ_BODY, int(self.m.geom_bodyid[g])) or ""
        return name.startswith(("robot0_", "gripper0_", "mount0_"))

    def joint_qpos(self, name: str) -> float:
        """The first joint of an object or a region site (drawer slide, knob, door hinge)."""
        rs = self.rs
        joints = rs.object_sites_dict[name].joints if name in rs.object_sites_dict else rs.get_object(name).joints
        return float(self.rs.sim.data.qpos[self.rs.sim.model.get_joint_qpos_addr(joints[0])])
