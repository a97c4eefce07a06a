"""The paper's comparison: every model trained by one recipe for one env-step budget, then tested.

    python -m tools.compare --config configs/memonav.yaml --out results/compare \
        [--models memonav,vgm,cnnlstm] [--datasets test_1goal_hard,test_2goal] [--limit N] \
        [--table-only] [--no-shared-encoders] [key=value ...]

Each model is the recipe's config (`--config` plus the overrides given here, the same for every
model) with the model's own agent settings (`MODELS`).  For each model, in `--out`:
  runs/<model>/                 its training run (`python -m memonav_jax.train`); a run left
                                unfinished is resumed, a finished one (runs/<model>/done.json) is kept;
  <model>__<dataset>.json       its evaluation on data/episodes/<dataset>.json (sampled actions,
                                actuation noise, forgetting p = --forget for the models with
                                the forgetting module, none for the others), with the commit, the
                                env-step budget and the training wall clock; an existing file is
                                not redone;
  table.md                      SR / SPL on 1-goal and PR / PPL on 2-, 3-, 4-goal with 95 %
                                intervals, one row per model, from whatever JSON exists and was
                                made by this recipe (another recipe's rows are listed, not mixed in);
                                under it, the paper's Table 2 layout (the map models by their
                                components: forgetting, LTM, GATv2) and what STOP reads in each of
                                those results (STOP precision and recall, P(STOP) and the
                                target-distance head per distance bucket).
A model whose training is another's is tested from that run: the forgetting module acts only at
test time (unless agent.train_forgetting), so memonav_no_forgetting is memonav's run tested
without it, as the paper's ablation is, and Table 2's "forgetting only" and "LTM only" rows
(vgm_forgetting, memonav_gcn_no_forgetting) are VGM's and memonav_gcn's runs: its six rows take
three trainings.
Models can be run one at a time (`--models vgm`); the table gathers them all.  A training
stopped by `run.time_limit_s` is resumed by the next call and evaluated once it ends; a run made
by another recipe is refused.  Every model after the first starts from the first run's pretrained
F_loc and F_vis (`run.encoders_from`): the models differ only in keys that neither pretraining
reads, so these are the encoders each would pretrain (`--no-shared-encoders` pretrains anew).
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from memonav_jax.cli import entry_point, error_exit, parse_with_overrides
from memonav_jax.env.metrics import stop_markdown_table
from memonav_jax.evaluate import record as result_record

# name -> agent overrides on top of the recipe: the paper's Table 1 rows, its Table 2 ablations (with
# memonav_no_ltm, which Table 2 lacks), ours.  Table 2's "forgetting only" (vgm_forgetting) and "LTM
# only" (memonav_gcn_no_forgetting) are VGM's and memonav_gcn's runs tested otherwise.
MODELS: dict[str, tuple[str, ...]] = {
    "memonav": ("agent.variant=memonav",),
    "vgm": ("agent.variant=vgm",),
    "cnnlstm": ("agent.variant=cnnlstm",),
    "memonav_no_forgetting": ("agent.variant=memonav", "agent.forgetting=false"),
    "memonav_no_ltm": ("agent.variant=memonav", "agent.ltm=none"),
    "memonav_gcn": ("agent.variant=memonav", "agent.graph=gcn"),
    "vgm_forgetting": ("agent.variant=vgm", "agent.forgetting=true"),
    "memonav_gcn_no_forgetting": ("agent.variant=memonav", "agent.graph=gcn", "agent.forgetting=false"),
    "memonav_goal_match": ("agent.variant=memonav", "agent.goal_match=true"),
}
DATASETS = ("test_1goal_hard", "test_2goal", "test_3goal", "test_4goal")
TABLE_COLUMNS = (("1-goal", "test_1goal_hard", "sr", "spl"), ("2-goal", "test_2goal", "pr", "ppl"),
                 ("3-goal", "test_3goal", "pr", "ppl"), ("4-goal", "test_4goal", "pr", "ppl"))
Runner = Callable[[list[str]], int]
EVALUATION_KEYS = ("env.motion.noise", "agent.forget_fraction")  # set by each evaluation (--noise, --forget)
ENCODERS_FILE = "encoders.msgpack"  # memonav_jax.train.encoders.TREE_FILE (not imported: that pulls in JAX)


@dataclass(frozen=True)
class Experiment:
    """Where the comparison lives and how each step is run."""

    config: str
    out: Path
    overrides: tuple[str, ...] = ()
    episodes_dir: Path = Path("data/episodes")
    forget: float = 0.2
    limit: int | None = None
    share_encoders: bool = True

    def run_dir(self, model: str) -> Path:
        """The training run `model` is tested from: runs/<trained_as(model)>."""
        return self.out / "runs" / self.trained_as(model)

    def trained_as(self, model: str) -> str:
        """The model of `MODELS` with the fewest agent overrides (the first of those) whose training
        is `model`'s: the forgetting module acts only at test time (unless agent.train_forgetting),
        so memonav_no_forgetting is memonav's run tested without it, as the paper's ablation is,
        vgm_forgetting VGM's tested with it, memonav_gcn_no_forgetting memonav_gcn's without it."""
        own = training_config(self, model)
        return min((m for m in MODELS if training_config(self, m) == own), key=lambda m: len(MODELS[m]))

    def result_path(self, model: str, dataset: str) -> Path:
        return self.out / f"{model}__{dataset}.json"

    def encoder_source(self, model: str) -> Path | None:
        """The run of another model of this recipe whose pretrained F_loc and F_vis a new run of
        `model` starts from (the same encoders it would pretrain: memonav_jax/train/encoders.py)."""
        if not self.share_encoders or has_checkpoint(self.run_dir(model)):
            return None
        for other in MODELS:
            ready = self.run_dir(other) != self.run_dir(model) and (self.run_dir(other) / ENCODERS_FILE).is_file()
            if ready and not recipe_differences(self, other):
                return self.run_dir(other)
        return None

    def train_command(self, model: str) -> list[str]:
        run_dir = self.run_dir(model)
        resume = ["--resume"] if has_checkpoint(run_dir) else []
        source = self.encoder_source(model)
        shared = [f"run.encoders_from={source}"] if source else []
        return [sys.executable, "-m", "memonav_jax.train", "--config", self.config, "--run-dir", str(run_dir),
                "--no-tensorboard", *resume, *self.overrides, *MODELS[self.trained_as(model)], *shared]

    def evaluate_command(self, model: str, dataset: str, out: Path) -> list[str]:
        limit = ["--limit", str(self.limit)] if self.limit else []
        return [sys.executable, "-m", "memonav_jax.evaluate", "--checkpoint", str(self.run_dir(model)),
                "--episodes", str(self.episodes_dir / f"{dataset}.json"), "--noise",
                "--forget", str(forget_fraction(self, model)),
                *limit, "--out", str(out)]


def has_checkpoint(run_dir: Path) -> bool:
    """True when the run's checkpoint folder holds a saved step (a failed first start leaves it empty)."""
    folder = run_dir / "checkpoints"
    return folder.is_dir() and any(p.name.isdigit() for p in folder.iterdir())


