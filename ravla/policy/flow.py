"""Flow matching (sec. 2.2): A^(k) = (1 − k)·A^(0) + k·A, target F = A − A^(0), Euler steps.

Flow time k ∈ [0, 1] (0: the prior, 1: the action chunk). In training k is drawn as GR00T N1.5
draws it: k = (s − u) / s with u ~ Beta(α, β), s = 0.999, which favours the noisy end.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ravla.distributed import Shard

NOISE_S = 0.999  # GR00T N1.5's ``noise_s``


def sample_time(
    n: int, alpha: float, beta: float, generator: torch.Generator | None = None, rows: Shard | None = None
) -> Tensor:
    """(n,) flow times in [0, 1); with ``rows``, this process's rows of the global batch's draw."""
    # torch's Beta has no generator argument: draw it from two Gammas via the generator's uniforms
    u = _beta(rows.total if rows is not None else n, alpha, beta, generator)
    u = rows.take(u) if rows is not None else u
    return ((NOISE_S - u) / NOISE_S).clamp(0.0, 1.0)


def _beta(n: int, a: float, b: float, generator: torch.Generator | None) -> Tensor:
    x = torch._standard_gamma(torch.full((n,), float(a)), generator=generator)
    y = torch._standard_gamma(torch.full((n,), float(b)), generator=generator)
    return x / (x + y)


def interpolate(a0: Tensor, a1: Tensor, k: Tensor) -> Tensor:
    """a0, a1 (B, h, A), k (B,) → A^(k) (B, h, A)."""
    k = k[:, None, None]
    return (1 - k) * a0 + k * a1
