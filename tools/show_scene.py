"""Draws one procedural house or MJCF scene: a top-down map with a pose, and the RGB-D panorama at that pose.

    python -m tools.show_scene --scene-id 12 --out house12.png
    python -m tools.show_scene --scene-id 3 --split val --pose 2.5 3.0 1.57 --out val3.png

A user's MJCF scene (converted as for training, env/scenes/mjcf.py; the pose is in the
converted scene's frame, shifted by the offset the title gives):

    python -m tools.show_scene --scenes my_scene.xml --out mine.png

Without --split, --scene-id is the global scene id; with --split it is the index of the scene
within that split (``scenes.scene_ids(split, N + 1)[N]``).  The default pose is a random free
cell (seeded by --seed) with a random heading.  Boxes are drawn as their footprints in their
colours (boxes that hang above the agent are outlined only), the navigable grid is shaded.
"""

from __future__ import annotations

import argparse
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from memonav_jax.cli import entry_point, refusing  # noqa: E402
from memonav_jax.env import scenes  # noqa: E402
from memonav_jax.env.scenes.occupancy import AGENT_HEIGHT  # noqa: E402
from memonav_jax.env.scenes.scene import FIRST_OBJECT_SLOT, GRID_CELL, GRID_SIZE, Scene  # noqa: E402


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene-id", type=int, default=None,
                        help="global scene id, or the index within --split when that is given")
    parser.add_argument("--scenes", metavar="FILE.xml", default=None, help="draw this MJCF scene instead of a house")
    parser.add_argument("--start", type=float, nargs=2, metavar=("X", "Y"), default=None,
                        help="with --scenes: a point of the region to navigate (the file's coordinates)")
    parser.add_argument("--split", choices=scenes.SPLITS, default=None)
    parser.add_argument("--pose", type=float, nargs=3, metavar=("X", "Y", "YAW"), default=None,
                        help="agent pose: metres, metres, radians (default: a random free cell)")
    parser.add_argument("--num-boxes", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0, help="seed of the default pose")
    parser.add_argument("--out", required=True, help="output PNG path")
    args = parser.parse_args(argv)
    if (args.scene_id is None) == (args.scenes is None):
        parser.error("give --scene-id N (a procedural house) or --scenes FILE.xml (an MJCF scene)")
    if args.scene_id is not None and args.scene_id < 0:
        parser.error(f"--scene-id must be >= 0, got {args.scene_id}")
    if args.start is not None and args.scenes is None:
        parser.error("--start is read only with --scenes")
    return args


def global_scene_id(scene_id: int, split: str | None) -> int:
    """The global id of `scene_id` (an index within `split` when a split is given)."""
    return scene_id if split is None else int(scenes.scene_ids(split, scene_id + 1)[scene_id])


def default_pose(scene: Scene, seed: int) -> np.ndarray:
    """(3,) float32 pose (x, y, yaw) at the centre of a random free cell, random heading."""
    rng = np.random.default_rng(seed)
    cells = np.argwhere(np.asarray(scene.free))
    if len(cells) == 0:
        raise ValueError("the scene has no free cell to stand on")
    i, j = cells[rng.integers(len(cells))]
    return np.array([(i + 0.5) * GRID_CELL, (j + 0.5) * GRID_CELL, rng.uniform(-np.pi, np.pi)], np.float32)


