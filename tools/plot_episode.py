"""Pictures of what a trained agent did: paths, topological maps, panoramas, LTM variation, GIFs.

    python -m tools.plot_episode --checkpoint runs/quick --episodes data/episodes/val_1goal_easy.json \
        --ids 0 3 --steps 50 100 -1 --out pics/ [--gif] [--mp4] [--forget 0.2] [--greedy] [--seed 1]
    python -m tools.plot_episode --checkpoint runs/quick --pool-kind 1goal_easy --count 4 --ids 0 1 --out pics/

--ids are indices into the dataset file (or into a pool of --count episodes of --pool-kind
sampled on the run's validation scenes with --seed).  For each chosen episode it writes
  episode<ID>_step<T>.png  at each --steps T (negative T counts from the end, -1 = the last step):
                           the top-down scene (boxes in their colours, navigable cells shaded), the
                           path walked so far, the start (S) and the numbered goals, the topological
                           map at step T (nodes where they were last written, edges, forgotten nodes
                           as grey crosses, the current node under a yellow arrow, node colour = goal
                           attention) and the current and goal panoramas;
  episode<ID>_ltm.png      the L2 change of the LTM output between consecutive steps with the goal
                           switches marked (paper appendix, "The Variation of the LTM");
  episode<ID>_stop.png     the geodesic distance to the current goal with the STOPs chosen, and per
                           step the policy's P(STOP) and the target-distance head's estimate against
                           its label (is STOP reading the goal?);
  episode<ID>.gif / .mp4   with --gif / --mp4, the episode animated over at most --max-frames
                           evenly spread steps (mp4 needs imageio-ffmpeg).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from memonav_jax.cli import entry_point, error_exit, parse_with_overrides, refusing  # noqa: E402
from memonav_jax.env.episodes import KINDS  # noqa: E402
from memonav_jax.env.scenes.occupancy import AGENT_HEIGHT  # noqa: E402
from memonav_jax.env.scenes.scene import FIRST_OBJECT_SLOT, GRID_CELL, GRID_SIZE, Scene, scene_at  # noqa: E402

GIF_FRAME_MS = 150


class PlotError(ValueError):
    """A request the episodes cannot satisfy (e.g. an id outside the dataset)."""


def parse_args(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="tools/plot_episode.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--checkpoint", required=True, help="run directory (or its checkpoints/ folder)")
    p.add_argument("--step", type=int, help="checkpoint step (default: the latest with a policy)")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--episodes", help="episode dataset JSON file")
    source.add_argument("--pool-kind", choices=KINDS,
                        help="sample --count episodes of this kind on the run's val scenes instead")
    p.add_argument("--count", type=int, default=4, help="episodes sampled with --pool-kind (default 4)")
    p.add_argument("--ids", type=int, nargs="+", required=True, help="episode indices to draw")
    p.add_argument("--steps", type=int, nargs="+", default=[-1],
                   help="steps to draw the map at (default: -1, the last)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--gif", action="store_true", help="also write an animated GIF per episode")
    p.add_argument("--mp4", action="store_true", help="also write an MP4 per episode (needs imageio-ffmpeg)")
    p.add_argument("--max-frames", type=int, default=100,
                   help="most frames of a GIF / MP4, spread evenly (default 100)")
    p.add_argument("--forget", type=float, help="forgetting fraction p (0 disables; default: the config's)")
    p.add_argument("--greedy", action="store_true", help="argmax actions (default: sampled)")
    p.add_argument("--seed", type=int, default=1, help="seed of the episodes' actions and of --pool-kind sampling")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="dotted config overrides, e.g. env.max_steps=200")
    args = parse_with_overrides(p, argv)
    if args.forget is not None and not 0.0 <= args.forget < 1.0:
        p.error(f"--forget must be in [0, 1), got {args.forget}")
    if args.max_frames < 2:
        p.error(f"--max-frames must be at least 2, got {args.max_frames}")
    if args.count < 1:
        p.error(f"--count must be at least 1, got {args.count}")
    if min(args.ids) < 0:
        p.error(f"--ids must be non-negative episode indices, got {args.ids}")
    return args


def forgetting_overrides(fraction: float | None) -> list[str]:
    """Config overrides for forgetting fraction p (None: keep the config's; 0: forgetting off)."""
    if fraction is None:
        return []
    if fraction == 0:
        return ["agent.forgetting=false"]
    return ["agent.forgetting=true", f"agent.forget_fraction={fraction}"]


# ----------------------------------------------------------------------------- episodes


def episode_source(args, cfg, env):
    """(env params, one name per pool episode) of --episodes or of a sampled --pool-kind pool."""
    from memonav_jax import world

    if args.episodes is not None:
        episodes, params = world.dataset_params(env, args.episodes)
        return params, [str(e.episode_id) for e in episodes]
    bank = world.scene_bank(cfg, "val")
    params = world.episode_params(env, bank, args.pool_kind, args.count, args.seed)
    return params, [f"{args.pool_kind} #{k}" for k in range(params.num_episodes)]


def check_ids(ids, num_episodes: int, where: str) -> list[int]:
    """The distinct ids in order; PlotError naming the ones outside [0, num_episodes)."""
    bad = [i for i in ids if not 0 <= i < num_episodes]
    if bad:
        raise PlotError(f"--ids {bad} are outside {where}, which has {num_episodes} episodes (0 .. {num_episodes - 1})")
    return list(dict.fromkeys(ids))


def resolve_steps(steps, length: int) -> list[int]:
    """Distinct steps in [0, length): negative ones count from the end, too large ones clip to the last."""
    resolved = [length + s if s < 0 else s for s in steps]
    return sorted({min(max(s, 0), length - 1) for s in resolved})


# ----------------------------------------------------------------------------- drawing


def box_corners(center, half, yaw) -> np.ndarray:
    """(4, 2) footprint corners of a box rotated by yaw about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.asarray(half[:2])
    return np.asarray(center[:2]) + local @ np.array([[c, s], [-s, c]])


def draw_scene(ax, scene: Scene) -> None:
    """Navigable cells shaded, box footprints in their colours (boxes above the agent outlined)."""
    size = GRID_SIZE * GRID_CELL
    ax.imshow(np.asarray(scene.free).T, origin="lower", cmap="Greys", vmin=0, vmax=4, alpha=0.6,
              extent=(0, size, 0, size), interpolation="nearest")
    for k in np.flatnonzero(np.asarray(scene.box_valid)[FIRST_OBJECT_SLOT:]) + FIRST_OBJECT_SLOT:
        center, half = scene.box_center[k], scene.box_half[k]
        hangs = center[2] - half[2] >= AGENT_HEIGHT
        ax.add_patch(Polygon(box_corners(center, half, float(scene.box_yaw[k])), closed=True, edgecolor="k",
                             linewidth=0.4, facecolor="none" if hangs else tuple(scene.box_rgb[k]),
                             linestyle=":" if hangs else "-"))
    extent = np.asarray(scene.extent)
    ax.set_xlim(-0.3, extent[0] + 0.3)
    ax.set_ylim(-0.3, extent[1] + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def draw_path(ax, traj, i: int, t: int) -> None:
    """The path up to step t, the agent's heading there, the start and the numbered goals."""
    xy = traj.path(i)[: t + 1]
    ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:red", linewidth=1.5, alpha=0.8, zorder=3)
    x, y, yaw = traj.pose[t, i]
    ax.arrow(x, y, 0.35 * np.cos(yaw), 0.35 * np.sin(yaw), width=0.04, color="tab:red", zorder=6)
    sx, sy = traj.start[i, :2]
    ax.scatter([sx], [sy], marker="s", s=80, c="white", edgecolors="k", zorder=5)
    ax.annotate("S", (sx, sy), ha="center", va="center", fontsize=7, zorder=6)
    current_goal = traj.goal_index[t, i]
    for k in range(int(traj.num_goals[i])):
        gx, gy = traj.goals[i, k, :2]
        ax.scatter([gx], [gy], marker="*", s=260 if k == current_goal else 160, zorder=5,
                   c="tab:orange" if k == current_goal else "khaki", edgecolors="k")
        ax.annotate(str(k + 1), (gx, gy), ha="center", va="center", fontsize=7, zorder=6)


def draw_graph(ax, traj, i: int, t: int):
    """The topological map at step t; returns the scatter whose colours are the goal attention."""
    valid, forgotten = traj.valid[t, i], traj.forgotten[t, i]
    xy, attention = traj.node_xy[t, i], traj.goal_attention[t, i]
    a, b = np.nonzero(np.triu(traj.adjacency[t, i] & valid[:, None] & valid[None, :]))
    if a.size:
        touches_forgotten = forgotten[a] | forgotten[b]
        ax.add_collection(LineCollection(np.stack([xy[a], xy[b]], axis=1), zorder=4, linewidths=1.0,
                                         colors=np.where(touches_forgotten[:, None], [[0.6, 0.6, 0.6, 0.6]],
                                                         [[0.1, 0.1, 0.4, 0.9]]),
                                         linestyles=["--" if f else "-" for f in touches_forgotten]))
    kept, lost = valid & ~forgotten, valid & forgotten
    vmax = max(float(attention[kept].max()) if kept.any() else 0.0, 1e-6)
    points = ax.scatter(xy[kept, 0], xy[kept, 1], c=attention[kept], cmap="viridis", vmin=0.0, vmax=vmax,
                        s=55, edgecolors="k", linewidths=0.6, zorder=7)
    ax.scatter(xy[lost, 0], xy[lost, 1], marker="x", c="dimgrey", s=45, linewidths=1.5, zorder=7)
    cx, cy = xy[traj.current[t, i]]
    ax.scatter([cx], [cy + 0.28], marker="v", s=140, c="gold", edgecolors="k", zorder=8)
    return points


def draw_panorama(ax, rgb: np.ndarray, title: str) -> None:
    ax.imshow(rgb, interpolation="nearest", aspect="auto")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def step_title(traj, i: int, t: int, name: str) -> str:
    valid, forgotten = traj.valid[t, i], traj.forgotten[t, i]
    return (f"{name} · step {t + 1}/{traj.episode_length(i)} · goal {traj.goal_index[t, i] + 1}/"
            f"{traj.num_goals[i]} · {int(valid.sum())} nodes, {int((valid & forgotten).sum())} forgotten")


def step_figure(scene: Scene, traj, i: int, t: int, rgb, goal_rgb, name: str, dpi: int = 100):
    """The figure of env i at step t: map with path and graph on the left, panoramas on the right."""
    fig = plt.figure(figsize=(12, 6), dpi=dpi, layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=(1.0, 1.25))
    ax = fig.add_subplot(grid[:, 0])
    draw_scene(ax, scene)
    draw_path(ax, traj, i, t)
    points = draw_graph(ax, traj, i, t)
    fig.colorbar(points, ax=ax, fraction=0.04, pad=0.02, label="goal attention")
    draw_panorama(fig.add_subplot(grid[0, 1]), rgb, "current panorama")
    draw_panorama(fig.add_subplot(grid[1, 1]), goal_rgb, f"goal {traj.goal_index[t, i] + 1} panorama")
    fig.suptitle(step_title(traj, i, t, name), fontsize=10)
    return fig


def ltm_figure(traj, i: int, name: str):
    """L2 change of the LTM output between consecutive steps, goal switches as green lines."""
    change = traj.ltm_change(i)
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=100)
    ax.plot(np.arange(1, change.size + 1), change, color="tab:blue", linewidth=1.2)
    for k, t in enumerate(traj.goal_switches(i)):
        ax.axvline(t, color="tab:green", linestyle="--", linewidth=1.2, label="new goal" if k == 0 else None)
    if traj.goal_switches(i).size:
        ax.legend(loc="upper right", fontsize=8)
    if not np.any(traj.ltm[:, i]):
        ax.text(0.5, 0.5, "this agent has no LTM (its output is zero)", transform=ax.transAxes, ha="center")
    ax.set_xlabel("step t")
    ax.set_ylabel("‖LTM(t) − LTM(t−1)‖₂")
    ax.set_title(f"{name}: variation of the LTM", fontsize=10)
    fig.tight_layout()
    return fig