def subprocess_runner(command: list[str]) -> int:
    """Runs one command with this process's stdout/stderr; returns its exit status."""
    print("$ " + " ".join(command), flush=True)
    return subprocess.call(command)


def git_commit() -> str:
    """The commit of the running code (`$MEMONAV_COMMIT` where it runs from a copy without .git)."""
    from memonav_jax.provenance import code_commit

    return code_commit() or "unknown"


def env_steps_of(run_dir: Path) -> int:
    """Env-steps a finished run trained on, from its resolved config: every stage's updates times
    its env-steps per update (DAgger's rehearsal streams included), as the job's plan counts them."""
    from memonav_jax.config import env_steps_per_update, load_config, stage_lengths

    cfg = load_config(str(run_dir / "config.yaml"))
    lengths = stage_lengths(cfg)
    return int(sum(lengths[s] * (env_steps_per_update(cfg, s) or 0) for s in cfg.run.stages))


def run_finished(run_dir: Path) -> bool:
    from memonav_jax.checkpoint import run_finished as finished

    return finished(run_dir)


def recipe_overrides(overrides: Sequence[str]) -> list[str]:
    """The overrides that define the recipe: bookkeeping ones (run.time_limit_s, ...) left out."""
    from memonav_jax.config import BOOKKEEPING_KEYS

    return [o for o in overrides if o.split("=", 1)[0] not in BOOKKEEPING_KEYS]


