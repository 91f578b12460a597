"""A store at an fsspec URL without S3's conditional overwrite (``memory://``): the same store, and the
lease's fallback (delete, then create exclusively) for taking over a lapsed lease."""

from __future__ import annotations

import json
import time
import uuid

import pytest

from ravla.errors import RavlaError
from ravla.store.zarr_store import ZarrStore


def test_a_memory_url_store_appends_verifies_and_keeps_one_writer(tmp_path, episode_factory):
    root = f"memory://ravla-{uuid.uuid4().hex[:8]}"
    st = ZarrStore(ZarrStore.Options(root=root, lease_seconds=1, staging=str(tmp_path)), name="st")
    with st.writer():
        st.episodes.extend([episode_factory(T=10, seed=i) for i in range(2)])
        with pytest.raises(RavlaError, match="another process .* is writing to this store"):
            with ZarrStore(ZarrStore.Options(root=root), name="st").writer():
                pass
    again = ZarrStore(ZarrStore.Options(root=root), name="st", create=False)
    assert again.url == f"{root}/st" and again.path is None
    assert again.episodes.episode_ends.tolist() == [10, 20] and again.verify() == []
    # a lease another writer holds refuses; one left by a writer that died, lapsed, is taken over
    lease = (again.loc / ".writer.lease").path
    for expires in (time.time() + 60, time.time() - 1):
        again.loc.fs.pipe_file(lease, json.dumps({"owner": "dead pid 1", "token": "x", "expires": expires}).encode())
        if expires > time.time():
            with pytest.raises(RavlaError, match=r"another process \(dead pid 1, lease .writer.lease\)"):
                with again.writer():
                    pass
    with again.writer():
        again.episodes.append(episode_factory(T=5, seed=9))
    assert len(ZarrStore(ZarrStore.Options(root=root), name="st").episodes) == 3
