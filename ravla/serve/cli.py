"""``ravla serve``, ``ravla run``, ``ravla buffer add`` and ``ravla bench serve``.

``register(app)`` adds ``serve`` and ``run`` to the top-level app and, when the app has them,
``add`` to its ``buffer`` group and ``serve`` to its ``bench`` group (``register_buffer`` and
``register_bench`` do the last two alone).
"""

from __future__ import annotations

import functools
import logging
import signal
import sys
from pathlib import Path
from typing import Any, TypedDict

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.table import Table

from ravla.errors import RavlaError

out = Console()
err = Console(stderr=True)
log = logging.getLogger(__name__)

TokenOpt = typer.Option(None, "--token", envvar="RAVLA_TOKEN", help="Shared secret; required off loopback.")
SIM = "sim"  # the spec's embodiment as configured (the twin); embodiments add robots (``robots``)
OverrideOpt = typer.Option(
    [],
    "-o",
    "--override",
    help="Override a spec field: -o device=cpu, -o precision=bf16 (a store directory takes only these two).",
)


def _store_of(target: str, overrides: list[str] | tuple[str, ...] = ()) -> tuple[Any, Any]:
    """(spec or None, store) from a spec YAML, a store directory or a store URL."""
    from ravla.spec import load_spec
    from ravla.store import open_store

    if target.endswith((".yaml", ".yml")):
        spec = load_spec(Path(target), overrides)
        store = open_store(spec)
    else:
        spec, store = None, open_store(target)  # a directory or a store URL (s3://bucket/prefix/name)
    len(store.episodes)  # the cheap index check: a store whose index does not check out is refused here
    return spec, store


class _Device(TypedDict):
    """load_policy's device and precision keywords."""

    device: str
    precision: str


def _device_of(spec: Any, overrides: list[str]) -> _Device:
    """load_policy's device and precision: the spec's (overrides applied), else ``-o device=…`` /
    ``-o precision=…`` over auto / fp32 for a store directory."""
    if spec is not None:
        return {"device": spec.device, "precision": spec.precision}
    out_: _Device = {"device": "auto", "precision": "fp32"}
    for o in overrides:
        key, _, value = o.partition("=")
        if key.strip() == "device":
            out_["device"] = value.strip()
        elif key.strip() == "precision":
            out_["precision"] = value.strip()
        else:
            raise RavlaError(f"a store directory takes only -o device=… and -o precision=…, not '{o}'", where="-o")
    return out_


