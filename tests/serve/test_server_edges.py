"""Paths the quick loop did not reach: the token's length and exactness, the protocol's dtype whitelist,
the server's internal-error answer."""

from __future__ import annotations

from urllib.parse import quote

import numpy as np
import pytest
from nearest_policy import ACTION_DIM, H, NearestPolicy, observation
from websockets.sync.client import connect

from ravla.errors import RavlaError
from ravla.serve import protocol
from ravla.serve.client import PolicyClient
from ravla.serve.server import PolicyServer

pytestmark = pytest.mark.timeout(60)
TOKEN = "s3cret-token-123"


@pytest.mark.parametrize("short", ["", "x", "1234567"])
def test_a_token_under_8_characters_is_refused(policy, short):
    with pytest.raises(RavlaError, match="at least 8 characters"):
        PolicyServer(policy, port=0, token=short)
    PolicyServer(policy, port=0, token="12345678")  # 8 is enough


@pytest.mark.parametrize("given", [TOKEN[:-1], TOKEN[:8], TOKEN[:1], TOKEN + "x", TOKEN.upper(), " " + TOKEN])
def test_only_the_exact_token_is_accepted_never_a_prefix_or_extension(policy, given):
    with PolicyServer(policy, host="127.0.0.1", port=0, token=TOKEN) as s:
        with pytest.raises(RavlaError, match="missing or wrong token"):
            PolicyClient(s.url, token=given)
        with pytest.raises(Exception, match="401"):
            with connect(s.url + f"/?token={quote(given)}"):
                pass
        with PolicyClient(s.url, token=TOKEN) as c:
            assert c.infer(observation())["actions"].shape == (H, ACTION_DIM)
    assert policy.calls == 1


@pytest.mark.parametrize("how", ["--token", "RAVLA_TOKEN"])
def test_ravla_serve_refuses_a_token_under_8_characters_before_loading_anything(tmp_path, monkeypatch, how):
    """The CLI's own check, before a model is loaded for nothing: the store named does not even exist."""
    import typer
    from typer.testing import CliRunner

    from ravla.serve.cli import register

    app = typer.Typer()
    register(app)
    monkeypatch.delenv("RAVLA_TOKEN", raising=False)
    args = ["serve", str(tmp_path / "no-such-store"), "--method", "ra-vla", "--port", "0"]
    if how == "--token":
        r = CliRunner().invoke(app, [*args, "--token", "1234567"])
    else:
        r = CliRunner().invoke(app, args, env={"RAVLA_TOKEN": "1234567"})
    assert isinstance(r.exception, RavlaError), (r.output, r.exception)
    assert "at least 8 characters" in str(r.exception) and r.exception.where == "--token"


@pytest.mark.parametrize("given", [TOKEN[:-1], TOKEN + "x"])
def test_the_health_check_names_the_policy_only_for_the_exact_token(policy, given):
    import json
    import urllib.request

    def health(token: str) -> dict:
        req = urllib.request.Request(f"http://127.0.0.1:{s.port}/healthz", headers={"Authorization": f"Bearer {token}"})
        with urllib.request.urlopen(req, timeout=5) as r:
            return json.loads(r.read())

    with PolicyServer(policy, host="127.0.0.1", port=0, token=TOKEN) as s:
        assert "method" not in health(given)
        assert health(TOKEN)["method"] == "nearest"


def _array(dtype: str, shape: list[int], data: bytes) -> dict:
    return {"__ndarray__": True, "data": data, "dtype": dtype, "shape": shape}


@pytest.mark.parametrize("dtype", ["|O", "<c8", "<U4", "|V8", "<M8[s]"])
def test_the_protocol_refuses_arrays_of_dtypes_off_the_whitelist(dtype):
    raw = protocol.pack({"x": _array(dtype, [2], b"\0" * (2 * np.dtype(dtype).itemsize))})
    with pytest.raises(protocol.ProtocolError, match="is not accepted"):
        protocol.unpack(raw)
    for ok in ("<f4", "|u1", "|b1", "<i8"):  # the whitelist itself decodes
        assert protocol.unpack(protocol.pack({"x": _array(ok, [2], b"\1" * (2 * np.dtype(ok).itemsize))}))[
            "x"
        ].shape == (2,)


def test_a_disallowed_dtype_over_the_wire_is_an_error_answer_and_the_connection_goes_on(server):
    obs = {**observation(), "state": _array("|O", [13], b"\0" * 13 * 8)}
    with connect(server.url) as ws:
        ws.recv(timeout=5)
        ws.send(protocol.pack({"type": "infer", "id": 1, "obs": obs}))
        bad = protocol.unpack(ws.recv(timeout=5))
        ws.send(protocol.pack({"type": "infer", "id": 2, "obs": observation()}))
        good = protocol.unpack(ws.recv(timeout=5))
    assert bad["ok"] is False and "dtype object is not accepted" in bad["error"]
    assert good["ok"] is True and good["id"] == 2


class Buggy(NearestPolicy):
    def infer(self, obs: dict) -> dict:
        if obs["instruction"] == "divide":
            return {"actions": np.zeros((H, ACTION_DIM), np.float32) + 1 // len(obs["images"]) // 0}
        return super().infer(obs)


def test_a_bug_in_the_policy_is_an_internal_error_answer_and_the_server_goes_on(caplog):
    with PolicyServer(Buggy(), port=0) as s, PolicyClient(s.url) as c, PolicyClient(s.url) as other:
        with pytest.raises(RavlaError, match="policy server: internal error: ZeroDivisionError"):
            c.infer({**observation(), "instruction": "divide"})
        assert c.infer(observation())["actions"].shape == (H, ACTION_DIM)  # the same connection goes on
        assert other.infer(observation())["actions"].shape == (H, ACTION_DIM)
    assert any("failed" in r.getMessage() and r.exc_info for r in caplog.records)  # logged with its traceback
