"""Options before the command: --version, -v / --log-level; and validate checks task names."""

from __future__ import annotations

import subprocess
import sys

from ravla.version import __version__


def ravla(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ravla", *args], capture_output=True, text=True, timeout=120)


def test_version():
    r = ravla("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"ravla {__version__}"


def test_verbose_shows_ravla_s_info_lines_and_only_those(tmp_path):
    quiet, loud = ravla("validate", "configs/quickstart.yaml"), ravla("-v", "validate", "configs/quickstart.yaml")
    assert quiet.returncode == loud.returncode == 0
    assert "INFO" not in quiet.stderr
    info = [line for line in loud.stderr.splitlines() if line.startswith("INFO")]
    assert "INFO ravla.cli: tasks.held_out: press-pedal" in info, loud.stderr
    assert all(line.split()[1].startswith("ravla") for line in info), loud.stderr
    debug = ravla("--log-level", "debug", "validate", "configs/quickstart.yaml")
    assert "DEBUG" in debug.stderr


def test_unknown_log_level_is_one_line():
    r = ravla("--log-level", "loud", "plugins")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "error: --log-level: unknown log level 'loud'; levels: debug, info, warning, error" in r.stderr


def test_validate_refuses_a_task_the_embodiment_does_not_have():
    r = ravla("validate", "configs/quickstart.yaml", "-o", "tasks.held_out=[close-drawr]")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "tasks.held_out[0]: unknown task or group 'close-drawr'" in r.stderr