def add_train_wall(run_dir: Path, seconds: float) -> float:
    """Adds one call's training wall clock to the run's total (kept across resumed calls); returns the total."""
    path = run_dir / "train_wall_s.json"
    total = (json.loads(path.read_text())["train_wall_s"] if path.exists() else 0.0) + seconds
    path.write_text(json.dumps({"train_wall_s": total}))
    return total


def expected_config(exp: Experiment, model: str) -> dict:
    """The config this experiment trains `model` with, as a nested dict (a fresh copy)."""
    return copy.deepcopy(_loaded_config(exp, model))


@functools.lru_cache(maxsize=64)
def _loaded_config(exp: Experiment, model: str) -> dict:
    from memonav_jax import configlib
    from memonav_jax.config import load_config

    return configlib.to_dict(load_config(exp.config, [*exp.overrides, *MODELS[model]]))


def training_config(exp: Experiment, model: str) -> dict:
    """What training reads of `model`'s config: `expected_config` with agent.forgetting set aside
    where training does not forget (agent.train_forgetting off)."""
    cfg = expected_config(exp, model)
    if not cfg["agent"]["train_forgetting"]:
        cfg["agent"] = {**cfg["agent"], "forgetting": None}
    return cfg


def differing_keys(found: dict, expected: dict) -> list[str]:
    """Dotted config keys in which two nested config dicts differ, bookkeeping keys aside."""
    from memonav_jax import configlib
    from memonav_jax.config import BOOKKEEPING_KEYS

    return sorted(configlib.changed_keys(found, expected) - BOOKKEEPING_KEYS)


def recipe_differences(exp: Experiment, model: str) -> list[str]:
    """Config keys in which the existing run of `model` differs from what this experiment would
    train (bookkeeping keys such as run.time_limit_s aside); [] when there is no run yet."""
    saved = exp.run_dir(model) / "config.yaml"
    if not saved.is_file():
        return []
    from memonav_jax import configlib
    from memonav_jax.config import load_config

    return differing_keys(configlib.to_dict(load_config(str(saved))), expected_config(exp, exp.trained_as(model)))


def result_recipe_differences(exp: Experiment, model: str, result: dict) -> list[str]:
    """Why a result JSON of `model` is not of this experiment's recipe: the config keys in which
    the config it was evaluated with (read at today's code, so a new key takes its default)
    differs from the one this experiment trains, bookkeeping keys and `EVALUATION_KEYS` aside;
    [] when it is the same recipe."""
    from memonav_jax import configlib
    from memonav_jax.config import Config

    if "config" not in result:
        return ["no config recorded"]
    try:
        found = configlib.to_dict(configlib.from_dict(Config, result["config"]))
    except configlib.ConfigError as exc:
        return [f"its config does not load at this commit ({exc})"]
    return [k for k in differing_keys(found, expected_config(exp, model)) if k not in EVALUATION_KEYS]


def forget_fraction(exp: Experiment, model: str) -> float:
    """The forgetting fraction `model` is tested with: `exp.forget` for a model with the forgetting
    module, 0 for one without (VGM, CNN-LSTM, the no-forgetting ablation), as the paper tests them."""
    return exp.forget if expected_config(exp, model)["agent"]["forgetting"] else 0.0


