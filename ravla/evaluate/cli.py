"""``ravla report merge | sizes | diagnose``: reports over several stores (table 2's folds, table 4's sweep)
and the offline diagnosis of one store's methods."""

from __future__ import annotations

import json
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

    @report_app.command("diagnose")
    def diagnose(
        store: Path = typer.Argument(..., help="Store directory of a run (after fit-policy)."),
        method: list[str] = typer.Option([], "--method", help="Method to diagnose (repeatable; default: all)."),
        seed: int = typer.Option(0, help="Denoising seed."),
        replan_every: int = typer.Option(None, help="Steps of the chunk compared (default: the evaluation's)."),
        queries: str = typer.Option(
            "context", help="Buffer whose demonstrations are the queries: context (unseen) or train (trained on)."
        ),
        max_queries: int = typer.Option(None, help="At most this many queries per task, evenly spread."),
    ) -> None:
        """Offline, leave one demonstration out: retrieval error vs the head's error per method."""
        from ravla.evaluate.diagnose import diagnose_store, render

        out = diagnose_store(
            store,
            methods=method or None,
            seed=seed,
            replan_every=replan_every,
            queries=queries,
            max_queries_per_task=max_queries,
        )
        print(render(out))
        print(json.dumps({m: d["overall"] for m, d in out["methods"].items()}))

    @report_app.command("view")
    def view(
        store: Path = typer.Argument(..., help="Store directory of an evaluated run."),
        out: Path = typer.Option(
            None, help="Folder for the page (default: STORE/view; the report stage's is STORE/report/view)."
        ),
        buffer: str = typer.Option(None, help="Also browse this buffer's episodes and segments, e.g. context."),
        serve: bool = typer.Option(False, help="Serve the page on 127.0.0.1 until Ctrl-C."),
        port: int = typer.Option(8765, help="Port for --serve (0: any free one)."),
    ) -> None:
        """A static page of every kept rollout: frames, each chunk's retrieved segments, the actions."""
        from ravla.evaluate.viewer import serve_view, write_view

        summary = write_view(store, out, buffer=buffer)
        for note in summary["notes"]:
            print(f"note: {note}")
        print(
            f"wrote {summary['index']}: {summary['rollouts']} rollouts, {summary['episodes']} buffer episodes, "
            f"{summary['bytes'] / 1e6:.1f} MB"
        )
        if serve:
            serve_view(
                Path(summary["index"]).parent,
                port,
                on_ready=lambda url: print(f"serving {url} (Ctrl-C stops)", flush=True),
            )

    @report_app.command("sizes")
    def sizes(
        stores: list[Path] = typer.Argument(..., help="Store directories of the N sweep (one per N)."),
        method: str = typer.Option("ra-vla", help="Methods whose name starts with this form the K row."),
    ) -> None:
        """Average success vs buffer size N and retrieval size K (paper table 4)."""
        from rich.console import Console

        from ravla.evaluate.merge import load_results, sizes_table

        Console().print(sizes_table([load_results(s) for s in stores], method), markup=False, highlight=False)
