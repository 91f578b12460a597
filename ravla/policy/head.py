"""The action head g_ψ (sec. 2.2, 3.1; GR00T N1.5's flow-matching head): the built-in kind ``dit``
of ``ravla.heads`` (``ravla.policy.head_base``), options the spec's ``head`` section.

Tokens of the DiT's own sequence: one state token (state encoder) and h action tokens (action
encoder on the noisy chunk A^(k), plus positions). Memory of its cross-attention layers: the
current observation's features H_t, and — chosen per layer by the grounding scheme — the retrieved
segments, each encoded as [H' tokens; one s' token; h A' tokens] with type and step embeddings
("the proprioceptive state and action sequences are encoded using separate linear encoders",
sec. 3.1, footnote). Padding (text padding in H, steps past an episode's end in A', missing
segments) is masked.

Flow time embedding → AdaLN of every block. Output: the velocity F̂ (B, h, A). Inference: Euler
from A^(0) in ``denoising_steps`` steps, each step scaled by the method's ``velocity_scale``
(1.0; appendix E's footnote). The head draws ε ~ N(0, I); the grounding scheme makes A^(0) of it
and the method's ``prior`` (``Grounding.initial``: the retrieved segments' mean chunk for
``retrieved-mean``, sec. 3.3 remark, RA-VLA's default; ε for ``gaussian``), and turns the head's
chunk into the executed one (``Grounding.output``; RICL's blend) and the demonstration into the
head's training target (``Grounding.target``).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn

from ravla.backbones.base import feature_mask
from ravla.distributed import Shard
from ravla.grounding.base import Grounding, Memory, SegmentMemory
from ravla.policy import head_base
from ravla.policy.context import Context
from ravla.policy.dit import KV, DiT
from ravla.spec import AdherenceSpec, HeadSpec, PriorSpec


def timestep_embedding(k: Tensor, dim: int) -> Tensor:
    """k (B,) in [0, 1] → (B, dim) sinusoidal features of 1000·k (GR00T's 1000 time buckets)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=k.device) / half)
    a = 1000.0 * k.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(a), torch.sin(a)], dim=-1)