def train(exp: Experiment, model: str, runner: Runner, finished: Callable[[Path], bool] = run_finished) -> dict | None:
    """Trains `model`'s run (`Experiment.trained_as`) unless it is finished; returns its done.json
    record, or None when the training stopped before its end (`run.time_limit_s`): the next call
    resumes it.  A run made by another recipe is refused, so one table never mixes recipes."""
    model = exp.trained_as(model)
    differences = recipe_differences(exp, model)
    if differences:
        shown = ", ".join(differences[:8]) + (f" and {len(differences) - 8} more" if len(differences) > 8 else "")
        error_exit(f"{exp.run_dir(model)} was trained with another recipe ({shown} differ from --config "
                   f"{exp.config} with these overrides): give another --out, or delete that run and its "
                   f"{model}__*.json to train it again")
    done = exp.run_dir(model) / "done.json"
    if done.exists():
        return json.loads(done.read_text())
    start = time.time()
    status = runner(exp.train_command(model))
    if status != 0:
        error_exit(f"training {model} failed with exit status {status}; fix it and run the same command "
                   "again: the run resumes from its last checkpoint", status=status or 1)
    wall_s = add_train_wall(exp.run_dir(model), time.time() - start)
    if not finished(exp.run_dir(model)):
        print(f"{model}: training stopped before its end; it is not evaluated: run the same command again to "
              "continue it", flush=True)
        return None
    record = {"model": model, "commit": git_commit(), "train_wall_s": round(wall_s, 1),
              "env_steps": env_steps_of(exp.run_dir(model)), "agent_overrides": list(MODELS[model]),
              "recipe": exp.config, "recipe_overrides": recipe_overrides(exp.overrides),
              "finished": time.strftime("%Y-%m-%d")}
    done.write_text(json.dumps(record, indent=1))
    return record


def evaluate(exp: Experiment, model: str, dataset: str, training: dict, runner: Runner) -> None:
    """Writes `<model>__<dataset>.json` unless it exists."""
    path = exp.result_path(model, dataset)
    if path.exists():
        return
    partial = path.with_suffix(".partial.json")
    status = runner(exp.evaluate_command(model, dataset, partial))
    if status != 0:
        error_exit(f"evaluating {model} on {dataset} failed with exit status {status}", status=status or 1)
    result = json.loads(partial.read_text())
    result.update(model=model, dataset=dataset, training=training, evaluated_at_commit=git_commit())
    result_record.write(path, result)
    partial.unlink()


def dataset_summary(result: dict, dataset: str) -> dict:
    """The summary block of `dataset` in an evaluation JSON."""
    return result["datasets"][dataset]["summary"]


def cell(summary: dict, key: str) -> str:
    """`12.3 [10.1, 14.5]` (percent) for metric `key` of a summary."""
    return f"{100 * summary[key]:.1f} [{100 * summary[key + '_lo']:.1f}, {100 * summary[key + '_hi']:.1f}]"


def table(exp: Experiment, models: Sequence[str] = tuple(MODELS)) -> str:
    """The markdown table (paper Table 1 layout) from every evaluation JSON in `exp.out` trained by
    this experiment's recipe; results of another recipe are listed under the table, not mixed in.
    Under it, the paper's Table 2 layout of the map models (`component_table`) and
    `stop_markdown_table` of those results, one row per (model, dataset), where their summaries
    hold the STOP diagnostics."""
    included, left_out = included_results(exp, models)
    head = "| model | env-steps | " + " | ".join(f"{name} {a.upper()} | {name} {b.upper()}"
                                               for name, _, a, b in TABLE_COLUMNS) + " |"
    rows = [head, "|" + "---|" * (2 + 2 * len(TABLE_COLUMNS))]
    rows += [f"| {model} | {env_steps / 1e6:.2f} M | " + " | ".join(result_cells(found, both=True)) + " |"
             for model, (env_steps, found) in included.items()]
    shared = [f"{m} is {exp.trained_as(m)}'s run tested with "
              + ", ".join(sorted(set(MODELS[m]) - set(MODELS[exp.trained_as(m)]))) for m in included
              if exp.trained_as(m) != m]
    stops = {f"{m}, {d}": s for m, (_, found) in included.items() for d, s in found.items() if "stop/precision" in s}
    note = ["", "Left out: " + "; ".join(left_out) + "."] if left_out else []
    note += ["", "Shared runs: " + "; ".join(shared) + "."] if shared else []
    components = component_table(exp, included)
    component_section = ["", "The paper's Table 2 layout (its components in each model):", "", components] \
        if components else []
    stop_section = ["", "What STOP reads in each result:", "", stop_markdown_table(stops, digits=3)] if stops else []
    return "\n".join(rows + note + component_section + stop_section) + "\n"


