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
FINGER_PADS = ("gripper0_finger1_pad_collision", "gripper0_finger2_pad_collision")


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
        m, d = self.m, self.d
        b = self.body_id(name) if body is None else body
        geoms = [g for g in self._subtree.get(b, []) if m.geom_contype[g] or m.geom_conaffinity[g]]
        geoms = geoms or self._subtree.get(b, [])
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        pts = []
        for g in geoms:
            c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
            pts.append(d.geom_xpos[g] + (c + signs * h) @ d.geom_xmat[g].reshape(3, 3).T)
        world = np.concatenate(pts)  # (8 n, 3)
        R, p = d.xmat[b].reshape(3, 3), d.xpos[b]
        local = (world - p) @ R
        llo, lhi = local.min(0), local.max(0)
        return Box(world.min(0), world.max(0), p + R @ ((llo + lhi) / 2), (lhi - llo) / 2, R.copy())

    def joint_qpos(self, name: str) -> float:
        """The first joint of an object or a region site (drawer slide, knob, door hinge)."""
        rs = self.rs
        joints = rs.object_sites_dict[name].joints if name in rs.object_sites_dict else rs.get_object(name).joints
        return float(self.rs.sim.data.qpos[self.rs.sim.model.get_joint_qpos_addr(joints[0])])
