"""Forgetting sweep: navigation metrics against the forgotten fraction p (the paper's Fig. on p).

    python -m tools.sweep_forgetting --checkpoint runs/memonav --episodes data/episodes/test_2goal.json \
        data/episodes/test_3goal.json --fractions 0 0.2 0.4 0.6 0.8 --out sweeps/memonav [--greedy] [--seed 1] \
        [--limit N] [key=value ...]

Every dataset is evaluated at every p in the same batches (`evaluate.batch.evaluate_pool_at_fractions`:
each env carries its own p; p = 0 forgets nothing, the same as forgetting off), with the same
randomness for an episode at every p.  `--chunk` counts episode-fraction pairs.
Writes into --out:
  sweep.json  the code's commit, the checkpoint, the seed and the overrides; per dataset and p:
              the `metrics.summarise` summary (SR, SPL, PR, PPL with 95 % confidence intervals,
              steps, ...) plus the mean number of nodes and forgotten nodes;
  sweep.md    a markdown table, one row per p, SR / PR and SPL / PPL columns per dataset (%);
  sweep.png   SR / PR and SPL / PPL against p, one line per dataset.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from memonav_jax.cli import entry_point, error_exit, parse_with_overrides, refusing  # noqa: E402
from memonav_jax.env import metrics  # noqa: E402
from memonav_jax.evaluate import record as result_record  # noqa: E402
from memonav_jax.provenance import code_commit  # noqa: E402


def parse_args(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="tools/sweep_forgetting.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--checkpoint", required=True, help="run directory (or its checkpoints/ folder)")
    p.add_argument("--step", type=int, help="checkpoint step (default: the latest with a policy)")
    p.add_argument("--episodes", required=True, nargs="+", help="episode dataset JSON file(s)")
    p.add_argument("--fractions", type=float, nargs="+", default=[0.0, 0.2, 0.4, 0.6, 0.8],
                   help="forgetting fractions p in [0, 1) (default 0 0.2 0.4 0.6 0.8)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--greedy", action="store_true", help="argmax actions (default: sampled, as the paper)")
    p.add_argument("--seed", type=int, default=1, help="evaluation seed (default 1), the same at every p")
    p.add_argument("--chunk", type=int, default=1024, help="episodes run at once (lower it to save memory)")
    p.add_argument("--limit", type=int, help="evaluate only the first N episodes of each dataset")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="dotted config overrides, e.g. env.motion.noise=true")
    args = parse_with_overrides(p, argv)
    bad = [f for f in args.fractions if not 0.0 <= f < 1.0]
    if bad:
        p.error(f"--fractions must lie in [0, 1), got {bad}")
    if len(set(args.fractions)) != len(args.fractions):
        p.error(f"--fractions has repeated values: {args.fractions}")
    if args.chunk <= 0:
        p.error(f"--chunk must be positive, got {args.chunk}")
    if args.limit is not None and args.limit <= 0:
        p.error(f"--limit must be positive, got {args.limit}")
    return args


def dataset_name(path: str) -> str:
    return Path(path).stem


def summarise_results(params, results: dict) -> dict:
    """`metrics.summarise` of an `evaluate_pool` result on `params`' pool, plus node counts."""
    import jax

    pool = jax.device_get(params.pool)
    batch = metrics.EpisodeBatch(num_goals=np.asarray(pool.num_goals), goals_reached=results["goals_reached"],
                                 path_length=results["path_length"], leg_lengths=np.asarray(pool.leg_geodesic),
                                 steps=results["steps"])
    summary = metrics.summarise(batch)
    summary["nodes"] = float(np.mean(results["nodes"]))
    summary["forgotten_nodes"] = float(np.mean(results["forgotten"]))
    return summary