def included_results(exp: Experiment, models: Sequence[str]) -> tuple[dict, list[str]]:
    """({model: (env-steps, {dataset: summary})} of the models with results of this recipe, in the
    order of `models`; ["model (why)"] of those whose results are of another recipe)."""
    included, left_out = {}, []
    for model in models:
        paths = [exp.result_path(model, d) for _, d, _, _ in TABLE_COLUMNS if exp.result_path(model, d).exists()]
        found, unusable = read_results(paths)
        if unusable:
            left_out.append(f"{model} ({'; '.join(unusable)})")
            continue
        if not found:
            continue
        first = next(iter(found.values()))
        differences = result_recipe_differences(exp, model, first)
        if differences:
            left_out.append(f"{model} (trained by another recipe: {', '.join(differences[:4])})")
            continue
        included[model] = (first["training"]["env_steps"], {d: dataset_summary(r, d) for d, r in found.items()})
    return included, left_out


def read_results(paths: Sequence[Path]) -> tuple[dict, list[str]]:
    """({dataset: result} of the result JSONs at `paths`, [why each unusable one cannot be used]):
    a file that is not JSON, or one without the training record that `evaluate` adds (an
    evaluation JSON of memonav_jax.evaluate copied in by hand), is reported, not read."""
    found, unusable = {}, []
    for path in paths:
        dataset = path.stem.split("__", 1)[1]
        try:
            result = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            unusable.append(f"{path.name} is not a JSON file: delete it and run the same command again")
            continue
        if not isinstance(result, dict) or "training" not in result:
            unusable.append(f"{path.name} has no training record, so it was not written by tools/compare: "
                            "delete it and let tools/compare evaluate the model")
            continue
        found[dataset] = result
    return found, unusable


def result_cells(found: dict, both: bool) -> list[str]:
    """The cells of one model's row: SR (and SPL) on 1-goal, PR (and PPL) on 2-, 3-, 4-goal, "—"
    where a dataset has no result; both=False leaves SPL and PPL out."""
    cells = []
    for _, d, a, b in TABLE_COLUMNS:
        s = found.get(d)
        keys = (a, b) if both else (a,)
        cells += [cell(s, k) for k in keys] if s else ["—"] * len(keys)
    return cells


def components_of(exp: Experiment, model: str) -> tuple[bool, bool, bool] | None:
    """(forgetting, LTM, GATv2 working memory) of a map model of the paper; None for the others
    (CNN-LSTM has no map, goal_match is beyond the paper)."""
    agent = expected_config(exp, model)["agent"]
    if agent["variant"] == "cnnlstm" or agent["goal_match"]:
        return None
    return bool(agent["forgetting"]), agent["ltm"] != "none", agent["graph"] == "gatv2"


