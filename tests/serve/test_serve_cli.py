"""``ravla buffer add`` against a running server, and ``ravla serve``'s refusal to bind openly without a token."""

from __future__ import annotations

import numpy as np
import pytest
import typer
from nearest_policy import ACTION_DIM, CAMS, STATE_DIM, NearestPolicy
from typer.testing import CliRunner

from ravla.data.episode import Episode, EpisodeMeta
from ravla.errors import RavlaError
from ravla.serve.cli import register
from ravla.serve.server import PolicyServer

pytestmark = pytest.mark.timeout(60)


def _app() -> typer.Typer:
    app, buffer_app, bench_app = typer.Typer(), typer.Typer(), typer.Typer()
    app.add_typer(buffer_app, name="buffer")
    app.add_typer(bench_app, name="bench")
    register(app)
    return app


def _store(tmp_path):
    from ravla.store.zarr_store import ZarrStore

    store = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="demos")
    rng = np.random.default_rng(0)
    T = 6
    with store.writer():
        store.episodes.append(
            Episode(
                {
                    "action": rng.normal(size=(T, ACTION_DIM)).astype(np.float32),
                    "state": rng.normal(size=(T, STATE_DIM)).astype(np.float32),
                    **{f"image.{c}": np.zeros((T, 8, 8, 3), np.uint8) for c in CAMS},
                },
                EpisodeMeta(task="close-drawer", instruction="close the drawer", source="teleop", split="context"),
            )
        )
    return tmp_path / "demos"


def test_buffer_add_sends_a_stored_episode_to_the_running_server(tmp_path):
    path = _store(tmp_path)
    policy = NearestPolicy()
    n0 = len(policy.keys)
    with PolicyServer(policy, port=0) as server:
        r = CliRunner().invoke(_app(), ["buffer", "add", str(path), "--episode", "0", "--server", server.url])
    assert r.exit_code == 0, (r.output, r.exception)
    assert "6 segments added" in r.output and f"buffer now {n0 + 6}" in r.output
    assert policy.tasks[-6:] == ["close-drawer"] * 6


def test_serve_refuses_an_open_bind_without_a_token(tmp_path, monkeypatch):
    monkeypatch.delenv("RAVLA_TOKEN", raising=False)
    r = CliRunner().invoke(_app(), ["serve", str(tmp_path), "--method", "ra-vla", "--host", "0.0.0.0"])
    assert isinstance(r.exception, RavlaError) and "needs a token" in str(r.exception)
