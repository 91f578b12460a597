import os

import pytest

# Before anything imports mujoco: its Renderer (used as a reference in the image tests) picks the GL
# backend at import. EGL renders on CPU through llvmpipe.
os.environ.setdefault("MUJOCO_GL", "egl")

from ravla_libero.embodiment import Libero  # noqa: E402


@pytest.fixture(scope="session")
def physics() -> Libero:
    """One physics-only LIBERO embodiment for the whole session (building envs takes seconds)."""
    emb = Libero(Libero.Options(render=False, keep_envs=1))
    yield emb
    emb.close()