def serve(
    spec_or_store: str = typer.Argument(
        ...,
        help="A spec YAML, a store directory (stores/<name>), or a bundle (ravla export): a directory or a "
        "Hugging Face Hub model id (user/repo).",
    ),
    method: str | None = typer.Option(
        None, "--method", "-m", help="The trained method to serve, e.g. ra-vla (a bundle's own by default)."
    ),
    host: str = typer.Option("127.0.0.1", help="Address to bind; anything but loopback needs --token."),
    port: int = typer.Option(8000, help="TCP port."),
    token: str | None = TokenOpt,
    buffer: str = typer.Option("context", help="The buffer retrieved from (split name or stored buffer)."),
    threads: int | None = typer.Option(None, help="torch intra-op threads."),
    max_request_mb: float | None = typer.Option(
        None, help="Largest request (an add_demo episode) in MiB; default: sized to the observation spec."
    ),
    max_sigma: float = typer.Option(
        1e3, help="Refuse states and demos this many standard deviations from the store's mean."
    ),
    max_demo_steps: int = typer.Option(
        2000, min=1, help="Longest add_demo episode (its encoding holds the model thread)."
    ),
    obs_map: str | None = typer.Option(
        None,
        "--obs-map",
        help="How openpi-form frames name things: a preset (openpi-libero), a YAML file, or "
        "image.<camera>=<key>,state=<key>,instruction=<key>,actions=<key>; default: the bundle's, else ravla's form.",
    ),
    override: list[str] = OverrideOpt,
) -> None:
    """Serve one composed policy over websockets: openpi's protocol, with ravla's requests as extensions."""
    from ravla.serve.server import PolicyServer, check_port, is_loopback

    check_port(port)  # these before loading a model for nothing
    if not is_loopback(host) and not token:
        raise RavlaError(
            f"binding to {host} (not loopback) needs a token: pass --token (or RAVLA_TOKEN)", where="--host"
        )
    if token is not None and len(token) < 8:
        raise RavlaError("the token must be at least 8 characters", where="--token")
    from ravla.policy.bundle import hub_snapshot, is_bundle, serving_config
    from ravla.policy.load import load_policy, trained_methods
    from ravla.serve import obs_map as obs_maps

    mapping = obs_maps.parse(obs_map) if obs_map is not None else None  # a bad map is refused before loading

    bundle = hub_snapshot(spec_or_store) or (Path(spec_or_store) if is_bundle(Path(spec_or_store)) else None)
    if bundle is not None:  # a local bundle, or a Hub id's cached snapshot
        policy = load_policy(bundle, method, buffer=buffer, threads=threads, **_device_of(None, override))
        method = policy.metadata()["method"]
        own = serving_config(bundle).get("obs_map")
        if mapping is None and own is not None:  # the bundle's own
            mapping = obs_maps.parse(own, where=f"{bundle}/ravla-bundle.json serve.obs_map")
    else:
        spec, store = _store_of(spec_or_store, override)
        if method is None:
            have = trained_methods(store)
            raise RavlaError(
                "serving from a store needs --method, one of its trained methods: "
                + (", ".join(have) if have else "none yet (run ravla compose)"),
                where="--method",
            )
        policy = load_policy(store, method, buffer=buffer, threads=threads, **_device_of(spec, override))
    server = PolicyServer(
        policy,
        host=host,
        port=port,
        token=token,
        warmup=True,
        max_sigma=max_sigma,
        max_demo_steps=max_demo_steps,
        max_request_bytes=None if max_request_mb is None else int(max_request_mb * 2**20),
        obs_map=mapping,
    )
    err.print(f"serving [bold]{method}[/] on ws://{host}:{port}  (health: http://{host}:{port}/healthz, Ctrl-C stops)")
    if mapping is not None:
        err.print(f"observation map {server.obs_map.describe()}", soft_wrap=True, markup=False)
    server.run()


def _robot(reg: Any, section: Any, robot: str | None, host: str | None) -> tuple[str, Any]:
    """The robot to drive and the embodiment section for it: ``sim`` is the spec's section as it is;
    any other is one of the embodiment plugin's ``robots``, its options made by ``robot_options``."""
    from ravla.registry import PluginSpec

    cls = reg.get("embodiments", section.kind, where="embodiment.kind")
    robots = dict(getattr(cls, "robots", {}) or {})
    robot = robot or next(iter(robots), SIM)
    if robot == SIM:
        return robot, section
    if robot not in robots:
        raise RavlaError(
            f"unknown robot '{robot}' for embodiment '{section.kind}'; robots: {', '.join([SIM, *robots])}",
            where="--robot",
        )
    try:
        options = cls.robot_options(section.options, robot, host)
    except ValidationError as exc:
        raise RavlaError(f"options for --robot {robot}: {exc.errors()[0]['msg']}", where="embodiment") from None
    return robot, PluginSpec(kind=section.kind, options=options)


