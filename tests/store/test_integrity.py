"""compose's episode check: the first decodes every episode and seals the files; later ones decode
only the episodes whose chunk files changed, and a damaged chunk is refused naming its episode."""

import json

import pytest

from ravla.errors import RavlaError
from ravla.store.integrity import SEAL, check_episodes
from ravla.store.zarr_store import ZarrStore


def store_of(tmp_path, make_episode, n=6, **options):
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path), lowdim_chunk=40, **options), name="st")
    with st.writer():
        for i in range(n):
            st.episodes.append(make_episode(T=24, seed=i, task=f"task-{i % 2}"))
    return st


def chunk_files(tmp_path, key):
    return sorted(p for p in (tmp_path / "st/episodes.zarr/data" / key / "c").rglob("*") if p.is_file())


def flip(path):
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    path.write_bytes(bytes(raw))


def test_the_first_check_decodes_everything_and_later_ones_only_what_changed(tmp_path, episode_factory):
    st = store_of(tmp_path, episode_factory)
    first = check_episodes(st)
    assert first["episodes"] == first["decoded"] == 6 and (tmp_path / "st" / SEAL).is_file()
    assert check_episodes(st)["decoded"] == 0
    with st.writer():
        st.episodes.append(episode_factory(T=24, seed=99))
    after = check_episodes(ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st"))
    # the new episode, and the one whose action/state chunk (40 rows) it now shares
    assert after["episodes"] == 7 and 1 <= after["decoded"] <= 2
    assert check_episodes(st)["decoded"] == 0


@pytest.mark.parametrize("key", ["image.agentview", "action"])
def test_a_flipped_chunk_is_refused_naming_its_episode_after_a_seal(tmp_path, key, episode_factory):
    st = store_of(tmp_path, episode_factory)
    check_episodes(st)
    files = chunk_files(tmp_path, key)
    flip(files[-1])
    with pytest.raises(RavlaError, match=r"episode \d+ \(task-\d\) (no longer matches its content hash|is unreadable)"):
        check_episodes(ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st"))


def test_a_flipped_chunk_is_refused_without_a_seal_and_a_deleted_one_too(tmp_path, episode_factory):
    st = store_of(tmp_path, episode_factory)
    flip(chunk_files(tmp_path, "image.wrist")[3])
    with pytest.raises(RavlaError, match=r"episode \d+ \(task-\d\) is unreadable|episode \d+ \(task-\d\) no longer"):
        check_episodes(st)
    assert not (tmp_path / "st" / SEAL).exists()  # nothing sealed over damage
    st2 = store_of(tmp_path / "b", episode_factory)
    check_episodes(st2)
    chunk_files(tmp_path / "b", "state")[0].unlink()
    with pytest.raises(RavlaError, match=r"episode \d+ \(task-\d\)"):
        check_episodes(st2)


def test_array_metadata_changed_beyond_its_shape_decodes_every_episode(tmp_path, episode_factory):
    st = store_of(tmp_path, episode_factory)
    check_episodes(st)
    meta = tmp_path / "st/episodes.zarr/data/action/zarr.json"
    m = json.loads(meta.read_text())
    m["attributes"] = {"note": "edited"}
    meta.write_text(json.dumps(m))
    assert check_episodes(st)["decoded"] == 6