class DiTHead(head_base.ActionHead):
    """GR00T N1.5's flow-matching DiT head (the spec's ``head`` section)."""

    Options = HeadSpec

    def __init__(self, spec: HeadSpec | None = None, *, feature_dim: int, state_dim: int, action_dim: int, **_: object):
        super().__init__()
        spec = self.spec = self.options = spec or HeadSpec()
        self.default_steps = spec.denoising_steps
        C, h = spec.hidden, spec.horizon
        self.horizon, self.action_dim, self.state_dim, self.feature_dim = h, action_dim, state_dim, feature_dim
        self.obs_proj = nn.Sequential(nn.LayerNorm(feature_dim), nn.Linear(feature_dim, C))
        self.seg_feat = nn.Sequential(nn.LayerNorm(feature_dim), nn.Linear(feature_dim, C))
        self.seg_state = nn.Linear(state_dim, C)
        self.seg_action = nn.Linear(action_dim, C)
        self.seg_type = nn.Parameter(torch.randn(3, C) * 0.02)  # H' / s' / A' tokens
        self.seg_pos = nn.Parameter(torch.randn(1, 1, h, C) * 0.02)
        self.state_enc = nn.Sequential(nn.Linear(state_dim, C), nn.SiLU(), nn.Linear(C, C))
        self.action_enc = nn.Sequential(nn.Linear(action_dim, C), nn.SiLU(), nn.Linear(C, C))
        self.action_pos = nn.Parameter(torch.randn(1, h, C) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(C, C), nn.SiLU(), nn.Linear(C, C))
        self.dit = DiT(C, spec.heads, spec.layers, spec.dropout)
        self.decoder = nn.Linear(C, action_dim)

    # -- memory ------------------------------------------------------------------------------

    def obs_memory(self, features: Tensor, mask: Tensor | None = None) -> Memory:
        """H_t (B, T, D), mask (B, T) → Memory (B, T, C)."""
        mask = feature_mask(features) if mask is None else mask
        return Memory(self.obs_proj(features), mask)

    def segment_memory(self, ctx: Context) -> SegmentMemory:
        """Context of K segments → SegmentMemory (B, K, T + 1 + h, C)."""
        f = self.seg_feat(ctx.features) + self.seg_type[0]  # (B, K, T, C)
        s = (self.seg_state(ctx.states) + self.seg_type[1])[:, :, None]  # (B, K, 1, C)
        a = self.seg_action(ctx.chunks) + self.seg_pos + self.seg_type[2]  # (B, K, h, C)
        fmask = feature_mask(ctx.features) & ctx.valid[..., None]
        mask = torch.cat([fmask, ctx.valid[..., None], ctx.chunk_mask & ctx.valid[..., None]], dim=2)
        return SegmentMemory(torch.cat([f, s, a], dim=2), mask)

    def memory_cache(
        self, features: Tensor, mask: Tensor | None, ctx: Context | None, grounding: Grounding
    ) -> list[KV]:
        """Keys/values of every cross-attention layer, computed once per chunk."""
        obs = self.obs_memory(features, mask)
        # a scheme that prompts the backbone with the segments gives the head none of them directly
        direct = grounding.uses_context and not grounding.conditions_backbone
        seg = self.segment_memory(ctx) if ctx is not None and direct else None
        return self.dit.cache(grounding.layer_memories(obs, seg, self.dit.n_cross))

    # -- flow --------------------------------------------------------------------------------

    def velocity(self, x: Tensor, k: Tensor, state: Tensor, cache: list[KV]) -> Tensor:
        """A^(k) (B, h, A), k (B,), s_t (B, S), cached memory → F̂ (B, h, A)."""
        temb = self.time_mlp(timestep_embedding(k, self.spec.hidden))
        tokens = torch.cat([self.state_enc(state)[:, None], self.action_enc(x) + self.action_pos], dim=1)
        out = self.dit(tokens, temb, cache)
        return self.decoder(out[:, 1:])

    def forward(
        self,
        x: Tensor,
        k: Tensor,
        state: Tensor,
        features: Tensor,
        mask: Tensor | None,
        ctx: Context | None,
        grounding: Grounding,
    ) -> Tensor:
        """One velocity prediction (training): (B, h, A)."""
        return self.velocity(x, k, state, self.memory_cache(features, mask, ctx, grounding))

    def initial(
        self,
        batch: int,
        ctx: Context | None,
        grounding: Grounding,
        prior: PriorSpec | None = None,
        *,
        train: bool,
        generator: torch.Generator | None = None,
        rows: Shard | None = None,
    ) -> Tensor:
        """A^(0) (B, h, A): ``grounding.initial`` of ε ~ N(0, I) and the method's prior (None: the
        grounding's default). ε is drawn on the CPU generator (the same numbers on every device),
        whatever the prior; with ``rows``, as this process's rows of the global batch's draw (torchrun)."""
        shape = (rows.total if rows is not None else batch, self.horizon, self.action_dim)
        eps = torch.randn(shape, generator=generator)
        eps = (rows.take(eps) if rows is not None else eps).to(self.action_pos.device)
        return grounding.initial(eps, ctx, prior, train=train)

    def loss(
        self,
        grounding: Grounding,
        batch: Any,
        ctx: Context | None,
        rand_ctx: Context | None = None,
        adherence: AdherenceSpec | None = None,
        *,
        generator: torch.Generator | None = None,
        prior: PriorSpec | None = None,
        shard: Shard | None = None,
    ) -> dict[str, Tensor]:
        """The flow-matching losses of ``ravla.policy.losses.head_loss`` (L_rel, + λ·L_adhere)."""
        from ravla.policy.losses import head_loss

        return head_loss(
            self, grounding, batch, ctx, rand_ctx, adherence, generator=generator, prior=prior, shard=shard
        )

    @torch.no_grad()
    def sample(
        self,
        features: Tensor,
        mask: Tensor | None,
        state: Tensor,
        ctx: Context | None,
        grounding: Grounding,
        prior: PriorSpec | None = None,
        *,
        steps: int | None = None,
        velocity_scale: float = 1.0,
        generator: torch.Generator | None = None,
        trajectory: list[Tensor] | None = None,
    ) -> Tensor:
        """An action chunk in normalised units (B, h, A). ``trajectory`` collects A^(0), …, A^(1)."""
        B = features.shape[0]
        if not grounding.needs_head:  # replay: the retrieved chunk as it is
            return grounding.output(torch.zeros(B, self.horizon, self.action_dim, device=features.device), ctx)
        steps = steps or self.spec.denoising_steps
        cache = self.memory_cache(features, mask, ctx, grounding)  # K/V once for all steps
        x = self.initial(B, ctx, grounding, prior, train=False, generator=generator)
        if trajectory is not None:
            trajectory.append(x.clone())
        dk = 1.0 / steps
        for i in range(steps):
            k = torch.full((B,), i * dk, device=x.device)
            x = x + dk * velocity_scale * self.velocity(x, k, state, cache)
            if trajectory is not None:
                trajectory.append(x.clone())
        return grounding.output(x, ctx)  # the executed chunk (RICL: w·A'_1 + (1 − w)·π)
