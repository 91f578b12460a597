"""The spec: one pydantic model, loaded from YAML, that composes every part of an experiment.

Plugin-typed sections are ``{kind: <name>, ...options}``. Each is a field typed as a discriminated
union on ``kind`` of its group's installed kinds, built from the registry when the spec model is
first used: every kind's ``Options`` model extended with ``kind: Literal[<kind>]``. A validated
section is a ``PluginSpec`` whose ``options`` is an instance of that plugin's own ``Options``; it
dumps back to ``{kind, ...options}``, so ``Spec.model_validate(spec.resolved())`` is the same spec.
A typo is reported with its full path (``retriever.hidden_size: extra field not permitted``), an
unknown kind with the installed ones. ``spec_json_schema()`` (``ravla schema``) is the same model
as a JSON schema, for editors. Overrides from the command line, ``-o a.b=value``, are applied to
the YAML before validation; ``value`` is read as YAML.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import re
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    GetCoreSchemaHandler,
    SerializerFunctionWrapHandler,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)
from pydantic_core import PydanticCustomError, core_schema

from ravla.device import Precision, check_name
from ravla.errors import RavlaError
from ravla.registry import DATA_NEUTRAL, SINGULAR, PluginSpec, Registry, registry

log = logging.getLogger(__name__)

# Plugin sections, their groups and defaults (the embedded defaults: local zarr, CPU). None: the
# group's only installed kind, else the section is required (the core names no plugin).
PLUGIN_SECTIONS: dict[str, tuple[str, dict[str, Any] | None]] = {
    "store": ("stores", {"kind": "zarr"}),
    "embodiment": ("embodiments", None),
    "source": ("sources", {"kind": "scripted"}),
    "backbone": ("backbones", {"kind": "tiny"}),
    "retriever": ("retrievers", {"kind": "action-aware"}),
    "index": ("indexes", {"kind": "exact"}),
}


def section_default(section: str) -> dict[str, Any]:
    """A plugin section's default: its fixed kind, or the only installed kind of its group (none:
    ``{}``, which the registry refuses naming the installed kinds)."""
    group, default = PLUGIN_SECTIONS[section]
    if default is not None:
        return dict(default)
    kinds = registry().kinds(group)
    return {"kind": kinds[0]} if len(kinds) == 1 else {}


# The section models of each group: (the registry they were built from, kind -> model), and the
# plugin Options model each section model extends.
_SECTION_MODELS: dict[str, tuple[Registry, int, dict[str, type[BaseModel]]]] = {}
_OPTIONS_OF: dict[type[BaseModel], type[BaseModel]] = {}


def section_models(group: str) -> dict[str, type[BaseModel]]:
    """Per installed kind of ``group`` that loads, its ``Options`` model extended with ``kind:
    Literal[<kind>]``: the members of the group's discriminated union."""
    reg = registry()
    cached = _SECTION_MODELS.get(group)
    if cached is not None and cached[0] is reg and cached[1] == reg.generation:
        return cached[2]
    models: dict[str, type[BaseModel]] = {}
    for info in reg.info(group):
        if info.plugin is None:
            continue  # failed to load: refused by name in _kind_problem
        options: type[BaseModel] = info.plugin.Options
        if "kind" in options.model_fields:
            log.warning(
                "%s kind '%s' (%s): its Options define 'kind', which names the kind in a spec; left out of the spec",
                group,
                info.kind,
                info.distribution,
            )
            continue
        doc = " ".join((options.__doc__ or info.plugin.__doc__ or "").strip().split("\n\n")[0].split())
        words = re.split(r"[^A-Za-z0-9]+", info.kind)
        name = SINGULAR[group].title() + "".join(w[:1].upper() + w[1:] for w in words)  # RetrieverActionAware
        while any(m.__name__ == name for m in models.values()):
            name += "_"
        namespace = {
            "__module__": __name__,
            "__qualname__": name,
            "__doc__": f"{SINGULAR[group]} '{info.kind}' ({info.distribution})" + (f": {doc}" if doc else ""),
            "__annotations__": {"kind": Literal[info.kind]},
        }
        meta: Any = type(options)  # pydantic's model metaclass
        model = meta(name, (options,), namespace)
        _OPTIONS_OF[model] = options
        models[info.kind] = model
    _SECTION_MODELS[group] = (reg, reg.generation, models)
    return models


