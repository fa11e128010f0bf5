"""A training run's log: ``log.jsonl`` (one JSON record per line) and its ``curve.png``.

:class:`RunLog` appends records and forwards each to a ``progress`` callable (the CLI's display);
:func:`read_log` reads them back and :func:`plot_curve` draws loss, learning rate and validation
RMSE with matplotlib, when that optional extra is installed. Record kinds are listed in
:mod:`pcnormal.train`.
"""
from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np

__all__ = ["RunLog", "read_log", "plot_curve", "atomic_write_text", "LOG", "CURVE", "ProgressFn"]

LOG = "log.jsonl"
CURVE = "curve.png"

#: Receives every log record (a dict with a ``"kind"`` key).
ProgressFn = Callable[[Dict[str, Any]], None]


def atomic_write_text(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` through a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


class RunLog:
    """Appends JSON records to ``log.jsonl`` and forwards them to ``progress``."""

    def __init__(self, run_dir: Path, progress: Optional[ProgressFn]):
        self.path = run_dir / LOG
        self.progress = progress

    def truncate_after(self, step: int) -> None:
        """Drop records of steps after ``step`` (from a run that stopped past its checkpoint)."""
        if not self.path.is_file():
            return
        keep = []
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if rec.get("step", 0) <= step:
                keep.append(line)
        atomic_write_text(self.path, "".join(k + "\n" for k in keep))

    def write(self, record: Dict[str, Any]) -> None:
        record = {"time": round(time.time(), 3), **record}
        with open(self.path, "a") as fh:
            fh.write(json.dumps(record, default=json_default) + "\n")
        self.emit(record)

    def emit(self, record: Dict[str, Any]) -> None:
        if self.progress is not None:
            self.progress(record)


def json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")


def read_log(run_dir) -> List[Dict[str, Any]]:
    """The records of ``RUN_DIR/log.jsonl``, in order; unreadable lines are skipped."""
    path = Path(run_dir) / LOG
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(ValueError):
            out.append(json.loads(line))
    return out


def plot_curve(run_dir) -> bool:
    """Write ``curve.png`` (loss, lr, validation RMSE) if matplotlib is importable."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception:  # noqa: BLE001 - optional extra
        return False
    records = read_log(run_dir)
    tr = [r for r in records if r.get("kind") == "train"]
    epochs = [r for r in records if r.get("kind") == "epoch"]
    ep = [r for r in epochs if r.get("val_rmse") is not None]
    if not tr:
        return False
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    seen = np.array([r["patches_seen"] for r in tr], dtype=np.float64)
    loss = np.array([r["loss"] for r in tr], dtype=np.float64)
    axes[0].plot(seen, loss, lw=0.5, alpha=0.4, label="per step")
    window = min(50, len(loss))                # one step's loss is too noisy to show the trend
    if window > 1:
        smooth = np.convolve(loss, np.ones(window) / window, mode="valid")
        axes[0].plot(seen[window - 1:], smooth, lw=1.5, label=f"mean of {window} steps")
    start, label = 0, "epoch mean"             # each epoch's mean, drawn over its patches (the
    for r in epochs:                           # log is in order: resume truncates it first)
        if r.get("loss_mean") is not None:
            axes[0].hlines(r["loss_mean"], start, r["patches_seen"], colors="k", lw=1.2,
                           label=label)
            label = None
        start = r["patches_seen"]
    axes[0].legend(fontsize=8)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("patches seen")
    axes[0].set_ylabel("training loss")
    axes[1].plot([r["patches_seen"] for r in tr], [r["lr"] for r in tr])
    axes[1].set_yscale("log")
    axes[1].set_xlabel("patches seen")
    axes[1].set_ylabel("learning rate")
    if ep:
        axes[2].plot([r["epoch"] for r in ep], [r["val_rmse"] for r in ep], marker="o")
    else:
        axes[2].text(0.5, 0.5, "no validation set\n(pcnormal train --val DIR --val-list FILE)",
                     ha="center", va="center", transform=axes[2].transAxes)
    axes[2].set_xlabel("epoch")
    axes[2].set_ylabel("validation RMSE (deg)")
    fig.tight_layout()
    tmp = Path(run_dir) / f".{CURVE}.tmp.png"
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, Path(run_dir) / CURVE)
    return True
