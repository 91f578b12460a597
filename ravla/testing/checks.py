"""One check per plugin group: ``check_<group>(cls, options=None)`` raises AssertionError saying what the
plugin got wrong, and returns quietly when it does what the stages need of it.

Each check first asks what the registry asks when a kind loads (``ravla.interfaces``: its base class
or protocol and its ``Options`` model), then builds the plugin with the context a stage passes and
calls it as the stage does, with the shapes docs/plugins.md gives. The checks of the model's groups
(backbone, retriever, index, grounding) then run a tiny real compose with the plugin in its spec
section (``ravla.testing.compose``: collect to evaluate on the memory store, seconds) and load the
trained policy from it; ``compose=False`` leaves that out.

``cls`` need not be installed: a class no entry point declares is added to the registry for the
duration of the check.
"""

from __future__ import annotations

import json
import threading
from typing import Any

import numpy as np

from ravla.errors import RavlaError
from ravla.interfaces import plugin_problem
from ravla.registry import SINGULAR
from ravla.testing.compose import METHODS, as_kind, tiny_compose, tiny_spec
from ravla.testing.toy import ToyEmbodiment

B = 4  # batch of the unit checks
CAMERAS = ["top", "wrist"]
IMAGE_SIZE = (16, 16)
TOKEN_DIM = 32


def _name(group: str, cls: Any) -> str:
    return f"{SINGULAR[group]} {getattr(cls, '__qualname__', repr(cls))}"


def _options(group: str, cls: Any, options: Any) -> Any:
    problem = plugin_problem(group, cls)
    assert problem is None, f"{_name(group, cls)} {problem}"
    if options is None or isinstance(options, dict):
        try:
            return cls.Options.model_validate(options or {})
        except Exception as exc:
            raise AssertionError(
                f"{_name(group, cls)}: its Options do not validate "
                f"{'without arguments' if options is None else options}; pass options= "
                f"({type(exc).__name__}: {exc})"
            ) from None
    assert isinstance(options, cls.Options), f"{_name(group, cls)}: options must be a {cls.__name__}.Options"
    return options


def _section(kind: str, options: Any) -> dict[str, Any]:
    return {"kind": kind, **options.model_dump(mode="json")}


def _build(group: str, cls: Any, options: Any, **context: Any) -> Any:
    try:
        return cls(options, **context)
    except Exception as exc:
        raise AssertionError(
            f"{_name(group, cls)} cannot be built as {cls.__name__}(options, "
            f"{', '.join(f'{k}=…' for k in context)}), as the stages build it: "
            f"{type(exc).__name__}: {exc}"
        ) from exc


def _np(x: Any) -> np.ndarray:
    import torch

    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _images(seed: int = 0, b: int = B) -> dict[str, Any]:
    import torch

    rng = np.random.default_rng(seed)
    return {c: torch.from_numpy(rng.integers(0, 256, (b, *IMAGE_SIZE, 3), dtype=np.uint8)) for c in CAMERAS}


def _tokens(seed: int = 0, b: int = B, n: int = 12, dim: int = TOKEN_DIM) -> Any:
    import torch

    from ravla.backbones.base import TokenBatch

    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(b, n, dtype=torch.bool)
    mask[1:, -3:] = False  # padding in all but the first row
    is_text = torch.zeros(n, dtype=torch.bool)
    is_text[-4:] = True
    return TokenBatch(torch.randn(b, n, dim, generator=g) * mask[..., None], mask, is_text)


def _close(a: Any, b: Any, atol: float = 1e-4) -> bool:
    a, b = _np(a), _np(b)
    return a.shape == b.shape and bool(np.allclose(a, b, atol=atol, rtol=1e-4))


def _module_round_trip(group: str, cls: Any, options: Any, module: Any, call: Any, **context: Any) -> None:
    """A fresh instance with the module's state_dict loaded (how a checkpoint rebuilds it) computes the same."""
    import torch

    name = _name(group, cls)
    assert isinstance(getattr(module, "options", None), cls.Options), (
        f"{name} does not keep its options as self.options (checkpoints record them)"
    )
    torch.manual_seed(1234)  # another initialisation than the first instance's
    again = _build(group, cls, cls.Options.model_validate(module.options.model_dump(mode="json")), **context)
    try:
        again.load_state_dict(module.state_dict())
    except Exception as exc:
        raise AssertionError(f"{name}: a fresh instance does not load its state_dict: {exc}") from exc
    module.eval()
    again.eval()
    with torch.no_grad():
        assert _close(call(module), call(again)), (
            f"{name}: a fresh instance with its state_dict loaded computes something else "
            "(state outside the state_dict?)"
        )


# -- retrievers ----------------------------------------------------------------------------------


