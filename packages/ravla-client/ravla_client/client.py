"""The policy client: what a robot computer runs. Needs numpy, msgpack and websockets only -- no torch.

    from ravla_client import PolicyClient
    policy = PolicyClient("ws://gpu-node:8000", token="...")   # metadata arrives on connect
    policy.metadata()["action_dim"]
    out = policy.infer({"images": {...}, "state": s, "instruction": "close the drawer"})
    out["actions"]            # (h, action_dim) float32
    out["server_timing"]      # {"server_s", "queue_s", "model_s"}; out["roundtrip_s"] as measured here
    policy.add_demo(episode)  # a corrective demonstration: the next retrieval can return it
    policy.reset()

It speaks ravla's envelope (``protocol.py``), which carries the extensions openpi's bare form has
no room for: request ids, errors as answers, reset, add_demo, server-side timing.
"""

from __future__ import annotations

import itertools
import json
import time
import urllib.request
from typing import Any
from urllib.parse import urlsplit

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI
from websockets.sync.client import connect

from ravla_client import protocol
from ravla_client.errors import RavlaError
from ravla_client.policy import BasePolicy


class PolicyClient(BasePolicy):
    def __init__(
        self,
        url: str = "ws://127.0.0.1:8000",
        *,
        token: str | None = None,
        timeout: float = 30.0,
        max_answer_bytes: int = 64 * 1024 * 1024,
    ):
        self.url, self.token, self.timeout = url, token, timeout
        scheme = urlsplit(url).scheme if isinstance(url, str) else ""
        if scheme not in ("ws", "wss"):
            raise RavlaError(f"a policy server URL is ws://host:port (or wss://), got {url!r}", where="--server")
        headers = {"Authorization": f"Bearer {token}"} if token else None
        try:
            # entered here, closed by close(): the client outlives any one block
            self._ws = connect(
                url, additional_headers=headers, open_timeout=timeout, max_size=max_answer_bytes, compression=None
            ).__enter__()
        except InvalidStatus as exc:
            code = exc.response.status_code
            why = "missing or wrong token" if code == 401 else f"HTTP {code}"
            raise RavlaError(
                f"policy server {url} refused the connection: {why}", where="--token" if code == 401 else None
            ) from None
        except (OSError, TimeoutError) as exc:
            raise RavlaError(f"cannot reach policy server {url}: {exc}") from None
        except (InvalidURI, ValueError) as exc:
            raise RavlaError(f"not a valid policy server URL ({exc})", where="--server") from None
        except InvalidHandshake as exc:
            raise RavlaError(f"{url} is not a websocket server ({type(exc).__name__}: {exc})") from None
        try:
            first = self._ws.recv(timeout=timeout)
            meta = protocol.unpack(first) if isinstance(first, bytes) else None
        except (ConnectionClosed, TimeoutError, protocol.ProtocolError) as exc:
            self._ws.close()
            raise RavlaError(f"{url} is not a ravla policy server (no metadata on connect: {exc})") from None
        if not isinstance(meta, dict) or not isinstance(meta.get("server"), dict) or "ravla" not in meta["server"]:
            self._ws.close()
            raise RavlaError(
                f"{url} is not a ravla policy server (its first frame was not ravla's metadata; "
                "an openpi server speaks only openpi's form)"
            )
        self._metadata: dict[str, Any] = meta
        self._ids = itertools.count(1)

    def metadata(self) -> dict[str, Any]:
        return dict(self._metadata)

    def request(self, kind: str, **fields: Any) -> dict[str, Any]:
        """One request, its answer; an error answer raises RavlaError with the server's message."""
        rid = next(self._ids)
        t0 = time.perf_counter()
        try:
            self._ws.send(protocol.pack({"type": kind, "id": rid, **fields}))
            frame = self._ws.recv(timeout=self.timeout)
        except ConnectionClosed as exc:
            why = "request too large" if exc.rcvd is not None and exc.rcvd.code == 1009 else "connection closed"
            raise RavlaError(f"policy server {self.url}: {why} ({exc})") from None
        except TimeoutError:
            raise RavlaError(f"policy server {self.url} did not answer '{kind}' within {self.timeout:g} s") from None
        roundtrip = time.perf_counter() - t0
        if isinstance(frame, str):  # openpi's error form: a server that did not take this as an envelope
            raise RavlaError(f"policy server: {frame}")
        answer = protocol.unpack(frame)
        if not isinstance(answer, dict) or answer.get("id") != rid:
            got = answer.get("id") if isinstance(answer, dict) else type(answer).__name__
            raise RavlaError(f"policy server answered request {got}, expected {rid}")
        if not answer.get("ok"):
            raise RavlaError(f"policy server: {answer.get('error')}")
        answer["roundtrip_s"] = roundtrip
        return answer

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        answer = self.request("infer", obs=obs)
        out = dict(answer["result"])
        out["server_timing"], out["roundtrip_s"] = answer["timing"], answer["roundtrip_s"]
        return out

    def reset(self) -> None:
        self.request("reset")

    def add_demo(self, episode: Any) -> dict[str, Any]:
        """Add an episode (ravla Episode, or {"data": {...}, "meta": {"task", "instruction"}}) to the buffer."""
        if hasattr(episode, "data") and hasattr(episode, "meta"):
            m = episode.meta
            episode = {
                "data": dict(episode.data),
                "meta": {
                    "task": m.task,
                    "instruction": m.instruction,
                    "source": m.source,
                    "split": m.split,
                    "success": m.success,
                },
            }
        result = self.request("add_demo", episode=episode)["result"]
        if "metadata" in result:
            self._metadata = result["metadata"]
        return result

    def health(self) -> dict[str, Any]:
        """GET /healthz of the same server."""
        u = urlsplit(self.url)
        scheme = "https" if u.scheme == "wss" else "http"
        req = urllib.request.Request(f"{scheme}://{u.netloc}/healthz")
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        with urllib.request.urlopen(req, timeout=self.timeout) as r:
            return json.loads(r.read())

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
