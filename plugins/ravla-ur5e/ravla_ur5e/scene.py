"""The tabletop world: table, lights, cameras, the arm, and the task's objects, as one MJCF.

The table top is the plane z = 0 of the task frame; the arm's base sits on it at the origin and
reaches toward +x. Physics and rendering settings are chosen for one CPU core:

- ``timestep`` 5 ms with the ``implicitfast`` integrator, 20 substeps per 10 Hz control step.
  Halving the timestep doubles the physics cost (the main cost, measured with ravla bench env); at 5 ms
  grasps of 3-8 cm objects hold with the finger servo force below.
- collision groups: only the wrist, hand and fingers collide, with the world and the objects;
  static parts never test against each other, and arm links never against each other.
- rendering: no shadows, no multisampling, no textures or reflections, a headlight plus one
  directional light; flat colours only; coarse tessellation (12 slices, 4 stacks, 1 quad per box
  face), which halves llvmpipe's render time against the defaults at 96 x 96.

Object builders return XML and register their names, so a task's predicates and expert can read
the same bodies, joints and geoms.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ravla_ur5e import gl

gl.choose()  # before mujoco is imported anywhere in this process

import mujoco  # noqa: E402

from ravla_ur5e import robot  # noqa: E402

TIMESTEP = 0.005  # s; see module docstring
CONTROL_HZ = 10.0  # the paper's real-arm rate (appendix "Real-World Experimental Setup")
SUBSTEPS = int(round(1.0 / CONTROL_HZ / TIMESTEP))

# contype / conaffinity: world geoms 1/3, robot 2/1 (so robot-robot never tests), movable fixtures
# (drawer, pedal, button) 4/2 (they meet the robot only, never their own static housing).
WORLD = 'contype="1" conaffinity="3"'
FIXTURE = 'contype="4" conaffinity="2"'
VISUAL = 'contype="0" conaffinity="0"'

COLOURS = {
    "red": "0.85 0.15 0.12 1",
    "green": "0.2 0.7 0.25 1",
    "blue": "0.15 0.35 0.85 1",
    "yellow": "0.95 0.8 0.1 1",
    "orange": "0.95 0.5 0.1 1",
    "purple": "0.55 0.25 0.7 1",
    "cyan": "0.1 0.75 0.8 1",
    "white": "0.92 0.92 0.9 1",
    "brown": "0.55 0.38 0.22 1",
    "grey": "0.5 0.5 0.52 1",
    "dark": "0.22 0.22 0.24 1",
    "pink": "0.95 0.55 0.7 1",
}


# drawer geometry shared with the tasks' experts (task frame, relative to the cabinet origin)
DRAWER_HALF = (0.12, 0.12, 0.06)  # cabinet half depth (x), width (y), height (z)
HANDLE_Z = 2 * DRAWER_HALF[2] - 0.012 + 0.04 + 0.006  # handle bar centre height: 0.154 m
DRAWER_FRONT_X = -DRAWER_HALF[0] + 0.008  # front plate centre x when closed


def _quat_z(yaw: float) -> str:
    return f"{np.cos(yaw / 2):.6f} 0 0 {np.sin(yaw / 2):.6f}"


@dataclass
class Scene:
    """MJCF pieces of one task instance, assembled by :meth:`xml`."""

    bodies: list[str] = field(default_factory=list)
    equality: list[str] = field(default_factory=list)
    init: dict[str, float] = field(default_factory=dict)  # initial positions of fixture joints

    # -- free objects ---------------------------------------------------------------------------
    def box(self, name: str, pos, half, colour: str, yaw: float = 0.0, mass: float = 0.1) -> None:
        hx, hy, hz = half
        self.bodies.append(
            f'<body name="{name}" pos="{pos[0]:.4f} {pos[1]:.4f} {hz + 0.0005:.4f}" quat="{_quat_z(yaw)}">'
            f'<freejoint name="{name}"/><geom name="{name}" type="box" size="{hx} {hy} {hz}" mass="{mass}" '
            f'rgba="{COLOURS[colour]}" friction="1 0.01 0.001" condim="4" {WORLD}/></body>'
        )

    def cylinder(self, name: str, pos, radius: float, half_h: float, colour: str, mass: float = 0.1) -> None:
        self.bodies.append(
            f'<body name="{name}" pos="{pos[0]:.4f} {pos[1]:.4f} {half_h + 0.0005:.4f}">'
            f'<freejoint name="{name}"/><geom name="{name}" type="cylinder" size="{radius} {half_h}" mass="{mass}" '
            f'rgba="{COLOURS[colour]}" friction="1 0.01 0.001" condim="4" {WORLD}/></body>'
        )

    # -- static goals ---------------------------------------------------------------------------
    def bin(self, name: str, pos, half: float, height: float, colour: str) -> None:
        """An open box; walls 1 cm thick."""
        t, h2 = 0.005, height / 2
        c = COLOURS[colour]
        walls = "".join(
            f'<geom type="box" size="{sx} {sy} {h2}" pos="{px} {py} {h2}" rgba="{c}" {WORLD}/>'
            for sx, sy, px, py in ((t, half, half, 0), (t, half, -half, 0), (half, t, 0, half), (half, t, 0, -half))
        )
        floor = f'<geom type="box" size="{half} {half} 0.002" pos="0 0 0.002" rgba="{c}" {WORLD}/>'
        self.bodies.append(f'<body name="{name}" pos="{pos[0]:.4f} {pos[1]:.4f} 0">{floor}{walls}</body>')

    def plate(self, name: str, pos, radius: float, colour: str) -> None:
        self.bodies.append(
            f'<body name="{name}" pos="{pos[0]:.4f} {pos[1]:.4f} 0"><geom name="{name}" type="cylinder" '
            f'size="{radius} 0.004" pos="0 0 0.004" rgba="{COLOURS[colour]}" {WORLD}/></body>'
        )

    def mark(self, name: str, pos, half: float, colour: str) -> None:
        self.bodies.append(
            f'<body name="{name}" pos="{pos[0]:.4f} {pos[1]:.4f} 0"><geom type="box" size="{half} {half} 0.0005" '
            f'pos="0 0 0.0005" rgba="{COLOURS[colour]}" {VISUAL}/></body>'
        )

    # -- articulated fixtures -------------------------------------------------------------------
    def drawer(
        self, name: str, pos, opening: float, colour: str = "brown", base: float = 0.0, damping: float = 8.0
    ) -> None:
        """A cabinet whose drawer slides out toward the robot (-x) by ``opening`` m (0..0.22),
        standing on a plinth ``base`` m high (0 for none); ``damping`` N s/m on its runners.

        Joint ``<name>`` is the drawer's travel; the handle is a bar on top of the front plate.
        """
        c, d = COLOURS[colour], COLOURS["white"]
        hd, hw, hh = DRAWER_HALF
        plinth = (
            (
                f'<geom type="box" size="{hd} {hw} {base / 2:.4f}" pos="{pos[0]:.4f} {pos[1]:.4f} {base / 2:.4f}" '
                f'rgba="{COLOURS["grey"]}" {WORLD}/>'
            )
            if base > 0
            else ""
        )
        cab = "".join(
            [
                f'<geom type="box" size="{hd} {hw} 0.006" pos="0 0 {2 * hh - 0.006}" rgba="{c}" {WORLD}/>',
                f'<geom type="box" size="{hd} 0.006 {hh}" pos="0 {hw - 0.006} {hh}" rgba="{c}" {WORLD}/>',
                f'<geom type="box" size="{hd} 0.006 {hh}" pos="0 {-hw + 0.006} {hh}" rgba="{c}" {WORLD}/>',
                f'<geom type="box" size="0.006 {hw} {hh}" pos="{hd - 0.006} 0 {hh}" rgba="{c}" {WORLD}/>',
            ]
        )
        tray = "".join(
            [
                f'<geom name="{name}_front" type="box" size="0.008 {hw - 0.008} {hh - 0.012}" pos="{-hd + 0.008} 0 {hh}" rgba="{d}" {FIXTURE}/>',
                f'<geom type="box" size="{hd - 0.02} {hw - 0.016} 0.004" pos="0 0 0.01" rgba="{d}" {VISUAL}/>',
                f'<geom type="box" size="{hd - 0.02} 0.004 0.03" pos="0 {hw - 0.018} 0.04" rgba="{d}" {VISUAL}/>',
                f'<geom type="box" size="{hd - 0.02} 0.004 0.03" pos="0 {-hw + 0.018} 0.04" rgba="{d}" {VISUAL}/>',
                # handle: a bar across the top of the front plate, standing on two posts
                f'<geom type="box" size="0.006 0.006 0.02" pos="{-hd + 0.008} 0.05 {2 * hh - 0.012 + 0.02}" rgba="{COLOURS["dark"]}" {FIXTURE}/>',
                f'<geom type="box" size="0.006 0.006 0.02" pos="{-hd + 0.008} -0.05 {2 * hh - 0.012 + 0.02}" rgba="{COLOURS["dark"]}" {FIXTURE}/>',
                f'<geom name="{name}_handle" type="box" size="0.008 0.06 0.006" pos="{-hd + 0.008} 0 {HANDLE_Z}" rgba="{COLOURS["dark"]}" {FIXTURE}/>',
            ]
        )
        self.bodies.append(
            f'{plinth}<body name="{name}_cabinet" pos="{pos[0]:.4f} {pos[1]:.4f} {base:.4f}">{cab}'
            f'<body name="{name}" pos="0 0 0"><inertial pos="0 0 0.04" mass="0.5" diaginertia="0.003 0.003 0.003"/>'
            f'<joint name="{name}" type="slide" axis="-1 0 0" range="0 0.22" damping="{damping}" frictionloss="1" ref="0"/>'
            f"{tray}</body></body>"
        )
        self.init[name] = opening

    def pedal_can(self, name: str, pos) -> None:
        """A trash can whose lid (joint ``<name>_lid``) opens when its pedal (``<name>_pedal``) is pressed.

        The pedal is a lever in front of the can (toward the robot); an equality constraint couples
        the lid to it: lid angle = 4 x pedal angle (a 0.25 rad press opens the lid by 1 rad).
        """
        r, h = 0.075, 0.16
        can, lid = COLOURS["grey"], COLOURS["dark"]
        self.bodies.append(
            f'<body name="{name}" pos="{pos[0]:.4f} {pos[1]:.4f} 0">'
            f'<geom type="cylinder" size="{r} {h / 2}" pos="0 0 {h / 2}" rgba="{can}" {WORLD}/>'
            f'<body name="{name}_lidbody" pos="{r} 0 {h}">'
            f'<inertial pos="{-r} 0 0.005" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>'
            f'<joint name="{name}_lid" type="hinge" axis="0 1 0" range="0 1.3" damping="0.05"/>'
            f'<geom type="cylinder" size="{r + 0.005} 0.006" pos="{-r} 0 0.006" rgba="{lid}" {VISUAL}/>'
            f'<geom type="box" size="0.01 0.02 0.008" pos="{-2 * r - 0.005} 0 0.008" rgba="{lid}" {VISUAL}/></body>'
            # pedal: hinge at its back end, plate reaching toward the robot, resting 0.25 rad up
            f'<body name="{name}_pedalbody" pos="{-r - 0.005} 0 0.018" quat="{np.cos(0.125):.6f} 0 {np.sin(0.125):.6f} 0">'
            f'<inertial pos="-0.06 0 0" mass="0.1" diaginertia="2e-4 2e-4 2e-4"/>'
            f'<joint name="{name}_pedal" type="hinge" axis="0 -1 0" range="0 0.25" stiffness="1.5" damping="0.3"/>'
            f'<geom name="{name}_pedal" type="box" size="0.065 0.05 0.008" pos="-0.065 0 0" rgba="{COLOURS["red"]}" {FIXTURE}/>'
            f"</body>"
            f'<geom type="box" size="0.012 0.05 0.009" pos="{-r - 0.005} 0 0.009" rgba="{lid}" {WORLD}/>'
            f"</body>"
        )
        self.equality.append(f'<joint joint1="{name}_lid" joint2="{name}_pedal" polycoef="0 4 0 0 0" solref="0.02 1"/>')

    def button(self, name: str, pos, colour: str = "orange") -> None:
        """A push button on a base; joint ``<name>`` travels 0..-15 mm against a spring."""
        self.bodies.append(
            f'<body name="{name}_base" pos="{pos[0]:.4f} {pos[1]:.4f} 0">'
            f'<geom type="box" size="0.045 0.045 0.02" pos="0 0 0.02" rgba="{COLOURS["dark"]}" {WORLD}/>'
            f'<body name="{name}" pos="0 0 0.04"><inertial pos="0 0 0.01" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>'
            f'<joint name="{name}" type="slide" axis="0 0 1" range="-0.016 0" stiffness="300" damping="3"/>'
            f'<geom name="{name}" type="cylinder" size="0.03 0.012" pos="0 0 0.012" rgba="{COLOURS[colour]}" {FIXTURE}/>'
            f"</body></body>"
        )

    # -- assembly -------------------------------------------------------------------------------
    def xml(self, image_size: int) -> str:
        eq = f"<equality>{''.join(self.equality)}</equality>" if self.equality else ""
        return f"""<mujoco model="ur5e-tabletop">