def _kind_problem(group: str, value: Any) -> tuple[str, str] | None:
    """Why ``value`` is not a section of an installed kind of ``group``: (the field, if any, and
    the message), the same as ``Registry.options`` says it; None when its kind is there."""
    reg = registry()
    if not isinstance(value, dict):
        return "", f"expected a mapping with 'kind', got {type(value).__name__}"
    if "kind" not in value:
        return "", f"missing 'kind'; installed: {', '.join(reg.kinds(group)) or 'none'}"
    kind = value["kind"]
    if not isinstance(kind, str):
        return "kind", f"'kind' must be a string, got {kind!r}"
    if kind in section_models(group):
        return None
    try:
        reg.get(group, kind)
    except RavlaError as exc:  # unknown, or failed to load
        return "kind", str(exc).removeprefix(f"{exc.where}: ")
    return "kind", f"{group} kind '{kind}' defines an option 'kind' and cannot be used in a spec"


class PluginField:
    """``Annotated[PluginSpec, PluginField(group)]``: a plugin section of ``group``, validated by the
    discriminated union of ``section_models(group)`` (the JSON schema is that union's), held as a
    ``PluginSpec`` of the plugin's own Options, dumped as ``{kind, ...options}``. An already
    validated ``PluginSpec`` is taken as it is."""

    def __init__(self, group: str) -> None:
        self.group = group

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        choices = {kind: handler.generate_schema(model) for kind, model in section_models(self.group).items()}
        inner = core_schema.tagged_union_schema(choices, discriminator="kind") if choices else core_schema.any_schema()
        return core_schema.no_info_wrap_validator_function(
            self._validate, inner, serialization=core_schema.plain_serializer_function_ser_schema(lambda p: p.dump())
        )

    def _validate(self, value: Any, handler: core_schema.ValidatorFunctionWrapHandler) -> PluginSpec[BaseModel]:
        if isinstance(value, PluginSpec):
            return value
        problem = _kind_problem(self.group, value)
        if problem is not None:
            raise PydanticCustomError("plugin_kind", "{message}", {"message": problem[1], "field": problem[0]})
        section = handler(value)
        options = _OPTIONS_OF[type(section)]
        return PluginSpec(section.kind, options.model_validate({k: v for k, v in section if k != "kind"}))


Store = Annotated[PluginSpec[BaseModel], PluginField("stores")]
Embodiment = Annotated[PluginSpec[BaseModel], PluginField("embodiments")]
Source = Annotated[PluginSpec[BaseModel], PluginField("sources")]
Backbone = Annotated[PluginSpec[BaseModel], PluginField("backbones")]
Retriever = Annotated[PluginSpec[BaseModel], PluginField("retrievers")]
Index = Annotated[PluginSpec[BaseModel], PluginField("indexes")]
Grounding = Annotated[PluginSpec[BaseModel], PluginField("grounding")]
Head = Annotated[PluginSpec[BaseModel], PluginField("heads")]


def _default(section: str) -> Any:
    """The field of a plugin section: its default is found when the spec is validated (the only
    installed embodiment), and shown in the JSON schema where it is fixed."""
    fixed = PLUGIN_SECTIONS[section][1]
    return Field(
        default_factory=lambda: section_default(section),
        json_schema_extra={"default": fixed} if fixed is not None else None,
    )


def values_hash(values: dict[str, Any]) -> str:
    """sha256 of sections' values as ``Spec.section_values`` gives them (what ``section_hash`` is)."""
    return hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()


def left_out(dump: dict[str, Any], **defaults: Any) -> dict[str, Any]:
    """``dump`` without the keys that hold the given default: options added after specs were
    written stay out of the resolved spec at their defaults, so those specs keep their hashes."""
    for key, default in defaults.items():
        if key in dump and dump[key] == default:
            dump.pop(key)
    return dump


class Section(BaseModel):
    # defer_build: the plugin unions are built from the registry when the spec is first used, not
    # when this module is imported (which would load every plugin)
    model_config = ConfigDict(extra="forbid", validate_default=True, defer_build=True)


class TasksSpec(Section):
    train: list[str] = Field(default_factory=list)  # task ids or task-group names of the embodiment
    held_out: list[str] = Field(default_factory=list)  # never enter pretrain / fit-retriever / fit-policy
    # training tasks also evaluated in distribution, each with context demonstrations of its own
    # (split context, never trained on); reported as the group "in-distribution", outside the average
    in_distribution: list[str] = Field(default_factory=list)


class ContextSpec(Section):
    demos_per_task: int = Field(3, ge=1)  # buffer size N per held-out task; 3 for LIBERO (sec. 4.1), 4 for UR5e