def box_corners(center, half, yaw) -> np.ndarray:
    """(4, 2) footprint corners of a box."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.asarray(half[:2])
    return np.asarray(center[:2]) + local @ np.array([[c, s], [-s, c]])


def draw_map(ax, scene: Scene, pose) -> None:
    """Top-down map: free grid shaded, box footprints coloured, pose as an arrow."""
    extent = np.asarray(scene.extent)
    ax.imshow(np.asarray(scene.free).T, origin="lower", cmap="Greys", vmin=0, vmax=4, alpha=0.6,
              extent=(0, GRID_SIZE * GRID_CELL, 0, GRID_SIZE * GRID_CELL), interpolation="nearest")
    for k in _object_slots(scene):
        center, half, yaw = scene.box_center[k], scene.box_half[k], float(scene.box_yaw[k])
        hangs = center[2] - half[2] >= AGENT_HEIGHT
        ax.add_patch(Polygon(box_corners(center, half, yaw), closed=True, edgecolor="k", linewidth=0.4,
                             facecolor="none" if hangs else tuple(scene.box_rgb[k]),
                             linestyle=":" if hangs else "-"))
    x, y, yaw = (float(v) for v in pose)
    ax.arrow(x, y, 0.6 * np.cos(yaw), 0.6 * np.sin(yaw), width=0.06, color="red", zorder=5)
    ax.set_xlim(-0.5, extent[0] + 0.5)
    ax.set_ylim(-0.5, extent[1] + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _object_slots(scene: Scene) -> np.ndarray:
    """Valid box slots other than the floor and ceiling, tall boxes drawn last (on top)."""
    valid = np.flatnonzero(np.asarray(scene.box_valid))
    valid = valid[valid >= FIRST_OBJECT_SLOT]
    return valid[np.argsort(scene.box_center[valid, 2] + scene.box_half[valid, 2], kind="stable")]


def render_at(scene: Scene, pose):
    """(rgb (H, W, 3) uint8, depth (H, W) float32) panorama at `pose` by the default renderer."""
    import jax
    import jax.numpy as jnp

    from memonav_jax.env.render import PanoramaConfig, render_panorama

    scene_j = jax.tree_util.tree_map(jnp.asarray, scene)
    rgb, depth = render_panorama(scene_j, jnp.asarray(pose, jnp.float32), PanoramaConfig())
    return np.asarray(rgb), np.asarray(depth)[..., 0]


def figure(scene: Scene, pose, title: str):
    """The matplotlib figure: map on the left, RGB and depth panoramas on the right."""
    rgb, depth = render_at(scene, pose)
    fig = plt.figure(figsize=(14, 6))
    grid = fig.add_gridspec(2, 2, width_ratios=(1, 1.6))
    draw_map(fig.add_subplot(grid[:, 0]), scene, pose)
    panels = ((rgb, "RGB", {}), (depth, "depth / max depth", dict(cmap="viridis", vmin=0, vmax=1)))
    for row, (image, name, kwargs) in enumerate(panels):
        ax = fig.add_subplot(grid[row, 1])
        ax.imshow(image, interpolation="nearest", **kwargs)
        ax.set_title(name)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title)
    return fig


def scene_and_name(args) -> tuple[Scene, str]:
    """The scene to draw and the start of its title."""
    if args.scenes is not None:
        from memonav_jax.env.scenes.mjcf import load_mjcf_scene

        loaded = load_mjcf_scene(args.scenes, args.num_boxes, start=args.start)
        shift = ", ".join(f"{v:+.2f}" for v in loaded.offset)
        return loaded.scene, f"{args.scenes} (shifted by {shift} m)"
    scene_id = global_scene_id(args.scene_id, args.split)
    return scenes.generate_scene(scene_id, args.num_boxes), f"scene {scene_id} ({scenes.split_of(scene_id)})"


@entry_point
def main(argv=None) -> int:
    args = parse_args(argv)
    with refusing(ValueError, FileNotFoundError):  # MJCFSceneError is a ValueError
        scene, name = scene_and_name(args)
        pose = np.asarray(args.pose, np.float32) if args.pose is not None else default_pose(scene, args.seed)
    title = (f"{name}, {int(scene.box_valid.sum())} boxes, "
             f"pose ({pose[0]:.2f}, {pose[1]:.2f}, {np.degrees(pose[2]):.0f}°)")
    fig = figure(scene, pose, title)
    fig.savefig(args.out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    print(f"wrote {args.out}: {title}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