def check_retriever(cls: Any, options: Any = None, *, compose: bool = True) -> None:
    """What fit-retriever, fit-policy and the policy call: built as ``cls(options, token_dim=E, cameras=[...])``;
    ``embed(TokenBatch (B, N, E), images {camera: uint8 (B, H, W, 3)} or None) → (B, dim)`` unit keys;
    a trainable one's ``alignment_loss(za, zb)``, a finite scalar that reaches its parameters."""
    import torch

    group = "retrievers"
    options = _options(group, cls, options)
    name = _name(group, cls)
    context = {"token_dim": TOKEN_DIM, "cameras": list(CAMERAS)}
    torch.manual_seed(0)
    r = _build(group, cls, options, **context)
    dim = getattr(r, "dim", None)
    assert isinstance(dim, int) and dim >= 1, f"{name} sets no key width: self.dim must be a positive int, got {dim!r}"
    for flag in ("trainable", "needs_images"):
        assert isinstance(getattr(r, flag), bool), f"{name}: {flag} must be a bool"
    tokens, images = _tokens(), _images()

    def embed(m: Any, t: Any = tokens, im: Any = images, rows: Any = slice(None)) -> Any:
        return m.embed(t.index(torch.arange(B)[rows]), {c: v[rows] for c, v in im.items()} if m.needs_images else None)

    r.eval()
    with torch.no_grad():
        try:
            z = embed(r)
        except Exception as exc:
            raise AssertionError(
                f"{name}.embed failed on a TokenBatch of shape {tuple(tokens.tokens.shape)}"
                f"{' and images' if r.needs_images else ''}: {type(exc).__name__}: {exc}"
            ) from exc
        assert isinstance(z, torch.Tensor) and tuple(z.shape) == (B, dim), (
            f"{name}.embed must return a tensor (B, dim) = {(B, dim)}, got {getattr(z, 'shape', type(z))}"
        )
        assert torch.isfinite(z).all(), f"{name}.embed returned NaN/inf"
        norms = z.norm(dim=-1)
        assert torch.allclose(norms, torch.ones_like(norms), atol=1e-4), (
            f"{name}.embed must return unit-norm keys (cosine search), got norms {norms.tolist()}"
        )
        assert _close(embed(r), z), f"{name}.embed is not deterministic in eval mode"
        assert _close(embed(r, rows=slice(1, 2))[0], z[1]), (
            f"{name}.embed of one sample differs from the same sample in a batch (keys are embedded in batches)"
        )
        if not r.needs_images:
            noisy = tokens.tokens + (~tokens.mask)[..., None] * 100.0
            from ravla.backbones.base import TokenBatch

            assert _close(embed(r, TokenBatch(noisy, tokens.mask, tokens.is_text)), z), (
                f"{name}.embed changes when padded tokens (mask False) change: it must ignore padding"
            )
    if r.trainable:
        params = [p for p in r.parameters() if p.requires_grad]
        assert params, f"{name} is trainable but has no parameter that requires grad"
        r.train()
        za = embed(r)
        zb = r.embed(_tokens(seed=1), _images(seed=1) if r.needs_images else None)
        try:
            loss = r.alignment_loss(za, zb)  # what fit-retriever minimises
        except Exception as exc:
            raise AssertionError(
                f"{name}.alignment_loss(za (B, dim), zb (B, dim)) failed: {type(exc).__name__}: {exc}"
            ) from exc
        assert isinstance(loss, torch.Tensor) and loss.ndim == 0 and torch.isfinite(loss), (
            f"{name}.alignment_loss must return a finite scalar tensor, got {loss!r}"
        )
        loss.backward()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in params), (
            f"{name} is trainable but its alignment_loss gives its parameters no gradient"
        )
        r.zero_grad()
    _module_round_trip(group, cls, options, r, embed, **context)
    if compose:
        with as_kind(group, cls) as kind:
            run = tiny_compose(tiny_spec(retriever=_section(kind, options)), what=name)
            for buffer in ("train", "context"):
                keys = run.store.read_buffer(buffer).keys
                assert keys.shape[1] == dim and np.allclose(np.linalg.norm(keys, axis=1), 1, atol=1e-4), (
                    f"{name}: the {buffer} buffer's keys are not unit vectors of width {dim}"
                )
            assert run.summaries["fit-retriever"]["default"]["kind"] == kind
            if r.trainable:
                assert run.summaries["fit-retriever"]["default"].get("steps"), (
                    f"{name} is trainable but fit-retriever did not train it"
                )
            _infer(run, "ra-vla", name)


# -- grounding -----------------------------------------------------------------------------------


