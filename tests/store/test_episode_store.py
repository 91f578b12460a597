"""Both backends behave alike: append, read back bit-exact, refuse what does not fit."""

from __future__ import annotations

import numpy as np
import pytest

from ravla.errors import RavlaError
from ravla.store.memory import MemoryStore
from ravla.store.zarr_store import ZarrStore


@pytest.fixture(params=["zarr", "memory"])
def store(request, tmp_path):
    if request.param == "zarr":
        return ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="s")
    return MemoryStore()


def test_appended_episodes_read_back_exactly(store, episode_factory):
    eps = [episode_factory(T=10 + i, seed=i, task=f"t{i % 2}") for i in range(4)]
    with store.writer():
        for ep in eps:
            store.episodes.append(ep)
    assert len(store.episodes) == 4
    assert store.episodes.episode_ends.tolist() == [10, 21, 33, 46]
    for i, ep in enumerate(eps):
        got = store.episodes.get(i)
        assert got.meta.task == ep.meta.task and got.meta.seed == i
        assert len(got.meta.sha256) == 64
        for k in ep.data:
            np.testing.assert_array_equal(got.data[k], ep.data[k])
    assert store.episodes.select(tasks=["t1"]) == [1, 3]
    assert store.verify() == []


def test_random_frame_reads_keep_order_and_repeats(store, episode_factory):
    with store.writer():
        for i in range(3):
            store.episodes.append(episode_factory(T=12, seed=i))
    frames = np.array([30, 2, 2, 17, 35])
    full = np.concatenate([store.episodes.get(i).data["action"] for i in range(3)])
    np.testing.assert_array_equal(store.episodes.read("action", frames), full[frames])


def test_episode_with_other_shapes_is_refused_and_nothing_changes(store, episode_factory):
    with store.writer():
        store.episodes.append(episode_factory(T=8, image=16))
        with pytest.raises(RavlaError, match="image.agentview"):
            store.episodes.append(episode_factory(T=8, image=32))
    assert len(store.episodes) == 1
    assert store.verify() == []


def test_nan_in_actions_is_refused_with_the_step(store, episode_factory):
    ep = episode_factory(T=8)
    ep.data["action"][5, 2] = np.nan
    with store.writer(), pytest.raises(RavlaError, match="'action' has NaN/inf at step 5"):
        store.episodes.append(ep)
    assert len(store.episodes) == 0


def test_ragged_episode_is_refused(store, episode_factory):
    ep = episode_factory(T=8)
    ep.data["state"] = ep.data["state"][:7]
    with store.writer(), pytest.raises(RavlaError, match="'state' has 7 steps but 'action' has 8"):
        store.episodes.append(ep)


def test_zarr_store_reopens_with_everything(tmp_path, episode_factory):
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="s")
    with st.writer():
        st.episodes.append(episode_factory(T=9, seed=3))
    st.update_manifest(normalization={"state": {"mean": [0.0]}})
    again = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="s")
    assert len(again.episodes) == 1 and again.episodes.meta(0).seed == 3
    assert again.manifest()["normalization"]["state"]["mean"] == [0.0]
    assert again.manifest()["layout"] == "ravla/1"


def test_torn_commit_of_episode_ends_is_not_an_episode(tmp_path, episode_factory):
    import zarr

    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="s")
    with st.writer():
        st.episodes.append(episode_factory(T=8, seed=0))
        st.episodes.append(episode_factory(T=8, seed=1))
    ends = zarr.open_array(tmp_path / "s/episodes.zarr/meta/episode_ends", mode="r+")
    ends.resize((3,))  # a writer died after growing episode_ends, before writing its entry
    again = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="s")
    assert len(again.episodes) == 2 and again.verify() == []
    with again.writer():
        assert again.episodes.append(episode_factory(T=5, seed=2)) == 2
    assert again.episodes.episode_ends.tolist() == [8, 16, 21]
