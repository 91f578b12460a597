"""The policy server: one composed policy behind a websocket, after openpi's ``WebsocketPolicyServer``.

    server = PolicyServer(ravla.load_policy(store, "ra-vla"), host="127.0.0.1", port=8000)
    server.run()                     # until Ctrl-C; or start() / stop() around other work

- metadata on connect: one frame holding the policy's ``metadata()`` map itself (action/observation
  spec, normalisation, horizon, spec hash, plus ``metadata_hash`` and ``server``), as openpi's
  server sends it;
- two forms of request on one port, told apart per frame (``ravla_client.protocol``): a map
  without a ``type`` key is openpi's bare observation, answered with the result map (``actions``
  (h, A), ``server_timing`` in openpi's ``infer_ms``) or, for an error, a text frame; a map with
  ``type`` is ravla's envelope (ids, ``ok``/``error`` answers, server-side timing), which also
  carries the extensions: ``reset``, ``metadata``, ``add_demo``. So openpi's
  ``WebsocketClientPolicy`` and ravla's ``PolicyClient`` both work against a default server;
- ``infer``, ``reset``, ``metadata`` and ``add_demo`` requests (``protocol.py``); ``add_demo``
  hands an episode to the policy's ``add_episode`` so the next retrieval can return it: the buffer
  grows at test time, with no restart and no retraining;
- the model runs on one executor thread, so the event loop keeps answering health checks,
  handshakes and malformed requests while it computes, and requests reach the model in order;
- an observation map (``obs_map.py``; ``ravla serve --obs-map openpi-libero``) says which keys of
  openpi's bare frames are which camera, the state and the instruction, and what the chunk is
  called on the way out, so a client that sends its robot's own names (openpi's LIBERO example:
  ``observation/image``, ``observation/wrist_image``, ``observation/state``, ``prompt``) works
  unchanged; without one a bare frame is ravla's form (``prompt`` accepted for the instruction);
- ``GET /healthz`` answers ``{"status": "ok", ...}`` without a websocket;
- binds to loopback by default; any other address needs a token, sent by clients as
  ``Authorization: Bearer <token>``, ``Authorization: Api-Key <token>`` (openpi's client) or
  ``?token=``, and a handshake without it gets 401;
- bounded cost per request: a request over the limit sized to the observation spec (an
  inference; an add_demo episode of ``max_demo_steps``) closes that connection (1009); what
  decoding a frame may build is bounded before it is built (``protocol.decode_limits``: keys per
  map, items per list, bytes per string and binary, maps and lists per frame, all sized to the
  spec; a map of 11 M keys is refused at its header), and frames are decoded on threads of their
  own, never on the event loop, so one client's frame does not stall the others; an
  instruction over 1 KiB or 128 words is refused before anything tokenises it; at most
  ``max_connections`` connections at once (503 past it), so memory is bounded without a token too;
- arrays are checked against the metadata's shapes and dtypes, and values against the store's
  statistics (``max_sigma`` standard deviations); a chunk that is not finite is an error answer,
  never ``ok``; a malformed request gets an error answer and the connection, and every other one,
  goes on; a bug in the policy is an ``internal error`` answer and the server goes on;
- an add_demo episode has the store's keys and cameras exactly and at least one segment horizon
  of steps; one of a task the buffer has never held is added (that is test-time adaptation), and
  the answer says so (``unknown_task``) and the server logs it.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import ipaddress
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from ravla.data.episode import Episode, EpisodeMeta, check_episode
from ravla.errors import RavlaError
from ravla.serve import obs_map as obs_maps
from ravla.serve import protocol
from ravla.version import __version__

log = logging.getLogger(__name__)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class PolicyServer:
    def __init__(
        self,
        policy: Any,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        token: str | None = None,
        max_request_bytes: int | None = None,
        warmup: bool = False,
        max_sigma: float | None = protocol.MAX_SIGMA,
        max_demo_steps: int = protocol.MAX_DEMO_STEPS,
        max_connections: int = 128,
        obs_map: Any = None,
    ):
        if not is_loopback(host) and not token:
            raise RavlaError(
                f"binding to {host} (not loopback) needs a token: pass --token (or RAVLA_TOKEN)", where="--host"
            )
        if token is not None and len(token) < 8:
            raise RavlaError("the token must be at least 8 characters", where="--token")
        check_port(port)
        self.policy, self.host, self.port, self.token = policy, host, port, token
        self.max_sigma, self.max_demo_steps, self.max_connections = max_sigma, max_demo_steps, max_connections
        self._connections = 0
        # openpi-form frames through this map (obs_map.py); ravla's own form without one
        self.obs_map = obs_maps.parse(obs_map).check(dict(policy.metadata())) if obs_map is not None else obs_maps.RAVLA
        sizing = self.obs_map.sizing(dict(policy.metadata()))
        infer_limit, limit = protocol.request_limits(
            sizing,
            max_demo_steps=max_demo_steps,
            add_demo=callable(getattr(policy, "add_episode", None)),
        )
        self.max_request_bytes = limit if max_request_bytes is None else int(max_request_bytes)
        self.max_infer_bytes = min(infer_limit, self.max_request_bytes)
        self.decode_limits = protocol.decode_limits(
            sizing,
            add_demo=callable(getattr(policy, "add_episode", None)),
            max_request_bytes=self.max_request_bytes,
            max_infer_bytes=self.max_infer_bytes,
            max_demo_steps=max_demo_steps,
        )
        self.warmup = warmup  # one inference before listening: the first client does not pay for lazy init
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ravla-policy")
        # requests are decoded here, not on the event loop (their cost is bounded by decode_limits,
        # but a 64 MiB frame's copy still takes milliseconds); apart from the model's thread, so a
        # decode never waits behind an inference
        self._decoder = ThreadPoolExecutor(max_workers=2, thread_name_prefix="ravla-decode")
        self._refresh_metadata()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.requests = 0

    def _refresh_metadata(self) -> None:
        meta = dict(self.policy.metadata())
        meta["metadata_hash"] = protocol.metadata_hash(meta)
        meta["server"] = {
            "ravla": __version__,
            "requests": list(protocol.REQUESTS),
            "openpi": True,
            "add_demo": callable(getattr(self.policy, "add_episode", None)),
            "max_request_bytes": self.max_request_bytes,
            "max_infer_bytes": self.max_infer_bytes,
            "max_instruction_bytes": protocol.MAX_INSTRUCTION_BYTES,
            "max_sigma": self.max_sigma,
            "max_demo_steps": self.max_demo_steps,
            "obs_map": self.obs_map.model_dump(),
        }
        self.metadata = meta

    # -- running ------------------------------------------------------------------------------
    async def serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        if self.warmup:
            t0 = time.perf_counter()
            blank = protocol.blank_observation(self.metadata)
            await self._loop.run_in_executor(self._executor, lambda: (self.policy.infer(blank), self.policy.reset()))
            log.info("warm-up inference took %.2f s", time.perf_counter() - t0)
        async with serve(
            self._handler,
            self.host,
            self.port,
            process_request=self._process_request,
            max_size=self.max_request_bytes,
            compression=None,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]  # the real one when port=0
            log.info("serving %s on ws://%s:%d", self.metadata.get("method"), self.host, self.port)
            self._ready.set()
            await self._stop.wait()

    def run(self) -> None:
        """Serve until Ctrl-C."""
        try:
            asyncio.run(self.serve())
        except KeyboardInterrupt:
            log.info("server stopped")
        except OSError as exc:  # the address is taken or cannot be bound
            raise RavlaError(
                f"cannot listen on {self.host}:{self.port}: {exc.strerror or exc}", where="--port"
            ) from None
        finally:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._decoder.shutdown(wait=False, cancel_futures=True)

    def start(self, timeout: float = 10.0) -> PolicyServer:
        """Serve on a background thread; returns once listening (``self.port`` is then the bound port)."""

        def target() -> None:
            try:
                asyncio.run(self.serve())
            except BaseException as exc:  # handed to start()
                self._error = exc
                self._ready.set()

        self._thread = threading.Thread(target=target, daemon=True, name="ravla-serve")
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise RavlaError(f"policy server did not start on {self.host}:{self.port}: {self._error}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._executor.shutdown(wait=False, cancel_futures=True)
        self._decoder.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # -- HTTP before the upgrade: health check and token ---------------------------------------
    def _authorized(self, request: Request) -> bool:
        if self.token is None:
            return True
        auth = request.headers.get("Authorization", "")
        scheme, _, given = auth.partition(" ")
        if scheme not in ("Bearer", "Api-Key"):  # Api-Key: what openpi's client sends
            given = ""
        if not given:
            given = (parse_qs(urlsplit(request.path).query).get("token") or [""])[0]
        return hmac.compare_digest(given.encode(), self.token.encode())

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        path = urlsplit(request.path).path
        if path == "/healthz":
            body = {"status": "ok", "requests": self.requests}
            if self._authorized(request):
                body.update(method=self.metadata.get("method"), metadata_hash=self.metadata["metadata_hash"])
            data = json.dumps(body).encode()
            headers = Headers([("Content-Type", "application/json"), ("Content-Length", str(len(data)))])
            return Response(http.HTTPStatus.OK.value, "OK", headers, data)
        if not self._authorized(request):
            log.warning("refused a connection from %s: missing or wrong token", connection.remote_address)
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")
        if self._connections >= self.max_connections:
            log.warning(
                "refused a connection from %s: %d connections open", connection.remote_address, self._connections
            )
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE, f"too many connections (limit {self.max_connections})\n"
            )
        return None

    # -- the websocket ------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        self._connections += 1
        prev_total: float | None = None  # the previous request's receipt-to-sent time (openpi's prev_total_ms)
        try:
            await ws.send(protocol.pack(self.metadata))
            async for message in ws:
                t0 = time.perf_counter()
                await ws.send(await self._answer(message, t0, prev_total))
                prev_total = time.perf_counter() - t0
        except ConnectionClosed:
            pass
        finally:
            self._connections -= 1

    async def _answer(self, message: bytes | str, t0: float, prev_total: float | None) -> bytes | str:
        """The frame that answers ``message``: in the envelope form, or in openpi's for a bare observation."""
        rid, bare = None, False
        try:
            if isinstance(message, str):
                raise protocol.ProtocolError("requests are binary msgpack, got a text frame")
            loop = asyncio.get_running_loop()
            req = await loop.run_in_executor(self._decoder, protocol.unpack, message, self.decode_limits)
            if not isinstance(req, dict):
                raise protocol.ProtocolError(f"a request is a map, got {type(req).__name__}")
            bare = not protocol.is_envelope(req)
            if bare:  # openpi's form: the frame is the observation, read through the observation map
                kind = "infer"
                req = {"obs": self.obs_map.apply(req, self.metadata)}
            else:
                rid, asked = req.get("id"), req.get("type")
                if not isinstance(asked, str) or asked not in protocol.REQUESTS:
                    raise protocol.ProtocolError(
                        f"unknown request type {asked!r}; types: {', '.join(protocol.REQUESTS)}"
                    )
                kind = asked
            if kind != "add_demo" and len(message) > self.max_infer_bytes:
                raise protocol.ProtocolError(
                    f"a '{kind}' request of {len(message)} bytes; the limit for the "
                    f"policy's observation spec is {self.max_infer_bytes}"
                )
            call = self._prepare(kind, req)
            queued = time.perf_counter()
            result, model_s, started = await asyncio.get_running_loop().run_in_executor(self._executor, _timed, call)
            self.requests += 1
            if kind == "add_demo":
                self._refresh_metadata()
                result = {**result, "metadata": self.metadata}
            server_s, queue_s = time.perf_counter() - t0, started - queued
            if bare:
                timing = {"infer_ms": model_s * 1e3, "queue_ms": queue_s * 1e3, "server_ms": server_s * 1e3}
                if prev_total is not None:
                    timing["prev_total_ms"] = prev_total * 1e3
                return protocol.pack({**self.obs_map.result(result), "server_timing": timing})
            timing = {"server_s": server_s, "queue_s": queue_s, "model_s": model_s}
            return protocol.pack({"id": rid, "ok": True, "result": result, "timing": timing})
        except (protocol.ProtocolError, RavlaError) as exc:
            log.info("request %s refused: %s", rid, exc)
            error = str(exc)
        except Exception as exc:  # a bug in the policy must not take the server down
            log.exception("request %s failed", rid)
            error = f"internal error: {type(exc).__name__}: {exc}"
        return error if bare else protocol.pack({"id": rid, "ok": False, "error": error})

    def _prepare(self, kind: str, req: dict[str, Any]) -> Any:
        """Validate on the event loop; return the call the executor runs."""
        if kind == "infer":
            obs = protocol.check_observation(req.get("obs"), self.metadata, max_sigma=self.max_sigma)
            return lambda: protocol.check_finite_chunk(self.policy.infer(obs))
        if kind == "reset":
            return lambda: (self.policy.reset(), {})[1]
        if kind == "metadata":
            return lambda: self.metadata
        add = getattr(self.policy, "add_episode", None)
        if not callable(add):
            raise RavlaError(
                f"policy '{self.metadata.get('method')}' cannot add demonstrations at test time (it has no add_episode)"
            )
        ep = protocol.check_episode(
            req.get("episode"), self.metadata, max_sigma=self.max_sigma, max_steps=self.max_demo_steps
        )
        m = ep["meta"]
        meta = EpisodeMeta(
            task=m["task"],
            instruction=m["instruction"],
            source=str(m.get("source", "operator")),
            split=str(m.get("split", "context")),
            success=bool(m.get("success", True)),
            extra={"added_by": "add_demo"},
        )
        episode = Episode(ep["data"], meta)
        check_episode(episode, where="add_demo.episode")

        def call() -> dict[str, Any]:
            known = self._known_tasks()
            result = dict(add(episode) or {})
            if known is not None and meta.task not in known:
                log.warning(
                    "add_demo: task '%s' is new to the buffer (it held %d task(s)); added for test-time adaptation",
                    meta.task,
                    len(known),
                )
                result.update(
                    unknown_task=True,
                    note=f"task '{meta.task}' was not in the buffer; its demonstration "
                    "was added, and retrieval can now return it",
                )
            else:
                result.setdefault("unknown_task", False)
            return result

        return call

    def _known_tasks(self) -> set[str] | None:
        """The tasks the policy's buffer holds, where the policy can tell (None: it cannot)."""
        known = getattr(self.policy, "known_tasks", None)
        if callable(known):
            return {str(t) for t in known()}
        if isinstance(self.metadata.get("tasks"), list):
            return {str(t) for t in self.metadata["tasks"]}
        table = getattr(self.policy, "table", None)
        if table is not None and getattr(table, "task", None) is not None:
            return {str(t) for t in table.task}
        return None


def check_port(port: Any, where: str = "--port") -> int:
    """A TCP port (0: any free one); checked before a model is loaded for nothing."""
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise RavlaError(f"port {port!r} is not a TCP port (0-65535; 0 picks a free one)", where=where)
    return port


def _timed(call: Any) -> tuple[Any, float, float]:
    started = time.perf_counter()
    result = call()
    return result, time.perf_counter() - started, started
