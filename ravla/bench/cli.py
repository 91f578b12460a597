"""The ``ravla bench`` commands: their options and output here, the measurement in the module each
names (``ravla.bench.latency``, ``.store``, ``.retrieval``, ``.train``, ``.startup``; ``env`` registers
its own), imported when the command runs. Registering them imports no torch and no zarr, so that
``ravla --help`` and ``ravla bench --help`` start at once (``ravla bench cli`` measures that).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.table import Table

from ravla.errors import RavlaError


def register(app: typer.Typer) -> None:
    from ravla.bench import env  # light: numpy and the embodiment registry, imported as the command runs

    for add in (_store, env.register, _latency, _retrieval, _train, _cli):
        add(app)


def _store(app: typer.Typer) -> None:
    @app.command("store")
    def bench_store(
        episodes: int = typer.Option(400, help="Episodes in the main store."),
        frames: int = typer.Option(104, help="Frames per episode (26 segments each at stride 4)."),
        image_size: int = typer.Option(96, help="Square image size of both cameras."),
        batch: int = typer.Option(256, help="Segments per random batch read."),
        batches: int = typer.Option(30, help="Batches timed."),
        variants: bool = typer.Option(True, help="Also compare image chunking and codecs on a small store."),
        root: Path | None = typer.Option(None, help="Where to build the bench stores (default: a temp dir)."),
    ) -> None:
        """Appends/s and random 256-segment batch reads/s on a store of >= 10,000 segments."""
        import shutil
        import tempfile

        from ravla.bench.store import measure

        console = Console()
        base = Path(root) if root else Path(tempfile.mkdtemp(prefix="ravla-bench-"))
        rows = []
        try:
            runs: list[dict[str, Any]] = [dict(episodes=episodes)]
            if variants:
                runs += [
                    dict(episodes=60, image_chunk=1, image_codec="zstd"),
                    dict(episodes=60, image_chunk=16, image_codec="lz4"),
                    dict(episodes=60, image_chunk=1, image_codec="lz4"),
                ]
            for k, run in enumerate(runs):
                d = base / f"run{k}"
                opts = {key: v for key, v in run.items() if key != "episodes"}
                r = measure(
                    d,
                    episodes=run["episodes"],
                    frames=frames,
                    size=image_size,
                    batch=batch,
                    batches=batches,
                    horizon=16,
                    stride=4,
                    **opts,
                )
                rows.append(r)
                shutil.rmtree(d, ignore_errors=True)
        finally:
            if root is None:
                shutil.rmtree(base, ignore_errors=True)
        table = Table(title="ravla bench store (zarr, local disk)")
        for col in (
            "episodes",
            "segments",
            "image chunk / codec",
            "append ep/s",
            "append frames/s",
            "256-seg batch ms (p50/p90)",
            "batches/s",
            "segments/s",
            "check s (first / again / +1 ep)",
            "disk MB",
            "ratio",
        ):
            table.add_column(col)
        from ravla.store.zarr_store import ZarrStore

        default = ZarrStore.Options()  # a row without store options is the store as it writes by default
        for r in rows:
            o = r["store_options"]
            table.add_row(
                str(r["episodes"]),
                str(r["segments"]),
                f"{o.get('image_chunk', default.image_chunk)} / {o.get('image_codec', default.image_codec)}",
                str(r["append_episodes_per_s"]),
                str(r["append_frames_per_s"]),
                f"{r['batch_read_median_ms']} / {r['batch_read_p90_ms']}",
                str(r["batches_per_s"]),
                str(r["segments_per_s"]),
                f"{r['check_first_s']} / {r['check_again_s']} / {r['check_after_append_s']}",
                str(r["disk_mb"]),
                str(r["compression_ratio"]),
            )
        console.print(table)
        console.print(json.dumps(rows), markup=False, highlight=False, soft_wrap=True)


def _retrieval(app: typer.Typer) -> None:
    @app.command("retrieval")
    def bench_retrieval(
        sizes: str = typer.Option("1e4,1e5,1e6", help="Numbers of keys N, comma-separated."),
        dim: int = typer.Option(512, help="Key dimension (the action-aware retriever's 512)."),
        k: int = typer.Option(8, help="Top-K for recall@K."),
        queries: int = typer.Option(200, help="Timed batch-1 queries per index."),
        warmup: int = typer.Option(10, help="Untimed queries first."),
        threads: int = typer.Option(2, help="torch / faiss threads."),
        index: str = typer.Option("ivf,hnsw", help="faiss index types to compare with exact: ivf, hnsw, flat."),
        hnsw_max: float = typer.Option(1e5, help="Largest N for HNSW (its build is slow: ~6 min at 1e6)."),
        nlist: int = typer.Option(1024, help="IVF lists."),
        nprobe: int = typer.Option(8, help="IVF lists probed per query."),
        bandwidth: bool = typer.Option(True, help="Measure memory bandwidth (numpy copy of 1 GiB)."),
        json_out: Path | None = typer.Option(None, "--json", help="Also write the raw results here."),
    ) -> None:
        """Query latency and recall@K of exact and faiss search vs buffer size N."""
        from ravla.bench.retrieval import measure, memory_bandwidth

        console = Console(width=132)
        size_list = [int(float(s)) for s in sizes.split(",") if s.strip()]
        kinds = [s.strip() for s in index.split(",") if s.strip()]
        bw = memory_bandwidth() if bandwidth else None
        res = measure(
            size_list,
            dim=dim,
            k=k,
            queries=queries,
            warmup=warmup,
            threads=threads,
            kinds=kinds,
            hnsw_max=int(hnsw_max),
            nlist=nlist,
            nprobe=nprobe,
            log=lambda r: console.log(f"{r['index']} N={r['n']}: {r['median_ms']:.3f} ms"),
        )
        res["memory_bandwidth_gbs"] = bw
        table = Table(
            title=f"top-{k} retrieval, {dim}-d float32 keys, batch-1 queries ({queries} timed), {threads} threads"
        )
        for col in ("index", "N", "build s", "median ms", "p10 ms", "p90 ms", f"recall@{k}", "scan GB/s"):
            table.add_column(col, justify="right")
        for r in res["rows"]:
            table.add_row(
                r["index"],
                f"{r['n']:.0e}",
                f"{r['build_s']:.2f}",
                f"{r['median_ms']:.3f}",
                f"{r['p10_ms']:.3f}",
                f"{r['p90_ms']:.3f}",
                f"{r['recall']:.3f}",
                f"{r['scan_gbs']:.1f}" if r["scan_gbs"] is not None else "",
            )
        console.print(table)
        if bw is not None:
            console.print(f"memory bandwidth (numpy copy of 1 GiB, read + write): {bw:.1f} GB/s")
        if json_out:
            json_out.write_text(json.dumps(res, indent=2))


def _train(app: typer.Typer) -> None:
    @app.command("train")
    def bench_train(
        backbones: str = typer.Option(
            "tiny,efficientnet-lite0",  # ravla.bench.train.BACKBONES
            help="Backbones, comma-separated: kind, or kind/option=value/... (e.g. efficientnet-lite0/grid=4).",
        ),
        samples: int = typer.Option(256, help="Training samples (random observations)."),
        batch: int = typer.Option(32, help="Batch size (the quickstart's)."),
        steps: int = typer.Option(20, help="Timed steps per measurement."),
        warmup: int = typer.Option(3, help="Untimed steps first, each time."),
        rounds: int = typer.Option(3, help="Rounds: every (backbone, step) timed once per round, in random order."),
        threads: int = typer.Option(1, help="torch intra-op threads."),
        hidden: int = typer.Option(128, help="Head width (the quickstart's)."),
        layers: int = typer.Option(4, help="DiT blocks."),
        heads: int = typer.Option(4, help="Attention heads."),
        image_size: int = typer.Option(96, help="Camera image side (two cameras, the UR5e twin's)."),
        state_dim: int = typer.Option(13, help="State dimension (UR5e: 13)."),
        action_dim: int = typer.Option(7, help="Action dimension (UR5e: 7)."),
        json_out: Path | None = typer.Option(None, "--json", help="Also write the raw results here."),
    ) -> None:
        """Training steps/s of the same head: tiny (trained with it) vs a frozen, cached backbone."""
        import torch

        from ravla.bench.train import measure
        from ravla.spec import HeadSpec

        torch.set_num_threads(threads)
        res = measure(
            [b.strip() for b in backbones.split(",") if b.strip()],
            samples=samples,
            batch=batch,
            steps=steps,
            warmup=warmup,
            rounds=rounds,
            head_spec=HeadSpec(layers=layers, hidden=hidden, heads=heads, horizon=16),
            image_size=image_size,
            state_dim=state_dim,
            action_dim=action_dim,
        )
        s = res["setup"]
        table = Table(
            title=f"training steps/s, batch {s['batch']}, {s['threads']} thread(s), head {layers} blocks × {hidden}; "
            f"median of {s['rounds']} rounds of {s['steps']} steps after {s['warmup']}; "
            f"load average {s['load_average']['start'][0]:.1f} → {s['load_average']['end'][0]:.1f}"
        )
        for col in ("backbone", "H (T, D)", "cache s", "cache B/sample", "pretrain", "fit RA-VLA", "fit RAEA"):
            table.add_column(col, justify="right")
        for r in res["rows"]:
            table.add_row(
                r["backbone"] + (" (frozen)" if r["frozen"] else ""),
                f"{r['features'][0]} × {r['features'][1]}",
                f"{r['cache_s']:.2f}",
                f"{r['cache_bytes_per_sample']:,}",
                f"{r['pretrain_steps_per_s']:.2f}",
                f"{r['fit_policy_ra_vla_steps_per_s']:.2f}",
                f"{r['fit_policy_raea_steps_per_s']:.2f}",
            )
        console = Console(width=132)
        console.print(table)
        a = res["rows"][0]
        for b in res["rows"][1:]:
            console.print(
                f"{b['backbone']} / {a['backbone']}: "
                + "; ".join(
                    f"{name} {b[f'{job}_vs_first']:.2f}x"
                    for name, job in (
                        ("pretrain", "pretrain"),
                        ("fit RA-VLA", "fit_policy_ra_vla"),
                        ("fit RAEA", "fit_policy_raea"),
                    )
                )
                + " (steps/s, median over the rounds of the ratio within a round)"
            )
        if json_out:
            json_out.write_text(json.dumps(res, indent=2))


# the synthetic mode's model size: options that a trained store's policy has its own value for
SYNTHETIC_ONLY = ("ks", "hidden", "layers", "heads", "image_size", "state_dim", "action_dim", "steps", "backbone")


def _latency(app: typer.Typer) -> None:
    @app.command("latency")
    def bench_latency(
        ctx: typer.Context,
        store: str | None = typer.Argument(
            None,
            metavar="STORE",
            help="A store (directory or URL) or its spec YAML: time its trained --method. "
            "Without it: the synthetic mode (an untrained model of the size below).",
        ),
        method: list[str] = typer.Option(
            [], "--method", "-m", help="With STORE: the trained method to time (repeat it to compare several)."
        ),
        ks: str = typer.Option("1,2,4,8", help="Synthetic: numbers of retrieved segments K."),
        runs: int = typer.Option(100, help="Timed rounds (synthetic: every configuration once per round)."),
        warmup: int = typer.Option(10, help="Untimed rounds first."),
        threads: int = typer.Option(1, help="torch intra-op threads."),
        hidden: int = typer.Option(256, help="Synthetic: head width (HeadSpec.hidden)."),
        layers: int = typer.Option(16, help="Synthetic: DiT blocks (8 cross-attend)."),
        heads: int = typer.Option(8, help="Synthetic: attention heads."),
        image_size: int = typer.Option(96, help="Synthetic: camera image side (two cameras, the UR5e twin's)."),
        state_dim: int = typer.Option(13, help="Synthetic: state dimension (UR5e: 13)."),
        action_dim: int = typer.Option(7, help="Synthetic: action dimension (UR5e: 7)."),
        steps: int = typer.Option(4, help="Synthetic: denoising steps."),
        backbone: str = typer.Option(
            "tiny", help="Synthetic: backbone kind, default options (tiny, efficientnet-lite0, ...)."
        ),
        device: str = typer.Option("auto", help="With STORE: where the policy runs (auto, cpu, cuda)."),
        json_out: Path | None = typer.Option(None, "--json", help="Also write the raw results here."),
    ) -> None:
        """Latency of one whole action chunk: a store's trained policy (STORE --method M), or, without
        STORE, a synthetic untrained model per grounding scheme and K."""
        if store is None:
            if method:
                raise RavlaError("needs STORE, the store the method was trained in", where="--method")
            res = _latency_synthetic(
                ks, runs, warmup, threads, hidden, layers, heads, image_size, state_dim, action_dim, steps, backbone
            )
        else:
            given = [n for n in SYNTHETIC_ONLY if _source(ctx, n) == "COMMANDLINE"]
            if given:
                flag = "--" + given[0].replace("_", "-")
                raise RavlaError(
                    f"sizes the synthetic model; a trained policy has its own (drop {flag}, or drop STORE)",
                    where=flag,
                )
            res = _latency_store(store, method, runs, warmup, threads, device)
        if json_out:
            json_out.write_text(json.dumps(res, indent=2))


def _source(ctx: typer.Context, name: str) -> str:
    """Where an option's value came from (COMMANDLINE, DEFAULT, ...): click's ParameterSource by name."""
    source = ctx.get_parameter_source(name)
    return source.name if source is not None else "DEFAULT"


def _latency_store(store: str, methods: list[str], runs: int, warmup: int, threads: int, device: str) -> Any:
    from ravla.bench.latency import measure_store

    res = measure_store(store, methods, runs=runs, warmup=warmup, threads=threads, device=device)
    s, o = res["setup"], res["setup"]["observation"]
    console = Console(width=132)
    console.print(
        f"trained policies of {store}: one action chunk (policy.infer: backbone, retrieval, head; "
        "M params: backbone + head; head: blocks × width, denoising steps), "
        f"{res['rows'][0]['device']}, {s['threads']} thread(s); {s['runs']} runs after {s['warmup']} warm-up"
        + (", the methods interleaved in a random order each round" if len(res["rows"]) > 1 else ""),
        soft_wrap=True,
    )
    table = Table()
    for col in ("method", "retrieves", "M params", "head", "part", "median ms", "p10 ms", "p90 ms"):
        table.add_column(col, justify="right" if col.endswith(" ms") else "left")
    for r in res["rows"]:
        p = r["params"]
        blocks = f"{r['head_layers']}×{r['head_hidden']}, " if r["head_layers"] else ""
        what = [
            f"{r['method']} ({r['grounding']})",
            f"K={r['k']} of {r['buffer_segments']}" if r["k"] else "nothing",
            f"{p['backbone'] / 1e6:.2f} + {p['head'] / 1e6:.2f}",
            f"{blocks}{r['denoising_steps']} steps",
        ]
        for i, part in enumerate(r["parts"]):
            table.add_row(
                *(what if i == 0 else ["", "", "", ""]),
                part["part"],
                f"{part['median_ms']:.2f}",
                f"{part['p10_ms']:.2f}",
                f"{part['p90_ms']:.2f}",
            )
    console.print(table)
    console.print(
        f"observation: episode {o['episode']} ({o['split']}, task {o['task']}), frame {o['frame']}, "
        f"cameras {', '.join(s['cameras'])} {'×'.join(map(str, s['image_shape']))}",
        soft_wrap=True,
    )
    return res


def _latency_synthetic(
    ks: str,
    runs: int,
    warmup: int,
    threads: int,
    hidden: int,
    layers: int,
    heads: int,
    image_size: int,
    state_dim: int,
    action_dim: int,
    steps: int,
    backbone: str,
) -> Any:
    from ravla.bench.latency import FLAT, SCHEMES, measure, within

    k_list = sorted({int(k) for k in ks.split(",") if k.strip()})
    res = measure(
        k_list,
        runs=runs,
        warmup=warmup,
        threads=threads,
        hidden=hidden,
        layers=layers,
        heads=heads,
        image_size=image_size,
        state_dim=state_dim,
        action_dim=action_dim,
        horizon=16,
        steps=steps,
        backbone_kind=backbone,
    )
    console = Console(width=132)
    s, p = res["setup"], res["params"]
    table = Table(
        title=f"synthetic (untrained model, random weights) — one action chunk, {s['backbone']} backbone + head: "
        f"{s['denoising_steps']} Euler steps, batch 1, {s['threads']} threads; backbone {p['backbone'] / 1e6:.2f} M, "
        f"head {p['head'] / 1e6:.1f} M params ({s['layers']} blocks × {s['hidden']}, {s['cross_layers']} cross); "
        f"{s['runs']} runs after {s['warmup']} warm-up"
    )
    for col in ("scheme", "K", "backbone tokens", "memory/layer", "median ms", "p10 ms", "p90 ms", "x K=min"):
        table.add_column(col, justify="right")
    for r in res["rows"]:
        table.add_row(
            r["scheme"],
            str(r["k"]) if r["k"] else "–",
            str(r["backbone_tokens"]),
            str(r["memory_per_layer"]),
            f"{r['median_ms']:.2f}",
            f"{r['p10_ms']:.2f}",
            f"{r['p90_ms']:.2f}",
            f"{r['vs_k1']:.3f}",
        )
    console.print(table)
    lo, hi = min(k_list), max(k_list)
    by = {(r["scheme"], r["k"]): r for r in res["rows"]}
    ratios = {sc: by[(sc, hi)]["median_ms"] / by[(sc, lo)]["median_ms"] for sc in SCHEMES}
    flat = "within" if within(ratios["pairwise"]) else "NOT within"
    console.print(
        "; ".join(
            f"{sc} K={hi} / K={lo}: {r:.3f}" + (f" ({flat} ±{FLAT:.0%} of 1)" if sc == "pairwise" else "")
            for sc, r in ratios.items()
        )
    )
    console.print(
        "synthetic: random weights at the size above, not a trained policy; "
        "ravla bench latency STORE --method M times a store's",
        soft_wrap=True,
    )
    res["pairwise_flat"] = {"ratio": ratios["pairwise"], "tolerance": FLAT, "within": within(ratios["pairwise"])}
    return res


def _cli(app: typer.Typer) -> None:
    @app.command("cli")
    def bench_cli(
        runs: int = typer.Option(10, min=1, help="Timed runs per command and side."),
        warmup: int = typer.Option(1, min=0, help="Untimed runs first, per command and side."),
        command: list[str] = typer.Option(
            [],
            "--command",
            "-c",
            help="ravla's arguments to time, e.g. -c 'bench --help' (default: --version and --help).",
        ),
        baseline: str | None = typer.Option(
            None,
            help="Also time this revision of this checkout (a git worktree, removed afterwards) or this "
            "checkout directory, with the same interpreter: before and after in one run.",
        ),
        baseline_python: str | None = typer.Option(
            None, help="Also time (or, with --baseline, run the baseline with) this interpreter, e.g. an old venv's."
        ),
        json_out: Path | None = typer.Option(None, "--json", help="Also write the raw results here."),
    ) -> None:
        """Start-up time of ravla --version and --help in fresh processes (median of N), before/after."""
        import contextlib
        import shlex
        import sys

        from ravla.bench.startup import Side, checkout_path, measure, this_side, worktree

        commands = [shlex.split(c) for c in command] or [["--version"], ["--help"]]
        with contextlib.ExitStack() as stack:
            sides = []
            if baseline is not None or baseline_python is not None:
                path = None
                label = "baseline"
                if baseline is not None:
                    root = Path(baseline)
                    if not root.is_dir():
                        root = stack.enter_context(worktree(baseline))
                    path = checkout_path(root)
                    label = f"baseline {baseline}"
                python = baseline_python or sys.executable
                if baseline_python and not Path(baseline_python).exists():
                    raise RavlaError(f"no interpreter at {baseline_python}", where="--baseline-python")
                sides.append(Side(label, python, path))
            sides.append(this_side())
            res = measure(sides, commands, runs=runs, warmup=warmup)
        s = res["setup"]
        table = Table(
            title=f"ravla start-up, fresh processes: median of {s['runs']} runs after {s['warmup']} warm-up "
            f"(python {s['python']}, {s['cpus']} CPUs, load {s['load_average_end'][0]:.1f})"
            if s["load_average_end"]
            else f"ravla start-up, fresh processes: median of {s['runs']} runs after {s['warmup']} warm-up"
        )
        for col in ("side", "command", "median s", "p10 s", "p90 s", "min s", "imports", "exit"):
            table.add_column(col, justify="left" if col in ("side", "command", "imports") else "right")
        for r in res["rows"]:
            table.add_row(
                r["side"],
                r["command"],
                f"{r['median_s']:.2f}",
                f"{r['p10_s']:.2f}",
                f"{r['p90_s']:.2f}",
                f"{r['min_s']:.2f}",
                ", ".join(r["imports"]) or "no torch, no zarr",
                str(r["exit"]),
            )
        console = Console(width=132)
        console.print(table)
        if len(sides) > 1:
            for r in res["rows"]:
                if r["side"] != sides[0].label:
                    base = r["median_s"] / r["vs_first"]
                    console.print(
                        f"{r['command']}: {sides[0].label} {base:.2f} s → {r['side']} {r['median_s']:.2f} s "
                        f"({1 / r['vs_first']:.1f}x as fast)"
                    )
        for side in res["sides"]:
            where = os.pathsep.join(side["pythonpath"]) if side["pythonpath"] is not None else "as installed"
            console.print(f"{side['label']}: {side['python']}, PYTHONPATH {where}", soft_wrap=True)
        if json_out:
            json_out.write_text(json.dumps(res, indent=2))
