"""Rollouts and collection on a local Ray of 2 CPUs give what the local process pool gives for the
same seeds; the pools of one process share one Ray session and give their CPUs back when they end
(a pool whose actors held theirs hung CI); the Ray that ravla starts listens on loopback only,
without a dashboard."""

import faulthandler
import time

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="the ray extra is installed by scripts/setup.sh --test")

from ravla.errors import RavlaError  # noqa: E402
from ravla.evaluate.scripted import ExpertPolicy, ZeroPolicy  # noqa: E402
from ravla.pool import WorkerPool, _connect_ray  # noqa: E402
from ravla.registry import registry  # noqa: E402
from ravla.spec import EvaluateSpec  # noqa: E402
from ravla.stages.evaluate import evaluate_methods  # noqa: E402

SECTION = {"kind": "ur5e", "image_size": 32}
TASKS = ["press-button", "press-pedal"]
SEEDS = [100_000, 100_001]


@pytest.fixture(autouse=True)
def _watchdog():
    """A hang inside Ray's C++ core reaches neither the signal nor the thread timeout (it held the
    GIL in a CI run): faulthandler's C watchdog ends the run with every thread's stack instead of
    waiting out CI's clock."""
    faulthandler.dump_traceback_later(300, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


def _evaluate(tmp_path, backend):
    reg = registry()
    emb = reg.build("embodiments", reg.options("embodiments", SECTION, where="embodiment"))
    ev = EvaluateSpec(trials_per_task=len(SEEDS), workers=2, backend=backend, replan_every=8, videos=False)
    out = evaluate_methods(
        [("expert", ExpertPolicy, {"kind": "expert", "k": None}), ("zero", ZeroPolicy, {"kind": "method", "k": 0})],
        embodiment=emb,
        embodiment_section=SECTION,
        held=TASKS,
        seeds=SEEDS,
        groups={},
        ev=ev,
        out_dir=tmp_path / backend,
    )
    return {
        m: sorted((t["task"], t["seed"], t["success"], t["steps"]) for t in out["methods"][m]["trials"])
        for m in ("expert", "zero")
    }


@pytest.mark.slow
def test_ray_rollouts_equal_the_process_pool_s(tmp_path):
    local, on_ray = _evaluate(tmp_path, "local"), _evaluate(tmp_path, "ray")
    assert on_ray == local
    assert sum(s for _, _, s, _ in local["expert"]) == len(TASKS) * len(SEEDS)  # the expert solves them
    assert not any(s for _, _, s, _ in local["zero"])
    assert ray.is_initialized()  # kept for the next pool of this process (collect's, then evaluate's)


@pytest.mark.slow
def test_ray_collect_stores_what_serial_collect_stores(tmp_path):
    import ravla

    def collect(sub, extra):
        spec_path = tmp_path / sub / "spec.yaml"
        spec_path.parent.mkdir()
        spec_path.write_text(f"""
name: ray-collect
store: {{kind: zarr, root: {tmp_path / sub / "stores"}}}
embodiment: {{kind: ur5e, image_size: 32}}
tasks: {{train: [press-button, lift-block], held_out: [press-pedal]}}
source: {{kind: scripted, demos_per_task: 2}}
context: {{demos_per_task: 1}}
""")
        spec = ravla.load_spec(spec_path, extra)
        ravla.compose(spec, until="collect")
        return ravla.open_store(spec).episodes

    serial = collect("serial", [])
    on_ray = collect("ray", ["collect.workers=2", "collect.backend=ray"])
    assert len(serial) == len(on_ray) == 5
    assert [(m.task, m.split, m.seed) for m in serial.metas()] == [(m.task, m.split, m.seed) for m in on_ray.metas()]
    for i in range(len(serial)):
        a, b = serial.get(i).data, on_ray.get(i).data
        assert set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a), i


def _node(_: int) -> str:
    return ray.get_runtime_context().get_node_id()


def _nothing() -> None:
    pass


def test_pools_of_one_process_share_one_ray_session():
    def nodes(workers):
        with WorkerPool(workers, _nothing, (), backend="ray", where="evaluate.backend") as pool:
            return set(pool.imap(_node, range(4))), ray.get_runtime_context().get_node_id()

    first, driver = nodes(2)
    assert first == {driver} and ray.is_initialized()
    total, deadline = ray.cluster_resources()["CPU"], time.monotonic() + 10
    while ray.available_resources().get("CPU", 0) < total and time.monotonic() < deadline:
        time.sleep(0.2)
    assert ray.available_resources().get("CPU", 0) == total  # the pool's actors gave their CPUs back
    assert nodes(2) == (first, driver)  # the same node: Ray was not started again
    assert _connect_ray(None, 2, "collect.backend") is False
    cpus = int(ray.cluster_resources()["CPU"])
    with pytest.raises(RavlaError, match=f"{cpus + 1} workers, but the local Ray .* has {cpus} CPUs"):
        _connect_ray(None, cpus + 1, "evaluate.backend")  # Ray is not started again
    assert ray.get_runtime_context().get_node_id() == driver


def test_the_ray_ravla_starts_is_on_loopback_without_a_dashboard():
    _connect_ray(None, 2, "evaluate.backend")  # ours, started here or by the tests before
    assert ray.is_initialized()
    assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.1"]
    assert ray.cluster_resources()["CPU"] >= 2
    assert ray.get_runtime_context().get_node_id()  # connected
    assert not ray._private.worker.global_worker.node.address_info.get("webui_url")
    assert ray._private.ray_constants.ENABLE_RAY_CLUSTER is False  # single-machine mode while ours runs


def test_an_unreachable_ray_cluster_is_one_clear_error():
    _connect_ray(None, 2, "evaluate.backend")  # a local session of ours is up: asking for another replaces it
    with pytest.raises(RavlaError, match="cannot reach the Ray cluster at 'ray://127.0.0.1:1'"):
        _connect_ray("ray://127.0.0.1:1", 2, "evaluate.backend")
    assert not ray.is_initialized()
    assert ray._private.ray_constants.ENABLE_RAY_CLUSTER  # cluster mode is Ray's again
