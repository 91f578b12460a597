"""``faiss``: approximate search for large buffers (docs/scale.md) — IVF-Flat or HNSW, inner product.

IVF needs training data: it is (re)built from all keys on the first search after an ``add``;
with fewer than 39·nlist keys, nlist shrinks so each list has about 39 training points (faiss's
own minimum). ``flat`` is faiss's exact scan.

``device: cuda`` (or ``cuda:N``) moves ``flat`` and ``ivf`` onto a GPU with faiss's GPU build
(``faiss-gpu``); where it has no GPU support, sees no GPU, or the type has no GPU version (HNSW),
the index stays on the CPU with a one-line logged notice.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np
from pydantic import Field

from ravla.errors import RavlaError
from ravla.index.base import Index, pad_results
from ravla.registry import Options as _Options

log = logging.getLogger(__name__)


class FaissIndex(Index):
    class Options(_Options):
        type: Literal["ivf", "hnsw", "flat"] = "ivf"
        nlist: int = Field(
            1024, ge=1
        )  # IVF lists (nlist 1024, nprobe 8 → recall@8 ≈ 0.998 on 10^6 keys, docs/benchmarks/retrieval.md)
        nprobe: int = Field(8, ge=1)
        hnsw_m: int = Field(32, ge=2)  # HNSW32
        ef_search: int = Field(128, ge=1)
        ef_construction: int = Field(40, ge=1)  # faiss's default
        threads: int | None = None  # faiss OpenMP threads; None leaves faiss's default
        device: str = Field("cpu", pattern=r"^(cpu|cuda(:\d+)?)$")  # cuda: a GPU where faiss has one, else the CPU

    def __init__(self, options: FaissIndex.Options | None = None, *, dim: int, **_: object):
        try:
            import faiss
        except ImportError:
            raise RavlaError(
                "the faiss index needs faiss-cpu: pip install 'ravla[faiss]'", where="index.kind"
            ) from None
        self.faiss = faiss
        self.options = options or FaissIndex.Options()
        if self.options.threads:
            faiss.omp_set_num_threads(self.options.threads)
        self.dim = dim
        self._keys: list[np.ndarray] = []
        self._n = 0
        # flat and HNSW: built here; IVF: trained on the first search. Any, as faiss's GPU copies are
        # other classes than the CPU index they come from
        self._index: Any = None
        self._gpu = self._gpu_resources()  # None: search on the CPU
        if self.options.type == "hnsw":
            self._index = faiss.IndexHNSWFlat(dim, self.options.hnsw_m, faiss.METRIC_INNER_PRODUCT)
            self._index.hnsw.efConstruction = self.options.ef_construction
        elif self.options.type == "flat":
            self._index = self._place(faiss.IndexFlatIP(dim))

    def _gpu_resources(self) -> Any:
        """faiss GPU resources for ``device: cuda``, or None with a one-line notice why not."""
        if self.options.device == "cpu":
            return None
        faiss, why = self.faiss, None
        if self.options.type == "hnsw":
            why = "faiss has no GPU HNSW"
        elif not hasattr(faiss, "StandardGpuResources"):
            why = "this faiss has no GPU support (faiss-cpu; install faiss-gpu)"
        elif faiss.get_num_gpus() <= self._gpu_id():
            why = f"faiss sees {faiss.get_num_gpus()} GPU(s)"
        if why:
            log.warning("index.device: %s requested, %s; searching on the CPU", self.options.device, why)
            return None
        return faiss.StandardGpuResources()

    def _gpu_id(self) -> int:
        return int(self.options.device.split(":")[1]) if ":" in self.options.device else 0

    def _place(self, index: Any) -> Any:
        return index if self._gpu is None else self.faiss.index_cpu_to_gpu(self._gpu, self._gpu_id(), index)

    def add(self, keys: np.ndarray) -> None:
        k = np.ascontiguousarray(keys, dtype=np.float32).reshape(-1, self.dim)
        self._n += len(k)
        if self.options.type == "ivf":
            self._keys.append(k)
            self._index = None  # rebuilt (trained) on the next search
        else:
            self._index.add(k)

    def _build_ivf(self) -> None:
        faiss = self.faiss
        keys = np.concatenate(self._keys) if self._keys else np.zeros((0, self.dim), np.float32)
        self._keys = [keys]
        nlist = max(1, min(self.options.nlist, len(keys) // 39))
        quantizer = faiss.IndexFlatIP(self.dim)
        index = faiss.IndexIVFFlat(quantizer, self.dim, nlist, faiss.METRIC_INNER_PRODUCT)
        if len(keys):
            index.train(keys)
            index.add(keys)
        index.nprobe = min(self.options.nprobe, nlist)
        self._quantizer = quantizer  # keep alive beside the index
        self._index = self._place(index)

    def build(self) -> None:
        """Train/finish the index now (otherwise done lazily by the first search)."""
        if self.options.type == "ivf" and self._index is None:
            self._build_ivf()

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        self.build()
        q = np.ascontiguousarray(queries, dtype=np.float32).reshape(-1, self.dim)
        if self.options.type == "hnsw":
            self._index.hnsw.efSearch = max(self.options.ef_search, k)
        kk = min(k, self._n)
        if kk == 0:
            return pad_results(np.zeros((len(q), 0), np.float32), np.zeros((len(q), 0), np.int64), k)
        s, i = self._index.search(q, kk)
        s = np.where(i < 0, -np.inf, s).astype(np.float32)
        return pad_results(s, i, k)

    def __len__(self) -> int:
        return self._n
