"""Run logging: `metrics.jsonl` (one JSON object per logged update), TensorBoard, progress bars."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm


class RunLogger:
    """Appends slash-namespaced scalar metrics to `RUN_DIR/metrics.jsonl` and TensorBoard events."""

    def __init__(self, run_dir: Path, tensorboard: bool = True):
        self.path = Path(run_dir) / "metrics.jsonl"
        self.file = self.path.open("a")
        self.writer = None
        if tensorboard:
            from tensorboardX import SummaryWriter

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


def progress_bar(stage: str, total: int, initial: int) -> tqdm:
    return tqdm(total=total, initial=initial, desc=stage, unit="upd", dynamic_ncols=True, leave=True)


def short_postfix(metrics: dict, keys: tuple[str, ...]) -> dict:
    """The few metrics shown on the progress bar, shortened."""
    return {k.split("/")[-1]: f"{metrics[k]:.3g}" for k in keys if k in metrics}
