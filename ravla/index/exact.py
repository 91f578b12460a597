"""``exact``: brute-force scan, one matrix product and a top-K (appendix B's implementation)."""

from __future__ import annotations

import numpy as np
import torch

from ravla.index.base import Index, pad_results
from ravla.registry import Options as _Options


class ExactIndex(Index):
    class Options(_Options):
        pass

    def __init__(self, options: ExactIndex.Options | None = None, *, dim: int, **_: object):
        self.options = options or ExactIndex.Options()
        self.dim = dim
        self._keys = torch.zeros(0, dim)

    def add(self, keys: np.ndarray) -> None:
        k = torch.as_tensor(np.ascontiguousarray(keys, dtype=np.float32)).reshape(-1, self.dim)
        self._keys = k if len(self._keys) == 0 else torch.cat([self._keys, k])

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = torch.as_tensor(np.ascontiguousarray(queries, dtype=np.float32)).reshape(-1, self.dim)
        kk = min(k, len(self._keys))
        if kk == 0:
            return pad_results(np.zeros((len(q), 0), np.float32), np.zeros((len(q), 0), np.int64), k)
        with torch.no_grad():
            s, i = torch.topk(q @ self._keys.T, kk, dim=1)  # (B, N) → (B, kk)
        return pad_results(s.numpy(), i.numpy(), k)

    def __len__(self) -> int:
        return int(self._keys.shape[0])
