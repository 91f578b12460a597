"""``ravla compose | validate | schema | plugins | export | buffer | bench | serve``: a thin layer over the Python API.

A ``RavlaError`` (a user mistake) is printed as one line on stderr with exit status 2; anything
else is a bug and keeps its traceback.
"""

from __future__ import annotations

import contextlib
import errno
import importlib
import logging
import signal
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

from ravla.errors import RavlaError

app = typer.Typer(
    add_completion=False,
    pretty_exceptions_enable=False,
    no_args_is_help=True,
    help="Retrieval-augmented VLA policies: compose experiments from a YAML spec.",
)
buffer_app = typer.Typer(no_args_is_help=True, help="Inspect, verify, import and export stores.")
bench_app = typer.Typer(no_args_is_help=True, help="Measurements the project reports.")
app.add_typer(buffer_app, name="buffer")
app.add_typer(bench_app, name="bench")

out = Console()
err = Console(stderr=True)
log = logging.getLogger(__name__)

OverrideOpt = typer.Option([], "-o", "--override", help="Override a spec field: -o a.b=value (value is YAML).")
LOG_LEVELS = ("debug", "info", "warning", "error")
VerboseOpt = typer.Option(False, "-v", "--verbose", help="Log progress (INFO), e.g. evaluation every 10 %.")
LogLevelOpt = typer.Option(None, "--log-level", help="debug | info | warning | error.")


def _version(value: bool) -> None:
    if value:
        from ravla.version import __version__

        typer.echo(f"ravla {__version__}")
        raise typer.Exit()