class CollectSpec(Section):
    # processes that roll out demonstrations, one task at a time each; the episodes are the same as
    # with 1 (per-task seeds, appended in task order), so this is not part of the stage's hash
    workers: int = Field(1, ge=1)
    backend: Literal["local", "ray"] = "local"  # local processes, or Ray actors (ravla.pool; the ray extra)
    address: str | None = None  # Ray: "auto", "ray://host:port", or None for a local Ray started for the run


class SegmentsSpec(Section):
    horizon: int = Field(16, ge=1)  # action horizon h (sec. 4.1)
    stride: int = Field(4, ge=1)  # slicing stride s (appendix E)


class AdherenceSpec(Section):
    weight: float = Field(0.1, ge=0)  # lambda (appendix E)
    margin: float = Field(0.01, ge=0)  # m (appendix E)
    # where the hinge max(0, m − (L_irrel − L_rel)) is taken (sec. 3.3's formula reads either way):
    # batch — once, on the batch means of L_rel and L_irrel (ravla's reading so far); sample — per
    # sample on its own L_rel_i, L_irrel_i, then averaged over the samples. Left out of the dump at
    # "batch", so specs written before it keep their hashes
    hinge: Literal["batch", "sample"] = "batch"

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        return left_out(handler(self), hinge="batch")


class PriorSpec(Section):
    """A^(0), where flow matching starts (sec. 3.3, remark)."""

    # retrieved-mean: the mean chunk of the retrieved segments (RA-VLA); gaussian: N(0, I) (the baselines)
    kind: Literal["retrieved-mean", "gaussian"] = "gaussian"
    # std of noise added to the retrieved mean in training; 0 as the paper ("initialise A^(0) with the mean")
    noise: float = Field(0.0, ge=0)


BUILTIN_HEAD = "dit"  # the kind of ravla.heads the top-level `head` section configures (ravla.policy.head)

# sampling-only options of a method: changing them re-evaluates it but does not re-fit it
SAMPLING_OPTIONS = ("velocity_scale",)


class MethodSpec(Section):
    name: str
    grounding: Grounding
    adherence: AdherenceSpec | None = None  # the contextual adherence loss; None trains with L_rel only
    retriever: Retriever | None = None  # overrides the spec's retriever for this method (table 1's rows)
    # None: the grounding's default — retrieved-mean for pairwise (RA-VLA), N(0, I) for every baseline
    prior: PriorSpec | None = None
    # Euler step scale at inference (appendix E footnote: "reducing the update magnitude"); 1.0 as the main tables
    velocity_scale: float = Field(1.0, gt=0)
    # the method's action head, a kind of ravla.heads; None (the default, left out of the resolved
    # spec): the built-in DiT of the spec's top-level `head` section, started from the pretrained head
    head: Head | None = None

    @model_validator(mode="after")
    def _default_prior(self) -> MethodSpec:
        if self.prior is None:  # the grounding scheme's default (Grounding.prior_spec)
            self.prior = registry().get("grounding", self.grounding.kind).prior_spec()
        return self

    @property
    def resolved_prior(self) -> PriorSpec:
        """``prior``, never None once validated (``_default_prior`` fills in the grounding's default)."""
        assert self.prior is not None, "a validated MethodSpec has its prior"
        return self.prior

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # a method without a head of its own dumps as before heads were a group (same hashes)
        return left_out(handler(self), head=None)

    def fit_dump(self) -> dict[str, Any]:
        """What the method's head is trained from: everything but its name and the sampling options."""
        d = self.model_dump(mode="json")
        for key in ("name", *SAMPLING_OPTIONS):
            d.pop(key, None)
        return d


class HeadSpec(Section):
    layers: int = Field(16, ge=2)  # DiT blocks, alternating self- / cross-attention (GR00T N1.5)
    hidden: int = Field(256, ge=8)
    heads: int = Field(8, ge=1)
    horizon: int = Field(16, ge=1)  # action horizon (sec. 4.1)
    denoising_steps: int = Field(4, ge=1)  # Euler steps at inference (sec. 4.1)
    beta_alpha: float = 1.5  # flow time ~ Beta(alpha, beta), as GR00T N1.5
    beta_beta: float = 1.0
    dropout: float = Field(0.0, ge=0, lt=1)

    @model_validator(mode="before")
    @classmethod
    def _moved(cls, data: Any) -> Any:
        if isinstance(data, dict):
            moved = [k for k in ("prior", "prior_noise") if k in data]
            if moved:
                raise ValueError(
                    f"head.{moved[0]} is now a per-method option: write methods[i].prior: "
                    "{kind: retrieved-mean | gaussian, noise: 0.0} (the default: retrieved-mean "
                    "without noise for pairwise grounding, gaussian for every other method)"
                )
        return data


