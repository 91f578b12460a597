"""Resume checkpoints of the training loop: a stage killed at step 1900 of 2000 goes on from the last one.

Every ``checkpoint_every`` steps (and after the last) :func:`ravla.train.loop.train` writes what
the remaining steps depend on: the trained module's state, the optimizer's (and the grad scaler's),
the weights' moving average (``ema``), every random generator the loop and the step draw from (the
batch sampler's numpy generator, the step's torch generator, torch's global one, the step's own
numpy generators: ``Step.rngs``) and the per-step losses and metrics so far. A re-run restores it
and goes on, so it ends with the weights, summary and logs of an uninterrupted run, bit for bit
on the CPU.

The file is a checkpoint like the stages' own (``ravla.policy.checkpoint``: safetensors tensors,
JSON for the rest, nothing pickled), written atomically, outside the stage's directory so that it
survives the stage's fresh partial directory: ``<stage root>/.resume/<stage>/<key>/<name>.safetensors``,
``key`` made of the stage's hash and its inputs' outputs. The stage runner deletes
``.resume/<stage>`` when the stage has finished.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ravla.errors import RavlaError

if TYPE_CHECKING:  # torch is imported where it is used: the stage runner clears resume files without it
    import torch

log = logging.getLogger(__name__)

DIR = ".resume"
EXT = ".safetensors"


def stage_dir(store: Any, stage: str) -> Path | None:
    """Where the resume checkpoints of ``stage`` live (None: a store without stage directories)."""
    root = store.stage_root()
    return None if root is None else Path(root) / DIR / stage


def clear(store: Any, stage: str) -> None:
    """Delete the stage's resume checkpoints (it has finished)."""
    d = stage_dir(store, stage)
    if d is not None:
        shutil.rmtree(d, ignore_errors=True)
        try:
            d.parent.rmdir()  # .resume itself, when no other stage has a run to resume
        except OSError:
            pass


@dataclass
class Resume:
    """Where one training run's resume checkpoint goes, and how often.

    ``earlier_seconds``: the training seconds that the checkpoint restored by :meth:`restore` took in
    earlier processes (0 without one); every checkpoint saved adds this process's seconds to it, so
    a run resumed twice still reports all of its parts (up to each part's last checkpoint)."""

    path: Path
    every: int
    earlier_seconds: float = 0.0
    _t0: float = field(default_factory=time.perf_counter, repr=False)

    def due(self, done: int, total: int) -> bool:
        return done % self.every == 0 or done == total

    def save(
        self,
        done: int,
        total: int,
        model: torch.nn.Module,
        opt: torch.optim.Optimizer,
        scaler: Any,
        rng: np.random.Generator,
        gen: torch.Generator,
        history: list[dict[str, float]],
        extra: list[dict[str, float]],
        ema: Any = None,
    ) -> None:
        import torch

        from ravla.policy import checkpoint

        payload: dict[str, Any] = {
            "kind": "resume",
            "step": done,
            "steps": total,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "scaler": scaler.state_dict() if scaler is not None else None,
            "rng": _np_state(rng),
            "step_rngs": {k: _np_state(g) for k, g in _step_rngs(model).items()},
            "generator": gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_initialized() else None,
            "history": history,
            "extra": extra,
            "columns": [list(history[0]), list(extra[0])] if history else [[], []],
            "ema": {str(i): t for i, t in enumerate(ema.shadow)} if ema is not None else None,
            "seconds": self.earlier_seconds + time.perf_counter() - self._t0,
        }  # JSON sorts keys
        checkpoint.save(self.path, payload)

    def restore(
        self,
        total: int,
        model: torch.nn.Module,
        opt: torch.optim.Optimizer,
        scaler: Any,
        rng: np.random.Generator,
        gen: torch.Generator,
        ema: Any = None,
    ) -> tuple[int, list[dict[str, float]], list[dict[str, float]]]:
        """Load the last checkpoint into the arguments (and the weights' moving average into
        ``ema``); (steps done, history, extra). (0, [], []) without one."""
        import torch

        self._t0, self.earlier_seconds = time.perf_counter(), 0.0
        payload = self._read(total)
        if payload is None:
            return 0, [], []
        if ema is not None and not payload.get("ema"):
            log.warning("ignoring the resume checkpoint %s: it has no moving average of the weights", self.path)
            return 0, [], []
        model.load_state_dict(payload["model"])
        if ema is not None:
            for i, s in enumerate(ema.shadow):
                s.copy_(payload["ema"][str(i)])
        opt.load_state_dict(_optimizer_state(payload["optimizer"]))
        if scaler is not None and payload["scaler"] is not None:
            scaler.load_state_dict(payload["scaler"])
        rng.bit_generator.state = payload["rng"]
        for k, g in _step_rngs(model).items():
            g.bit_generator.state = payload["step_rngs"][k]
        gen.set_state(payload["generator"])
        torch.set_rng_state(payload["torch_rng"])
        cuda = payload.get("cuda_rng")
        if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
        self.earlier_seconds = float(payload.get("seconds") or 0.0)  # written before it was saved: 0
        log.info("resuming from step %d of %d (%s)", payload["step"], total, self.path)
        losses, metrics = payload["columns"]
        return (
            int(payload["step"]),
            [{k: h[k] for k in losses} for h in payload["history"]],
            [{k: e[k] for k in metrics} for e in payload["extra"]],
        )

    def _read(self, total: int) -> dict[str, Any] | None:
        from ravla.policy import checkpoint

        if not self.path.is_file():
            return None
        try:
            payload = checkpoint.load(self.path)
        except RavlaError as exc:  # written atomically, so this is a foreign or damaged file
            log.warning("ignoring the resume checkpoint %s: %s", self.path, exc)
            return None
        if payload.get("kind") != "resume" or payload.get("steps") != total:
            log.warning("ignoring the resume checkpoint %s: not one of this run", self.path)
            return None
        return payload


def _np_state(g: np.random.Generator) -> dict[str, Any]:
    return dict(g.bit_generator.state)


def _step_rngs(model: torch.nn.Module) -> dict[str, np.random.Generator]:
    return dict(getattr(model, "rngs", None) or {})


def _optimizer_state(saved: dict[str, Any]) -> dict[str, Any]:
    """An optimizer state as saved (its per-parameter keys became strings in JSON) as torch takes it."""
    return {"state": {int(k): v for k, v in saved["state"].items()}, "param_groups": saved["param_groups"]}
