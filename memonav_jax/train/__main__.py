"""`python -m memonav_jax.train [--config CONFIG] [--run-dir DIR] [--resume] [key=value ...]`"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

from memonav_jax.cli import XLA_FAILURE_STATUS, entry_point, error_exit, parse_with_overrides, refusing, xla_failure_message

EPILOG = """overrides: dotted config keys, e.g.  ppo.lr=3e-4  ppo.num_envs=64  agent.variant=vgm
examples:
  python -m memonav_jax.train                                   # default MemoNav, default scenes
  python -m memonav_jax.train --config configs/quick.yaml --run-dir runs/quick
  python -m memonav_jax.train --run-dir runs/quick --resume     # continue a run with its own config
  python -m memonav_jax.train --run-dir runs/quick --resume bc.updates=500   # ... and a longer BC stage
  python -m memonav_jax.train --run-dir runs/bc --resume "run.stages=[pretrain,bc,ppo]"   # a finished run, PPO added
  python -m memonav_jax.train run.time_limit_s=3000             # checkpoint and stop after 50 min
exit status: 0 done or stopped by run.time_limit_s; 2 bad input; 3 training diverged (NaN/inf);
  4 XLA could not compile or run a program (out of memory, a compiler error); 130/143 SIGINT/SIGTERM.
  Every non-zero status leaves the run's checkpoints as they were."""



def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="python -m memonav_jax.train", description="Train a MemoNav / VGM / CNN-LSTM agent "
        "(stages: F_loc pretraining, behaviour cloning, PPO) on procedural MJX scenes.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", help="YAML config file (default: built-in MemoNav defaults; with --resume, "
                        "the run's own DIR/config.yaml)")
    parser.add_argument("--run-dir", help="output directory (default: runs/<variant>-<time>)")
    parser.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --run-dir")
    parser.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard event files")
    parser.add_argument("overrides", nargs="*", help="dotted config overrides key=value")
    return parse_with_overrides(parser, argv)


@entry_point
def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from memonav_jax.checkpoint import CheckpointError
    from memonav_jax.config import load_config
    from memonav_jax.configlib import ConfigError

    if args.resume and not args.run_dir:
        error_exit("--resume needs --run-dir (the run to continue)")
    if args.resume and not Path(args.run_dir).is_dir():
        error_exit(f"--resume: the run directory {args.run_dir} does not exist; give the --run-dir of an "
                   "earlier run, or drop --resume to start a new one")
    if args.resume and args.config is None and (Path(args.run_dir) / "config.yaml").is_file():
        args.config = str(Path(args.run_dir) / "config.yaml")  # a resumed run keeps its own config
    with refusing(ConfigError):
        cfg = load_config(args.config, args.overrides)
    run_dir = args.run_dir or f"runs/{cfg.agent.variant}-{time.strftime('%Y%m%d-%H%M%S')}"
    if cfg.run.encoders_from and not args.resume:
        from memonav_jax.train import encoders

        with refusing(CheckpointError):
            encoders.require(cfg.run.encoders_from)

    from memonav_jax import compilation, parallel
    from memonav_jax.train import job

    compilation.use_compilation_cache()
    parallel.initialize_distributed()
    import jax

    try:
        with refusing(CheckpointError, ConfigError), refusing(job.TrainingDiverged, status=3):
            result = job.run(cfg, run_dir, resume=args.resume, tensorboard=not args.no_tensorboard)
    except jax.errors.JaxRuntimeError as failure:
        error_exit(job_failure_message(failure, run_dir, jax.default_backend()), XLA_FAILURE_STATUS)
    except job.Interrupted as stop:
        if stop.step is None:  # it stopped at once: name the last one
            stop.step = latest_checkpoint_step(run_dir)
        print(interrupted_message(stop, run_dir), flush=True)
        return stop.exit_code
    if result is None:
        print(f"stopped at run.time_limit_s={cfg.run.time_limit_s:g} with a checkpoint; continue with: "
              f"python -m memonav_jax.train --run-dir {run_dir} --resume run.time_limit_s=0")
        return 0
    print(f"done: {run_dir}")
    return 0


def job_failure_message(failure: BaseException, run_dir: str, backend: str) -> str:
    """One line: what XLA refused, what to change, and that the run's checkpoints are untouched."""
    latest = latest_checkpoint_step(run_dir)
    kept = (f"the run's checkpoints are intact (latest: step {latest}); continue with: python -m memonav_jax.train "
            f"--run-dir {run_dir} --resume KEY=VALUE" if latest is not None else "no checkpoint was written yet")
    return xla_failure_message(
        failure, backend,
        f"lower the stage's num_envs (bc, dagger, ppo), raise ppo.minibatches, or set agent.compute_dtype=bfloat16; {kept}",
        f"a setting that changes the program (agent.compute_dtype, agent.replay=scan, the stage's num_envs) may "
        f"avoid it; {kept}")


def latest_checkpoint_step(run_dir: str) -> int | None:
    folder = Path(run_dir) / "checkpoints"
    if not folder.is_dir():
        return None
    from memonav_jax.checkpoint import Checkpointer

    return Checkpointer(folder, create=False).latest_step()


def interrupted_message(stop, run_dir: str) -> str:
    """What a stop signal did to the run, and how to continue it."""
    resume = f"python -m memonav_jax.train --run-dir {run_dir} --resume"
    if stop.checkpointed:
        return f"stopped by {stop.signal_name} with a checkpoint at step {stop.step}; continue with: {resume}"
    if stop.step is not None:
        return (f"stopped by {stop.signal_name} at once (no new checkpoint); the run's latest checkpoint is step "
                f"{stop.step}; continue with: {resume}")
    return f"stopped by {stop.signal_name} before the first checkpoint; nothing to resume (start the run again)"


def exit_now_if_compiling(status: int, exit_process=os._exit, threads=threading.enumerate) -> None:
    """Ends the process with `status` at once (stdout and stderr flushed) while an ahead-of-time
    compile thread (`train.ahead`, threads named compile-*) is still alive: interpreter shutdown
    would tear that daemon thread down inside an XLA compilation and abort the process ("FATAL:
    exception not rethrown", signal 6) instead of exiting with `status`.  The job has written its
    checkpoints and closed its logs by then (checkpoints are saved synchronously).  `threads()` lists
    the live threads."""
    if any(t.name.startswith("compile-") and t.is_alive() for t in threads()):
        sys.stdout.flush()
        sys.stderr.flush()
        exit_process(status)


if __name__ == "__main__":
    code = main()
    exit_now_if_compiling(code)
    sys.exit(code)
