"""A clean virtualenv in a test's tmp dir, for the tests that install a distribution the way a user does."""

from __future__ import annotations

import os
import subprocess
import venv
from pathlib import Path


def make_venv(where: Path, *requirements: str, timeout: float = 240) -> Path:
    """A virtualenv at ``where`` (no system site-packages) with ``requirements`` pip-installed from the
    registry or local paths, no cache outside it; returns its python."""
    venv.EnvBuilder(with_pip=True, system_site_packages=False, clear=True).create(where)
    python = where / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    r = subprocess.run(
        [str(python), "-m", "pip", "install", "-q", "--no-cache-dir", "--disable-pip-version-check", *requirements],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return python


def venv_run(python: Path, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run ``python args`` with the repository off the path (the virtualenv sees only what it installed)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    return subprocess.run(
        [str(python), *args], capture_output=True, text=True, timeout=timeout, env=env, cwd=python.parents[2]
    )