@app.callback()
def _options(
    verbose: bool = VerboseOpt,
    log_level: str | None = LogLevelOpt,
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    """Options that come before the command: ravla -v compose SPEC (compose takes them after it too)."""
    _set_log_level(verbose, log_level)


def _set_log_level(verbose: bool, log_level: str | None) -> None:
    if not verbose and log_level is None:
        return  # as set before (the default WARNING, or the options before the command)
    level = (log_level or "info").lower()
    if level not in LOG_LEVELS:
        raise RavlaError(f"unknown log level '{level}'; levels: {', '.join(LOG_LEVELS)}", where="--log-level")
    root = logging.getLogger()
    root.setLevel(level.upper())
    if level == "info":  # ravla's and its plugins' progress; other libraries only when they warn
        for handler in root.handlers:
            handler.addFilter(lambda r: r.levelno >= logging.WARNING or r.name.startswith("ravla"))


class _Bar:
    """One bar of a rich ``Progress`` over an iterable; ``set_postfix`` (tqdm's) adds text to its label."""

    def __init__(self, progress: Progress, it: Iterable[Any], total: int | None, desc: str):
        self.progress, self.it, self.desc = progress, it, desc
        self.task = progress.add_task(desc, total=total, unit="it")
        self._unit = "it"

    @property
    def unit(self) -> str:
        """What one item is (tqdm's ``unit``): the training loop sets "step", evaluation "trial"."""
        return self._unit

    @unit.setter
    def unit(self, value: str) -> None:
        self._unit = value
        self.progress.update(self.task, unit=value)

    def __iter__(self):
        try:
            for x in self.it:
                yield x
                self.progress.advance(self.task)
        finally:
            self.progress.remove_task(self.task)

    def set_postfix(self, **values: Any) -> None:
        self.progress.update(self.task, postfix=", ".join(f"{k} {v}" for k, v in values.items()))


class _PostfixColumn(ProgressColumn):
    """A bar's postfix (the running loss of a training loop), empty for the others."""

    def render(self, task: Any) -> Text:
        return Text(task.fields.get("postfix", ""))


class _RateColumn(ProgressColumn):
    """Items per second (steps/s of a training loop), as the log lines say it."""

    def render(self, task: Any) -> Text:
        return Text(_rate(task.speed, task.fields.get("unit", "it")) if task.speed else "")


class _Lines:
    """A bar's content as log lines on a stderr that is not a terminal (a redirect, ``nohup``, CI), where
    rich draws no bar: a line every 10 % of the total or every ``every`` seconds, whichever comes first,
    and one at the end — ``pretrain: step 30/300 (10%), loss 1.2345, 2.95 steps/s, 0:00:10 elapsed,
    0:01:31 left``."""

    def __init__(
        self, console: Console, it: Iterable[Any], total: int | None, desc: str, every: float = 30.0, clock: Any = None
    ):
        self.console, self.it, self.total, self.desc, self.every = console, it, total, desc, every
        self.clock = clock or time.monotonic
        self.unit = "it"  # tqdm's name for what one item is: the training loop sets "step", evaluation "trial"
        self.postfix = ""

    def set_postfix(self, **values: Any) -> None:
        self.postfix = ", ".join(f"{k} {v}" for k, v in values.items())

    def __iter__(self):
        start = last = self.clock()
        done = tenth = 0
        for x in self.it:
            yield x
            done += 1
            now = self.clock()
            at = done * 10 // self.total if self.total else 0
            if at > tenth or now - last >= self.every:
                self.console.print(self.line(done, now - start), markup=False, highlight=False, soft_wrap=True)
                tenth, last = at, now

    def line(self, done: int, elapsed: float) -> str:
        count = f"{done}/{self.total} ({100 * done // self.total}%)" if self.total else str(done)
        parts = [f"{self.desc}: " + (count if self.unit == "it" else f"{self.unit} {count}")]
        if self.postfix:
            parts.append(self.postfix)
        rate = done / elapsed if elapsed > 0 else None
        if rate:
            parts.append(_rate(rate, self.unit))
        parts.append(f"{_clock(elapsed)} elapsed")
        if rate and self.total:
            parts.append(f"{_clock((self.total - done) / rate)} left")
        return ", ".join(parts)


def _rate(per_s: float, unit: str) -> str:
    return f"{per_s:.3g} {unit if unit == 'it' else unit + 's'}/s"


def _clock(seconds: float) -> str:
    """h:mm:ss, as rich's time columns show it."""
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


@contextlib.contextmanager
def _logs_above(progress: Progress):
    """Log lines go through the live display's stderr (printed above the bars, not through them)."""
    handlers = [h for h in logging.getLogger().handlers if type(h) is logging.StreamHandler]
    streams = [h.stream for h in handlers]
    for h in handlers:
        h.setStream(sys.stderr)  # on a terminal rich has put its redirect there
    try:
        yield
    finally:
        for h, stream in zip(handlers, streams, strict=True):
            h.setStream(stream)


def _progress_factory(progress: Progress):
    """Bars on a terminal; where rich draws none (stderr redirected, ``nohup``, CI, TERM=dumb) the
    same content as log lines (``_Lines``)."""
    console = progress.console
    bars = console.is_terminal and not console.is_dumb_terminal

    def wrap(it: Iterable[Any], total: int | None = None, desc: str = "") -> _Bar | _Lines:
        return _Bar(progress, it, total, desc) if bars else _Lines(console, it, total, desc)

    return wrap


def _progress(console: Console | None = None) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(bar_width=30),
        MofNCompleteColumn(),
        _PostfixColumn(),
        _RateColumn(),
        TimeElapsedColumn(),
        TextColumn("left"),
        TimeRemainingColumn(),
        console=console or err,
        transient=True,
    )


@app.command()
def validate(spec: Path, override: list[str] = OverrideOpt) -> None:
    """Print the fully resolved spec (every default filled in), or the error."""
    import yaml

    from ravla.spec import load_spec

    s = load_spec(spec, override)
    _check_tasks(s)
    # plain echo: a console that wraps lines would break the YAML
    typer.echo(yaml.safe_dump(s.resolved(), sort_keys=False, default_flow_style=None, width=110).rstrip())


@app.command()
def schema() -> None:
    """Print the spec's JSON schema, with every installed plugin's options (for editors: docs/spec.md)."""
    import json

    from ravla.registry import GROUPS, registry
    from ravla.spec import spec_json_schema

    typer.echo(json.dumps(spec_json_schema(), indent=2))
    for info in (i for g in GROUPS for i in registry().info(g) if i.plugin is None):
        err.print(
            f"plugin {info.group}/{info.kind} ({info.distribution}) failed to load, left out of the schema: "
            f"{info.error}",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )


def _check_tasks(s: Any) -> None:
    """Task and group names resolve in the embodiment (compose would refuse them at collect)."""
    from ravla.embodiment import resolve_tasks
    from ravla.registry import registry

    emb = registry().build("embodiments", s.embodiment)
    for which in ("train", "held_out"):
        tasks = resolve_tasks(emb, getattr(s.tasks, which), where=f"tasks.{which}")
        log.info("tasks.%s: %s", which, ", ".join(tasks))