def check_grounding(cls: Any, options: Any = None, *, compose: bool = True) -> None:
    """What the head, fit-policy and the policy call: built as ``cls(options)``; ``layer_memories``,
    ``interpolation`` / ``output`` / ``target`` (``output(target(A)) = A``), ``fit`` / ``state`` / ``load_state``."""
    import torch

    from ravla.grounding.base import Memory, SegmentMemory
    from ravla.policy.context import Context

    group = "grounding"
    options = _options(group, cls, options)
    name = _name(group, cls)
    g = _build(group, cls, options)
    k = g.k
    assert isinstance(k, int) and k >= 0, f"{name}: k (segments retrieved) must be an int ≥ 0, got {k!r}"
    assert g.default_prior in ("gaussian", "retrieved-mean"), (
        f"{name}: default_prior must be 'gaussian' or 'retrieved-mean', got {g.default_prior!r}"
    )
    for flag in ("uses_context", "needs_head", "conditions_backbone"):
        assert isinstance(getattr(g, flag), bool), f"{name}: {flag} must be a bool"
    K, T, Ls, C, h, A, n_cross = max(k, 1), 5, 7, 8, 16, 3, 4
    gen = torch.Generator().manual_seed(0)
    obs = Memory(torch.randn(B, T, C, generator=gen), torch.ones(B, T, dtype=torch.bool))
    seg_mask = torch.ones(B, K, Ls, dtype=torch.bool)
    seg_mask[-1] = False  # the last sample retrieved nothing
    seg = SegmentMemory(torch.randn(B, K, Ls, C, generator=gen) * seg_mask[..., None], seg_mask)
    if g.needs_head:
        for segs in ([seg] if g.uses_context else []) + ([None] if not g.uses_context or g.conditions_backbone else []):
            try:
                mems = g.layer_memories(obs, segs, n_cross)
            except Exception as exc:
                got = "None" if segs is None else "(B, K, Ls, C)"
                raise AssertionError(
                    f"{name}.layer_memories(obs (B, T, C), {got}, "
                    f"n_cross={n_cross}) failed: {type(exc).__name__}: {exc}"
                ) from exc
            assert isinstance(mems, list) and len(mems) == n_cross, (
                f"{name}.layer_memories must return one Memory per cross-attention layer ({n_cross}), got "
                f"{len(mems) if isinstance(mems, list) else type(mems).__name__}"
            )
            for i, m in enumerate(mems):
                assert isinstance(m, Memory), f"{name}.layer_memories[{i}] is a {type(m).__name__}, not a Memory"
                assert m.tokens.ndim == 3 and m.tokens.shape[0] == B and m.tokens.shape[2] == C, (
                    f"{name}.layer_memories[{i}].tokens must be (B, L, C) = ({B}, L, {C}), got {tuple(m.tokens.shape)}"
                )
                assert m.mask.dtype == torch.bool and tuple(m.mask.shape) == tuple(m.tokens.shape[:2]), (
                    f"{name}.layer_memories[{i}].mask must be bool (B, L), got {m.mask.dtype} {tuple(m.mask.shape)}"
                )
                assert m.mask.any(dim=1).all(), f"{name}.layer_memories[{i}] leaves a sample nothing to attend to"
    distance = torch.tensor([0.0, 0.5, 1.0, 3.0])
    w = g.interpolation(distance)
    if w is not None:
        assert tuple(w.shape) == (B,) and torch.isfinite(w).all() and (w >= 0).all() and (w < 1).all(), (
            f"{name}.interpolation(distance (B,)) must be None or weights (B,) in [0, 1), got {w}"
        )
    valid = torch.ones(B, K, dtype=torch.bool)
    valid[-1] = False
    ctx = Context(
        torch.randn(B, K, T, C, generator=gen),
        torch.randn(B, K, A, generator=gen),
        torch.randn(B, K, h, A, generator=gen),
        torch.ones(B, K, h, dtype=torch.bool),
        valid,
        distance,
    )
    actions, pi = torch.randn(B, h, A, generator=gen), torch.randn(B, h, A, generator=gen)
    out = g.output(pi, ctx)
    assert tuple(out.shape) == (B, h, A) and torch.isfinite(out).all(), (
        f"{name}.output(π (B, h, A), ctx) must be a finite (B, h, A) chunk, got {tuple(out.shape)}"
    )
    assert _close(g.output(pi, None), pi), f"{name}.output(π, None) must be π (nothing retrieved)"
    target = g.target(actions, ctx)
    assert tuple(target.shape) == (B, h, A) and torch.isfinite(target).all(), (
        f"{name}.target(A (B, h, A), ctx) must be a finite (B, h, A) chunk"
    )
    if g.needs_head:  # without a head (replay) nothing is trained to the target, nor is there a π to keep
        assert _close(g.output(target, ctx), actions, atol=1e-3), (
            f"{name}: output(target(A, ctx), ctx) must give A back (π trained to target executes A)"
        )
        assert _close(out[-1], pi[-1]), f"{name}.output must leave a sample that retrieved nothing as π"
    g.fit(torch.rand(32, generator=gen) + 0.1)
    state = g.state()
    assert isinstance(state, dict), f"{name}.state() must be a dict, got {type(state).__name__}"
    try:
        state = json.loads(json.dumps(state))
    except TypeError as exc:
        raise AssertionError(f"{name}.state() must hold plain numbers (saved with the checkpoint): {exc}") from None
    fresh = _build(group, cls, options)
    fresh.load_state(state)
    assert fresh.state() == state, f"{name}.load_state(state()) does not restore state()"
    assert _close(fresh.output(pi, ctx), g.output(pi, ctx)), (
        f"{name}: a fresh instance with load_state(state()) executes another chunk"
    )
    if compose:
        with as_kind(group, cls) as kind:
            method = {"name": "under-test", "grounding": _section(kind, options)}
            run = tiny_compose(tiny_spec(methods=[METHODS[0], method]), what=name)
            summary = run.summaries["fit-policy"].get("under-test")
            assert summary and summary.get("grounding") == kind, (
                f"{name}: fit-policy's summary has no method under-test with grounding {kind}"
            )
            _infer(run, "under-test", name)


# -- indexes -------------------------------------------------------------------------------------


