"""Run logging: `metrics.jsonl` (one JSON object per logged update), TensorBoard, progress bars."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm


class RunLogger:
    """Appends slash-namespaced scalar metrics to `RUN_DIR/metrics.jsonl` and TensorBoard events.

    `resume_step`: the global step of the checkpoint a resumed run continues from; records after
    it (of updates the resumed run redoes) are dropped from metrics.jsonl so each step appears once.
    Without it the run is a new one and metrics.jsonl starts empty (a run killed before its first
    checkpoint leaves records that no resume can continue).
    """

    def __init__(self, run_dir: Path, tensorboard: bool = True, resume_step: int | None = None):
        self.path = Path(run_dir) / "metrics.jsonl"
        if resume_step is not None and self.path.is_file():
            drop_records_after(self.path, resume_step)
        self.file = self.path.open("a" if resume_step is not None else "w")
        self.writer = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                print("warning: tensorboardX is not installed, so metrics go to metrics.jsonl only "
                      "(pip install tensorboardx, or pass --no-tensorboard to silence this)", file=sys.stderr)
            else:
                self.writer = SummaryWriter(str(Path(run_dir) / "tensorboard"))

    def log(self, step: int, metrics: dict) -> dict:
        """Writes one record; returns the metrics as plain floats."""
        plain = {k: float(np.asarray(v)) for k, v in metrics.items()}
        self.file.write(json.dumps({"step": int(step), **plain}) + "\n")
        self.file.flush()
        if self.writer is not None:
            for k, v in plain.items():
                if math.isfinite(v):
                    self.writer.add_scalar(k, v, int(step))
            self.writer.flush()
        return plain

    def close(self) -> None:
        self.file.close()
        if self.writer is not None:
            self.writer.close()


def drop_records_after(path: Path, step: int) -> None:
    """Rewrites a metrics.jsonl without its records of steps > `step` and without a last line cut
    short (no newline: a process killed while writing it); other unreadable lines are kept."""
    kept = []
    for line in path.read_text().split("\n")[:-1]:  # after the last newline: nothing, or a cut-short write
        try:
            later = int(json.loads(line)["step"]) > step
        except (ValueError, KeyError, TypeError):
            later = False
        if not later:
            kept.append(line)
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(x + "\n" for x in kept))
    tmp.replace(path)


def progress_bar(stage: str, total: int, initial: int) -> tqdm:
    return tqdm(total=total, initial=initial, desc=stage, unit="upd", dynamic_ncols=True, leave=True)


def short_postfix(metrics: dict, keys: tuple[str, ...]) -> dict:
    """The few metrics shown on the progress bar, shortened."""
    return {k.split("/")[-1]: f"{metrics[k]:.3g}" for k in keys if k in metrics}