@app.command()
def compose(
    spec: Path,
    override: list[str] = OverrideOpt,
    until: str | None = typer.Option(None, help="Stop after this stage."),
    force: list[str] = typer.Option([], help="Re-run this stage (repeatable; 'all' for every stage)."),
    verbose: bool = VerboseOpt,
    log_level: str | None = LogLevelOpt,
) -> None:
    """Run the stages collect → pretrain → encode → fit-retriever → fit-policy → evaluate → report."""
    from ravla.runner import compose as run

    _set_log_level(verbose, log_level)
    s = _load(spec, override)
    with _term_as_interrupt() as terminated, _progress() as progress:

        def on_stage(r: Any) -> None:
            mark = {
                "ran": "[green]ran[/]",
                "skipped": "[dim]skipped (up to date)[/]",
                "unavailable": "[yellow]not available in this installation[/]",
            }[r.status]
            err.print(f"  {r.name:<14} {mark} {r.seconds:8.1f}s")

        try:
            with _logs_above(progress):
                results = run(s, until=until, force=force, progress=_progress_factory(progress), on_stage=on_stage)
        except KeyboardInterrupt:
            from ravla.store.interrupted import settle_zarr_reads

            settle_zarr_reads()  # zarr's reads pending at the Ctrl-C would each print a traceback at exit
            err.print(_interrupted(s), markup=False, highlight=False, soft_wrap=True)
            raise typer.Exit(128 + (terminated[0] if terminated else signal.SIGINT)) from None
    from ravla import distributed

    main = distributed.is_main()
    distributed.close()
    if not main:  # under torchrun rank 0 alone reports
        return
    from ravla.stages.summary import line

    table = Table(title=f"ravla compose {s.name}", show_footer=True)
    table.add_column("stage", footer="total")
    table.add_column("status")
    table.add_column("seconds", justify="right", footer=f"{sum(r.seconds for r in results):.1f}")
    table.add_column("summary", overflow="fold")
    for r in results:
        table.add_row(r.name, r.status, f"{r.seconds:.1f}", Text(line(r.name, r.summary)))
    out.print(table)
    for r in results:
        if r.name == "report" and r.summary.get("results"):
            from ravla.evaluate.terminal import results_table

            out.print(results_table(r.summary["results"]))
        elif r.name == "report" and r.summary.get("table"):  # a report an older ravla wrote, skipped
            out.print(r.summary["table"], markup=False, highlight=False)


@contextlib.contextmanager
def _term_as_interrupt() -> Iterator[list[int]]:
    """``kill PID`` (SIGTERM) stops compose as Ctrl-C does — the usual way to stop a run started with
    ``nohup ... &``. A job a non-interactive shell starts in the background inherits SIGINT ignored,
    so ``kill -INT PID`` would do nothing: an ignored SIGINT is taken too. The signal taken is
    appended to the list given; the previous handlers are back afterwards (compose may run inside a
    caller's process)."""
    got: list[int] = []

    def on_signal(signum: int, frame: Any) -> None:
        got.append(signum)
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    before = {signal.SIGTERM: signal.signal(signal.SIGTERM, on_signal)}
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        before[signal.SIGINT] = signal.signal(signal.SIGINT, on_signal)
    try:
        yield got
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def _interrupted(s: Any) -> str:
    """The one line a Ctrl-C'd (or SIGTERMed) compose ends with: what the same command keeps when it runs again."""
    from ravla.spec import TRAIN_SECTIONS

    line = (
        "interrupted: the same command goes on from where it stopped (finished stages, collect's finished"
        " tasks, evaluate's finished methods, the training stages' last checkpoints)"
    )
    lost = [name for name in TRAIN_SECTIONS if getattr(s, name).checkpoint_every is None]
    if lost:
        line += "; " + ", ".join(lost) + " start over (no checkpoint_every: -o " + lost[0] + ".checkpoint_every=N)"
    return line


def _load(spec: Path, override: list[str]) -> Any:
    from ravla.spec import load_spec

    return load_spec(spec, override)