def stop_figure(traj, i: int, name: str, success_distance: float):
    """Above: the geodesic distance to the current goal, the success radius and the steps where the
    agent chose STOP.  Below: the policy's P(STOP), and the target-distance head's estimate against
    its label max(1 − d/2, 0).  Goal switches as green lines in both."""
    from memonav_jax.env.geodesic import STOP

    trace = traj.stop_trace(i)
    steps = np.arange(trace["goal_distance"].size)
    stops = steps[traj.action[: steps.size, i] == STOP]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 4.8), dpi=100, sharex=True)
    top.plot(steps, trace["goal_distance"], color="tab:blue", linewidth=1.2, label="geodesic distance")
    top.axhline(success_distance, color="tab:gray", linestyle=":", linewidth=1.0, label="success radius")
    top.scatter(stops, trace["goal_distance"][stops], color="tab:red", zorder=3, s=18, label="STOP")
    top.set_ylabel("to the goal (m)")
    bottom.plot(steps, trace["stop_prob"], color="tab:red", linewidth=1.2, label="P(STOP)")
    bottom.plot(steps, trace["closeness"], color="tab:purple", linewidth=1.2, label="distance head")
    bottom.plot(steps, trace["closeness_label"], color="tab:purple", linestyle="--", linewidth=1.0,
                label="its label max(1 − d/2, 0)")
    bottom.set_ylim(-0.02, 1.02)
    bottom.set_xlabel("step t")
    for ax in (top, bottom):
        for t in traj.goal_switches(i):
            ax.axvline(t, color="tab:green", linestyle="--", linewidth=1.0)
        ax.legend(loc="upper right", fontsize=7)
    top.set_title(f"{name}: what STOP reads", fontsize=10)
    fig.tight_layout()
    return fig


