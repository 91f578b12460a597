"""The README's Python example is docs/api_example.py, and it runs: after the README's command the
example composes the same spec (every stage skipped) and gets a chunk from the trained policy."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).parents[2]
EXAMPLE = ROOT / "docs" / "api_example.py"
README = ROOT / "README.md"


def readme_example() -> str:
    """The code block under the README's paragraph that names docs/api_example.py."""
    found = re.findall(r"`docs/api_example\.py`[^\n]*\n\n```python\n(.*?)^```$", README.read_text(), re.M | re.S)
    assert len(found) == 1, "the README has one Python example naming docs/api_example.py"
    return found[0]


def test_the_readme_shows_docs_api_example_py_as_it_is():
    assert readme_example() == EXAMPLE.read_text()


def test_the_example_composes_the_quickstart_spec_without_overrides():
    # an override here would give the example another spec than the README's command: the next
    # `ravla compose configs/quickstart.yaml` would then re-run the stages it changed
    calls = re.findall(r"ravla\.load_spec\(([^)]*)\)", EXAMPLE.read_text())
    assert calls == ['"configs/quickstart.yaml"']


# the quickstart at seconds per stage: only its sizes, as a user would shrink it (fewer tasks, demos,
# steps, trials); every other field is the file's own
SMALL = {
    "tasks": {"train": ["open-drawer", "press-button"]},
    "source": {"demos_per_task": 2},
    "context": {"demos_per_task": 2},
    "pretrain": {"steps": 2},
    "fit_retriever": {"steps": 2},
    "fit_policy": {"steps": 2},
    "evaluate": {"trials_per_task": 1, "sctx_samples": 8, "latency_runs": 1, "latency_ks": [1, 2]},
}


@pytest.mark.slow
def test_the_example_runs_after_the_readme_command_and_skips_every_stage(tmp_path):
    spec = yaml.safe_load((ROOT / "configs" / "quickstart.yaml").read_text())
    for section, fields in SMALL.items():
        spec[section].update(fields)
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "quickstart.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    # the README's command, then the example, both in the directory a user runs them from
    first = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "compose", "configs/quickstart.yaml"],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=tmp_path,
    )
    assert first.returncode == 0, first.stderr[-3000:]
    r = subprocess.run([sys.executable, str(EXAMPLE)], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    stages = {line.split()[0]: line.split()[1] for line in r.stdout.splitlines() if not line.startswith("chunk")}
    assert list(stages) == ["collect", "pretrain", "encode", "fit-retriever", "fit-policy", "evaluate", "report"]
    assert set(stages.values()) == {"skipped"}, r.stdout
    chunk = [line for line in r.stdout.splitlines() if line.startswith("chunk")]
    # the UR5e's 7 action dims over the head's horizon, retrieved from the held-out task's demonstrations
    want = f"chunk ({spec['head']['horizon']}, 7) from segments of {sorted(spec['tasks']['held_out'])}"
    assert chunk == [want], r.stdout
