"""The status table of docs/results/README.md, made from docs/results/tables.json and each run's results.json.

tables.json names the run folder(s) under docs/results/ that stand for each paper table:
``{"ur5e-table1": "ur5e-sized", "ur5e-table3": ["ur5e-sized", "ur5e-sized-table3-margin"], …}``.
For every folder the table gives the run's name, when it was made (date, ravla commit) and its
successes per method, summed over its held-out tasks and over its in-distribution tasks, read from
the folder's results.json. The table sits in the README between the two ``results-status``
markers.

    python scripts/results_status.py           # rewrite the table in the README
    python scripts/results_status.py --check   # exit 1, naming the difference, if it is not current
"""

from __future__ import annotations

import argparse
import difflib
import json
import sys
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
BEGIN = "<!-- results-status: made by scripts/results_status.py from tables.json; edit tables.json, not this table -->"
END = "<!-- /results-status -->"

# the paper's tables, in the order the table lists them
PAPER = {
    "ur5e-table1": "table 1, UR5e twin (held-out group)",
    "ur5e-table2": "table 2, UR5e leave-one-out",
    "ur5e-table3": "table 3, S_ctx with / without L_adhere (and the margin sweep)",
    "ur5e-table4": "table 4, N and K",
    "ur5e-figure6": "figure 6, latency per chunk vs K",
    "libero-table1": "table 1, LIBERO (the paper's protocol: libero_goal held out)",
    "libero-table1-sized": "table 1, LIBERO sized (two training tasks, three held out)",
    "ur5e-frozen-sizing": "sizing the frozen backbone: vanilla in distribution, trained on the eight extra tasks",
}


class StatusError(Exception):
    """tables.json or a run folder is not what the table needs; the message names which."""


def load_tables(results: Path = RESULTS) -> dict[str, list[str]]:
    path = results / "tables.json"
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise StatusError(f"{path}: {exc}") from exc
    if not isinstance(raw, dict):
        raise StatusError(f"{path}: an object of paper table → run folder(s)")
    tables: dict[str, list[str]] = {}
    for key, value in raw.items():
        if key not in PAPER:
            raise StatusError(f"{path}: unknown table '{key}'; tables: {', '.join(PAPER)}")
        folders = [value] if isinstance(value, str) else value
        if not isinstance(folders, list) or not folders or not all(isinstance(f, str) for f in folders):
            raise StatusError(f"{path}: {key}: a run folder or a list of them")
        for folder in folders:
            if not (results / folder / "results.json").is_file():
                raise StatusError(f"{path}: {key}: {results / folder / 'results.json'} does not exist")
        tables[key] = folders
    return tables


def _successes(methods: dict[str, Any], tasks: list[str]) -> str:
    """'method s/n, …' summed over ``tasks`` (a method without them is left out); '–' for no tasks."""
    parts = []
    for name, method in methods.items():
        rates = method.get("rates", {}).get("tasks", {})
        cells = [rates[t]["success"] for t in tasks if t in rates]
        if cells:
            parts.append(f"{name} {sum(c['successes'] for c in cells)}/{sum(c['trials'] for c in cells)}")
    return ", ".join(parts) if parts else "–"


def run_row(results: Path, folder: str) -> list[str]:
    """[run link, made, held out, in distribution] of one run folder."""
    data = json.loads((results / folder / "results.json").read_text())
    ev = data.get("evaluation") or {}
    in_dist = list(ev.get("in_distribution") or [])
    held_out = [t for t in ev.get("held_out") or [] if t not in in_dist]
    methods = ev.get("methods") or {}
    report = f"{folder}/report.md" if (results / folder / "report.md").is_file() else f"{folder}/"
    made = f"{str(data.get('generated', '?'))[:10]}, `{(data.get('versions') or {}).get('ravla_git', '?')[:8]}`"
    return [
        f"[`{folder}/`]({report}) ({data.get('name', '?')})",
        made,
        _successes(methods, held_out),
        _successes(methods, in_dist) if in_dist else "–",
    ]


def status_table(results: Path = RESULTS) -> str:
    """The markdown table, markers included."""
    tables = load_tables(results)
    lines = [
        BEGIN,
        "| paper | run (name) | made (date, commit) | held out: successes / trials | in distribution |",
        "|---|---|---|---|---|",
    ]
    first: dict[str, str] = {}  # folder → the table whose row gave its numbers
    for key in (k for k in PAPER if k in tables):
        for i, folder in enumerate(tables[key]):
            label = f"{PAPER[key]} (`{key}`)" if i == 0 else "〃"
            row = run_row(results, folder)
            if folder in first:  # a run that stands for several tables: its numbers once
                row[2:] = [f"as for `{first[folder]}`", ""]
            first.setdefault(folder, key)
            lines.append("| " + " | ".join([label, *row]) + " |")
    lines.append(END)
    return "\n".join(lines)


def replace_table(readme: str, table: str) -> str:
    """The README with the text between the markers (markers included) replaced by ``table``."""
    if readme.count(BEGIN) != 1 or readme.count(END) != 1 or readme.index(BEGIN) > readme.index(END):
        raise StatusError("docs/results/README.md: expected one pair of results-status markers, begin before end")
    start, end = readme.index(BEGIN), readme.index(END) + len(END)
    return readme[:start] + table + readme[end:]


def main(argv: list[str] | None = None, results: Path = RESULTS) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="do not write; exit 1 if the README's table is stale")
    args = parser.parse_args(argv)
    readme_path = results / "README.md"
    try:
        readme = readme_path.read_text()
        new = replace_table(readme, status_table(results))
    except StatusError as exc:
        print(f"results_status: {exc}", file=sys.stderr)
        return 2
    if args.check:
        if new != readme:
            diff = difflib.unified_diff(readme.splitlines(), new.splitlines(), "README.md", "made", lineterm="", n=0)
            print("docs/results/README.md: the status table is not what tables.json and the runs' results.json give;")
            print("run python scripts/results_status.py", file=sys.stdout)
            print("\n".join(list(diff)[:40]))
            return 1
        return 0
    if new != readme:
        readme_path.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
