"""Per-step training metrics: a CSV under the stage's directory, and TensorBoard when it is installed.

One row per optimisation step: ``step`` (1-based), ``loss`` and the step's other losses (``rel``,
``irrel``, ``adhere``, ``hinge`` for a method with the adherence loss), ``lr``, ``grad_norm`` (the
gradients' total norm before clipping) and ``steps_per_s`` (this step's rate). The file is
``<stage>/logs/<name>.csv`` (``pretrain``, the retriever id in fit-retriever, the method name in
fit-policy); TensorBoard's event files go to ``<stage>/logs/tb/<name>/`` (``pip install 'ravla[tb]'``).
The ``logs/`` folder is listed in the stage's manifest but left out of its outputs' digest (the
step rates differ from run to run; the weights do not), so a re-run's logs do not re-run the
stages after it.
"""

from __future__ import annotations

import csv
import logging
import shutil
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

LOGS = "logs"
_tb_missing_said = False


def csv_path(stage_dir: Path, name: str) -> Path:
    return Path(stage_dir) / LOGS / f"{name}.csv"


class MetricsLog:
    """Rows to ``<dir>/logs/<name>.csv`` (and TensorBoard); :meth:`close` when done."""

    def __init__(self, stage_dir: Path, name: str, *, tensorboard: bool = True, flush_s: float = 2.0):
        self.path = csv_path(stage_dir, name)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("w", newline="")
        self._writer: csv.DictWriter | None = None
        self._tb = _tb_writer(self.path.parent / "tb" / name) if tensorboard else None
        self._flush_s, self._flushed = flush_s, time.monotonic()

    def write(self, row: dict[str, float]) -> None:
        """One step's row: ``{"step": n, name: value, ...}`` (the first row fixes the columns)."""
        if self._writer is None:
            self._writer = csv.DictWriter(self._file, fieldnames=list(row), extrasaction="ignore")
            self._writer.writeheader()
        self._writer.writerow({k: _fmt(v) for k, v in row.items()})
        if self._tb is not None:
            for k, v in row.items():
                if k != "step":
                    self._tb.add_scalar(k, v, int(row["step"]))
        if time.monotonic() - self._flushed >= self._flush_s:
            self.flush()

    def flush(self) -> None:
        self._file.flush()
        if self._tb is not None:
            self._tb.flush()
        self._flushed = time.monotonic()

    def close(self) -> None:
        self.flush()
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def _fmt(v: Any) -> Any:
    return repr(float(v)) if isinstance(v, float) else v  # repr: the value read back is the value written


def _tb_writer(d: Path) -> Any:
    global _tb_missing_said
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # torch's writer needs the tensorboard package
        if not _tb_missing_said:
            log.info("TensorBoard is not installed (pip install 'ravla[tb]'): per-step metrics go to CSV only")
            _tb_missing_said = True
        return None
    return SummaryWriter(log_dir=str(d))


def carry_log(src_dir: Path, name: str, dst_dir: Path, new_name: str | None = None) -> None:
    """Copy run ``name``'s log (CSV and TensorBoard) from stage directory ``src_dir`` to ``dst_dir``:
    a kept checkpoint keeps the log of the run that made it."""
    new_name = new_name or name
    src, dst = csv_path(src_dir, name), csv_path(dst_dir, new_name)
    if src.is_file() and src != dst:
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)
        tb = src.parent / "tb" / name
        if tb.is_dir():
            shutil.copytree(tb, dst.parent / "tb" / new_name, dirs_exist_ok=True)


def read_csv(path: Path) -> dict[str, list[float]]:
    """A metrics CSV as columns of floats."""
    with Path(path).open(newline="") as f:
        rows = list(csv.DictReader(f))
    cols = list(rows[0]) if rows else []
    return {c: [float(r[c]) for r in rows if r.get(c) not in (None, "")] for c in cols}
