"""``ravla report merge | sizes``: reports over several stores (table 2's folds, table 4's sweep)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    report_app = typer.Typer(no_args_is_help=True, help="Reports over several stores.")
    app.add_typer(report_app, name="report")

    @report_app.command("merge")
    def merge(
        stores: list[Path] = typer.Argument(..., help="Store directories (or their results.json), one per fold."),
        out: Path = typer.Option(..., help="Directory for the merged report, e.g. docs/results/ur5e-table2."),
        name: str = typer.Option("merged", help="Title of the merged report."),
    ) -> None:
        """Join leave-one-out folds into one report (paper table 2)."""
        from rich.console import Console

        from ravla.evaluate.merge import write_merged

        summary = write_merged(stores, out, name=name)
        Console().print(summary["table"], markup=False, highlight=False)

    @report_app.command("sizes")
    def sizes(
        stores: list[Path] = typer.Argument(..., help="Store directories of the N sweep (one per N)."),
        method: str = typer.Option("ra-vla", help="Methods whose name starts with this form the K row."),
    ) -> None:
        """Average success vs buffer size N and retrieval size K (paper table 4)."""
        from rich.console import Console

        from ravla.evaluate.merge import load_results, sizes_table

        Console().print(sizes_table([load_results(s) for s in stores], method), markup=False, highlight=False)
