"""A LeRobot export's statistics and metadata as lerobot writes them: per-episode statistics (a sample
of the frames for images, counts in frames), aggregated across episodes as lerobot aggregates them,
the per-episode ``stats/*`` columns, the video feature's ``info`` keys; and an imported dataset that
records no success keeps it unknown.

The reference below is written from lerobot's definitions (``lerobot/datasets/compute_stats.py``):
per episode and dimension a 5000-bin histogram between min − 1e-10 and max + 1e-10, a quantile q
the point where the cumulative count reaches q·n, linearly placed within its bin; images sampled
(all frames below 100, else max(100, T**0.75) evenly spaced), per channel, / 255, count = frames;
episodes folded in one at a time, quantiles averaged weighted by count."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ravla.data.lerobot import EPISODES_PATH, VideoOptions
from ravla.data.lerobot_video import available_encoders
from ravla.store.interchange import export_episodes
from ravla.store.zarr_store import ZarrStore

QS = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
LENGTHS = (9, 14, 120, 11)  # the 120-frame episode's images are sampled: 100 of its frames


def make_store(tmp_path: Path, episode_factory) -> Path:
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="src")
    with st.writer():
        for i, T in enumerate(LENGTHS):
            st.episodes.append(episode_factory(T=T, seed=i, task=["lift", "stack"][i % 2], image=12))
        st.update_manifest(embodiment={"robot_type": "ur5e", "fps": 20, "cameras": ["agentview", "wrist"]})
    return tmp_path / "src"


def ref_quantiles(x: np.ndarray) -> dict[str, np.ndarray]:
    """x (N, D) float: each column's quantiles from a 5000-bin histogram, as lerobot places them."""
    out: dict[str, list[float]] = {k: [] for k in QS}
    for col in x.T:
        edges = np.linspace(col.min() - 1e-10, col.max() + 1e-10, 5001)
        cum = np.cumsum(np.histogram(col, bins=edges)[0])
        for k, q in QS.items():
            target = q * len(col)
            b = int(np.argmax(cum >= target))  # the first bin whose cumulative count reaches the target
            below = cum[b - 1] if b else 0.0
            if b == 0:
                out[k].append(edges[0])
            else:
                out[k].append(edges[b] + (target - below) / (cum[b] - below) * (edges[b + 1] - edges[b]))
    return {k: np.array(v) for k, v in out.items()}


def ref_episode(x: np.ndarray, count: int) -> dict[str, np.ndarray]:
    """lerobot's moments: in float32 (at least), the std from the mean and the mean of squares."""
    x = x.astype(np.result_type(x.dtype, np.float32))
    mean = x.mean(0)
    return {
        "mean": mean,
        "std": np.sqrt(np.maximum(0, (x**2).mean(0) - mean**2)),
        "min": x.min(0),
        "max": x.max(0),
        "count": np.array([count]),
        **ref_quantiles(x),
    }


def ref_image_episode(frames: np.ndarray) -> dict[str, np.ndarray]:
    T = len(frames)
    n = T if T < 100 else max(100, int(T**0.75))
    picked = frames[np.round(np.linspace(0, T - 1, n)).astype(int)]
    s = ref_episode(picked.reshape(-1, 3), n)
    return {k: v if k == "count" else v / 255.0 for k, v in s.items()}


