"""`python -m memonav_jax.evaluate --checkpoint RUN_DIR --episodes FILE [FILE ...] --out OUT.json`

Evaluates every episode of each dataset in parallel (chunked), the episode loop jitted, and
writes per-dataset metrics (SR, SPL, PR, PPL and the reference code's PPL, with 95 % confidence
intervals, mean steps, nodes and forgotten nodes; the STOP diagnostics "stop/..." of
`evaluate.batch.stop_summary`: STOP precision and recall, P(STOP) and the target-distance head's
estimate by distance to the goal, the distance at which episodes stop; the behaviour "actions/..." and "end/..." of `evaluate.behaviour`:
the share of each action, the forward steps that did not move the agent, the turns that undo
the turn before them, how episodes ended) plus
per-episode records; prints three markdown tables (navigation metrics, STOP diagnostics, behaviour;
one row per dataset).  The JSON also holds the evaluated config (the
checkpoint's, with the evaluation's overrides) and the code's commit.  The same --seed gives the
same numbers.  `--expert` plays the in-env shortest-path expert in the checkpoint's env instead of
its policy: what a perfect planner scores under the same noise, and its action shares.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from memonav_jax.cli import XLA_FAILURE_STATUS, entry_point, error_exit, parse_with_overrides, refusing, xla_failure_message
from memonav_jax.env import metrics
from memonav_jax.evaluate import record as result_record
from memonav_jax.provenance import code_commit


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m memonav_jax.evaluate", description=__doc__.split("\n\n")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="run directory (or its checkpoints/ folder)")
    p.add_argument("--step", type=int, help="checkpoint step (default: the latest with a policy)")
    p.add_argument("--episodes", required=True, nargs="+", help="episode dataset JSON file(s)")
    p.add_argument("--forget", type=float, help="forgetting fraction p (0 disables; default: the config's)")
    p.add_argument("--greedy", action="store_true", help="argmax actions (default: sampled, as the paper)")
    p.add_argument("--expert", action="store_true",
                   help="the in-env shortest-path expert acts instead of the checkpoint's policy (the checkpoint "
                        "still gives the env): the reference for every measure, with the same actuation noise")
    p.add_argument("--noise", action="store_true", help="actuation noise on (the paper's protocol)")
    p.add_argument("--seed", type=int, default=1, help="evaluation seed (default 1, as the reference)")
    p.add_argument("--devices", type=int, default=0, help="devices to shard episodes over (0 = all visible)")
    p.add_argument("--limit", type=int, help="evaluate only the first N episodes of each dataset")
    p.add_argument("--chunk", type=int, default=1024, help="episodes run at once (lower it to save memory)")
    p.add_argument("--out", required=True, help="output JSON file")
    p.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. env.max_steps=300")
    args = parse_with_overrides(p, argv)
    if args.forget is not None and not 0.0 <= args.forget < 1.0:
        p.error(f"--forget must be in [0, 1), got {args.forget}")
    if args.limit is not None and args.limit <= 0:
        p.error(f"--limit must be positive, got {args.limit}")
    if args.chunk <= 0:
        p.error(f"--chunk must be positive, got {args.chunk}")
    if args.expert and args.greedy:
        p.error("--greedy chooses the policy's actions; with --expert no policy acts: drop one of the two")
    return args


def evaluation_overrides(args) -> list[str]:
    over = list(args.overrides)
    if args.noise:
        over.append("env.motion.noise=true")
    if args.forget is not None:
        over += ["agent.forgetting=" + ("true" if args.forget > 0 else "false")]
        if args.forget > 0:
            over.append(f"agent.forget_fraction={args.forget}")
    return over


def dataset_name(path: str) -> str:
    return Path(path).stem


def evaluate_dataset(actor, variables, loc_variables, path: str, seed: int, chunk: int,
                     greedy: bool, limit: int | None = None, mesh=None,
                     expert: bool = False) -> tuple[dict, list[dict]]:
    """(summary, per-episode records) of one dataset file (its first `limit` episodes if given)."""
    from memonav_jax import world
    from memonav_jax.evaluate import behaviour
    from memonav_jax.evaluate.batch import evaluate_pool, stop_summary

    actor = world.dataset_actor(actor, path)  # the file's scenes, whatever the training config's
    eps, params = world.dataset_params(actor.env, path, limit=limit)
    bar = tqdm(total=len(eps), desc=dataset_name(path), unit="ep")
    res = evaluate_pool(actor, variables, loc_variables, params, jax.random.PRNGKey(seed), chunk=chunk,
                        greedy=greedy, progress=bar.update, mesh=mesh, expert=expert)
    bar.close()
    pool = jax.device_get(params.pool)
    batch = metrics.EpisodeBatch(num_goals=np.asarray(pool.num_goals), goals_reached=res["goals_reached"],
                                 path_length=res["path_length"], leg_lengths=np.asarray(pool.leg_geodesic),
                                 steps=res["steps"])
    summary = metrics.summarise(batch)
    summary["nodes"] = float(res["nodes"].mean())
    summary["forgotten_nodes"] = float(res["forgotten"].mean())
    summary.update(stop_summary(res))
    reasons = behaviour.end_reasons(res["ended_by_stop"], res["steps"], actor.env.config.max_steps)
    summary.update(behaviour.action_summary(res["action_counts"], res["blocked_forwards"], res["turn_reversals"],
                                            reasons))
    per_episode = [{"episode_id": str(e.episode_id), "scene_id": int(e.scene_id),
                    **{k: float(res[k][i]) for k in ("success", "spl", "progress", "ppl", "reference_ppl",
                                                      "path_length", "steps", "nodes", "forgotten")},
                    "stop_distance": float(res["stop_distance"][i]) if res["ended_by_stop"][i] else None,
                    "actions": {name: int(res["action_counts"][i, a]) for a, name in behaviour.ACTION_NAMES.items()},
                    "blocked_forwards": int(res["blocked_forwards"][i]),
                    "turn_reversals": int(res["turn_reversals"][i]),
                    "ended_by": str(reasons[i])}
                   for i, e in enumerate(eps)]
    return summary, per_episode


@entry_point
def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from memonav_jax import configlib
    from memonav_jax.checkpoint import CheckpointError
    from memonav_jax.env.episodes import EpisodeError

    for path in args.episodes:
        if not os.path.isfile(path):
            error_exit(f"episode file {path} does not exist")
    try:
        with refusing(CheckpointError, configlib.ConfigError, EpisodeError, ValueError):
            cfg, results = evaluate_all(args)
    except jax.errors.JaxRuntimeError as failure:
        error_exit(xla_failure_message(failure, jax.default_backend(), f"lower --chunk (now {args.chunk})",
                                       "--chunk or --devices change the program and may avoid it"),
                   XLA_FAILURE_STATUS)
    out = {"checkpoint": str(args.checkpoint), "policy": "expert" if args.expert else "checkpoint",
           "commit": code_commit(), "seed": args.seed, "greedy": args.greedy,
           "noise": args.noise, "forget": cfg.agent.forget_fraction if cfg.agent.forgetting else 0.0,
           "config": configlib.to_dict(cfg), "datasets": results}
    result_record.write(args.out, out)
    summaries = {name: r["summary"] for name, r in results.items()}
    from memonav_jax.evaluate.behaviour import behaviour_markdown_table

    print(metrics.markdown_table(summaries) + "\n\n" + metrics.stop_markdown_table(summaries) + "\n\n"
          + behaviour_markdown_table(summaries))
    return 0


def evaluate_all(args):
    """(the evaluated config, {dataset name: {"file", "summary", "episodes"}}) of the parsed args."""
    from memonav_jax import parallel
    from memonav_jax.acting.actor import Actor
    from memonav_jax.acting.restore import load_policy

    cfg, actor, variables, loc_variables = load_policy(args.checkpoint, args.step, evaluation_overrides(args))
    mesh = parallel.make_mesh(args.devices)
    if mesh.size > 1:
        actor = Actor(actor.env, actor.cfg, mesh=mesh)
    results = {}
    for path in args.episodes:
        summary, per_episode = evaluate_dataset(actor, variables, loc_variables, path, args.seed, args.chunk,
                                                args.greedy, args.limit, mesh if mesh.size > 1 else None, args.expert)
        results[dataset_name(path)] = {"file": path, "summary": summary, "episodes": per_episode}
    return cfg, results


if __name__ == "__main__":
    sys.exit(main())
