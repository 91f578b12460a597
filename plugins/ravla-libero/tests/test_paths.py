"""LIBERO imports offline: no prompt, no hub, assets from the PyPI asset packages."""

import os
import subprocess
import sys
from pathlib import Path

import yaml

from ravla_libero import paths


def test_config_written_in_plugin_dir_and_idempotent(tmp_path, monkeypatch):
    monkeypatch.setenv("RAVLA_LIBERO_HOME", str(tmp_path / "cfg"))
    d = paths.write_config()
    cfg = yaml.safe_load((d / "config.yaml").read_text())
    assert d == tmp_path / "cfg"
    assert set(cfg) == {"benchmark_root", "bddl_files", "init_states", "datasets", "assets"}
    assert Path(cfg["assets"]) == paths.assets_dir()
    assert (Path(cfg["bddl_files"]) / "libero_goal" / "turn_on_the_stove.bddl").is_file()
    mtime = (d / "config.yaml").stat().st_mtime_ns
    paths.write_config()
    assert (d / "config.yaml").stat().st_mtime_ns == mtime  # unchanged content is not rewritten


def test_import_with_no_stdin_and_no_home_config(tmp_path):
    """Upstream calls input() when config.yaml is missing; through ravla_libero it must not."""
    env = {
        **os.environ,
        "RAVLA_LIBERO_HOME": str(tmp_path / "cfg"),
        "HOME": str(tmp_path / "home"),
        "HF_HUB_OFFLINE": "1",
    }
    env.pop("LIBERO_CONFIG_PATH", None)
    code = (
        "from ravla_libero.paths import libero, assets_dir; m = libero(); "
        "import libero.libero as L; assert L.get_assets_path() == str(assets_dir()), L.get_assets_path(); "
        "print(L.libero_config_path)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith(str(tmp_path / "cfg"))
    assert not (tmp_path / "home" / ".libero").exists()