class TrainSpec(Section):
    steps: int = Field(1000, ge=0)
    batch_size: int = Field(64, ge=1)
    lr: float = Field(3e-4, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    threads: int = Field(2, ge=1)  # torch intra-op threads
    grad_clip: float = Field(1.0, gt=0)  # max gradient norm (GR00T N1.5's fine-tuning default)
    # steps between resume checkpoints (model, optimizer, RNG states; ravla.train.resume); None: none.
    # Not part of any hash: a resumed run ends with the bytes of an uninterrupted one
    checkpoint_every: int | None = Field(None, ge=1)
    # learning rate over the steps: constant `lr`, or a half cosine from `lr` at the first step to 0
    # at the last (Diffusion Policy's decay, without its warm-up); a function of the step alone, so
    # a resumed run follows the same curve
    schedule: Literal["constant", "cosine"] = "constant"
    # exponential moving average of the trained weights with this decay (Diffusion Policy's 0.9999 at
    # its step counts), warmed up as min(ema, (1 + t) / (10 + t)); the stage keeps the averaged
    # weights. None: the last step's weights
    ema: float | None = Field(None, gt=0, lt=1)
    # options added after specs were written, with their defaults: left out of the dump at those,
    # so every spec written before them keeps its hashes (a subclass adds its own)
    LEFT_OUT: ClassVar[dict[str, Any]] = {"schedule": "constant", "ema": None}

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        return left_out(handler(self), **type(self).LEFT_OUT)


# Each training stage's own defaults are its section's: a spec that gives only some fields of a
# section (e.g. `fit_policy: {checkpoint_every: 100}`) keeps the stage's steps / lr for the rest.
class PretrainSpec(TrainSpec):
    steps: int = Field(2000, ge=0)
    # training samples every `stride`-th frame of the train episodes; None: the segments' stride
    # (segment starts, as fit-policy). 1 trains on every frame: the same demonstrations, 4x the
    # distinct images for the backbone (the CPU-sized one overfits the segment starts)
    stride: int | None = Field(None, ge=1)
    # random shift of the training images by up to this many pixels (edge-padded, cropped back;
    # DrQ / Diffusion Policy style); 0: none. Training only: features are computed unshifted
    shift: int = Field(0, ge=0)
    # a frozen backbone's cached views per training sample: view 0 the images as rendered, each
    # further one shifted by up to `shift` pixels (one seeded draw), a view drawn per sample and
    # step; 1: no augmentation (a backbone trained in pretrain takes a fresh shift every step instead)
    views: int = Field(1, ge=1)
    LEFT_OUT: ClassVar[dict[str, Any]] = {**TrainSpec.LEFT_OUT, "stride": None, "shift": 0, "views": 1}


class FitRetrieverSpec(TrainSpec):
    steps: int = Field(1000, ge=0)
    batch_size: int = Field(256, ge=1)
    lr: float = Field(1e-4, gt=0)


class FitPolicySpec(TrainSpec):
    steps: int = Field(2000, ge=0)
    lr: float = Field(1e-4, gt=0)
    # training samples: segment starts of the train buffer (every stride-th frame), or every frame of
    # the train episodes, each with its own features and retrieved context (encoded in fit-policy)
    samples: Literal["segment-starts", "every-frame"] = "segment-starts"
    log_every: int = Field(10, ge=1)  # steps averaged into one point of the loss / adherence curves


KEEP_ROLLOUTS = 3  # evaluate.keep_rollouts' default (left out of the resolved spec at it)


class EvaluateSpec(Section):
    trials_per_task: int = Field(50, ge=1)  # 50 on LIBERO, 12 on the UR5e (sec. 4.1)
    replan_every: int = Field(8, ge=1)  # actions of each 16-step chunk executed before re-planning
    workers: int = Field(1, ge=1)  # rollout processes; 1 runs in-process
    backend: Literal["local", "ray"] = "local"  # local processes, or Ray actors (ravla.pool; the ray extra)
    address: str | None = None  # Ray: "auto", "ray://host:port", or None for a local Ray started for the run
    sctx_samples: int = Field(1000, ge=1)  # S_ctx averaged over this many samples (table 3)
    videos: bool = True
    max_steps: int | None = Field(None, ge=1)  # overrides every task's step budget (None: the task's own)
    video_stride: int = Field(2, ge=1)  # record every n-th control step for the rollout videos
    # rollouts kept for `ravla report view` per task and method (frames and per-chunk retrievals): the
    # first n seeds, the same for every method; 0: none (docs/evaluation.md gives the bytes per rollout)
    keep_rollouts: int = Field(KEEP_ROLLOUTS, ge=0)
    alignment_tolerance: int = Field(1, ge=0)  # retrieval alignment counts a hit within ± this many strides (§9)
    # a held-out task with fewer than context.demos_per_task demonstrations (e.g. its scripted expert
    # failed every attempt): "error" stops the stage, "skip" leaves the task out and the report says so
    short_context: Literal["error", "skip"] = "error"
    expert_reference: bool = False  # add an "expert" row: the scripted expert on the same seeds (upper bound)
    # add a "random" row: uniformly random actions in the embodiment's action space, seeded per trial (chance)
    random_reference: bool = False
    latency_ks: list[int] = Field(default_factory=lambda: [1, 2, 4, 8])  # K of the latency-vs-K curve (figure 6)
    latency_runs: int = Field(20, ge=0)  # chunks timed per K (0: no curve; the rollouts' latency is still kept)
    threads: int = Field(1, ge=1)  # torch threads per rollout process: batch-1 inference beside the renderer
    # gains nothing from more, and oversubscribed cores made chunks ~10x slower here (docs/evaluation.md)
    # the buffer size N of the rollouts: the first n context demonstrations of each task in the
    # buffer (table 4's N sweep without re-fitting anything); None: all context.demos_per_task
    context_demos: int | None = Field(None, ge=1)
    # evaluate only these methods (by name; the expert reference row too when it is on); None: all
    methods: list[str] | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # left out at their defaults, so every spec written before them keeps its hashes
        return left_out(
            handler(self), context_demos=None, methods=None, random_reference=False, keep_rollouts=KEEP_ROLLOUTS
        )


class Spec(Section):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    seed: int = 0
    # where every stage computes: auto (CUDA when present, else CPU) | cpu | cuda | cuda:N | mps;
    # not part of any stage's hash (the numbers are the same model's), `-o device=cpu` overrides
    device: str = "auto"
    # autocast dtype of the forward passes (weights stay fp32); part of the training stages' hashes
    # when not fp32, since it changes what they learn
    precision: Precision = "fp32"
    store: Store = _default("store")
    embodiment: Embodiment = _default("embodiment")
    tasks: TasksSpec = Field(default_factory=TasksSpec)
    source: Source = _default("source")
    collect: CollectSpec = Field(default_factory=CollectSpec)
    context: ContextSpec = Field(default_factory=ContextSpec)
    segments: SegmentsSpec = Field(default_factory=SegmentsSpec)
    backbone: Backbone = _default("backbone")
    retriever: Retriever = _default("retriever")
    index: Index = _default("index")
    methods: list[MethodSpec] = Field(default_factory=list)
    head: HeadSpec = Field(default_factory=HeadSpec)
    pretrain: PretrainSpec = Field(default_factory=PretrainSpec)
    fit_retriever: FitRetrieverSpec = Field(default_factory=FitRetrieverSpec)
    fit_policy: FitPolicySpec = Field(default_factory=FitPolicySpec)
    evaluate: EvaluateSpec = Field(default_factory=EvaluateSpec)

    @field_validator("device")
    @classmethod
    def _device(cls, v: str) -> str:
        return check_name(v)

    @model_validator(mode="after")
    def _consistent(self) -> Spec:
        if self.head.horizon != self.segments.horizon:
            raise ValueError(
                f"head.horizon ({self.head.horizon}) must equal segments.horizon ({self.segments.horizon})"
            )
        names = [m.name for m in self.methods]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"methods: duplicate name(s) {', '.join(sorted(dup))}")
        for ref, on in (("expert", self.evaluate.expert_reference), ("random", self.evaluate.random_reference)):
            if on and ref in names:
                raise ValueError(f"methods: '{ref}' is the name of evaluate's {ref} reference row; rename the method")
        unknown = [n for n in self.evaluate.methods or [] if n not in names]
        if unknown:
            raise ValueError(
                f"evaluate.methods: unknown method(s) {', '.join(unknown)}; methods: {', '.join(names) or 'none'}"
            )
        n_ctx = self.evaluate.context_demos
        if n_ctx is not None and n_ctx > self.context.demos_per_task:
            raise ValueError(
                f"evaluate.context_demos ({n_ctx}) exceeds context.demos_per_task ({self.context.demos_per_task}),"
                " the demonstrations the buffer holds"
            )
        for m in self.methods:
            if m.head is not None and m.head.kind == BUILTIN_HEAD and m.head.options == self.head:
                m.head = None  # the spec's own head, spelled out: the same method as without it
            horizon = getattr(m.head.options, "horizon", self.head.horizon) if m.head is not None else self.head.horizon
            if horizon != self.segments.horizon:
                raise ValueError(
                    f"methods.{m.name}.head.horizon ({horizon}) must equal segments.horizon ({self.segments.horizon})"
                )
        both = set(self.tasks.train) & set(self.tasks.held_out)
        if both:
            raise ValueError(f"tasks: {', '.join(sorted(both))} both in train and held_out")
        for i, m in enumerate(self.methods):
            _warn_unattended_segments(i, m, self.head)
        return self

    def resolved(self) -> dict[str, Any]:
        """The spec with every default filled in, as plain data."""
        return self.model_dump(mode="json")

    def section_values(self, *sections: str) -> dict[str, Any]:
        """The named sections (dotted paths allowed) as they are hashed: what a stage's outputs
        depend on (a stage's manifest keeps them, to say which field changed)."""
        full = self.resolved()
        for name in TRAIN_SECTIONS:  # how often a stage checkpoints does not change what it makes
            for key in UNHASHED_TRAIN_FIELDS:
                full[name].pop(key, None)
        _neutral_at_defaults(self, full)
        return {s: _get(full, s.split(".")) for s in sorted(sections)}

    def section_hash(self, *sections: str) -> str:
        """sha256 of the named sections (dotted paths allowed), the input of a stage's manifest."""
        return values_hash(self.section_values(*sections))

    def method(self, name: str) -> MethodSpec:
        for m in self.methods:
            if m.name == name:
                return m
        raise RavlaError(f"unknown method '{name}'; methods: {', '.join(m.name for m in self.methods)}")


