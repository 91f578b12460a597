"""Where tensors live and in which precision they are computed: the spec's ``device`` and ``precision``.

``device: auto`` is CUDA when torch sees a GPU, else the CPU, so a spec runs unchanged on a laptop
and on a GPU node. ``precision`` is the autocast dtype of the forward passes; weights (and the
optimiser's state) stay fp32, and fp16 on CUDA scales the loss (``torch.amp.GradScaler``). fp32 runs
no autocast at all, so CPU runs in fp32 give the same numbers as before these options existed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import re
from typing import Any, Literal

import torch

from ravla.errors import RavlaError

DEVICES = "auto, cpu, cuda, cuda:N, mps"
Precision = Literal["fp32", "bf16", "fp16"]
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
_PATTERN = re.compile(r"^(auto|cpu|mps|cuda(:\d+)?)$")


def check_name(name: str) -> str:
    """The spelling alone (for spec validation, on a machine that need not have the device)."""
    if not isinstance(name, str) or not _PATTERN.match(name):
        raise ValueError(f"unknown device '{name}'; devices: {DEVICES}")
    return name


def resolve(name: str = "auto", *, where: str = "device") -> torch.device:
    """The torch device for ``name``; a device this machine lacks is a one-line RavlaError."""
    try:
        check_name(name)
    except ValueError as exc:
        raise RavlaError(str(exc), where=where) from None
    if name == "auto":
        return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise RavlaError("mps requested, but this torch has no MPS device (Apple silicon only)", where=where)
        return torch.device("mps")
    n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    index = int(name.split(":")[1]) if ":" in name else 0
    if index >= n:
        raise RavlaError(f"{name} requested, {n} CUDA device(s) present", where=where)
    return torch.device("cuda", index) if ":" in name else torch.device("cuda")


def check_precision(precision: str, device: torch.device, *, where: str = "precision") -> None:
    if precision not in DTYPES:
        raise RavlaError(f"unknown precision '{precision}'; precisions: {', '.join(DTYPES)}", where=where)
    if precision == "fp16" and device.type == "cpu":
        raise RavlaError("fp16 autocast needs a GPU; on the CPU use bf16 or fp32", where=where)


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager[Any]:
    """torch.autocast for ``precision`` on ``device``; a no-op context for fp32."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=DTYPES[precision])


def grad_scaler(device: torch.device, precision: str) -> torch.amp.GradScaler | None:
    """A loss scaler where fp16 gradients could underflow (fp16 on CUDA); None otherwise."""
    if precision == "fp16" and device.type == "cuda":
        return torch.amp.GradScaler("cuda")
    return None


def to(obj: Any, device: torch.device) -> Any:
    """``obj`` with every tensor in it (dataclass fields, dict values, lists, tuples) on ``device``."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(
            obj, **{f.name: to(getattr(obj, f.name), device) for f in dataclasses.fields(obj) if f.init}
        )
    if isinstance(obj, dict):
        return {k: to(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to(v, device) for v in obj)
    return obj


def of(module: torch.nn.Module) -> torch.device:
    """The device of a module's first parameter or buffer (the CPU for one that has none)."""
    for t in module.parameters():
        return t.device
    for b in module.buffers():
        return b.device
    return torch.device("cpu")