def _under_stop_signals(fn: Any) -> Any:
    """``fn`` run under ``run_loop.stop_on_signals`` (typer reads ``fn``'s own signature through the wrapper)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from ravla.serve.run_loop import stop_on_signals

        with stop_on_signals():
            return fn(*args, **kwargs)

    return wrapper


@_under_stop_signals
def run(
    spec: Path = typer.Argument(..., help="The spec whose store records the episodes."),
    robot: str | None = typer.Option(
        None, help="Which robot: sim, or one the spec's embodiment provides (`ravla plugins`); default: its first one."
    ),
    host: str | None = typer.Option(None, help="The robot controller's address."),
    server: str | None = typer.Option(None, help="ws://host:port of a policy server; else in-process."),
    method: str | None = typer.Option(None, "--method", "-m", help="In-process: the trained method to run."),
    token: str | None = TokenOpt,
    task: str | None = typer.Option(None, help="Task id (default: the spec's first held-out task)."),
    episodes: int = typer.Option(1, min=1),
    max_steps: int | None = typer.Option(None, help="Steps per episode (default: the task's)."),
    replan_every: int | None = typer.Option(None, help="Actions of each chunk run before re-planning."),
    split: str = typer.Option("eval", help="Split the recorded episodes get (eval, context, train, other)."),
    source: str = typer.Option("rollout", help="Source tag of the recorded episodes."),
    seed: int = typer.Option(0),
    ask: bool | None = typer.Option(None, "--ask/--no-ask", help="Ask the operator for success (default on a tty)."),
    override: list[str] = OverrideOpt,
) -> None:
    """Control loop robot → policy → robot, recording every episode into the store.

    Ctrl-C, kill -INT PID or kill -TERM PID stops the arm and keeps the partial episode (exit 130 / 143)."""
    from ravla.embodiment import resolve_tasks
    from ravla.registry import registry
    from ravla.serve.run_loop import Stopped, check_compatible, run_episodes
    from ravla.spec import load_spec
    from ravla.store import open_store

    if (server is None) == (method is None):
        raise RavlaError("give either --server ws://... or --method M (in-process)", where="--server")
    from ravla.data.episode import SPLITS

    if split not in SPLITS:  # before the arm moves, not when the first episode is stored
        raise RavlaError(f"unknown split '{split}'; choices: {', '.join(SPLITS)}", where="--split")
    s = load_spec(spec, override)
    store = open_store(s)
    len(store.episodes)  # refuse a store whose index does not check out before anything moves
    reg = registry()
    robot, emb_spec = _robot(reg, s.embodiment, robot, host)
    embodiment = reg.build("embodiments", emb_spec)
    es = embodiment.spec()
    task = task or next(iter(resolve_tasks(embodiment, s.tasks.held_out, where="tasks.held_out")), None)
    if task is None:
        raise RavlaError("no --task given and the spec has no held-out task", where="--task")
    if server:
        from ravla.serve.client import PolicyClient

        policy = PolicyClient(server, token=token)
    else:
        from ravla.policy.load import load_policy

        policy = load_policy(store, method, **_device_of(s, override))
    check_compatible(policy.metadata(), es.action_dim, es.state_dim, es.cameras)
    from ravla.serve.protocol import blank_observation

    policy.infer(blank_observation(policy.metadata()))  # warm-up, before the arm is connected
    env = embodiment.make_env(task, seed)
    arm = getattr(env, "arm", None)
    ask = sys.stdin.isatty() if ask is None else ask
    judge = _operator_judge if (ask and robot != SIM) else None
    try:
        results = run_episodes(
            env,
            policy,
            store,
            episodes=episodes,
            max_steps=max_steps,
            replan_every=replan_every or s.evaluate.replan_every,
            split=split,
            source=source,
            seed=seed,
            judge=judge,
            on_stop=arm.stop if arm is not None else None,
            extra={"robot": robot, "server": server, "host": host},
        )
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, Stopped) else int(signal.SIGINT)
        name = signal.Signals(signum).name
        err.print(f"[yellow]interrupted ({name}): the arm was stopped and the partial episode recorded[/]")
        raise typer.Exit(128 + signum) from None
    finally:
        if arm is not None:
            arm.close()
    table = Table("episode", "task", "steps", "success", "infer median ms", "infer p99 ms")
    for r in results:
        table.add_row(
            str(r["episode"]),
            r["task"],
            str(r["steps"]),
            str(r["success"]),
            f"{r.get('infer_median_s', 0) * 1e3:.1f}",
            f"{r.get('infer_p99_s', 0) * 1e3:.1f}",
        )
    out.print(table)


def _operator_judge(env: Any) -> tuple[bool, bool]:
    success = typer.confirm(f"{env.task.id}: did the episode succeed?", default=False)
    subgoal = success or typer.confirm("was the sub-goal reached?", default=False)
    return success, subgoal


def buffer_add(
    source: str = typer.Argument(..., help="A store directory or spec YAML holding the demonstration."),
    episode: list[int] = typer.Option(..., "--episode", "-e", help="Episode index in that store (repeatable)."),
    server: str = typer.Option("ws://127.0.0.1:8000", help="The running policy server."),
    token: str | None = TokenOpt,
) -> None:
    """Add demonstrations to a running server's buffer: the next retrieval can return them."""
    from ravla.serve.client import PolicyClient

    _, store = _store_of(source)
    with PolicyClient(server, token=token) as client:
        for i in episode:
            if not 0 <= i < len(store.episodes):
                raise RavlaError(f"episode {i} not in the store ({len(store.episodes)} episodes)", where="--episode")
            r = client.add_demo(store.episodes.get(i))
            out.print(
                f"episode {i} ({store.episodes.meta(i).task}): {r.get('segments_added', '?')} segments added; "
                f"buffer now {r.get('buffer_segments', '?')}"
            )