_WARNED: set[tuple[str, int, int]] = set()


def _warn_unattended_segments(i: int, method: MethodSpec, head: HeadSpec) -> None:
    """Pairwise grounding gives each cross-attention layer one segment (ravla.grounding.pairwise):
    with K above the DiT's cross layers (blocks 0, 2, …: ⌈layers / 2⌉), only that many of the most
    relevant segments reach attention; the rest enter the informed prior only. The paper's head
    (16 blocks, 8 cross) has a layer for each of its K ≤ 8 ("leveraging the full retrieved
    context", sec. 3.1). A warning, not a refusal: the behaviour is defined and runs made with it
    stay readable. Said once per method, K and layer count in a process."""
    k = getattr(method.grounding.options, "k", None)
    own = method.head
    layers = head.layers if own is None else getattr(own.options, "layers", None) if own.kind == BUILTIN_HEAD else None
    if method.grounding.kind != "pairwise" or k is None or layers is None:
        return
    n_cross = (layers + 1) // 2
    key = (method.name, k, n_cross)
    if k > n_cross and key not in _WARNED:
        _WARNED.add(key)
        where = f"methods[{i}].head.layers" if own is not None else "head.layers"
        log.warning(
            "methods[%d].grounding.k (%d) exceeds the %d cross-attention layers of %s (%d): only the %d most "
            "relevant segments reach attention, the rest only the informed prior; use %s ≥ %d",
            i,
            k,
            n_cross,
            where,
            layers,
            n_cross,
            where,
            2 * k,
        )


