"""The trivial-room recipe of test_learning.py, measured after each stage (BC, then DAgger): SR on
the held-out and the training episodes, greedy and sampled, each also with every episode given another
episode's goal panoramas (what the goal image is worth), and P(STOP) near vs far from the goal.

    python -m tests.integration.learning_report [--train-episodes N] [--bc-updates N] [--dagger-updates N] [--pretrain-steps N] [--narrow-vision] [--vis-from-probe STEPS [--probe-seed S]] [--train-on-shuffled-goals] [key=value ...] > report.jsonl

One JSON line per (stage, pool, policy), per stage's P(STOP) pair, and BC's imitation accuracy
(overall and per action, the mean of its last 100 updates); progress on stderr.
--train-on-shuffled-goals trains on another episode's goal panoramas (labels from the true goals):
what imitation accuracy the goal image buys.  --vis-from-probe starts BC from the F_vis of a direction
probe (tests.integration.direction_probe) trained that many steps.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax

from memonav_jax.evaluate.batch import evaluate_pool
from tests.integration import direction_probe
from tests.integration.test_learning import (
    BC_UPDATES,
    DAGGER_UPDATES,
    TRAIN_EPISODES,
    NARROW_VISION,
    pooled,
    recipe_config,
    recipe_setup,
    stop_probability_by_distance,
    train_bc,
    train_dagger,
    with_shuffled_goals,
)


def measure(stage: str, actor, state, loc, pools: dict) -> list[dict]:
    """Records of the policy in `state` on each pool {name: EnvParams}, greedy and sampled."""
    rows = []
    for pool_name, params in pools.items():
        for greedy in (True, False):
            r = evaluate_pool(actor, state.variables, loc, params, jax.random.PRNGKey(5), greedy=greedy)
            stopped = r["ended_by_stop"]
            rows.append({"stage": stage, "pool": pool_name, "policy": "greedy" if greedy else "sampled",
                         "success": float(r["success"].mean()), "steps": float(r["steps"].mean()),
                         "ended_by_stop": float(stopped.mean()),
                         "stop_distance": float(r["stop_distance"][stopped].mean()) if stopped.any() else None})
    diag = stop_probability_by_distance(actor, state, pools["held_out"])
    rows.append({"stage": stage, "p_stop_within_1m": pooled(diag, ("lt_0.5m", "0.5_1m")),
                 "p_stop_beyond_2m": pooled(diag, ("gt_2m",))})
    return rows


def with_probe_vision(state, probe: dict):
    """The BC train state with F_vis's parameters and input statistics taken from a direction probe."""
    params = {**state.params, "visual_encoder": probe["params"]["VisualEncoder_0"]}
    stats = {**state.batch_stats, "visual_encoder": probe["batch_stats"]["VisualEncoder_0"]}
    return state.replace(params=params, batch_stats=stats)


def imitation_row(bc_metrics: dict) -> dict:
    """BC's imitation accuracy, overall and per expert action, from `train_bc`'s averaged metrics."""
    names = ["accuracy"] + [k.removeprefix("bc/") for k in sorted(bc_metrics) if k.startswith("bc/acc/")]
    return {"stage": "bc", "imitation": {name: float(bc_metrics[f"bc/{name}"]) for name in names}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--train-episodes", type=int, default=TRAIN_EPISODES)
    p.add_argument("--bc-updates", type=int, default=BC_UPDATES)
    p.add_argument("--dagger-updates", type=int, default=DAGGER_UPDATES)
    p.add_argument("--pretrain-steps", type=int, default=0, help="contrastive F_loc steps before BC (0: random F_loc)")
    p.add_argument("--narrow-vision", action="store_true",
                   help="the recipe's earlier F_vis (test_learning.NARROW_VISION): tiny, no direction pretraining, trained by BC")
    p.add_argument("--vis-from-probe", type=int, default=0, metavar="STEPS",
                   help="start BC from the F_vis of a direction probe trained STEPS steps (tests.integration.direction_probe)")
    p.add_argument("--probe-seed", type=int, default=1, help="the direction probe's initialisation")
    p.add_argument("--train-on-shuffled-goals", action="store_true",
                   help="train on another episode's goal panoramas (the labels still from each episode's goal)")
    p.add_argument("overrides", nargs="*", help="config overrides on top of the recipe, e.g. dagger.lr=3e-4")
    args = p.parse_args(argv)
    begin = time.perf_counter()
    log = lambda message: print(f"[{time.perf_counter() - begin:7.1f} s] {message}", file=sys.stderr, flush=True)
    cfg = recipe_config(*(NARROW_VISION if args.narrow_vision else ()), *args.overrides)
    actor, train_params, eval_params, state, loc = recipe_setup(cfg, args.train_episodes, args.pretrain_steps, log=log)
    pools = {"held_out": eval_params, "training": train_params,
             "held_out_shuffled_goals": with_shuffled_goals(eval_params),
             "training_shuffled_goals": with_shuffled_goals(train_params)}
    if args.vis_from_probe:
        state = with_probe_vision(state, direction_probe.run(cfg, args.vis_from_probe, 256, 250, log=lambda r: log(
            f"probe {r['step']}: held-out loss {r['held_loss']:.3f}"), seed=args.probe_seed))
    trained_on = with_shuffled_goals(train_params) if args.train_on_shuffled_goals else train_params
    state, bc_metrics = train_bc(cfg, actor, trained_on, state, args.bc_updates, log=log)
    rows = [imitation_row(bc_metrics)] + measure("bc", actor, state, loc, pools)
    state, _ = train_dagger(cfg, actor, trained_on, state, args.dagger_updates, log=log)
    rows += measure("dagger", actor, state, loc, pools)
    for row in rows:
        print(json.dumps({**row, "train_episodes": args.train_episodes, "bc_updates": args.bc_updates,
                          "dagger_updates": args.dagger_updates, "pretrain_steps": args.pretrain_steps,
                          "train_on_shuffled_goals": args.train_on_shuffled_goals, "narrow_vision": args.narrow_vision,
                          "vis_from_probe": args.vis_from_probe, "probe_seed": args.probe_seed, "overrides": args.overrides}))
    log("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
