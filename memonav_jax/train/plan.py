"""The plan a training job prints when it starts: devices, run dir, stages and their lengths."""

from __future__ import annotations

from pathlib import Path

from memonav_jax.config import Config, env_steps_per_update

# On a CPU, a config above either size is one meant for an accelerator (the default is ≈ 60 M
# env-steps of 64×252 panoramas; configs/quick.yaml is ≈ 50 k env-steps of 16×63).
CPU_ENV_STEPS = 1_000_000
CPU_PANORAMA_PIXELS = 32 * 128


def stage_lines(cfg: Config, lengths: dict[str, int], resume_meta: dict | None) -> list[str]:
    """One line per stage of `cfg.run.stages`: its updates, env-steps and, when resuming, where it starts."""
    lines, stages = [], list(cfg.run.stages)
    resumed_at = stages.index(resume_meta["stage"]) if resume_meta else -1
    for index, stage in enumerate(stages):
        updates, per_update = lengths[stage], env_steps_per_update(cfg, stage)
        unit = "steps" if stage == "pretrain" else "updates"
        line = f"  {stage:<9}{updates:>7,} {unit}"
        if per_update:
            line += f" × {per_update:,} env-steps = {updates * per_update:,} env-steps"
        elif stage == "pretrain":
            line += f" × {cfg.pretrain.batch} panorama pairs"
        if stage == "pretrain" and cfg.run.encoders_from:
            line += f"  (skipped: F_loc and F_vis from {cfg.run.encoders_from})"
        elif index < resumed_at:
            line += "  (done)"
        elif index == resumed_at:
            line += f"  (resuming after update {resume_meta['stage_update']})"
        lines.append(line)
    return lines


def total_env_steps(cfg: Config, lengths: dict[str, int]) -> int:
    return sum(lengths[s] * (env_steps_per_update(cfg, s) or 0) for s in cfg.run.stages)


def cpu_warning(cfg: Config, lengths: dict[str, int]) -> str | None:
    """A pointer to configs/quick.yaml when a config sized for an accelerator runs on a CPU."""
    pano = cfg.env.panorama
    steps, pixels = total_env_steps(cfg, lengths), pano.height * pano.width
    if steps <= CPU_ENV_STEPS and pixels <= CPU_PANORAMA_PIXELS:
        return None
    return (f"warning: this config is sized for a GPU ({steps:,} env-steps of {pano.height}×{pano.width} panoramas) "
            "and would take many hours on a CPU; for a run of minutes use --config configs/quick.yaml")


def plan_lines(cfg: Config, run_dir: Path, devices: list, lengths: dict[str, int],
               resume_meta: dict | None = None) -> list[str]:
    """The start-up plan: devices, run dir, stages with lengths, and what to expect of the duration."""
    kinds = sorted({d.platform for d in devices})
    shown = ", ".join(str(d) for d in devices[:4]) + (", …" if len(devices) > 4 else "")
    limit = f" (run.time_limit_s stops the job after {cfg.run.time_limit_s:g} s)" if cfg.run.time_limit_s > 0 else ""
    lines = [f"devices: {len(devices)} × {', '.join(kinds)} ({shown})",
             f"run dir: {Path(run_dir).absolute()}",
             "stages:" + ("" if resume_meta is None else "  (resuming from the latest checkpoint)"),
             *stage_lines(cfg, lengths, resume_meta),
             ("duration: each stage's first update compiles it; the progress bars then show the time per update "
              f"and the time left{limit}")]
    if kinds == ["cpu"]:
        warning = cpu_warning(cfg, lengths)
        if warning:
            lines.append(warning)
    return lines


def scene_generation_note(cfg: Config) -> str | None:
    """A line announcing procedural houses about to be generated into the cache, None if all are cached."""
    sc = cfg.scenes
    if sc.source != "procedural":
        return None
    from memonav_jax.env.scenes import procedural

    missing = [(split, count) for split, count in (("train", sc.train_count), ("val", sc.val_count))
               if not procedural.bank_cache_path(split, count, sc.num_boxes).exists()]
    if not missing:
        return None
    counts = " + ".join(f"{count} {split}" for split, count in missing)
    return (f"scenes: generating {counts} houses ({sc.num_boxes} boxes) into {procedural.default_cache_dir()} "
            "(once; later runs read the cache)")