TRAIN_SECTIONS = ("pretrain", "fit_retriever", "fit_policy")
UNHASHED_TRAIN_FIELDS = ("checkpoint_every",)


def hashed_dump(section: PluginSpec) -> dict[str, Any]:
    """A plugin section as plain data for a hash: its data-neutral options at their defaults."""
    dumped = section.dump()
    _neutral_at_defaults(section, dumped)
    return dumped


def _neutral_at_defaults(model: Any, dumped: Any) -> None:
    """In ``dumped`` (``model`` as plain data), every data-neutral option at its default, in every
    section and plugin section, however deep (the hash stays what it was before the option was set)."""
    if isinstance(model, PluginSpec):
        model = model.options
    if isinstance(model, BaseModel) and isinstance(dumped, dict):
        for name, info in type(model).model_fields.items():
            key = info.alias or name
            if key not in dumped:
                continue
            extra = info.json_schema_extra
            if isinstance(extra, dict) and extra.get(DATA_NEUTRAL):
                default = info.get_default(call_default_factory=True)
                dumped[key] = TypeAdapter(info.annotation or Any).dump_python(default, mode="json")
            else:
                _neutral_at_defaults(getattr(model, name, None), dumped[key])
    elif isinstance(model, list | tuple) and isinstance(dumped, list):
        for m, d in zip(model, dumped, strict=False):
            _neutral_at_defaults(m, d)