@app.command()
def plugins() -> None:
    """Every installed plugin kind: group, kind, distribution, options with defaults."""
    from ravla.registry import GROUPS, registry

    table = Table(title="ravla plugins")
    for col in ("group", "kind", "distribution", "options (defaults)"):
        table.add_column(col, overflow="fold")
    broken = []
    for group in GROUPS:
        for info in registry().info(group):
            if info.plugin is None:
                broken.append(info)
                table.add_row(group, info.kind, info.distribution, f"[red]failed to load: {info.error}[/]")
                continue
            opts = ", ".join(f"{name}={_default(f)}" for name, f in info.plugin.Options.model_fields.items())
            table.add_row(group, info.kind, info.distribution, opts or "—")
    out.print(table)
    for info in broken:
        err.print(
            f"plugin {info.group}/{info.kind} ({info.distribution}, {info.target}) failed to load: {info.error}",
            markup=False,
            highlight=False,
        )


def _default(field: Any) -> str:
    from pydantic_core import PydanticUndefined

    if field.default is not PydanticUndefined:
        return repr(field.default)
    if field.default_factory is not None:
        try:
            return repr(field.default_factory())
        except TypeError:
            return "…"
    return "(required)"


@app.command()
def export(
    store: str = typer.Argument(..., help="A store directory or URL (stores/<name>) with the trained method."),
    method: str = typer.Option(..., "--method", "-m", help="The trained method to export, e.g. ra-vla."),
    out_dir: Path = typer.Option(..., "--out", help="A new or empty directory for the bundle."),
    no_buffer: bool = typer.Option(False, "--no-buffer", help="Leave the context buffer out (an empty one)."),
    buffer: str = typer.Option("context", help="The buffer to bundle (split name or stored buffer)."),
    push_to_hub: str | None = typer.Option(None, "--push-to-hub", help="Then upload it as this Hub model repo."),
    obs_map: str | None = typer.Option(
        None, "--obs-map", help="The observation map ravla serve uses for it (a preset such as openpi-libero, …)."
    ),
) -> None:
    """Write a trained method as a self-contained policy bundle (safetensors + JSON, hashed)."""
    from ravla.policy.bundle import export_bundle, upload_folder
    from ravla.store import open_store
    from ravla.store.location import local_path

    serve = None
    if obs_map is not None:
        from ravla.serve.obs_map import parse

        serve = {"obs_map": parse(obs_map).model_dump()}
    st = open_store(store, create=False)
    # a bundle is a local directory: s3:/x (a URL that lost its //) is refused, not made a directory
    d = export_bundle(st, method, local_path(out_dir), buffer=buffer, include_buffer=not no_buffer, serve=serve)
    files = sorted(p.name for p in d.iterdir())
    size = sum(p.stat().st_size for p in d.iterdir()) / 2**20
    out.print(f"exported {method} to {d}: {len(files)} files, {size:.1f} MiB ({', '.join(files)})", soft_wrap=True)
    if push_to_hub:
        url = upload_folder(d, push_to_hub)
        out.print(f"pushed to {url}")


@buffer_app.command("info")
def buffer_info(store: str = typer.Argument(..., help="Store directory or URL (s3://bucket/prefix/name).")) -> None:
    """Episodes per task and split, frames, arrays, buffers and the manifest of a store."""
    from collections import Counter

    from ravla.store import open_store

    st = open_store(store, create=False)
    eps = st.episodes
    table = Table(title=f"{store}: {len(eps)} episodes, {int(eps.episode_ends[-1]) if len(eps) else 0} frames")
    for col in ("task", "split", "episodes", "success"):
        table.add_column(col)
    counts: Counter[tuple[str, str]] = Counter()
    ok: Counter[tuple[str, str]] = Counter()
    unknown: Counter[tuple[str, str]] = Counter()  # success None: a dataset (LeRobot's) that records none
    for m in eps.metas():
        counts[(m.task, m.split)] += 1
        ok[(m.task, m.split)] += int(m.success is True)
        unknown[(m.task, m.split)] += int(m.success is None)
    for (task, split), n in sorted(counts.items()):
        u = unknown[(task, split)]
        cell = "unknown" if u == n else f"{ok[(task, split)]}" + (f" ({u} unknown)" if u else "")
        table.add_row(task, split, str(n), cell)
    out.print(table)
    if sum(unknown.values()):
        out.print(f"success unknown for {sum(unknown.values())} episode(s): their dataset records none")
    out.print(f"arrays: {', '.join(eps.keys()) or 'none'}")
    for name in st.buffers():
        b = st.read_buffer(name, verify=False)
        out.print(f"buffer {name}: {len(b)} segments, keys {tuple(b.keys.shape)}, features {tuple(b.features.shape)}")
    manifest = st.manifest()
    out.print(
        f"layout {manifest.get('layout')}, written by ravla {manifest.get('ravla_version')}, "
        f"normalisation: {'yes' if manifest.get('normalization') else 'no'}"
    )


