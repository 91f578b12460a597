"""Context buffers: stored with per-segment hashes; a changed segment is named and refused."""

from __future__ import annotations

import numpy as np
import pytest

from ravla.errors import RavlaError
from ravla.store.base import BufferData
from ravla.store.memory import MemoryStore
from ravla.store.zarr_store import ZarrStore


def make_buffer(n: int = 40, seed: int = 0) -> BufferData:
    rng = np.random.default_rng(seed)
    return BufferData(
        keys=rng.normal(size=(n, 512)).astype(np.float32),
        features=rng.normal(size=(n, 6, 32)).astype(np.float32),
        states=rng.normal(size=(n, 13)).astype(np.float32),
        chunks=rng.normal(size=(n, 16, 7)).astype(np.float32),
        mask=np.ones((n, 16), bool),
        episode=np.arange(n) // 10,
        t=(np.arange(n) % 10) * 4,
        task=np.array(["stack-box" if i < 20 else "lift" for i in range(n)], dtype=object),
        attrs={"retriever": "action-aware"},
    )


@pytest.mark.parametrize("backend", ["zarr", "memory"])
def test_buffer_round_trip(tmp_path, backend):
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="s") if backend == "zarr" else MemoryStore()
    data = make_buffer()
    with st.writer():
        st.write_buffer("train", data)
    got = st.read_buffer("train")
    for f in BufferData.ARRAYS:
        np.testing.assert_array_equal(getattr(got, f), getattr(data, f))
    assert got.attrs == {"retriever": "action-aware"}
    assert st.buffers() == ["train"] and st.verify() == []


def test_changed_segment_is_named_and_loading_it_fails(tmp_path):
    import zarr

    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="s")
    with st.writer():
        st.write_buffer("train", make_buffer())
    chunks = zarr.open_array(tmp_path / "s/buffers/train.zarr/chunks", mode="r+")
    chunks[7, 3, 1] = 123.0  # someone edits the stored values behind ravla's back
    problems = st.verify()
    assert len(problems) == 1 and "segment 7 (episode 0, t 28, task stack-box)" in problems[0]
    with pytest.raises(RavlaError, match="segment 7"):
        st.read_buffer("train")


def test_rewriting_a_buffer_replaces_it_whole(tmp_path):
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="s")
    with st.writer():
        st.write_buffer("b", make_buffer(n=40, seed=0))
        st.write_buffer("b", make_buffer(n=12, seed=1))
    assert len(st.read_buffer("b")) == 12
    assert not list((tmp_path / "s/buffers").glob(".*"))  # no temporary leftovers


@pytest.mark.parametrize("backend", ["zarr", "memory"])
def test_changed_buffer_attrs_are_named_by_verify_and_refused(tmp_path, backend):
    """A buffer's attrs (its normalisation, segments, retriever) are covered by a hash like its segments."""
    import json

    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="s") if backend == "zarr" else MemoryStore()
    data = make_buffer()
    data.attrs = {"retriever": "action-aware", "normalization": {"state": {"mean": [0.5, 1.0], "std": [1.0, 2.0]}}}
    with st.writer():
        st.write_buffer("train", data)
    assert st.verify() == [] and st.read_buffer("train").attrs == data.attrs
    if backend == "zarr":
        meta = tmp_path / "s/buffers/train.zarr/zarr.json"
        doc = json.loads(meta.read_text())
        doc["attributes"]["attrs"]["normalization"]["state"]["mean"][0] = 0.75  # edited behind ravla's back
        meta.write_text(json.dumps(doc))
    else:
        st._buffers["train"][0].attrs["normalization"]["state"]["mean"][0] = 0.75
    problems = st.verify()
    assert len(problems) == 1 and "buffer 'train': its attrs" in problems[0]
    with pytest.raises(RavlaError, match="its attrs .* changed"):
        st.read_buffer("train")
    assert st.read_buffer("train", verify=False).attrs["normalization"]["state"]["mean"][0] == 0.75