def _get(d: Any, path: list[str]) -> Any:
    for p in path:
        d = d[int(p)] if isinstance(d, list) else d.get(p)
    return d


def apply_override(raw: dict[str, Any], override: str) -> None:
    """Apply ``a.b.c=value`` to raw YAML data; list items by index or by ``name``."""
    if "=" not in override:
        raise RavlaError(f"override '{override}' is not of the form path=value", where="-o")
    path, _, text = override.partition("=")
    keys = [k for k in path.strip().split(".") if k]
    if not keys:
        raise RavlaError(f"override '{override}' has an empty path", where="-o")
    try:
        value = _yaml(text, f"-o {path.strip()}")
    except yaml.YAMLError:
        value = text
    if keys[0] == "grounding" and "grounding" not in raw:
        # `-o grounding.k=4`: every method whose grounding has that option
        hit = False
        for m in raw.get("methods") or []:
            g = m.get("grounding") if isinstance(m, dict) else None
            if isinstance(g, dict) and _accepts("grounding", g, keys[1]):
                _set(g, keys[1:], value, override)
                hit = True
        if not hit:
            raise RavlaError(f"no method's grounding has option '{keys[1]}'", where=f"-o {override}")
        return
    if keys[0] in PLUGIN_SECTIONS and keys[0] not in raw and len(keys) > 1:
        raw[keys[0]] = section_default(keys[0])  # `-o store.root=x` extends the default
    _set(raw, keys, value, override)


def _accepts(group: str, section: dict[str, Any], key: str) -> bool:
    try:
        plugin = registry().get(group, section.get("kind", ""))
    except RavlaError:
        return False
    return key in plugin.Options.model_fields


def _set(node: Any, keys: list[str], value: Any, override: str) -> None:
    for i, k in enumerate(keys):
        last = i == len(keys) - 1
        if isinstance(node, list):
            idx = next((j for j, m in enumerate(node) if isinstance(m, dict) and m.get("name") == k), None)
            if idx is None:
                try:
                    idx = int(k)
                    node[idx]
                except (ValueError, IndexError):
                    raise RavlaError(f"no list item '{k}'", where=f"-o {override}") from None
            if last:
                node[idx] = value
            else:
                node = node[idx]
        elif isinstance(node, dict):
            if last:
                node[k] = value
            else:
                node = node.setdefault(k, {})
        else:
            raise RavlaError(f"'{'.'.join(keys[:i])}' is not a mapping", where=f"-o {override}")


_built_for: tuple[Registry, int] | None = None  # the registry (and its generation) the unions were built from


def _current_models() -> None:
    """Build (or, after ``reset_registry()`` or a kind added in-process, rebuild) the spec models
    from the current registry."""
    global _built_for
    reg = registry()
    if _built_for is None or _built_for[0] is not reg or _built_for[1] != reg.generation:
        MethodSpec.model_rebuild(force=True)
        Spec.model_rebuild(force=True)
        _built_for = (reg, reg.generation)


def _error(exc: ValidationError, raw: Any) -> tuple[str, str]:
    """The path (``methods[1].grounding.k``) and one-line message of a validation's first error.
    The discriminated unions put the kind in the location (``retriever.action-aware.hidden``); it
    is left out, found as the ``kind`` of the data at that point."""
    err = exc.errors()[0]
    path, node, prev = "", raw, None
    for part in err["loc"]:
        if isinstance(part, int):
            path += f"[{part}]"
            node = node[part] if isinstance(node, list) and -len(node) <= part < len(node) else None
        elif isinstance(node, dict) and part not in node and node.get("kind") == part:
            pass  # the union's tag
        elif (
            node is None
            and prev is not None
            and prev in _PLUGIN_FIELDS
            and part in registry().kinds(_PLUGIN_FIELDS[prev])
        ):
            pass  # the tag of a section filled in by its default
        else:
            path += f".{part}" if path else str(part)
            node = node.get(part) if isinstance(node, dict) else None
        prev = part
    ctx = err.get("ctx") or {}
    if err["type"] == "plugin_kind" and ctx.get("field"):
        path += f".{ctx['field']}" if path else ctx["field"]
    msg = "extra field not permitted" if err["type"] == "extra_forbidden" else err["msg"]
    return path, msg


