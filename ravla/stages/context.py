"""``StageContext``: what a stage's ``run(ctx)`` gets from the runner (``ravla.runner``).

The spec, the store, the directory the stage writes to, a progress wrapper, the device, and the
checks every stage shares: the episodes it reads (recorded for its manifest), the tasks of each
use, the held-out leak check, its metrics logs and resume checkpoints.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from ravla.errors import RavlaError
from ravla.registry import registry
from ravla.spec import Spec
from ravla.store.base import Store

T = TypeVar("T")


Progress = Callable[..., Iterable[Any]]


def _no_progress(it: Iterable[T], total: int | None = None, desc: str = "") -> Iterable[T]:
    return it


@dataclass
class StageContext:
    """What a stage gets: the spec, the store, its own directory, and a progress wrapper."""

    spec: Spec
    store: Store
    stage: str
    progress: Progress = _no_progress  # progress(iterable, total=None, desc="") -> iterable
    force: bool = False  # the stage was forced: parts it could keep (per-method checkpoints) are redone
    device: Any = None  # torch.device the stage computes on (None: the spec's device, resolved)
    _embodiment: Any = field(default=None, repr=False)
    out_dir: Path | None = None  # where this run writes (compose: a fresh directory swapped in at the end)
    episodes_read: set[int] = field(default_factory=set)
    resume_key: str | None = None  # the stage's hash and its inputs' outputs: names its resume checkpoints
    resumes: list[Any] = field(default_factory=list)  # the resume locations handed out (their earlier seconds)
    kept_seconds: float = 0.0  # seconds of parts kept from an interrupted run (evaluate's finished methods)

    def __post_init__(self) -> None:
        if self.device is None:
            from ravla.device import resolve

            self.device = resolve(self.spec.device)

    @property
    def main(self) -> bool:
        """This process writes the stage's outputs (rank 0 under torchrun; always in one process)."""
        from ravla import distributed

        return distributed.is_main()

    @property
    def dir(self) -> Path:
        """Where the stage writes its outputs."""
        return self.out_dir if self.out_dir is not None else self.store.stage_dir(self.stage)

    @property
    def previous(self) -> Path:
        """The stage's outputs of its last finished run (what it may keep); ``dir`` outside compose."""
        return self.store.stage_dir(self.stage)

    def read_episodes(self, idx: Iterable[int], *, verify: bool = False) -> list[int]:
        """Record the episodes this stage reads (its manifest and checkpoints name them); with
        ``verify``, refuse any whose stored content no longer matches its hash."""
        idx = [int(i) for i in idx]
        if verify:
            eps = self.store.episodes
            for i in idx:
                meta = eps.meta(i)
                try:
                    ok = eps.stored_hash(i) == meta.sha256
                except Exception as exc:  # a corrupted chunk fails to decode
                    raise RavlaError(
                        f"episode {i} ({meta.task}) is unreadable ({type(exc).__name__}); stage "
                        f"'{self.stage}' refuses it: run ravla buffer verify",
                        where="episodes",
                    ) from None
                if not ok:
                    raise RavlaError(
                        f"episode {i} ({meta.task}): its stored content does not match its hash; stage "
                        f"'{self.stage}' refuses it: run ravla buffer verify",
                        where="episodes",
                    )
        self.episodes_read.update(idx)
        return idx

    def episodes_record(self, idx: Iterable[int] | None = None) -> dict[str, Any]:
        """ids + hash of the episodes read so far (or of ``idx``), for a checkpoint's ``inputs``."""
        from ravla.store.artifacts import episodes_record

        return episodes_record(self.store.episodes, sorted(self.episodes_read if idx is None else idx))

    def stage_dir(self, name: str) -> Path:
        return self.store.stage_dir(name)

    def metrics(self, name: str) -> Any:
        """The per-step metrics log ``<stage>/logs/<name>.csv`` of this process (None on other ranks)."""
        from ravla.train.metrics import MetricsLog

        return MetricsLog(self.dir, name) if self.main else None

    def resume(self, name: str, every: int | None, salt: str = "") -> Any:
        """Where training run ``name`` of this stage keeps its resume checkpoint (``ravla.train.resume``);
        None when ``every`` is None or the stage runs outside the stage runner. ``salt``: what else
        the run is made from (a method's fit hash)."""
        from ravla.train import resume

        root = self.resume_root()
        if every is None or root is None:
            return None
        file = f"{name}-{salt[:16]}{resume.EXT}" if salt else f"{name}{resume.EXT}"
        res = resume.Resume(root / file, every)
        self.resumes.append(res)
        return res

    def resume_root(self) -> Path | None:
        """The directory of this run's resume files (``.resume/<stage>/<key>``, cleared by the stage
        runner when the stage finishes); None outside the stage runner."""
        from ravla.train import resume

        root = resume.stage_dir(self.store, self.stage)
        return None if root is None or self.resume_key is None else root / self.resume_key[:16]

    @property
    def earlier_seconds(self) -> float:
        """Seconds of this stage spent in earlier, interrupted processes (what its resume
        checkpoints and kept parts recorded): part of its wall time that this process did not see."""
        return self.kept_seconds + sum(r.earlier_seconds for r in self.resumes)

    def embodiment(self) -> Any:
        if self._embodiment is None:
            self._embodiment = registry().build("embodiments", self.spec.embodiment)
        return self._embodiment

    def tasks(self, which: str) -> list[str]:
        """Task ids of ``train``, ``held_out`` or ``in_distribution``, groups expanded."""
        from ravla.embodiment import resolve_tasks

        names = getattr(self.spec.tasks, which)
        return resolve_tasks(self.embodiment(), names, where=f"tasks.{which}")

    def evaluated_tasks(self) -> list[str]:
        """The tasks that get a context buffer and are evaluated: held-out, then in-distribution ones."""
        held = self.tasks("held_out")
        return held + [t for t in self.tasks("in_distribution") if t not in held]

    def check_no_leak(self, tasks: Iterable[str]) -> None:
        """Refuse training data that contains a held-out task (docs/architecture.md, "The stages of ravla compose")."""
        held = set(self.tasks("held_out"))
        leaked = sorted(set(tasks) & held)
        if leaked:
            raise RavlaError(
                f"held-out task(s) {', '.join(leaked)} in the input of training stage '{self.stage}'",
                where="tasks.held_out",
            )