def ref_aggregate(eps: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    n = np.array([e["count"][0] for e in eps], dtype=np.float64)
    w = n[:, None] / n.sum()
    mean = sum(wi * e["mean"] for wi, e in zip(w, eps, strict=True))
    var = sum(wi * (e["std"] ** 2 + (e["mean"] - mean) ** 2) for wi, e in zip(w, eps, strict=True))
    out = {
        "mean": mean,
        "std": np.sqrt(var),
        "min": np.min([e["min"] for e in eps], 0),
        "max": np.max([e["max"] for e in eps], 0),
        "count": np.array([n.sum()]),
    }
    for k in QS:
        out[k] = sum(wi * e[k] for wi, e in zip(w, eps, strict=True))
    return out


def episodes_of(src: Path):
    st = ZarrStore(ZarrStore.Options(root=str(src.parent)), path=src, create=False)
    return [st.episodes.get(i) for i in range(len(st.episodes))]


def test_stats_json_aggregates_per_episode_stats_the_way_lerobot_does(tmp_path, episode_factory):
    src = make_store(tmp_path, episode_factory)
    export_episodes(src, tmp_path / "ds")
    stats = json.loads((tmp_path / "ds/meta/stats.json").read_text())
    eps = episodes_of(src)

    action = ref_aggregate([ref_episode(e.data["action"], len(e)) for e in eps])
    for k, want in action.items():
        np.testing.assert_allclose(stats["action"][k], want, rtol=1e-5, atol=1e-6, err_msg=k)
    # not the exact quantile over all frames: lerobot's is a weighted mean of the episodes' own
    everything = np.concatenate([e.data["action"] for e in eps]).astype(np.float64)
    assert not np.allclose(stats["action"]["q10"], np.quantile(everything, 0.10, axis=0), atol=1e-3)

    img = ref_aggregate([ref_image_episode(e.image("wrist")) for e in eps])
    got = stats["observation.images.wrist"]
    assert got["count"] == [9 + 14 + 100 + 11]  # frames (sampled), not pixels
    for k, want in img.items():
        if k != "count":
            assert np.asarray(got[k]).shape == (3, 1, 1)
            np.testing.assert_allclose(np.asarray(got[k]).ravel(), want, rtol=1e-5, atol=1e-6, err_msg=k)
    assert stats["timestamp"]["max"] == pytest.approx([119 / 20]) and stats["index"]["count"] == [sum(LENGTHS)]


def test_the_episodes_table_has_lerobots_per_episode_stats_columns(tmp_path, episode_factory):
    src = make_store(tmp_path, episode_factory)
    export_episodes(src, tmp_path / "ds")
    table = pq.read_table(tmp_path / "ds" / EPISODES_PATH).to_pylist()
    features = ["observation.state", "action", "observation.images.agentview", "observation.images.wrist"]
    features += ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    for f in features:
        for s in ("min", "max", "mean", "std", "count", *QS):
            assert f"stats/{f}/{s}" in table[0], f"no column stats/{f}/{s}"
    for row, ep in zip(table, episodes_of(src), strict=True):
        want = ref_episode(ep.data["state"], len(ep))
        for k, v in want.items():
            np.testing.assert_allclose(row[f"stats/observation.state/{k}"], v, rtol=1e-5, atol=1e-6, err_msg=k)
        cam = ref_image_episode(ep.image("agentview"))
        assert row["stats/observation.images.agentview/count"] == [min(len(ep), 100)]
        np.testing.assert_allclose(
            np.asarray(row["stats/observation.images.agentview/q50"]).ravel(), cam["q50"], rtol=1e-5, atol=1e-6
        )
        assert row["stats/frame_index/max"] == [len(ep) - 1] and row["stats/frame_index/count"] == [len(ep)]


def test_video_feature_info_has_the_keys_lerobot_writes(tmp_path, episode_factory):
    encoder = "libsvtav1" if "libsvtav1" in available_encoders() else available_encoders()[0]
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="src")
    with st.writer():
        st.episodes.append(episode_factory(T=6, image=16))
    export_episodes(tmp_path / "src", tmp_path / "ds", fps=10, video=VideoOptions(encoder=encoder))
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())["features"]["observation.images.agentview"]["info"]
    assert info["is_depth_map"] is False and "video.is_depth_map" not in info
    assert info["video.fast_decode"] == 0 and info["video.video_backend"] == "pyav"
    assert info["video.extra_options"] == {} and (info["video.g"], info["video.crf"]) == (2, 30)
    assert info["video.preset"] == (12 if encoder == "libsvtav1" else None)


def test_a_dataset_that_records_no_success_imports_with_success_unknown(tmp_path, episode_factory):
    from typer.testing import CliRunner

    from ravla.cli import app

    src = make_store(tmp_path, episode_factory)
    export_episodes(src, tmp_path / "ds")
    path = tmp_path / "ds" / EPISODES_PATH
    pq.write_table(pq.read_table(path).drop_columns(["ravla/success"]), path)  # as a LeRobot-written dataset
    r = CliRunner().invoke(
        app, ["buffer", "import", str(tmp_path / "ds"), "--store", str(tmp_path / "dst"), "--format", "lerobot"]
    )
    assert r.exit_code == 0, r.output
    assert "success unknown for 4 (the dataset records none)" in " ".join(r.output.split())
    metas = [e.meta for e in episodes_of(tmp_path / "dst")]
    assert [m.success for m in metas] == [None] * 4

    info = CliRunner().invoke(app, ["buffer", "info", str(tmp_path / "dst")], env={"COLUMNS": "200"})
    assert info.exit_code == 0, info.output
    rows = [line for line in info.output.splitlines() if "lift" in line or "stack" in line]
    assert len(rows) == 2 and all("unknown" in line for line in rows), info.output
    assert "success unknown for 4 episode(s)" in " ".join(info.output.split())

    # the report says so too, from the store's episodes
    from ravla.evaluate.report import data_line
    from ravla.stages.report import data_record

    record = data_record(ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="dst"))
    assert record["train"]["episodes"] == 4 and record["train"]["success_unknown"] == 4
    assert "4 training episodes (test; success unknown for 4: their dataset records none)" in data_line(record)

    # and out again: unknown stays unknown (a null, not False or True)
    export_episodes(tmp_path / "dst", tmp_path / "ds2")
    assert pq.read_table(tmp_path / "ds2" / EPISODES_PATH).column("ravla/success").to_pylist() == [None] * 4