@buffer_app.command("verify")
def buffer_verify(store: str = typer.Argument(..., help="Store directory or URL (s3://bucket/prefix/name).")) -> None:
    """Recompute every episode, segment and checkpoint hash; name what changed (exit 2 if anything did)."""
    from ravla.runner import STAGE_NAMES
    from ravla.store import open_store
    from ravla.store.artifacts import read_stage_manifest

    st = open_store(store, create=False)
    with _progress() as progress:
        task = progress.add_task("verify", total=None)
        problems = st.verify()
        progress.remove_task(task)
    n_seg = sum(len(st.read_buffer(b, verify=False)) for b in st.buffers()) if not problems else None
    if problems:
        for p in problems:
            err.print(p, markup=False, highlight=False, soft_wrap=True)
        raise RavlaError(f"{len(problems)} problem(s) found", where=str(store))
    root = st.stage_root()  # listed, not created: a read-only store is verified too
    n_files = sum(
        len((read_stage_manifest(root / s) or {}).get("files") or {})
        for s in STAGE_NAMES
        if root is not None and (root / s).is_dir()
    )
    out.print(
        f"ok: {len(st.episodes)} episodes and {n_seg} segments in {len(st.buffers())} buffer(s) match their "
        f"hashes; {n_files} stage output file(s) (checkpoints among them) match their manifests and inputs",
        soft_wrap=True,
    )


@buffer_app.command("import")
def buffer_import(
    source: str = typer.Argument(
        ..., help="The dataset: a LeRobot v3 directory or Hub dataset id (lerobot/pusht), or hdf5 file(s)."
    ),
    store: str = typer.Option(
        ..., help="Store directory or URL (created if missing), e.g. stores/my-demos or s3://bucket/prefix/name."
    ),
    format: str = typer.Option(..., help="lerobot | libero-hdf5"),
    task: str | None = typer.Option(
        None, help="Task id for episodes that carry none (hdf5; LeRobot data not written by ravla)."
    ),
    split: str = typer.Option("train", help="Split for episodes that carry none: train | context | eval | other."),
    wait: bool = typer.Option(False, help="Wait for another writer instead of failing."),
) -> None:
    """Import a LeRobot v3 dataset (image or video mode) or a LIBERO/robomimic hdf5 file into a store."""
    from ravla.store.interchange import import_episodes

    r = import_episodes(source, store, format=format, task=task, split=split, wait=wait)
    skipped = f" ({r.skipped} already there, skipped)" if r.skipped else ""
    unknown = f"; success unknown for {r.unknown_success} (the dataset records none)" if r.unknown_success else ""
    out.print(f"imported {r.imported} episodes from {source} into {store}{skipped}{unknown}")


@buffer_app.command("export")
def buffer_export(
    store: str = typer.Argument(..., help="Store directory or URL (s3://bucket/prefix/name)."),
    dest: str = typer.Argument(..., help="A new or empty local directory for the dataset."),
    format: str = typer.Option("lerobot", help="lerobot"),
    split: str | None = typer.Option(None, help="Only this split."),
    mode: str = typer.Option("image", help="image (PNG frames, lossless) | video (MP4 per camera, as LeRobot)"),
    video_codec: str = typer.Option(
        "libsvtav1", help="Video mode encoder: libsvtav1 (AV1, LeRobot's default) | libx264 | libx265."
    ),
    crf: int = typer.Option(30, help="Video mode quality (LeRobot's default 30; lower is closer and larger)."),
    fps: float | None = typer.Option(None, help="Frames per second, for a store that records none."),
    robot_type: str | None = typer.Option(None, help="robot_type, for a store that records none."),
) -> None:
    """Export a store's episodes as a LeRobotDataset v3, in image or video mode."""
    from ravla.data.lerobot import VideoOptions
    from ravla.store.interchange import export_episodes

    if mode not in ("image", "video"):
        raise RavlaError(f"unknown mode '{mode}'; modes: image, video", where="--mode")
    video = VideoOptions(encoder=video_codec, crf=crf) if mode == "video" else None
    n = export_episodes(store, dest, format=format, split=split, fps=fps, robot_type=robot_type, video=video)
    out.print(f"exported {n} episodes from {store} to {dest} ({mode} mode)")


