"""Check ravla's LeRobot v3 export against the real lerobot (not in CI: several GB of installs).

    .venv/bin/python scripts/check_lerobot_export.py [--store DIR] [--venv /tmp/lerobot-venv] [--out FILE]

Run with ravla's venv. It

1. makes (once) a separate venv with lerobot 0.4.4 (the last release that reads dataset v3.0 on
   Python 3.11), torch 2.9.1 and torchvision 0.24.1 from PyPI — never ravla's .venv;
2. collects a small store on the UR5e twin (the quickstart's cameras, 2 tasks × 2 demos, real
   MuJoCo), unless ``--store`` names one, and exports it in image and in video mode;
3. runs itself inside the lerobot venv, which loads each export with
   ``LeRobotDataset(repo_id, root=...)`` and compares with the store's own episodes: lengths,
   feature shapes, every frame (state, action, each camera; exact in image mode, within the
   codec in video mode), and the statistics: ``meta/stats.json`` and the episodes' ``stats/*``
   columns against lerobot's own ``compute_episode_stats`` + ``aggregate_stats`` run on the same
   frames, and against a dataset that lerobot itself writes from those frames
   (``LeRobotDataset.create`` / ``add_frame`` / ``save_episode``).

lerobot 0.4.4 squares uint8 pixels in uint8 (it wraps), so its image std is wrong; lerobot 0.6
promotes to float32 first, which is what ravla does. The image std is therefore compared with
lerobot's code with that promotion, and the unpromoted 0.4.4 numbers are printed beside it.

Everything printed also goes to ``--out`` (default docs/stores-lerobot-check.txt).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PINS = ["lerobot==0.4.4", "torch==2.9.1", "torchvision==0.24.1"]
REPO = Path(__file__).resolve().parent.parent
COLLECTED = "collected: configs/quickstart.yaml, tasks open-drawer + close-drawer, 2 demos each"


def ensure_venv(venv: Path) -> Path:
    py = venv / "bin/python"
    probe = "import lerobot.datasets.lerobot_dataset, importlib.metadata as m; print(m.version('lerobot'))"
    if py.exists() and subprocess.run([py, "-c", probe], capture_output=True, text=True).stdout.strip() == "0.4.4":
        return py
    print(f"making {venv} with {' '.join(PINS)} (several GB, minutes)", flush=True)
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([py, "-m", "pip", "install", "--progress-bar", "off", *PINS], check=True)
    return py


def collect(work: Path) -> Path:
    import ravla

    overrides = [
        f"store.root={work}",
        "tasks.train=[open-drawer]",
        "tasks.held_out=[close-drawer]",
        "source.demos_per_task=2",
        "context.demos_per_task=2",
    ]
    spec = ravla.load_spec(REPO / "configs/quickstart.yaml", overrides)
    ravla.compose(spec, until="collect")
    return work / spec.name


def prepare(store: Path, work: Path) -> dict:
    """Export the store both ways and dump its episodes (the reference) as .npz."""
    import numpy as np

    from ravla.data.lerobot import VideoOptions
    from ravla.store.interchange import _store, export_episodes

    t = time.time()
    export_episodes(store, work / "image")
    t_img = time.time() - t
    t = time.time()
    export_episodes(store, work / "video", video=VideoOptions())
    t_vid = time.time() - t
    st = _store(store, create=False)
    arrays, instructions = {}, []
    for i in range(len(st.episodes)):
        ep = st.episodes.get(i)
        instructions.append(ep.meta.instruction)
        for k, v in ep.data.items():
            arrays[f"{i}/{k}"] = v
    np.savez(work / "reference.npz", **arrays)
    meta = {
        "store": str(store),
        "episodes": len(st.episodes),
        "frames": int(st.episodes.episode_ends[-1]),
        "fps": (st.manifest().get("embodiment") or {}).get("fps"),
        "instructions": instructions,
        "export_s": {"image": round(t_img, 2), "video": round(t_vid, 2)},
    }
    (work / "reference.json").write_text(json.dumps(meta))
    return meta


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, help="a ravla store to export (default: collect a small one)")
    ap.add_argument("--venv", type=Path, default=Path("/tmp/lerobot-venv"))
    ap.add_argument("--out", type=Path, default=REPO / "docs/stores-lerobot-check.txt")
    ap.add_argument("--keep", type=Path, help="work in this (new) directory and leave it there")
    ap.add_argument("--inside", type=Path, help=argparse.SUPPRESS)  # run by the lerobot venv
    args = ap.parse_args()
    if args.inside:
        inside(args.inside)
        return
    py = ensure_venv(args.venv)
    with tempfile.TemporaryDirectory(prefix="lerobot-check-") as tmp:
        work = Path(tmp) if args.keep is None else args.keep
        work.mkdir(parents=True, exist_ok=True)
        store = args.store or collect(work / "stores")
        meta = prepare(store, work)
        head = [
            f"$ .venv/bin/python scripts/check_lerobot_export.py{' --store ' + str(args.store) if args.store else ''}",
            f"date: {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}; {platform.platform()}",
            f"ravla store: {meta['store'] if args.store else COLLECTED}"
            f" — {meta['episodes']} episodes, {meta['frames']} frames, fps {meta['fps']}",
            f"ravla export: image mode {meta['export_s']['image']} s, video mode {meta['export_s']['video']} s",
        ]
        print("\n".join(head), flush=True)
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "HF_HOME": str(work / "hf")}
        r = subprocess.run(
            [py, __file__, "--inside", str(work)], env=env, capture_output=True, text=True, cwd=str(work)
        )
        body = r.stdout + (f"\n[stderr]\n{r.stderr[-4000:]}" if r.returncode else "")
        print(body, flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join(head) + "\n" + body)
        print(f"written to {args.out}")
        sys.exit(r.returncode)


# -- inside the lerobot venv -------------------------------------------------------------------------


def inside(work: Path) -> None:  # noqa: C901 - one linear report
    import importlib.metadata as md

    import numpy as np
    import pyarrow.parquet as pq
    import torch
    from lerobot.datasets import compute_stats as cs
    from lerobot.datasets.image_writer import write_image
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ref = np.load(work / "reference.npz")
    meta = json.loads((work / "reference.json").read_text())
    n_eps = meta["episodes"]
    cams = sorted({k.split("/", 1)[1][len("image.") :] for k in ref.files if "/image." in k})
    print(
        f"lerobot {md.version('lerobot')}, torch {torch.__version__}, torchvision {md.version('torchvision')}, "
        f"numpy {np.__version__}, python {platform.python_version()}"
    )
    problems: list[str] = []

    def check(ok: bool, what: str) -> None:
        print(f"  {'ok  ' if ok else 'DIFF'} {what}")
        if not ok:
            problems.append(what)

    def ep(i: int, key: str) -> np.ndarray:
        return ref[f"{i}/{key}"]

    # 1. load each export with LeRobotDataset, compare shapes and every frame
    for mode in ("image", "video"):
        root = work / mode
        t = time.time()
        ds = LeRobotDataset(f"ravla/check-{mode}", root=root, video_backend="pyav")
        print(f"\n[{mode} mode] LeRobotDataset('ravla/check-{mode}', root=...) loaded in {time.time() - t:.1f} s")
        check(
            ds.num_episodes == n_eps and ds.num_frames == meta["frames"],
            f"{ds.num_episodes} episodes, {ds.num_frames} frames (store: {n_eps}, {meta['frames']})",
        )
        check(ds.fps == meta["fps"], f"fps {ds.fps}")
        S, A = ep(0, "state").shape[1], ep(0, "action").shape[1]
        shapes = {k: tuple(v["shape"]) for k, v in ds.meta.features.items()}
        want = {"observation.state": (S,), "action": (A,)}
        want.update({f"observation.images.{c}": tuple(ep(0, f"image.{c}").shape[1:]) for c in cams})
        check(
            all(shapes.get(k) == v for k, v in want.items()), f"feature shapes {dict((k, shapes.get(k)) for k in want)}"
        )
        t = time.time()
        worst = {c: 0.0 for c in cams}
        mean_err = {c: [] for c in cams}
        exact_sa = True
        tasks_ok = True
        idx = 0
        for i in range(n_eps):
            T = len(ep(i, "action"))
            for f in range(T):
                item = ds[idx]
                idx += 1
                exact_sa &= np.array_equal(item["observation.state"].numpy(), ep(i, "state")[f])
                exact_sa &= np.array_equal(item["action"].numpy(), ep(i, "action")[f])
                exact_sa &= int(item["episode_index"]) == i and int(item["frame_index"]) == f
                tasks_ok &= item["task"] == meta["instructions"][i]
                for c in cams:
                    got = item[f"observation.images.{c}"].numpy()  # (C, H, W) float in [0, 1]
                    img = np.round(got.transpose(1, 2, 0) * 255).astype(int)
                    err = np.abs(img - ep(i, f"image.{c}")[f].astype(int))
                    worst[c] = max(worst[c], float(err.max()))
                    mean_err[c].append(float(err.mean()))
        print(f"  read {idx} frames through ds[i] in {time.time() - t:.1f} s")
        check(exact_sa, "state, action, episode_index, frame_index of every frame exactly as in the store")
        check(tasks_ok, "each frame's task is its episode's instruction")
        for c in cams:
            m = float(np.mean(mean_err[c]))
            ok = worst[c] == 0 if mode == "image" else m < 4.0
            check(
                ok,
                f"camera {c}: mean abs error {m:.3f} grey levels, max {worst[c]:.0f}"
                + (" (lossless)" if mode == "image" else " (lossy codec)"),
            )

    # 2. the statistics, as lerobot's own code computes them from the same frames
    print("\n[stats] lerobot's compute_episode_stats + aggregate_stats on the store's frames")
    png = work / "png"
    features = LeRobotDataset("ravla/check-image", root=work / "image").meta.features
    fps = meta["fps"]

    def episode_data(i: int, start: int) -> dict:
        T = len(ep(i, "action"))
        d = {
            "observation.state": ep(i, "state").astype(np.float32),
            "action": ep(i, "action").astype(np.float32),
            "timestamp": np.stack([f / fps for f in range(T)]),
            "frame_index": np.stack(list(range(T))),
            "episode_index": np.full((T,), i),
            "index": np.arange(start, start + T),
            "task_index": np.array(
                [sorted(set(meta["instructions"]), key=meta["instructions"].index).index(meta["instructions"][i])] * T
            ),
        }
        for c in cams:
            paths = []
            for f, frame in enumerate(ep(i, f"image.{c}")):
                p = png / c / f"{i:03d}-{f:04d}.png"
                p.parent.mkdir(parents=True, exist_ok=True)
                if not p.exists():
                    write_image(frame, p)
                paths.append(str(p))
            d[f"observation.images.{c}"] = paths
        return d

    def reference(promote: bool) -> tuple[list, dict]:
        orig = cs.RunningQuantileStats.update
        if promote:  # lerobot 0.6: `batch = batch.astype(np.result_type(batch.dtype, np.float32))` first

            def update(self, batch):  # type: ignore[no-untyped-def]
                return orig(self, batch.astype(np.result_type(batch.dtype, np.float32), copy=False))

            cs.RunningQuantileStats.update = update
        try:
            per_ep, total, start = [], None, 0
            for i in range(n_eps):
                s = cs.compute_episode_stats(episode_data(i, start), features)
                start += len(ep(i, "action"))
                per_ep.append(s)
                total = s if total is None else cs.aggregate_stats([total, s])
            return per_ep, total
        finally:
            cs.RunningQuantileStats.update = orig

    t = time.time()
    per_ep, total = reference(promote=True)
    per_ep_044, total_044 = reference(promote=False)
    print(f"  computed in {time.time() - t:.1f} s")
    ravla_stats = json.loads((work / "image/meta/stats.json").read_text())
    names = ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]

    def diff(a, b) -> float:
        return float(np.max(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))))

    print(f"  meta/stats.json: largest |ravla - lerobot| per feature over {', '.join(names)}")
    for key in features:
        if key not in total:
            continue
        d = {s: diff(ravla_stats[key][s], total[key][s]) for s in names}
        worst_s = max(d, key=lambda s: d[s])
        check(max(d.values()) < 1e-6, f"{key}: max {d[worst_s]:.2e} ({worst_s}); count {ravla_stats[key]['count']}")
    off = max(
        100 * float(np.max(np.abs(np.ravel(total[k]["mean"]) / np.ravel(total_044[k]["mean"]) - 1)))
        for k in (f"observation.images.{c}" for c in cams)
    )
    print(
        "    images: lerobot 0.4.4 averages uint8 pixels in float64 (an exact mean) but squares them in uint8, which "
        "wraps\n    (its std is wrong); lerobot 0.6 promotes to float32 first, then sums along the frames in float32 "
        f"(its\n    mean is off, here by up to {off:.2f} %). ravla writes lerobot 0.6's numbers:"
    )

    def r5(a) -> list:
        return np.ravel(a).round(5).tolist()

    for c in cams:
        key = f"observation.images.{c}"
        print(
            f"    {key} mean: ravla {r5(ravla_stats[key]['mean'])}, lerobot 0.6 {r5(total[key]['mean'])}, "
            f"lerobot 0.4.4 {r5(total_044[key]['mean'])}"
        )
        print(
            f"    {key} std:  ravla {r5(ravla_stats[key]['std'])}, lerobot 0.6 {r5(total[key]['std'])}, "
            f"lerobot 0.4.4 {r5(total_044[key]['std'])}"
        )
    a, b = np.array(ravla_stats["action"]["q01"]), np.array(ravla_stats["action"]["q99"])
    print(f"    action q01 {a.round(4).tolist()}\n    action q99 {b.round(4).tolist()}")

    for mode in ("image", "video"):
        rows = pq.read_table(work / mode / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
        cols = [k for k in rows[0] if k.startswith("stats/")]
        worst = 0.0
        for i, row in enumerate(rows):
            for key, st in per_ep[i].items():
                for s in names:
                    worst = max(worst, diff(row[f"stats/{key}/{s}"], st[s]))
        check(
            worst < 1e-6, f"[{mode}] meta/episodes: {len(cols)} stats/* columns, per-episode values within {worst:.2e}"
        )

    # 3. a dataset lerobot itself writes from the same frames (image mode)
    print("\n[native] LeRobotDataset.create + add_frame + save_episode with the same frames (image mode)")
    shutil.rmtree(work / "native", ignore_errors=True)
    feats = {
        k: v
        for k, v in features.items()
        if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")
    }
    t = time.time()
    native = LeRobotDataset.create("ravla/native", fps=fps, features=feats, root=work / "native", use_videos=False)
    for i in range(n_eps):
        for f in range(len(ep(i, "action"))):
            frame = {
                "observation.state": ep(i, "state")[f].astype(np.float32),
                "action": ep(i, "action")[f].astype(np.float32),
                "task": meta["instructions"][i],
            }
            frame.update({f"observation.images.{c}": ep(i, f"image.{c}")[f] for c in cams})
            native.add_frame(frame)
        native.save_episode()
    native.finalize()
    print(f"  written in {time.time() - t:.1f} s")
    nat_stats = json.loads((work / "native/meta/stats.json").read_text())
    nat_rows = pq.read_table(work / "native/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    # what lerobot 0.4.4 wrote is its own arithmetic on the same frames (no float32 promotion) ...
    worst = max(diff(nat_stats[k][s], total_044[k][s]) for k in nat_stats for s in names)
    worst_ep = max(
        diff(row[f"stats/{k}/{s}"], per_ep_044[i][k][s])
        for i, row in enumerate(nat_rows)
        for k in nat_stats
        for s in names
    )
    check(
        max(worst, worst_ep) < 1e-6,
        f"lerobot's own dataset: stats.json within {worst:.2e} and its stats/* columns within {worst_ep:.2e} of "
        "lerobot 0.4.4's functions as released on the same frames",
    )
    # ... so ravla's export (lerobot 0.6's arithmetic) differs from it only where the two versions differ
    for key in nat_stats:
        d = {s: diff(ravla_stats[key][s], nat_stats[key][s]) for s in names}
        bad = [s for s in names if d[s] >= 1e-6]
        expected = key.startswith("observation.images.") and set(bad) <= {"mean", "std"}
        check(
            not bad or expected,
            f"{key}: "
            + (
                "the same as lerobot 0.4.4 writes"
                if not bad
                else f"differs from what lerobot 0.4.4 writes in {', '.join(bad)} (max {max(d[s] for s in bad):.2e})"
                + (": 0.4.4 vs 0.6 pixel arithmetic, above" if expected else "")
            ),
        )
    nat_cols = pq.read_schema(work / "native/meta/episodes/chunk-000/file-000.parquet").names
    ours = pq.read_schema(work / "image/meta/episodes/chunk-000/file-000.parquet").names
    missing = [c for c in nat_cols if c not in ours]
    extra = [c for c in ours if c not in nat_cols]
    check(
        not missing,
        f"episodes table: every column lerobot writes is there ({len(nat_cols)}); "
        f"ravla's own besides: {', '.join(extra) or 'none'}",
    )
    nat_info = json.loads((work / "native/meta/info.json").read_text())
    our_info = json.loads((work / "image/meta/info.json").read_text())
    keys_missing = sorted(set(nat_info) - set(our_info))
    check(not keys_missing, f"info.json top-level keys: missing {keys_missing or 'none'}")
    vinfo = json.loads((work / "video/meta/info.json").read_text())["features"][f"observation.images.{cams[0]}"]["info"]
    print(
        "  video feature info (ravla's, as lerobot 0.6 writes it; 0.4.4 and 0.5 wrote video.is_depth_map):",
        json.dumps(vinfo),
    )

    print(f"\n{'all checks passed' if not problems else f'{len(problems)} check(s) differ'}")
    if problems:
        sys.exit(1)


if __name__ == "__main__":
    main()