def sweep(args) -> dict:
    """{dataset name: {"file", "num_goals", "by_fraction": [{"p", "summary"}, ...]}} over args.fractions."""
    import jax

    from memonav_jax import world
    from memonav_jax.acting.restore import load_policy
    from memonav_jax.evaluate.batch import evaluate_pool_at_fractions

    _, actor, variables, loc_variables = load_policy(args.checkpoint, args.step,
                                                     list(args.overrides) + ["agent.forgetting=true"])
    datasets: dict = {}
    for path in args.episodes:
        name = dataset_name(path)
        path_actor = world.dataset_actor(actor, path)  # the file's scenes, whatever the training config's
        _, params = world.dataset_params(path_actor.env, path, limit=args.limit)
        most_goals = int(np.max(jax.device_get(params.pool.num_goals)))
        results = evaluate_pool_at_fractions(path_actor, variables, loc_variables, params,
                                             jax.random.PRNGKey(args.seed), args.fractions, chunk=args.chunk,
                                             greedy=args.greedy)
        rows = [{"p": p, "summary": summarise_results(params, r)} for p, r in zip(args.fractions, results)]
        datasets[name] = {"file": path, "num_goals": most_goals, "by_fraction": rows}
        for row in rows:
            summary = row["summary"]
            print(f"p={row['p']:.2f} {name}: SR/PR {100 * summary['pr']:.1f} %, SPL/PPL {100 * summary['ppl']:.1f} %",
                  file=sys.stderr)
    return datasets


# ----------------------------------------------------------------------------- outputs


def json_ready(value):
    """The value with NaN / inf floats replaced by None (strict JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def percent_cell(summary: dict, key: str) -> str:
    """"mean ± half-interval" in percent (the interval left out when undefined)."""
    mean, low, high = (100 * summary[k] for k in (key, f"{key}_lo", f"{key}_hi"))
    if math.isnan(low) or math.isnan(high):
        return f"{mean:.1f}"
    return f"{mean:.1f} ± {(high - low) / 2:.1f}"


def markdown(datasets: dict, fractions) -> str:
    """One row per p; for each dataset its `metrics.DEFAULT_COLUMNS` (SR / PR, SPL / PPL) in %."""
    header = ["p"] + [f"{name} {title}" for name in datasets for title, _ in metrics.DEFAULT_COLUMNS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row, p in enumerate(fractions):
        cells = [f"{p:g}"]
        for entry in datasets.values():
            summary = entry["by_fraction"][row]["summary"]
            cells += [percent_cell(summary, key) for _, key in metrics.DEFAULT_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def sweep_figure(datasets: dict):
    """SR / PR and SPL / PPL (%) against p, one line (with its 95 % band) per dataset."""
    fig, axes = plt.subplots(1, len(metrics.DEFAULT_COLUMNS), figsize=(10, 4), dpi=100)
    for ax, (title, key) in zip(axes, metrics.DEFAULT_COLUMNS):
        for name, entry in datasets.items():
            rows = sorted(entry["by_fraction"], key=lambda r: r["p"])
            p = np.array([r["p"] for r in rows])
            mean, low, high = (100 * np.array([r["summary"][k] for r in rows]) for k in (key, f"{key}_lo", f"{key}_hi"))
            line, = ax.plot(p, mean, "o-", label=name)
            ax.fill_between(p, low, high, color=line.get_color(), alpha=0.15)
        ax.set_xlabel("forgotten fraction p")
        ax.set_ylim(bottom=0.0)
        ax.set_ylabel(f"{title} (%)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return fig


def write_outputs(args, datasets: dict) -> list[Path]:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {"checkpoint": str(args.checkpoint), "step": args.step, "commit": code_commit(), "seed": args.seed,
              "greedy": args.greedy, "limit": args.limit,
              "overrides": list(args.overrides), "fractions": list(args.fractions), "datasets": datasets}
    paths = [out / "sweep.json", out / "sweep.md", out / "sweep.png"]
    result_record.write(paths[0], json_ready(record))
    paths[1].write_text(markdown(datasets, args.fractions))
    fig = sweep_figure(datasets)
    fig.savefig(paths[2], bbox_inches="tight")
    plt.close(fig)
    return paths


@entry_point
def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from memonav_jax import configlib
    from memonav_jax.checkpoint import CheckpointError
    from memonav_jax.env.episodes import EpisodeError

    missing = [path for path in args.episodes if not os.path.isfile(path)]
    if missing:
        error_exit(f"episode file(s) {', '.join(missing)} do not exist")
    names = [dataset_name(path) for path in args.episodes]
    if len(set(names)) != len(names):
        error_exit(f"the episode files must have distinct names (their stems name the datasets), got {names}")
    with refusing(CheckpointError, configlib.ConfigError, EpisodeError):
        datasets = sweep(args)
    for path in write_outputs(args, datasets):
        print(path)
    print(markdown(datasets, args.fractions))
    return 0


if __name__ == "__main__":
    sys.exit(main())
