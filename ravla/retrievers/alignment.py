"""The behavioural alignment loss (sec. 3.2) and the retrieval alignment accuracy (docs/evaluation.md)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


def info_nce(za: Tensor, zb: Tensor, tau: float = 0.01) -> Tensor:
    """InfoNCE over B DTW-aligned pairs (za[i], zb[i]), unit vectors (B, C) → scalar.

    Every anchor's candidates are its positive and all 2B − 2 other embeddings of the batch (the
    other segments, of this task or another); both directions are averaged, as SimCLR's NT-Xent.
    τ = 0.01 (appendix E).
    """
    z = torch.cat([za, zb], dim=0)  # (2B, C)
    sim = z @ z.T / tau  # (2B, 2B)
    n = za.shape[0]
    sim = sim.masked_fill(torch.eye(2 * n, dtype=torch.bool, device=z.device), float("-inf"))
    target = torch.cat([torch.arange(n, 2 * n), torch.arange(0, n)]).to(z.device)
    return F.cross_entropy(sim, target)


def alignment_accuracy(
    query: np.ndarray | Tensor, keys: np.ndarray | Tensor, aligned: np.ndarray, tolerance: int = 1
) -> float:
    """Share of query segments whose top-1 key is the DTW-aligned one (± ``tolerance`` segments).

    query: (n_a, C) keys of demonstration a's segments; keys: (n_b, C) of demonstration b's;
    aligned: (n_a, 2) int (seg_a, seg_b) from ``ravla.data.dtw.aligned_pairs``. One stride of
    tolerance = one segment index (docs/evaluation.md).
    """
    q = torch.as_tensor(np.asarray(query), dtype=torch.float32)
    k = torch.as_tensor(np.asarray(keys), dtype=torch.float32)
    top = (q @ k.T).argmax(dim=1).numpy()  # (n_a,)
    hit = np.abs(top[aligned[:, 0]] - aligned[:, 1]) <= tolerance
    return float(hit.mean()) if len(hit) else 0.0
