"""The command line starts without torch and zarr: ``ravla --version``, the help of ravla and of each
command group (plugins' commands included) register their commands from light modules; the heavy
ones are imported when a command runs."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ravla.bench.startup import ENTRY, heavy_imports


def ravla_importtime(*args: str) -> subprocess.CompletedProcess:
    """``ravla ARGS`` in a fresh interpreter, as the console script runs it, under -X importtime."""
    return subprocess.run(
        [sys.executable, "-X", "importtime", "-c", ENTRY, *args],
        capture_output=True,
        text=True,
        timeout=300,
        env=None,
    )


@pytest.mark.parametrize(
    "args",
    [("--version",), ("--help",), (), ("bench", "--help"), ("buffer", "--help"), ("report", "--help")],
    ids=lambda a: " ".join(a) or "no-arguments",
)
def test_version_and_the_help_import_neither_torch_nor_zarr(args):
    r = ravla_importtime(*args)
    assert r.returncode in (0, 2), r.stderr[-2000:]  # no arguments: the help, exit 2 (click's no_args_is_help)
    assert heavy_imports(r.stderr) == [], f"ravla {' '.join(args)} imported {heavy_imports(r.stderr)}"
    assert r.stdout.strip(), "printed nothing"


def test_the_bench_help_lists_every_bench_command_the_plugins_included():
    r = ravla_importtime("bench", "--help")
    assert r.returncode == 0, r.stderr[-2000:]
    for name in ("store", "env", "latency", "retrieval", "train", "cli", "serve", "libero"):
        assert f" {name} " in r.stdout, (name, r.stdout)


def test_an_option_value_before_the_command_is_not_taken_for_the_command():
    # `--log-level info` once made "info" the command word: the bench group then had no commands
    r = ravla_importtime("--log-level", "info", "bench", "--help")
    assert r.returncode == 0 and " latency " in r.stdout, r.stdout + r.stderr[-2000:]