<compiler angle="radian" autolimits="true"/>
<option timestep="{TIMESTEP}" integrator="implicitfast" cone="pyramidal" iterations="30" ls_iterations="10">
  <flag warmstart="enable"/>
</option>
<visual>
  <quality shadowsize="0" offsamples="0" numslices="12" numstacks="4" numquads="1"/>
  <global offwidth="{max(image_size, 64)}" offheight="{max(image_size, 64)}"/>
  <headlight ambient="0.45 0.45 0.45" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
  <rgba haze="0 0 0 0"/>
</visual>
<worldbody>
  <light directional="true" castshadow="false" dir="-0.3 0.2 -1" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  <geom name="table" type="plane" size="1.2 0.9 0.05" pos="0.35 0 0" rgba="0.78 0.72 0.62 1" {WORLD}/>
  <geom type="box" size="1.6 1.6 0.01" pos="0.3 0 -0.75" rgba="0.35 0.37 0.4 1" {VISUAL}/>
  <camera name="agentview" pos="1.0 0.0 0.75" xyaxes="0 1 0 -0.8064 0.0000 0.5914" fovy="50"/>
  {robot.arm_xml()}
  {"".join(self.bodies)}
</worldbody>
{eq}
{robot.actuator_xml()}
{robot.contact_xml()}
</mujoco>"""

    def compile(self, image_size: int) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_string(self.xml(image_size))
