"""Builds episode datasets (JSON, schema in docs/episodes.md) on the procedural houses of a split.

One file:
    python -m tools.make_episodes --split test --kind 1goal_hard --count 1000 \
        --out data/episodes/test_1goal_hard.json
The committed evaluation sets (test_/val_ × 1goal_hard, 2goal, 3goal, 4goal, 1000 each):
    python -m tools.make_episodes --all

Scenes are the first `--num-scenes` houses of the split (`scenes.scene_ids`); the episodes are
spread evenly over them.  The seed of each file is `--seed` (episodes of one scene depend only
on the seed, the scene id and the kind).

Your own MJCF scenes (env/scenes/mjcf.py; .xml files or directories of them):
    python -m tools.make_episodes --scenes my_scenes/ --kind 1goal_easy --count 200 --out mine.json
`--start X Y` picks the navigable region holding that point (the files' coordinates) instead of
the largest enclosed one.  Every file records the scenes it was made on (its "scenes" header:
generator version and box count, or the MJCF files' paths and hashes), so evaluation rebuilds
them from the file.
"""

from __future__ import annotations

import argparse
import os
import sys

from memonav_jax.cli import entry_point, refusing
from memonav_jax.env import episodes, scenes
from memonav_jax.env.scenes.scene import DEFAULT_NUM_BOXES

COMMITTED_KINDS = ("1goal_hard", "2goal", "3goal", "4goal")
COMMITTED_SPLITS = ("test", "val")


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", choices=scenes.SPLITS, default="test")
    parser.add_argument("--kind", choices=episodes.KINDS, default="1goal_hard")
    parser.add_argument("--count", type=int, default=1000, help="episodes per file")
    parser.add_argument("--num-scenes", type=int, default=20, help="houses of the split to use")
    parser.add_argument("--num-boxes", type=int, default=DEFAULT_NUM_BOXES)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="output JSON path (one file)")
    parser.add_argument("--scenes", nargs="+", metavar="PATH", default=None,
                        help="MJCF scene files or directories of them (instead of the procedural houses)")
    parser.add_argument("--start", type=float, nargs=2, metavar=("X", "Y"), default=None,
                        help="with --scenes: a point of the region to navigate (default: the largest enclosed)")
    parser.add_argument("--all", action="store_true", help="write the 8 committed files into --out-dir")
    parser.add_argument("--out-dir", default="data/episodes")
    args = parser.parse_args(argv)
    if not args.all and not args.out:
        parser.error("give --out PATH for one file, or --all for the committed set")
    if args.count < 1 or args.num_scenes < 1:
        parser.error("--count and --num-scenes must be positive")
    if args.scenes is not None and args.all:
        parser.error("--all writes the committed sets on procedural houses; give --out with --scenes")
    if args.start is not None and args.scenes is None:
        parser.error("--start is read only with --scenes")
    return args


def write_one(split: str, kind: str, count: int, num_scenes: int, num_boxes: int, seed: int, out: str) -> None:
    """Generates the houses of `split`, samples the dataset and saves it atomically at `out`."""
    ids = scenes.scene_ids(split, num_scenes)
    dataset = episodes.make_dataset(ids, kind, count, seed, split=split, num_boxes=num_boxes, progress=True)
    episodes.save_dataset(dataset, out)
    print(f"wrote {len(dataset['episodes'])} {kind} episodes on {num_scenes} {split} houses to {out}")


def write_mjcf(paths, start, kind: str, count: int, num_boxes: int, seed: int, out: str) -> None:
    """Converts the MJCF scenes, samples the dataset on them and saves it atomically at `out`."""
    from memonav_jax.env.scenes.source import mjcf_scenes

    bank, record = mjcf_scenes(paths, num_boxes, start)
    dataset = episodes.make_dataset(bank, kind, count, seed, split="mjcf", num_boxes=num_boxes, progress=True,
                                    scene_source=record)
    episodes.save_dataset(dataset, out)
    print(f"wrote {len(dataset['episodes'])} {kind} episodes on {len(bank)} MJCF scenes to {out}")


@entry_point
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.scenes is not None:
        with refusing(ValueError, FileNotFoundError):  # MJCFSceneError is a ValueError
            write_mjcf(args.scenes, args.start, args.kind, args.count, args.num_boxes, args.seed, args.out)
        return 0
    if args.all:
        jobs = [(s, k, os.path.join(args.out_dir, f"{s}_{k}.json")) for s in COMMITTED_SPLITS for k in COMMITTED_KINDS]
    else:
        jobs = [(args.split, args.kind, args.out)]
    for split, kind, out in jobs:
        write_one(split, kind, args.count, args.num_scenes, args.num_boxes, args.seed, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
