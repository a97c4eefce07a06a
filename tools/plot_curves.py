"""Learning curves of a run from its metrics.jsonl, one panel per metric, against env-steps.

    python -m tools.plot_curves RUN_DIR/metrics.jsonl --out docs/figures/memonav_curve.png
    python -m tools.plot_curves metrics.jsonl --out curve.png --metrics bc/accuracy train/success
    python -m tools.plot_curves metrics.jsonl --out stop.png --metrics stop/p_stop_ acc/

A --metrics entry ending in "/" or "_" is a prefix: one panel holds every key that starts with it.

Env-steps on the x axis are reconstructed from the run's RUN_DIR/config.yaml when given with
--config (else the global update step is used): BC counts num_envs × clip_len per update, PPO
num_envs × rollout_len.  Metrics absent from the file are skipped with a note.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from memonav_jax.cli import entry_point, refusing  # noqa: E402

DEFAULT_METRICS = ("bc/action_ce", "bc/accuracy", "train/success", "train/spl", "eval/success")


def read_metrics(path: Path) -> list[dict]:
    """The JSON objects of a metrics.jsonl file in step order; a line that is not JSON raises
    ValueError.  A step logged twice (a run resumed by an older version) keeps its last record."""
    rows = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                row = json.loads(line)
            except json.JSONDecodeError as err:
                raise ValueError(f"{path}:{number} is not a JSON object ({err.msg})") from None
            rows[row.get("step", -number)] = row
    return [rows[k] for k in sorted(rows)]


def env_steps(rows: list[dict], layout: dict[str, tuple[int, int]]) -> list[float]:
    """Env-steps done at each row.  layout: {stage: (first global step of the stage, env-steps per
    update)} in stage order (0 env-steps per update for pretraining); rows before every stage, and
    all rows when layout is empty, get 0 and their global update step respectively."""
    if not layout:
        return [float(r.get("step", 0)) for r in rows]
    stages = list(layout.values())
    done_before, total = [], 0
    for k, (start, rate) in enumerate(stages):
        done_before.append(total)
        if k + 1 < len(stages):
            total += (stages[k + 1][0] - start) * rate
    out = []
    for r in rows:
        step = r.get("step", 0)
        current = [k for k, (start, _) in enumerate(stages) if step > start]
        if not current:
            out.append(0.0)
            continue
        k = current[-1]
        start, rate = stages[k]
        out.append(float(done_before[k] + (step - start) * rate))
    return out


def is_prefix(entry: str) -> bool:
    """A --metrics entry that names a group of keys ("stop/", "stop/p_stop_") rather than one key."""
    return entry.endswith(("/", "_"))


def panels(rows: list[dict], metrics: list[str]) -> dict[str, list[str]]:
    """{panel title: keys drawn in it}: an exact key is its own panel, a prefix entry one panel of
    every key with that prefix (sorted); entries matching no key are left out."""
    keys = sorted({k for r in rows for k in r if k != "step"})
    out = {}
    for entry in metrics:
        matched = [k for k in keys if k.startswith(entry)] if is_prefix(entry) else [k for k in keys if k == entry]
        if matched:
            out[entry] = matched
    return out


def plot(rows: list[dict], metrics: list[str], out: Path, layout: dict[str, tuple[int, int]]) -> list[str]:
    """Writes the figure; returns the --metrics entries plotted (one panel each)."""
    x = env_steps(rows, layout)
    groups = panels(rows, metrics)
    if not groups:
        raise ValueError(f"none of {metrics} is in the metrics file")
    fig, axes = plt.subplots(len(groups), 1, figsize=(7, 2.2 * len(groups)), squeeze=False, sharex=True)
    for ax, (title, names) in zip(axes[:, 0], groups.items()):
        for name in names:
            pts = [(xi, r[name]) for xi, r in zip(x, rows) if name in r]
            ax.plot([p[0] / 1e6 for p in pts], [p[1] for p in pts], marker="." if len(pts) < 40 else None,
                    label=name[len(title):] if len(names) > 1 else None)
        if len(names) > 1:
            ax.legend(fontsize=7, ncol=2)
        ax.set_ylabel(title, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("env-steps (millions, every stage with envs)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return list(groups)


def stage_layout(config_path: Path | None) -> dict[str, tuple[int, int]]:
    """{stage: (first global step, env-steps per update)} of a run's config (see `env_steps`)."""
    if config_path is None:
        return {}
    from memonav_jax.config import env_steps_per_update, load_config, stage_lengths

    cfg = load_config(str(config_path), [])
    layout, offset = {}, 0
    lengths = stage_lengths(cfg)
    for stage in cfg.run.stages:
        layout[stage] = (offset, env_steps_per_update(cfg, stage) or 0)
        offset += lengths[stage]
    return layout


@entry_point
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("metrics_file", type=Path)
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    p.add_argument("--config", type=Path, help="the run's config.yaml (env-steps per update)")
    p.add_argument("--metrics", nargs="+", default=list(DEFAULT_METRICS),
                   help='keys to plot, one panel each; an entry ending in "/" or "_" plots every key with that '
                        'prefix in one panel (e.g. stop/p_stop_)')
    args = p.parse_args(argv)
    with refusing(OSError, ValueError):
        rows = read_metrics(args.metrics_file)
        present = plot(rows, args.metrics, args.out, stage_layout(args.config))
    skipped = sorted(set(args.metrics) - set(present))
    print(f"wrote {args.out} ({', '.join(present)})" + (f"; not in the file: {', '.join(skipped)}" if skipped else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
