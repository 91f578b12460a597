"""The report's main table drawn for a terminal (rich), as ``ravla compose`` ends.

The numbers are the report stage's ``results`` (``ravla.evaluate.report.main_results``): the same
as report.md's main table, each cell as a rounded percentage with its trials (``33% 2/6``), the
reference rows marked and explained under the table, the best learned method in bold — or, when no
learned method is above the random row, a line that says so instead.
"""

from __future__ import annotations

from typing import Any

from rich.table import Table
from rich.text import Text

# what each reference row is, in the line under the table (another reference kind: its name)
REFERENCES = {
    "expert": "the scripted expert (what the task allows)",
    "random": "uniformly random actions (what chance reaches)",
    "replay": "the nearest retrieved chunk executed as it is, no head (how far copying gets)",
}


def results_table(results: dict[str, Any], title: str | None = None) -> Table:
    """``results`` (the report stage's) as a rich table with its explanation as the caption; the
    title is the results' own (held-out tasks, or in distribution) unless one is given."""
    title = title or results.get("title", "success on held-out tasks")
    table = Table(title=title, caption=caption(results), caption_justify="left")
    table.add_column("method")
    for c in results["columns"]:
        table.add_column(c["label"], justify="right", style="italic" if c["what"] == "subgoal" else None)
    table.add_column(results["average"], justify="right")
    for row in results["rows"]:
        best = row["average"]["best"]
        name = Text(row["method"], style="bold" if best else "")
        if row["reference"]:
            name = Text(f"{row['method']} (reference)", style="dim")
        cells = [_cell(c, dim=bool(row["reference"])) for c in [*row["cells"], row["average"]]]
        table.add_row(name, *cells)
    return table


def _cell(c: dict[str, Any], dim: bool) -> Text:
    n = f" {c['successes']}/{c['trials']}" if c.get("trials") else ""
    return Text(f"{100 * c['rate']:.0f}%{n}", style="bold" if c["best"] else ("dim" if dim else ""))


def caption(results: dict[str, Any]) -> str:
    """Which rows are references and what each is; which learned method is best, or why none is."""
    rows = results["rows"]
    refs = [r for r in rows if r["reference"]]
    lines = []
    if refs:
        what = [f"{r['method']}: {REFERENCES.get(r['reference'], 'a reference row')}" for r in refs]
        lines.append("References, not ranked — " + "; ".join(what) + ".")
    verdict = results.get("verdict")
    learned = [r for r in rows if not r["reference"]]
    best = [r["method"] for r in learned if r["average"]["best"]]
    average = results["average"]
    if verdict in ("best", "beats-random") and best:
        rate = next(r["average"]["rate"] for r in learned if r["average"]["best"])
        above = f", above random's {100 * results['random']:.0f}%" if results.get("random") is not None else ""
        lines.append(f"Best learned method (bold): {' and '.join(best)}, {100 * rate:.0f}% {average.lower()}{above}.")
    elif verdict == "not-above-random":
        lines.append(
            f"No learned method beats random ({100 * (results.get('random') or 0):.0f}% {average.lower()}): "
            "none is marked best."
        )
    elif verdict == "none-succeeded":
        lines.append("No learned method succeeded: none is marked best.")
    if results.get("trials_per_task"):
        n = results["trials_per_task"]
        lines.append(f"Success rate and successes/trials, {n} trial{'s' if n != 1 else ''} per task and method.")
    return "\n".join(lines)