def bench_serve(
    spec_or_store: str | None = typer.Argument(
        None, help="Spec or store with a trained method; none: the synthetic stand-in."
    ),
    method: str | None = typer.Option(None, "--method", "-m"),
    requests: int = typer.Option(200, min=10, help="Requests per measurement."),
    clients: int = typer.Option(4, min=1, help="Concurrent clients for the throughput measurement."),
    threads: int = typer.Option(1, help="torch and BLAS threads of the policy, in-process and served alike."),
    port: int = typer.Option(0, help="Server port (0: a free one)."),
    attacks: bool = typer.Option(
        False, "--attacks", help="Also one client's latency while 1 and 4 others send crafted 64 MiB frames."
    ),
) -> None:
    """Round-trip latency on loopback vs in-process inference (median, p99), and throughput with N clients."""
    from ravla.serve.bench import bench

    if (spec_or_store is None) != (method is None):
        raise RavlaError(
            "give both SPEC_OR_STORE and --method, or neither (synthetic stand-in policy)", where="--method"
        )
    res = bench(spec_or_store, method, requests=requests, clients=clients, threads=threads, port=port, attacks=attacks)
    table = Table("measure", "median ms", "p99 ms", "requests/s")
    for row in res["rows"]:
        table.add_row(
            row["name"],
            f"{row['median_ms']:.2f}",
            f"{row['p99_ms']:.2f}",
            f"{row['rps']:.1f}" if row.get("rps") else "",
        )
    out.print(
        f"policy: {res['policy']}; {res['requests']} requests, {res['clients']} clients, {res['threads']} thread(s)"
    )
    out.print(table)
    for name, answers in res.get("attack_answers", {}).items():
        out.print(f"{name}: answered {'; '.join(answers)}", soft_wrap=True)


def register_buffer(app_buffer: typer.Typer) -> None:
    app_buffer.command("add")(buffer_add)


def register_bench(app_bench: typer.Typer) -> None:
    app_bench.command("serve")(bench_serve)


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
    app.command("run")(run)
    for group in getattr(app, "registered_groups", []):
        if group.name == "buffer" and group.typer_instance is not None:
            register_buffer(group.typer_instance)
        if group.name == "bench" and group.typer_instance is not None:
            register_bench(group.typer_instance)
