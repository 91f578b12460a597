"""MUJOCO_GL is chosen before mujoco is imported; no working backend is a clear error."""

import os
import subprocess
import sys

import pytest

SCRIPT = """
import ravla_ur5e.gl as gl
gl.BACKENDS = ("bogus-backend",)
import ravla_ur5e.scene  # chooses before importing mujoco
import os
from ravla.errors import RavlaError
from ravla_ur5e.embodiment import UR5e
emb = UR5e()
env = emb.make_env("press-button", 0, render=False)   # physics still works
env.reset(); env.step([0, 0, 0, 0, 0, 0, -1])
try:
    emb.make_env("press-button", 0, render=True)
except RavlaError as exc:
    print("ERR", exc)
print("GL", os.environ["MUJOCO_GL"])
"""


@pytest.mark.slow
def test_no_backend_leaves_physics_and_raises_on_render():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "ERR MuJoCo cannot render: neither EGL nor OSMesa works (bogus-backend:" in out.stdout
    assert "GL disable" in out.stdout


@pytest.mark.slow
def test_the_first_working_backend_is_chosen():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    code = "import ravla_ur5e.scene, os; print(os.environ['MUJOCO_GL'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() in ("egl", "osmesa")
