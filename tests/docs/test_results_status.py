"""docs/results/README.md's status table is what scripts/results_status.py makes of tables.json and
the runs' results.json, and tables.json names a run folder for each paper table."""

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "results_status.py"
RESULTS = ROOT / "docs" / "results"


def _module():
    spec = importlib.util.spec_from_file_location("results_status", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_readme_status_table_is_what_the_script_makes():
    out = subprocess.run([sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_tables_json_names_a_run_for_each_paper_table():
    tables = json.loads((RESULTS / "tables.json").read_text())
    for key in ("ur5e-table1", "ur5e-table2", "ur5e-table3", "ur5e-table4", "libero-table1"):
        assert key in tables, key
    for folders in _module().load_tables(RESULTS).values():
        for folder in folders:
            assert (RESULTS / folder / "results.json").is_file(), folder


def test_the_table_counts_successes_from_results_json():
    table = _module().status_table(RESULTS)
    data = json.loads((RESULTS / "ur5e-sized" / "results.json").read_text())
    tasks = data["evaluation"]["methods"]["ra-vla"]["rates"]["tasks"]
    held = [t for t in data["evaluation"]["held_out"] if t not in data["evaluation"]["in_distribution"]]
    n, s = sum(tasks[t]["success"]["trials"] for t in held), sum(tasks[t]["success"]["successes"] for t in held)
    row = next(line for line in table.splitlines() if "`ur5e-table1`" in line)
    assert f"ra-vla {s}/{n}," in row


def test_a_stale_table_is_found_and_rewritten(tmp_path):
    results = tmp_path / "results"
    shutil.copytree(RESULTS, results, ignore=shutil.ignore_patterns("videos", "*.png", "*.npz"))
    module = _module()
    tables = json.loads((results / "tables.json").read_text())
    tables["ur5e-table1"] = "ur5e-sized-table3-margin"  # another run now stands for table 1
    (results / "tables.json").write_text(json.dumps(tables))
    assert module.main(["--check"], results=results) == 1
    assert module.main([], results=results) == 0
    assert module.main(["--check"], results=results) == 0
    readme = (results / "README.md").read_text()
    assert "(`ur5e-table1`) | [`ur5e-sized-table3-margin/`]" in readme


def test_an_unknown_table_or_missing_folder_is_named(tmp_path, capsys):
    results = tmp_path / "results"
    results.mkdir()
    shutil.copy(RESULTS / "README.md", results / "README.md")
    module = _module()
    (results / "tables.json").write_text(json.dumps({"ur5e-table9": "x"}))
    assert module.main(["--check"], results=results) == 2
    assert "unknown table 'ur5e-table9'" in capsys.readouterr().err
    (results / "tables.json").write_text(json.dumps({"ur5e-table1": "no-such-run"}))
    assert module.main(["--check"], results=results) == 2
    assert "no-such-run/results.json does not exist" in capsys.readouterr().err
