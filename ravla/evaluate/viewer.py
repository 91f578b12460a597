"""The rollout viewer: a static page of what each rollout saw, retrieved and did.

    ravla report view stores/quickstart                    # writes stores/quickstart/view/index.html
    ravla report view stores/quickstart --buffer context   # and browses the context buffer's episodes
    write_view("stores/quickstart", buffer="context")      # the same from Python; returns a summary

The page is one folder: ``index.html`` (its CSS, script and data inline, no library, no network)
and ``img/`` (one WebP sprite sheet per rollout and per buffer episode shown). It opens from disk.

What it reads from the store: the evaluation (``report/results.json``, else
``evaluate/evaluation.json``), the rollouts the evaluate stage kept for it
(``evaluate.keep_rollouts`` per task and method: ``evaluate/videos/rollout__<method>__<task>__<seed>.npz``
with the frames and each chunk's record, :func:`ravla.evaluate.rollout.chunk_record`), and for
the segments those chunks retrieved, the buffer's rows (task, episode, t, the chunk A′ in
embodiment units) and the episodes' frames.

What it shows:

- an index: success per method and task with Wilson 95 % intervals (a cell links to that method's
  first kept rollout of the task), and the kept rollouts, filtered by task, method and outcome;
- per task and seed every method's rollout side by side, on one step scrubber: both cameras; the
  chunk planned at that step with its top-K segments as strips of their frames (task, episode,
  t, score), the distance, RICL's w and the deviation of the executed steps from A′₁; per action
  dimension the chunk (executed steps solid) against A′₁; a timeline of the episode (each chunk's
  same-task share, the deviation per step, where the sub-goal was reached, the end);
- with ``buffer``: the buffer's episodes and their segments (what the retriever will see).
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from ravla.errors import RavlaError
from ravla.evaluate.metrics import EVALUATION
from ravla.evaluate.viewer_page import render_page
from ravla.store.location import Local

log = logging.getLogger(__name__)

# the page's folder: under report/ when the report stage writes it (one of its outputs, in its
# manifest); ``<store>/view`` when ``ravla report view`` does, so that making the page again (with a
# buffer, say) never changes a file a stage's manifest lists and ``ravla buffer verify`` checks
VIEW = "view"
SPRITE_COLUMNS = 16  # frames per row of a sprite sheet
MAX_SIDE = 16383  # pixels: the most a WebP image may have on a side
BUFFER_STRIDE = 2  # every n-th step of a buffer episode goes into its sprite
WEBP_QUALITY = 80  # lossy WebP: about 60 % of a JPEG's bytes at the same look, on sim renders


def write_view(
    store: Any,
    out_dir: str | Path | None = None,
    *,
    buffer: str | None = None,
    evaluation: dict[str, Any] | None = None,
    evaluate_dir: Path | None = None,
) -> dict[str, Any]:
    """Write the page for ``store`` (a path or a Store) into ``out_dir`` (default ``<store>/view``;
    the report stage writes ``<store>/report/view``); ``buffer``: also browse that buffer's episodes;
    ``evaluation``: the evaluation to show (default: the store's), ``evaluate_dir`` the files it
    names are under (default: ``<store>/evaluate``). Returns ``{"index", "rollouts", "episodes", "bytes",
    "notes"}``."""
    from ravla.store import open_store

    store = open_store(store, create=False) if not hasattr(store, "episodes") else store
    root = store.stage_root()
    if root is None:
        raise RavlaError("this store keeps no stage outputs, nothing to view", where=str(store))
    root = Path(root)
    out = Path(out_dir) if out_dir is not None else root / VIEW
    buffers = store.buffers()
    if buffer is not None and buffer not in buffers:
        raise RavlaError(
            f"no buffer '{buffer}' in the store; buffers: {', '.join(buffers) or 'none'}", where="--buffer"
        )
    if evaluation is None:
        evaluation = _evaluation(root)
    img = out / "img"
    try:
        img.mkdir(parents=True, exist_ok=True)
        for old in img.iterdir():
            if old.is_file() and old.name.startswith(("rollout-", "episode-")):
                old.unlink()  # a page made again names only its own images
    except OSError as exc:
        raise RavlaError(f"cannot write the page here ({exc.strerror or exc})", where=str(out)) from None
    notes: list[str] = []
    page: dict[str, Any] = {
        "title": str(getattr(store, "name", None) or root.name),
        "store": str(root),
        "generated": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "cameras": _cameras(store),
        "action_names": None,
        "notes": notes,
        "evaluation": None,
        "rollouts": [],
        "segments": {},
        "episodes": {},
        "buffer": None,
    }
    cache = _Buffers(store, img)
    if evaluation is None:
        notes.append("This store has no evaluation (run the evaluate and report stages): no rollouts to show.")
    else:
        page["evaluation"] = _results(evaluation)
        page["rollouts"] = _rollouts(evaluation, evaluate_dir or root / "evaluate", img, cache, notes)
        if not page["rollouts"]:
            notes.append(
                "The evaluation kept no rollouts for the viewer (evaluate.keep_rollouts: 0, or an evaluation "
                "made before the viewer): the table only. `ravla compose SPEC --force evaluate` keeps them."
            )
    if buffer is not None:
        page["buffer"] = cache.browse(buffer)
    page["segments"], page["episodes"] = cache.segments, cache.episodes
    page["action_names"] = next(
        (
            list(m["metadata"]["action_names"])
            for m in ((evaluation or {}).get("methods") or {}).values()
            if (m.get("metadata") or {}).get("action_names")
        ),
        None,
    )
    index = out / "index.html"
    Local(index).write_bytes(render_page(page).encode())
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    log.info("rollout viewer: %s, %d rollouts, %.1f MB", index, len(page["rollouts"]), size / 1e6)
    return {
        "index": str(index),
        "rollouts": len(page["rollouts"]),
        "episodes": len(cache.episodes),
        "bytes": size,
        "notes": notes,
    }


def _evaluation(root: Path) -> dict[str, Any] | None:
    """The report's evaluation (what results.json says), else the evaluate stage's own."""
    for path, key in ((root / "report" / "results.json", "evaluation"), (root / "evaluate" / EVALUATION, None)):
        if path.is_file():
            try:
                data = json.loads(path.read_text())
            except ValueError as exc:
                raise RavlaError(f"not JSON ({exc})", where=str(path)) from None
            return data[key] if key else data
    return None


def _cameras(store: Any) -> list[str]:
    from ravla.store.segments import cameras_of

    try:
        return cameras_of(store.episodes)
    except RavlaError:
        return []


def _results(evaluation: dict[str, Any]) -> dict[str, Any]:
    """What the index's table needs: per method and task the success cell, the reference marks."""
    tasks = list(evaluation.get("held_out") or [])
    methods = {}
    for name, m in (evaluation.get("methods") or {}).items():
        r = m.get("rates") or {}
        methods[name] = {
            "kind": m.get("kind"),
            "reference": bool(m.get("reference")) or m.get("kind") not in (None, "method"),
            "context": bool(m.get("k")),
            "grounding": (m.get("grounding") or {}).get("kind"),
            "tasks": {t: _cell(((r.get("tasks") or {}).get(t) or {}).get("success")) for t in tasks},
            "average": _cell((r.get("average") or {}).get("success")),
            "subgoal": {t: _cell(((r.get("tasks") or {}).get(t) or {}).get("subgoal")) for t in tasks},
        }
    return {
        "tasks": tasks,
        "in_distribution": list(evaluation.get("in_distribution") or []),
        "instructions": evaluation.get("instructions") or {},
        "subgoals": evaluation.get("subgoals") or {},
        "trials_per_task": evaluation.get("trials_per_task"),
        "replan_every": evaluation.get("replan_every"),
        "not_evaluated": evaluation.get("not_evaluated") or {},
        "methods": methods,
    }


def _cell(c: dict[str, Any] | None) -> dict[str, Any] | None:
    if not c:
        return None
    return {k: c.get(k) for k in ("successes", "trials", "rate", "ci95")}


def _rollouts(
    evaluation: dict[str, Any], stage: Path, img: Path, cache: _Buffers, notes: list[str]
) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    missing = 0
    for name, m in (evaluation.get("methods") or {}).items():
        buffer = (m.get("metadata") or {}).get("buffer") or "context"
        for entry in m.get("rollouts") or []:
            path = stage / entry["file"]
            if not path.is_file():
                missing += 1
                continue
            with np.load(path) as z:
                frames, record = z["frames"], json.loads(z["record"].tobytes())
            n = len(out)
            steps, stride = int(record["steps"]), int(record.get("video_stride") or 1)
            # the step of each frame: every stride-th, and the last where the episode ended
            frame_steps = [min(i * stride, steps) for i in range(len(frames))]
            every = _thinned(frames)
            frames, frame_steps = frames[::every], frame_steps[::every]
            sprite = _sprite(frames, img / f"rollout-{n}.webp") if len(frames) else None
            chunks = []
            for c in record.get("chunks") or []:
                segments = []
                for i, row in enumerate(c.get("segments") or []):
                    if int(row) < 0:
                        continue  # fewer than K segments in the buffer
                    segments.append(
                        {
                            "row": int(row),
                            "key": cache.segment(buffer, int(row)),  # None: the buffer has no such row now
                            "score": _at(c.get("scores"), i),
                            "task": _at(c.get("tasks"), i),
                            "episode": _at(c.get("episodes"), i),
                            "t": _at(c.get("t"), i),
                        }
                    )
                chunks.append(
                    {
                        "step": c["step"],
                        "executed": c["executed"],
                        "actions": c["actions"],
                        "segments": segments,
                        "distance": c.get("distance"),
                        "weight": c.get("weight"),
                        "deviation": c.get("deviation"),
                    }
                )
            out.append(
                {
                    "id": n,
                    "method": name,
                    "task": record["task"],
                    "seed": record["seed"],
                    "success": bool(record["success"]),
                    "subgoal": bool(record.get("subgoal")),
                    "subgoal_step": record.get("subgoal_step"),
                    "steps": steps,
                    "budget": int(record.get("budget") or steps),
                    "buffer": buffer,
                    "sprite": sprite,
                    "frame_steps": frame_steps,
                    "chunks": chunks,
                    "bytes": int(entry.get("bytes") or path.stat().st_size),
                }
            )
    if missing:
        notes.append(f"{missing} kept rollout file(s) missing under {stage}: left out.")
    return out


def _at(values: list[Any] | None, i: int) -> Any:
    return values[i] if values is not None and i < len(values) else None


def _thinned(frames: np.ndarray) -> int:
    """Keep every n-th frame so that a sprite sheet of them fits a WebP's sides (very long rollouts)."""
    if not len(frames):
        return 1
    h, w = frames.shape[1:3]
    rows_fit, cols = max(1, MAX_SIDE // h), min(SPRITE_COLUMNS, max(1, MAX_SIDE // w))
    return max(1, math.ceil(len(frames) / (rows_fit * cols)))


def _sprite(frames: np.ndarray, path: Path) -> dict[str, Any]:
    """frames uint8 (F, H, W, 3) as one WebP grid of SPRITE_COLUMNS per row; where each frame is."""
    from PIL import Image

    f, h, w = frames.shape[:3]
    cols = min(f, SPRITE_COLUMNS, max(1, MAX_SIDE // w))
    rows = math.ceil(f / cols)
    grid = np.zeros((rows * h, cols * w, 3), np.uint8)
    for i in range(f):
        r, c = divmod(i, cols)
        grid[r * h : (r + 1) * h, c * w : (c + 1) * w] = frames[i, ..., :3]
    Image.fromarray(grid).save(path, format="WEBP", quality=WEBP_QUALITY)
    return {"src": f"img/{path.name}", "n": int(f), "cols": cols, "rows": rows, "w": int(w), "h": int(h)}


class _Buffers:
    """The buffers' rows and episodes the page refers to, read once, with the episodes' sprites."""

    def __init__(self, store: Any, img: Path):
        self.store, self.img = store, img
        self.data: dict[str, Any] = {}
        self.segments: dict[str, dict[str, Any]] = {}  # "<buffer>:<row>" -> what a strip shows
        self.episodes: dict[str, dict[str, Any]] = {}  # str(episode index) -> its sprite and meta
        self.missing: set[str] = set()

    def _buffer(self, name: str) -> Any:
        if name not in self.data:
            try:
                self.data[name] = self.store.read_buffer(name, verify=False)
            except (RavlaError, KeyError, OSError) as exc:
                log.warning("buffer %s unreadable for the viewer: %s", name, exc)
                self.data[name] = None
        return self.data[name]

    def segment(self, buffer: str, row: int) -> str | None:
        key = f"{buffer}:{row}"
        if key in self.segments:
            return key
        data = self._buffer(buffer)
        if data is None or not 0 <= row < len(data):
            return None
        ep = int(data.episode[row])
        mask = np.asarray(data.mask[row], dtype=bool)
        self.segments[key] = {
            "row": row,
            "buffer": buffer,
            "task": str(data.task[row]),
            "episode": ep,
            "t": int(data.t[row]),
            "length": int(mask.sum()),
            "chunk": np.asarray(data.chunks[row], dtype=np.float64)[mask].round(5).tolist(),  # (valid h, A)
        }
        self.episode(ep)
        return key

    def episode(self, ep: int) -> None:
        if str(ep) in self.episodes or str(ep) in self.missing:
            return
        from ravla.store.segments import cameras_of

        eps = self.store.episodes
        try:
            meta = eps.meta(ep)
            cams = cameras_of(eps)
            got = eps.get(ep, keys=[f"image.{c}" for c in cams])
        except (RavlaError, KeyError, IndexError, OSError) as exc:
            log.warning("episode %d unreadable for the viewer: %s", ep, exc)
            self.missing.add(str(ep))
            return
        ims = [np.asarray(got.data[f"image.{c}"]) for c in cams]
        length = int(len(ims[0])) if ims else 0
        sprite, stride = None, BUFFER_STRIDE
        if ims:
            h = min(im.shape[1] for im in ims)
            frames = np.concatenate([im[::BUFFER_STRIDE, :h] for im in ims], axis=2).astype(np.uint8)
            stride = BUFFER_STRIDE * _thinned(frames)
            sprite = _sprite(frames[:: stride // BUFFER_STRIDE], self.img / f"episode-{ep}.webp")
        self.episodes[str(ep)] = {
            "episode": ep,
            "task": meta.task,
            "instruction": meta.instruction,
            "split": meta.split,
            "seed": meta.seed,
            "length": length,
            "stride": stride,
            "sprite": sprite,
        }

    def browse(self, name: str) -> dict[str, Any]:
        """Every episode and segment of buffer ``name``: the page's buffer view."""
        data = self._buffer(name)
        if data is None:
            return {"name": name, "episodes": [], "note": f"buffer '{name}' could not be read"}
        by_episode: dict[int, list[str]] = {}
        for row in range(len(data)):
            key = self.segment(name, row)
            if key is not None:
                by_episode.setdefault(int(data.episode[row]), []).append(key)
        return {
            "name": name,
            "segments": len(data),
            "episodes": [{"episode": ep, "segments": keys} for ep, keys in sorted(by_episode.items())],
        }


def serve_view(folder: Path, port: int = 8765, on_ready: Any = None) -> None:
    """Serve ``folder`` on 127.0.0.1:``port`` until interrupted (the page needs no server; this is
    for a browser on another machine through an SSH tunnel)."""
    from functools import partial
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

    handler = partial(SimpleHTTPRequestHandler, directory=str(folder))
    try:
        server = ThreadingHTTPServer(("127.0.0.1", port), handler)
    except OSError as exc:
        raise RavlaError(f"cannot listen on 127.0.0.1:{port} ({exc.strerror or exc})", where="--port") from None
    url = f"http://127.0.0.1:{server.server_address[1]}/index.html"
    if on_ready is not None:
        on_ready(url)
    with server:
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