def component_table(exp: Experiment, included: dict) -> str:
    """The paper's Table 2 layout: one row per included map model, ordered by its components
    (none = VGM first, all three = MemoNav last), "✓" per component; "" when there is none."""
    rows = [(components_of(exp, m), m, found) for m, (_, found) in included.items()]
    rows = sorted(((c, m, found) for c, m, found in rows if c is not None), key=lambda r: (sum(r[0]), r[0][::-1]))
    if not rows:
        return ""
    mark = lambda on: "✓" if on else ""
    head = ["| Forget | LTM | WM | model | " + " | ".join(f"{name} {a.upper()}" for name, _, a, _ in TABLE_COLUMNS)
            + " |", "|---|---|---|---|" + "---|" * len(TABLE_COLUMNS)]
    return "\n".join(head + [f"| {' | '.join(mark(x) for x in c)} | {m} | " + " | ".join(result_cells(found, both=False))
                             + " |" for c, m, found in rows])


def run(exp: Experiment, models: Sequence[str], datasets: Sequence[str], runner: Runner = subprocess_runner,
        finished: Callable[[Path], bool] = run_finished) -> str:
    """Trains and evaluates what is missing, then writes and returns table.md."""
    exp.out.mkdir(parents=True, exist_ok=True)
    for model in models:
        if exp.trained_as(model) != model:
            print(f"{model}: tested from {exp.trained_as(model)}'s run (their training is the same: the forgetting "
                  "module acts at test time only)", flush=True)
        training = train(exp, model, runner, finished)
        if training is None:
            continue
        for dataset in datasets:
            evaluate(exp, model, dataset, training, runner)
    text = table(exp)
    (exp.out / "table.md").write_text(text)
    return text


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m tools.compare", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--config", default="configs/memonav.yaml", help="the recipe every model is trained with")
    p.add_argument("--out", required=True, help="output folder (runs, JSON per model and dataset, table.md)")
    p.add_argument("--models", default=",".join(MODELS), help=f"comma-separated, from {', '.join(MODELS)}")
    p.add_argument("--datasets", default=",".join(DATASETS), help="comma-separated names in --episodes-dir")
    p.add_argument("--episodes-dir", default="data/episodes", help="folder of the episode files")
    p.add_argument("--forget", type=float, default=0.2, help="forgetting fraction p at test time (default 0.2)")
    p.add_argument("--limit", type=int, help="evaluate only the first N episodes of each dataset")
    p.add_argument("--table-only", action="store_true", help="only assemble table.md from the JSON present")
    p.add_argument("--no-shared-encoders", action="store_true",
                   help="pretrain F_loc and F_vis in every model's run (default: later models start from the first "
                        "run's, which are the ones they would pretrain)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="recipe overrides, the same for every model")
    args = parse_with_overrides(p, argv)
    args.models = [m for m in args.models.split(",") if m]
    unknown = [m for m in args.models if m not in MODELS]
    if unknown:
        p.error(f"--models: unknown {unknown}; choose from {', '.join(MODELS)}")
    args.datasets = [d for d in args.datasets.split(",") if d]
    missing = [d for d in args.datasets if not (Path(args.episodes_dir) / f"{d}.json").is_file()]
    if missing and not args.table_only:
        p.error(f"--datasets: no file {', '.join(str(Path(args.episodes_dir) / (d + '.json')) for d in missing)}")
    if args.limit is not None and args.limit <= 0:
        p.error(f"--limit must be positive, got {args.limit}")
    if not 0.0 <= args.forget < 1.0:
        p.error(f"--forget must be in [0, 1), got {args.forget}")
    if not os.path.isfile(args.config):
        p.error(f"--config: no file {args.config}")
    return args


@entry_point
def main(argv=None) -> int:
    args = parse_args(argv)
    exp = Experiment(config=args.config, out=Path(args.out), overrides=tuple(args.overrides),
                     episodes_dir=Path(args.episodes_dir), forget=args.forget, limit=args.limit,
                     share_encoders=not args.no_shared_encoders)
    text = table(exp) if args.table_only else run(exp, args.models, args.datasets)
    if args.table_only:
        exp.out.mkdir(parents=True, exist_ok=True)
        (exp.out / "table.md").write_text(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