def check_index(cls: Any, options: Any = None, *, compose: bool = True) -> None:
    """What fit-policy and the policy call: built as ``cls(options, dim=D)``; ``add(keys (N, D))``,
    ``search(queries (B, D), k) → scores (B, k) float32 descending, ids (B, k) int64`` (−inf / −1 pad),
    ``len``."""
    group = "indexes"
    options = _options(group, cls, options)
    name = _name(group, cls)
    D = 8
    index = _build(group, cls, options, dim=D)
    assert len(index) == 0, f"{name}: a new index must be empty, len = {len(index)}"

    def search(q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        try:
            s, i = index.search(q, k)
        except Exception as exc:
            raise AssertionError(
                f"{name}.search(queries {q.shape}, k={k}) failed: {type(exc).__name__}: {exc}"
            ) from exc
        s, i = np.asarray(s), np.asarray(i)
        assert s.shape == i.shape == (len(q), k), (
            f"{name}.search must return (B, k) = {(len(q), k)}, got {s.shape}, {i.shape}"
        )
        assert s.dtype == np.float32 and i.dtype == np.int64, (
            f"{name}.search must return float32 scores and int64 ids, got {s.dtype}, {i.dtype}"
        )
        return s, i

    rng = np.random.default_rng(0)
    keys = rng.standard_normal((30, D)).astype(np.float32)
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    s, i = search(keys[:2], 3)
    assert (i == -1).all() and np.isneginf(s).all(), f"{name}: an empty index must return ids −1 and scores −inf"
    index.add(keys[:20])
    index.add(keys[20:])
    assert len(index) == 30, f"{name}: len after adding 20 then 10 keys is {len(index)}, not 30"
    s, i = search(keys[:5], 4)
    assert (i[:, 0] == np.arange(5)).all(), (
        f"{name}: a key's own row is not its top hit (ids are row numbers in the order added): {i[:, 0].tolist()}"
    )
    assert ((i >= 0) & (i < 30)).all(), f"{name}: ids out of range: {i.tolist()}"
    assert (np.diff(s, axis=1) <= 1e-6).all(), f"{name}: scores must be in descending order"
    assert np.allclose(s, np.einsum("bd,bkd->bk", keys[:5], keys[i]), atol=1e-4), (
        f"{name}: scores must be the inner products of the query and the returned keys"
    )
    s, i = search(keys[:2], 33)
    assert (i[:, 30:] == -1).all() and np.isneginf(s[:, 30:]).all() and (i[:, :30] >= 0).all(), (
        f"{name}: asked for more than it holds, an index must pad with id −1 and score −inf"
    )
    if compose:
        with as_kind(group, cls) as kind:
            run = tiny_compose(tiny_spec(index=_section(kind, options)), what=name)
            assert run.summaries["fit-policy"]["ra-vla"].get("context_found", 0) > 0, (
                f"{name}: fit-policy found no context for its samples"
            )
            _infer(run, "ra-vla", name)


# -- backbones -----------------------------------------------------------------------------------


def check_backbone(cls: Any, options: Any = None, *, compose: bool = True) -> None:
    """What pretrain, encode and the policy call: built as ``cls(options, cameras=[...], image_size=(H, W))``;
    ``tokens(images, instructions) → TokenBatch (B, N, token_dim)``, ``features(TokenBatch) → H (B, T,
    feature_dim) with padding rows zero, mask (B, T)``."""
    import torch

    from ravla.backbones.base import TokenBatch, feature_mask

    group = "backbones"
    options = _options(group, cls, options)
    name = _name(group, cls)
    context = {"cameras": list(CAMERAS), "image_size": IMAGE_SIZE}
    torch.manual_seed(0)
    bb = _build(group, cls, options, **context)
    for attr in ("token_dim", "feature_dim"):
        v = getattr(bb, attr, None)
        assert isinstance(v, int) and v >= 1, f"{name} sets no {attr}: it must be a positive int, got {v!r}"
    bb.prepare()
    bb.eval()
    images = _images()
    instructions = ["move to the left corner", "pick the block", "open the drawer", "x"]

    def tokens(m: Any, rows: slice = slice(None)) -> Any:
        return m.tokens({c: v[rows] for c, v in images.items()}, instructions[rows])

    with torch.no_grad():
        try:
            tb = tokens(bb)
        except Exception as exc:
            raise AssertionError(
                f"{name}.tokens(images {{camera: uint8 (B, H, W, 3)}}, instructions) failed: "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        assert isinstance(tb, TokenBatch), f"{name}.tokens must return a TokenBatch, got {type(tb).__name__}"
        N = tb.tokens.shape[1]
        assert tuple(tb.tokens.shape) == (B, N, bb.token_dim), (
            f"{name}.tokens: tokens must be (B, N, token_dim), got {tuple(tb.tokens.shape)}"
        )
        assert tb.mask.dtype == torch.bool and tuple(tb.mask.shape) == (B, N), (
            f"{name}.tokens: mask must be bool (B, N)"
        )
        assert tb.is_text.dtype == torch.bool and tuple(tb.is_text.shape) == (N,), (
            f"{name}.tokens: is_text must be bool (N,)"
        )
        assert torch.isfinite(tb.tokens).all(), f"{name}.tokens returned NaN/inf"
        h, m = bb.features(tb)
        T = h.shape[1]
        assert tuple(h.shape) == (B, T, bb.feature_dim) and tuple(m.shape) == (B, T) and m.dtype == torch.bool, (
            f"{name}.features must return H (B, T, feature_dim) and a bool mask (B, T), got {tuple(h.shape)}, "
            f"{tuple(m.shape)}"
        )
        assert torch.isfinite(h).all(), f"{name}.features returned NaN/inf"
        assert torch.equal(feature_mask(h), m), (
            f"{name}.features: padding rows of H must be exactly zero and real rows not (feature_mask(H) == mask)"
        )
        assert _close(tokens(bb).tokens, tb.tokens) and _close(bb.features(tb)[0], h), (
            f"{name} is not deterministic in eval mode"
        )
        one = tokens(bb, slice(1, 2))
        assert _close(one.tokens[0], tb.tokens[1]) and _close(bb.features(one)[0][0], h[1]), (
            f"{name}: one observation alone gives other tokens or features than in a batch"
        )
    _module_round_trip(group, cls, options, bb, lambda mod: mod.features(tokens(mod))[0], **context)
    if compose:
        with as_kind(group, cls) as kind:
            run = tiny_compose(tiny_spec(backbone=_section(kind, options)), what=name)
            enc = run.summaries["encode"]["train"]
            assert enc["segments"] > 0 and enc["features"][1] == bb.feature_dim, (
                f"{name}: encode cached features of width {enc['features'][1]}, not feature_dim {bb.feature_dim}"
            )
            _infer(run, "ra-vla", name)


# -- sources -------------------------------------------------------------------------------------


def check_source(
    cls: Any,
    options: Any = None,
    *,
    embodiment: Any = None,
    tasks: list[str] | None = None,
    per_task: int = 1,
    compose: bool = True,
) -> None:
    """What collect calls: built as ``cls(options, embodiment=...)``; ``episodes(tasks, split=, per_task=,
    seed_base=)`` yields valid episodes of those tasks and that split, ``stats()`` counts them per task.
    Without ``embodiment`` the toy reacher is used, and the collect stage runs with the source."""
    from ravla.data.episode import IMAGE_PREFIX, Episode, check_episode
    from ravla.store.memory import MemoryStore

    group = "sources"
    options = _options(group, cls, options)
    name = _name(group, cls)
    toy = embodiment is None
    emb = ToyEmbodiment() if toy else embodiment
    tasks = tasks or list(emb.tasks())[:2]
    src = _build(group, cls, options, embodiment=emb)
    try:
        episodes = list(src.episodes(list(tasks), split="train", per_task=per_task, seed_base=0))
    except Exception as exc:
        raise AssertionError(
            f"{name}.episodes({tasks}, split='train', per_task={per_task}, seed_base=0) failed: "
            f"{type(exc).__name__}: {exc}"
        ) from exc
    assert episodes, f"{name} yielded no episode of {tasks}"
    spec = emb.spec()
    for n, ep in enumerate(episodes):
        where = f"{name} episode {n}"
        assert isinstance(ep, Episode), f"{where} is a {type(ep).__name__}, not a ravla.data.episode.Episode"
        try:
            check_episode(ep, where=where)
        except RavlaError as exc:
            raise AssertionError(str(exc)) from None
        assert ep.meta.split == "train", f"{where}: split '{ep.meta.split}', asked for 'train'"
        assert ep.meta.task in tasks, f"{where}: task '{ep.meta.task}' was not asked for ({tasks})"
        assert ep.data["action"].shape[1:] == (spec.action_dim,), (
            f"{where}: actions {ep.data['action'].shape[1:]} per step, the embodiment's are ({spec.action_dim},)"
        )
        assert ep.data["state"].shape[1:] == (spec.state_dim,), (
            f"{where}: states {ep.data['state'].shape[1:]} per step, the embodiment's are ({spec.state_dim},)"
        )
        for key in ep.data:
            if key.startswith(IMAGE_PREFIX):
                cam = key[len(IMAGE_PREFIX) :]
                assert cam in spec.cameras, f"{where}: camera '{cam}' is not one of the embodiment's {spec.cameras}"
    stats = src.stats()
    assert isinstance(stats, dict), f"{name}.stats() must be a dict, got {type(stats).__name__}"
    for task, counts in stats.items():
        assert (
            task in tasks
            and isinstance(counts, dict)
            and set(counts) >= {"kept", "discarded"}
            and all(isinstance(v, int) for v in counts.values())
        ), f"{name}.stats() must map each task to {{'kept': int, 'discarded': int}}, got {task!r}: {counts!r}"
    kept = sum(c["kept"] for c in stats.values())
    assert kept == len(episodes), f"{name}.stats() counts {kept} kept episodes, it yielded {len(episodes)}"
    store = MemoryStore(name="conformance")
    with store.writer():
        try:
            store.episodes.extend(episodes)
        except RavlaError as exc:
            raise AssertionError(f"{name}: its episodes do not go into one episode store: {exc}") from None
    if compose and toy:
        with as_kind(group, cls) as kind:
            run = tiny_compose(tiny_spec(source=_section(kind, options)), until="collect", what=name)
            assert run.summaries["collect"]["episodes"] > 0, f"{name}: collect stored no episode"


# -- stores --------------------------------------------------------------------------------------


def check_store(cls: Any, options: Any = None, **context: Any) -> None:
    """What every stage calls: built as ``cls(options, name=<spec name>)``; episodes appended under the
    writer lock and read back bit for bit, ``extend`` all or nothing, one writer at a time, buffers
    round-tripped with their hashes, the manifest, stage directories, ``verify()`` clean."""
    from ravla.data.episode import Episode, EpisodeMeta
    from ravla.data.scripted import rollout
    from ravla.store.base import BufferData, EpisodeStore, Store

    group = "stores"
    options = _options(group, cls, options)
    name = _name(group, cls)
    store = _build(group, cls, options, **{"name": "conformance", **context})
    assert isinstance(store, Store), f"{name} built a {type(store).__name__}, not a ravla.store.base.Store"
    eps = store.episodes
    assert isinstance(eps, EpisodeStore), f"{name}.episodes must be a ravla.store.base.EpisodeStore"
    assert len(eps) == 0, f"{name}: a new store holds {len(eps)} episodes; check_store needs an empty one"
    emb = ToyEmbodiment()
    made = []
    for n, task in enumerate(["reach-left", "reach-right", "reach-up"]):
        env = emb.make_env(task, n)
        data, _ = rollout(env, emb.expert(env))
        made.append(
            Episode(
                data,
                EpisodeMeta(task=task, instruction=env.task.instruction, source="conformance", split="train", seed=n),
            )
        )
    with store.writer():
        assert store.episodes.append(made[0]) == 0, f"{name}: the first append must return index 0"
        assert store.episodes.extend(made[1:]) == [1, 2], f"{name}: extend must return the new indices [1, 2]"
        bad = Episode({k: v.copy() for k, v in made[0].data.items()}, made[0].meta)
        bad.data["action"][1, 0] = np.nan
        try:
            store.episodes.extend([made[0], bad])
        except RavlaError:
            pass
        else:
            raise AssertionError(f"{name}: extend accepted an episode with NaN actions")
    eps = store.episodes
    assert len(eps) == 3, f"{name}: a failed extend must add nothing (all or none); {len(eps)} episodes, not 3"
    lengths = [len(e) for e in made]
    assert list(np.asarray(eps.episode_ends)) == list(np.cumsum(lengths)), (
        f"{name}: episode_ends {list(eps.episode_ends)} are not the cumulative lengths {list(np.cumsum(lengths))}"
    )
    for i, ep in enumerate(made):
        got = eps.get(i)
        assert set(got.data) == set(ep.data), f"{name}: episode {i} reads back keys {sorted(got.data)}"
        for key, a in ep.data.items():
            assert got.data[key].dtype == a.dtype and np.array_equal(got.data[key], a), (
                f"{name}: episode {i}'s '{key}' does not read back as written"
            )
        meta = eps.meta(i)
        assert (meta.task, meta.split, meta.seed) == (ep.meta.task, ep.meta.split, ep.meta.seed), (
            f"{name}: episode {i}'s meta does not read back as written"
        )
        assert meta.sha256 and eps.stored_hash(i) == meta.sha256, f"{name}: episode {i}'s stored hash does not match"
    frames = np.array([lengths[0] + 1, 0, 0])
    assert np.array_equal(eps.read("action", frames), np.concatenate([e.data["action"] for e in made])[frames]), (
        f"{name}.episodes.read must return the rows at global frame indices, in the order asked, repeats allowed"
    )
    held, failed = threading.Event(), []

    def second_writer() -> None:
        try:
            with store.writer():
                failed.append(False)
        except RavlaError:
            failed.append(True)

    with store.writer():
        held.set()
        t = threading.Thread(target=second_writer)
        t.start()
        t.join(30)
    assert failed == [True], f"{name}: a second writer got the lock while the first held it (one writer at a time)"
    with store.writer():
        store.update_manifest(conformance={"n": 1})
        n = 5
        rng = np.random.default_rng(0)
        keys = rng.standard_normal((n, 4)).astype(np.float32)
        buf = BufferData(
            keys=keys,
            features=rng.standard_normal((n, 3, 2)).astype(np.float32),
            states=rng.standard_normal((n, 3)).astype(np.float32),
            chunks=rng.standard_normal((n, 16, 3)).astype(np.float32),
            mask=np.ones((n, 16), bool),
            episode=np.arange(n, dtype=np.int64) % 3,
            t=np.arange(n, dtype=np.int64) * 4,
            task=np.array(["reach-left"] * n, dtype=object),
            attrs={"retriever": {"kind": "x"}},
        )
        store.write_buffer("train", buf)
        stage = store.stage_dir("conformance")
        (stage / "out.txt").write_text("ok")
        store.publish_stage("conformance")
    assert store.manifest().get("conformance") == {"n": 1}, f"{name}: update_manifest does not read back"
    assert store.buffers() == ["train"], f"{name}.buffers() lists {store.buffers()}, not ['train']"
    back = store.read_buffer("train")
    for field in BufferData.ARRAYS:
        assert np.array_equal(np.asarray(getattr(back, field)), np.asarray(getattr(buf, field))), (
            f"{name}: buffer field '{field}' does not read back as written"
        )
    assert back.attrs.get("retriever") == {"kind": "x"}, f"{name}: buffer attrs do not read back"
    assert store.buffer_problems("train") == [], f"{name}: a buffer just written has problems"
    assert store.buffer_digest("train") == store.buffer_digest("train")
    assert (store.stage_dir("conformance") / "out.txt").read_text() == "ok", (
        f"{name}: a published stage's file does not read back"
    )
    problems = store.verify()
    assert problems == [], f"{name}.verify() finds problems in a store just written: {problems[:3]}"


# -- embodiments ---------------------------------------------------------------------------------


def check_embodiment(
    cls: Any, options: Any = None, *, tasks: list[str] | None = None, steps: int = 3, render: bool = True
) -> None:
    """What collect, evaluate and ``ravla run`` call: built as ``cls(options)``; ``spec()``, ``tasks()``,
    ``groups()``, and for ``tasks`` (default: the first) ``make_env(task, seed)`` whose observations match the
    spec, ``expert(env).act(obs)`` an action of the spec's width, ``steps`` steps of it, ``success()``,
    ``subgoal()``, ``close()``. A slow simulator: pass few steps (``render=False`` skips the images)."""
    from ravla.embodiment import EmbodimentSpec, TaskInfo, resolve_tasks

    group = "embodiments"
    options = _options(group, cls, options)
    name = _name(group, cls)
    emb = _build(group, cls, options)
    spec = emb.spec()
    assert isinstance(spec, EmbodimentSpec), f"{name}.spec() must return a ravla.embodiment.EmbodimentSpec"
    assert spec.action_dim >= 1 and spec.state_dim >= 1, f"{name}.spec(): no action or state dimension"
    for what in ("action_names", "state_names", "cameras"):
        names = list(getattr(spec, what))
        assert len(set(names)) == len(names), f"{name}.spec().{what} repeats a name: {names}"
    assert len(spec.image_size) == 2 and all(int(s) >= 1 for s in spec.image_size), (
        f"{name}.spec().image_size must be (H, W), got {spec.image_size}"
    )
    assert spec.control_hz > 0, f"{name}.spec().control_hz must be positive"
    all_tasks = emb.tasks()
    assert isinstance(all_tasks, dict) and all_tasks, f"{name}.tasks() must be a non-empty dict of TaskInfo"
    for tid, info in all_tasks.items():
        assert isinstance(info, TaskInfo) and info.id == tid, (
            f"{name}.tasks()['{tid}'] must be a TaskInfo with id '{tid}'"
        )
        assert isinstance(info.instruction, str) and info.instruction, f"{name}: task '{tid}' has no instruction"
        assert isinstance(info.max_steps, int) and info.max_steps >= 1, f"{name}: task '{tid}' max_steps must be ≥ 1"
    groups = emb.groups()
    assert isinstance(groups, dict), f"{name}.groups() must be a dict"
    for gname, members in groups.items():
        unknown = [t for t in members if t not in all_tasks]
        assert not unknown, f"{name}: group '{gname}' names unknown task(s) {unknown}"
        assert resolve_tasks(emb, [gname], where="tasks") == list(dict.fromkeys(members))
    version = getattr(emb, "data_version", None)
    assert version is None or isinstance(version, str), f"{name}.data_version must be a string, got {version!r}"
    robots = getattr(cls, "robots", None)
    if robots is not None:
        assert isinstance(robots, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in robots.items()), (
            f"{name}.robots must map robot names to descriptions"
        )
        assert callable(getattr(cls, "robot_options", None)), f"{name} sets robots but no robot_options classmethod"

    def check_obs(obs: Any, where: str) -> None:
        assert isinstance(obs, dict) and {"images", "state", "instruction"} <= set(obs), (
            f"{name}: {where} must be a dict with images, state and instruction, got "
            f"{sorted(obs) if isinstance(obs, dict) else type(obs).__name__}"
        )
        state = np.asarray(obs["state"])
        assert state.shape == (spec.state_dim,) and np.isfinite(state).all(), (
            f"{name}: {where}'s state must be finite ({spec.state_dim},), got {state.shape}"
        )
        assert isinstance(obs["instruction"], str), f"{name}: {where}'s instruction must be a str"
        if render:
            for cam in spec.cameras:
                assert cam in obs["images"], f"{name}: {where} lacks camera '{cam}'"
                img = np.asarray(obs["images"][cam])
                assert img.dtype == np.uint8 and img.shape == (*spec.image_size, 3), (
                    f"{name}: {where}'s image '{cam}' must be uint8 {(*spec.image_size, 3)}, "
                    f"got {img.dtype} {img.shape}"
                )

    for task in tasks or list(all_tasks)[:1]:
        env = emb.make_env(task, 0, render=render)
        try:
            assert getattr(env, "task", None) == all_tasks[task], (
                f"{name}: make_env('{task}', 0).task is not its TaskInfo"
            )
            obs = env.reset()
            check_obs(obs, f"make_env('{task}', 0).reset()")
            expert = emb.expert(env)
            for s in range(steps):
                action = np.asarray(expert.act(obs))
                assert action.shape == (spec.action_dim,) and np.isfinite(action).all(), (
                    f"{name}: the expert's action must be finite ({spec.action_dim},), got {action.shape}"
                )
                obs = env.step(action.astype(np.float32))
                check_obs(obs, f"step {s + 1} of '{task}'")
                for pred in ("success", "subgoal"):
                    v = getattr(env, pred)()
                    assert isinstance(v, (bool, np.bool_)), f"{name}: env.{pred}() must return a bool, got {v!r}"
        finally:
            env.close()


# -- shared --------------------------------------------------------------------------------------


def _infer(run: Any, method: str, what: str) -> None:
    """The trained method loads from the tiny compose's store and returns a chunk for an observation."""
    from ravla.policy.load import load_policy
    from ravla.testing.compose import EMBODIMENT

    if "evaluate" in run.summaries:
        assert method in run.summaries["evaluate"], f"{what}: evaluate reports no method {method}"
    env = run.embodiment.make_env("reach-up", 100_000)
    with as_kind("embodiments", ToyEmbodiment, EMBODIMENT):
        try:
            policy = load_policy(run.store, method, device="cpu", threads=1)
            out = policy.infer(env.reset())
        except Exception as exc:
            raise AssertionError(
                f"{what}: the policy of method {method} does not load and infer: {type(exc).__name__}: {exc}"
            ) from exc
    actions = np.asarray(out["actions"])
    spec = run.embodiment.spec()
    assert actions.shape == (run.spec.head.horizon, spec.action_dim) and np.isfinite(actions).all(), (
        f"{what}: the policy of {method} returned actions {actions.shape}, not a finite "
        f"({run.spec.head.horizon}, {spec.action_dim}) chunk"
    )


# -- heads ---------------------------------------------------------------------------------------


def check_head(cls: Any, options: Any = None, *, compose: bool = True) -> None:
    """What fit-policy and the policy call: built as ``cls(options, feature_dim=D, state_dim=S,
    action_dim=A)``, an ``nn.Module`` of chunk length ``horizon``; ``loss(grounding, batch, ctx, …)``
    (a finite scalar ``loss`` that reaches the parameters, with and without context and with the
    adherence loss), ``sample(features, mask, state, ctx, grounding, …)`` → (B, h, A) from the
    generator's draws; ``state_dict`` round trip. Then a tiny compose trains a method with this head
    (``methods[i].head``) and loads its policy."""
    import torch
    from torch import nn

    from ravla.grounding.none import NoGrounding
    from ravla.grounding.pairwise import PairwiseGrounding
    from ravla.policy.context import Context
    from ravla.policy.head_base import ActionHead
    from ravla.policy.losses import Batch
    from ravla.spec import AdherenceSpec

    group = "heads"
    options = _options(group, cls, options)
    name = _name(group, cls)
    D, S, A, T, K = 8, 3, 2, 5, 2
    dims = {"feature_dim": D, "state_dim": S, "action_dim": A}
    head = _build(group, cls, options, **dims)
    assert isinstance(head, nn.Module), f"{name} must be an nn.Module (fit-policy trains and saves its parameters)"
    assert isinstance(head, ActionHead), f"{name} must subclass ravla.policy.head_base.ActionHead"
    h = head.horizon
    assert isinstance(h, int) and h >= 1, f"{name}.horizon (the chunk length h) must be an int ≥ 1, got {h!r}"
    assert (head.feature_dim, head.state_dim, head.action_dim) == (D, S, A), (
        f"{name} must keep feature_dim, state_dim, action_dim as built, got "
        f"{(head.feature_dim, head.state_dim, head.action_dim)} for {(D, S, A)}"
    )
    gen = torch.Generator().manual_seed(0)
    valid = torch.ones(B, K, dtype=torch.bool)
    valid[-1] = False  # the last sample retrieved nothing
    ctx = Context(
        torch.randn(B, K, T, D, generator=gen),
        torch.randn(B, K, S, generator=gen),
        torch.randn(B, K, h, A, generator=gen),
        torch.ones(B, K, h, dtype=torch.bool),
        valid,
        torch.rand(B, generator=gen),
    )
    rand = Context(
        *(
            torch.roll(getattr(ctx, f), 1, 0)
            for f in ("features", "states", "chunks", "chunk_mask", "valid", "distance")
        )
    )
    features = torch.randn(B, T, D, generator=gen)
    batch = Batch(
        features,
        torch.ones(B, T, dtype=torch.bool),
        torch.randn(B, S, generator=gen),
        torch.randn(B, h, A, generator=gen),
        torch.ones(B, h, dtype=torch.bool),
    )
    pairwise, none = PairwiseGrounding(PairwiseGrounding.Options(k=K)), NoGrounding()
    head.train()
    for what, call in (
        ("without context", lambda: head.loss(none, batch, None, generator=torch.Generator().manual_seed(1))),
        ("with context", lambda: head.loss(pairwise, batch, ctx, generator=torch.Generator().manual_seed(1))),
        (
            "with the adherence loss",
            lambda: head.loss(pairwise, batch, ctx, rand, AdherenceSpec(), generator=torch.Generator().manual_seed(1)),
        ),
    ):
        head.zero_grad()
        try:
            out = call()
        except Exception as exc:
            raise AssertionError(
                f"{name}.loss(grounding, batch, ctx, …) {what} failed: {type(exc).__name__}: {exc}"
            ) from exc
        assert isinstance(out, dict) and "loss" in out, f"{name}.loss must return a dict with 'loss' ({what})"
        loss = out["loss"]
        assert isinstance(loss, torch.Tensor) and loss.ndim == 0 and torch.isfinite(loss), (
            f"{name}.loss {what}: 'loss' must be a finite scalar tensor, got {loss!r}"
        )
        loss.backward()
        grads = [p.grad for p in head.parameters() if p.grad is not None]
        assert grads and any(bool(g.abs().sum() > 0) for g in grads), (
            f"{name}.loss {what}: no gradient reaches the head's parameters (fit-policy would train nothing)"
        )
    head.eval()

    def sample(m: Any, grounding: Any, c: Any, seed: int = 3) -> Any:
        with torch.no_grad():
            return m.sample(features, None, batch.state, c, grounding, generator=torch.Generator().manual_seed(seed))

    for grounding, c, what in ((none, None, "without context"), (pairwise, ctx, "with context")):
        try:
            a = sample(head, grounding, c)
        except Exception as exc:
            raise AssertionError(
                f"{name}.sample(features, mask, state, ctx, grounding, …) {what} failed: {type(exc).__name__}: {exc}"
            ) from exc
        assert isinstance(a, torch.Tensor) and tuple(a.shape) == (B, h, A) and torch.isfinite(a).all(), (
            f"{name}.sample {what} must return a finite (B, h, A) = ({B}, {h}, {A}) chunk, got "
            f"{tuple(a.shape) if isinstance(a, torch.Tensor) else type(a).__name__}"
        )
        assert torch.equal(a, sample(head, grounding, c)), (
            f"{name}.sample {what}: the same generator seed must give the same chunk (policy.reset re-seeds it)"
        )
    fresh = _build(group, cls, options, **dims)
    fresh.load_state_dict(head.state_dict())
    fresh.eval()
    assert _close(sample(fresh, pairwise, ctx), sample(head, pairwise, ctx)), (
        f"{name}: a fresh instance with load_state_dict(state_dict()) samples another chunk"
    )
    if compose:
        with as_kind(group, cls) as kind:
            method = {"name": "under-test", "grounding": {"kind": "pairwise"}, "head": _section(kind, options)}
            run = tiny_compose(tiny_spec(methods=[METHODS[0], method]), what=name)
            summary = run.summaries["fit-policy"].get("under-test")
            assert summary and summary.get("head") == kind and summary.get("steps", 0) > 0, (
                f"{name}: fit-policy did not train a method under-test with head {kind} ({summary})"
            )
            _infer(run, "under-test", name)