# Commands contributed by the parts of ravla that own them: (module, function, group, the first
# command-line words that need them; None = no command, i.e. the top-level help). Imported only when
# needed, and each module registers without importing torch or zarr (its commands import what they
# measure or run when they run), so `ravla --help` and `ravla bench --help` start at once and `ravla
# --version` imports none of them (tests/cli/test_startup.py; `ravla bench cli` times it).
_EXTENSIONS = (
    ("ravla.bench.cli", "register", "bench", ("bench",)),
    ("ravla.serve.cli", "register_bench", "bench", ("bench",)),
    ("ravla.serve.cli", "register_buffer", "buffer", ("buffer",)),
    ("ravla.serve.cli", "register", "app", ("serve", "run", None)),
    ("ravla.evaluate.cli", "register", "app", ("report", None)),
)
# Plugins add commands through this entry-point group: the name is the command group extended
# (``bench``, ``buffer``, or ``app`` for top-level commands), optionally ``<group>.<anything>``; the
# value ``module:function`` is called with that typer app. Loaded when the first word is the group
# (``app``: always, the top-level help included; never for --version). The module the entry point
# names is imported to register: keep it light, importing torch inside the command's body.
CLI_GROUP = "ravla.cli"
_VALUED = ("--log-level",)  # options before the command that take a value: not the command word


def _plugin_extensions() -> list[tuple[str, str, str, tuple[str | None, ...]]]:
    from importlib.metadata import entry_points

    out = []
    for ep in entry_points(group=CLI_GROUP):
        target = ep.name.split(".", 1)[0]
        module, _, fn = ep.value.partition(":")
        if target not in ("bench", "buffer", "app") or not fn:
            logging.getLogger(__name__).warning(
                "ignoring %s entry point '%s = %s' (expected bench|buffer|app[.name] = module:function)",
                CLI_GROUP,
                ep.name,
                ep.value,
            )
            continue
        path: tuple[str | None, ...] = (target,) if target != "app" else ()
        out.append((module, fn, target, path))
    return out


def _first_word(argv: list[str]) -> tuple[str | None, list[str]]:
    """The command word (None: none, i.e. the top-level help) and the options before it."""
    before: list[str] = []
    it = iter(argv)
    for a in it:
        if not a.startswith("-"):
            return a, before
        before.append(a)
        if a in _VALUED:
            next(it, None)
    return None, before


def _register_extensions(argv: list[str]) -> None:
    first, before = _first_word(argv)
    if first is None and "--version" in before:
        return  # eager: typer prints the version before any command is looked at
    targets = {"bench": bench_app, "app": app, "buffer": buffer_app}
    for module, fn, target, wanted_by in (*_EXTENSIONS, *_plugin_extensions()):
        if wanted_by == ():
            wanted_by = (first,)  # a plugin's top-level commands: always there
        if first not in wanted_by:
            continue
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name and module.startswith(exc.name):
                continue  # that part is not in this installation
            logging.getLogger(__name__).warning("commands of %s unavailable: %s", module, exc)
            continue
        getattr(mod, fn)(targets[target])


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    _register_extensions(sys.argv[1:] if argv is None else argv)
    try:
        app(args=argv, standalone_mode=True)
    except RavlaError as exc:
        err.print(f"error: {exc}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        err.print(f"error: {disk_full_message(exc)}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(2)


def disk_full_message(exc: OSError) -> str:
    """A full disk (or quota) that no layer below turned into its own error (the episode store does,
    for an append), in one line: where, and what to do. Stores write each episode and each stage's
    manifest last, so what was committed before is intact and the same command goes on."""
    what = "no space left on the device" if exc.errno == errno.ENOSPC else "disk quota exceeded"
    where = f" writing {exc.filename}" if exc.filename else ""
    return f"{what}{where}; what was stored before is intact: free some space and run the same command again"


if __name__ == "__main__":
    main()