# field name -> group of every plugin-typed field (the spec's sections and a method's)
_PLUGIN_FIELDS = {**{s: g for s, (g, _) in PLUGIN_SECTIONS.items()}, "grounding": "grounding"}


def spec_from_dict(raw: Any, *, source: str = "spec") -> Spec:
    """Validate raw data (already overridden) into a Spec; errors name ``source`` and the field."""
    if not isinstance(raw, dict):
        raise RavlaError(f"a spec must be a mapping, got {type(raw).__name__}", where=source)
    unknown = set(raw) - set(Spec.model_fields)
    if unknown:
        raise RavlaError(
            f"unknown top-level key '{sorted(unknown)[0]}'; keys: {', '.join(Spec.model_fields)}", where=source
        )
    _check_depth(raw, source)  # before deepcopy and pydantic, which recurse
    _current_models()
    raw = copy.deepcopy(raw)
    try:
        return Spec.model_validate(raw)
    except ValidationError as exc:
        loc, msg = _error(exc, raw)
        raise RavlaError(msg, where=f"{source}: {loc}" if loc else source) from None


def spec_json_schema() -> dict[str, Any]:
    """The spec as a JSON schema (draft 2020-12) with every installed plugin's options, each plugin
    section a ``oneOf`` discriminated on ``kind``: what ``ravla schema`` prints, for editors."""
    _current_models()
    schema = Spec.model_json_schema()
    for group in SINGULAR:  # `kind` first in each plugin's options, as a spec writes it
        for model in section_models(group).values():
            d = schema["$defs"].get(model.__name__)
            if d is not None and "kind" in d.get("properties", {}):
                d["properties"] = {"kind": d["properties"].pop("kind"), **d["properties"]}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "ravla spec",
        "description": "An experiment: ravla validate SPEC, ravla compose SPEC (docs/spec.md).",
        **{k: v for k, v in schema.items() if k not in ("title", "description")},
    }


MAX_DEPTH = 64  # a spec is a few levels of mappings and lists; past this it is refused before parsing or validating


def _yaml(text: str, where: str) -> Any:
    """``yaml.safe_load(text)``, nesting checked first on the event stream (which the parser produces
    without recursing): a document nested thousands deep would exhaust Python's recursion in the
    composer, then in deepcopy and pydantic."""
    depth = 0
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.MappingStartEvent | yaml.SequenceStartEvent):
            depth += 1
            if depth > MAX_DEPTH:
                mark = event.start_mark
                raise RavlaError(
                    f"nested more than {MAX_DEPTH} levels deep; a spec is a few levels of mappings and lists",
                    where=f"{where}:{mark.line + 1}:{mark.column + 1}",
                )
        elif isinstance(event, yaml.MappingEndEvent | yaml.SequenceEndEvent):
            depth -= 1
    return yaml.safe_load(text)


def _check_depth(raw: Any, source: str) -> None:
    """Refuse data nested deeper than MAX_DEPTH (walked without recursion), naming the top-level key."""
    stack: list[tuple[Any, int, str]] = [(raw, 0, "")]
    while stack:
        value, depth, top = stack.pop()
        if not isinstance(value, dict | list | tuple):
            continue
        if depth >= MAX_DEPTH:
            raise RavlaError(
                f"nested more than {MAX_DEPTH} levels deep; a spec is a few levels of mappings and lists",
                where=f"{source}: {top}" if top else source,
            )
        items = value.items() if isinstance(value, dict) else enumerate(value)
        stack.extend((v, depth + 1, top or str(k)) for k, v in items)


def load_spec(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Spec:
    """Read a YAML spec, apply ``-o`` overrides, validate. Every failure is a one-line RavlaError."""
    path = Path(path)
    if not path.is_file():
        raise RavlaError("spec file not found", where=str(path))
    try:
        raw = _yaml(path.read_bytes().decode("utf-8"), str(path))
    except UnicodeDecodeError as exc:
        raise RavlaError(f"not UTF-8 text (byte {exc.start})", where=str(path)) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark else str(path)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise RavlaError(f"malformed YAML: {problem}", where=where) from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise RavlaError(f"a spec must be a mapping, got {type(raw).__name__}", where=str(path))
    for o in overrides:
        apply_override(raw, o)
    return spec_from_dict(raw, source=str(path))