def figure_pixels(fig) -> np.ndarray:
    """(H, W, 3) uint8 pixels of a drawn figure (closes it)."""
    fig.canvas.draw()
    pixels = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return pixels


# ----------------------------------------------------------------------------- outputs


def save_figure(fig, path: Path, written: list) -> None:
    fig.savefig(path, dpi=fig.dpi, bbox_inches="tight")
    plt.close(fig)
    written.append(path)


def frame_steps(length: int, max_frames: int) -> list[int]:
    """At most `max_frames` evenly spread steps of an episode of `length` steps, first and last included."""
    return sorted(set(np.linspace(0, length - 1, min(length, max_frames)).round().astype(int).tolist()))


def write_gif(frames: list[np.ndarray], path: Path, written: list) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=GIF_FRAME_MS, loop=0)
    written.append(path)


def write_mp4(frames: list[np.ndarray], path: Path, written: list) -> None:
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (imageio's ffmpeg backend)
    except ImportError:
        print(f"note: --mp4 needs imageio and imageio-ffmpeg (pip install imageio imageio-ffmpeg); {path} not written",
              file=sys.stderr)
        return
    imageio.mimwrite(path, frames, fps=1000 // GIF_FRAME_MS, macro_block_size=1)
    written.append(path)


def write_episode(args, env, source: "EpisodeSource", traj, i: int, name: str, out: Path) -> list[Path]:
    """Every requested picture of env i; returns the files written."""
    from memonav_jax.evaluate.trajectory import views_at

    episode, length = int(traj.episode_ids[i]), traj.episode_length(i)
    scene = scene_at(source.host_bank, int(traj.scene_index[i]))
    picture_steps = resolve_steps(args.steps, length)
    movie_steps = frame_steps(length, args.max_frames) if args.gif or args.mp4 else []
    all_steps = sorted(set(picture_steps) | set(movie_steps))
    rgb, goal_rgb = views_at(env, source.device, traj, i, all_steps)
    views = {t: (rgb[k], goal_rgb[k]) for k, t in enumerate(all_steps)}
    written: list[Path] = []
    for t in picture_steps:
        fig = step_figure(scene, traj, i, t, *views[t], name)
        save_figure(fig, out / f"episode{episode}_step{t + 1:03d}.png", written)
    save_figure(ltm_figure(traj, i, name), out / f"episode{episode}_ltm.png", written)
    save_figure(stop_figure(traj, i, name, env.config.success_distance), out / f"episode{episode}_stop.png", written)
    if movie_steps:
        frames = [figure_pixels(step_figure(scene, traj, i, t, *views[t], name, dpi=60)) for t in movie_steps]
        if args.gif:
            write_gif(frames, out / f"episode{episode}.gif", written)
        if args.mp4:
            write_mp4(frames, out / f"episode{episode}.mp4", written)
    return written


class EpisodeSource:
    """The env params on device and their scene bank on the host (drawing reads it often)."""

    def __init__(self, device_params):
        import jax

        self.device = device_params
        self.host_bank = jax.device_get(device_params.bank)


def run(args) -> list[Path]:
    """Loads the policy, records the chosen episodes and draws them; returns the files written."""
    import jax

    from memonav_jax.acting.restore import load_policy
    from memonav_jax.evaluate.trajectory import record_episodes

    overrides = list(args.overrides) + forgetting_overrides(args.forget)
    cfg, actor, variables, loc_variables = load_policy(args.checkpoint, args.step, overrides)
    if args.episodes is not None:
        from memonav_jax import world

        actor = world.dataset_actor(actor, args.episodes)  # the file's scenes, whatever the training config's
    params, names = episode_source(args, cfg, actor.env)
    ids = check_ids(args.ids, params.num_episodes, args.episodes or f"the sampled {args.pool_kind} pool")
    traj = record_episodes(actor, variables, loc_variables, params, np.asarray(ids), jax.random.PRNGKey(args.seed),
                           greedy=args.greedy)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source = EpisodeSource(params)
    written = []
    for i, episode in enumerate(ids):
        written += write_episode(args, actor.env, source, traj, i, names[episode], out)
    return written


@entry_point
def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from memonav_jax import configlib
    from memonav_jax.checkpoint import CheckpointError
    from memonav_jax.env.episodes import EpisodeError

    if args.episodes is not None and not os.path.isfile(args.episodes):
        error_exit(f"episode file {args.episodes} does not exist")
    with refusing(CheckpointError, configlib.ConfigError, EpisodeError, PlotError):
        written = run(args)
    for path in written:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
