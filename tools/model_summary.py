"""Parameter counts of the agents per top-level submodule, at paper sizes, as a table on stdout.

Shapes only (`jax.eval_shape`): nothing is allocated or computed, so it is instant.

    python tools/model_summary.py                      # memonav, vgm, cnnlstm at 64×252
    python tools/model_summary.py --ablations          # also every ablation preset
    python tools/model_summary.py --obs 32 128 --override embed_dim=256 hidden=256
"""

from __future__ import annotations

import argparse
import math
import re

import jax

from memonav_jax.agent import policy
from memonav_jax.agent.agent_config import ABLATIONS, AgentConfig, ablation_config, variant_config

VARIANTS = ("memonav", "vgm", "cnnlstm")
BATCH_STATS = "(batch_stats)"


def parameter_counts(cfg: AgentConfig, obs_shape: tuple[int, int] = (64, 252)) -> dict[str, int]:
    """{top-level submodule: trainable parameter count}; stacked LSTM layers are summed as "lstm",
    and the non-trainable F_vis statistics appear under "(batch_stats)"."""
    shapes = jax.eval_shape(lambda key: policy.init_params(cfg, key, obs_shape), jax.random.PRNGKey(0))
    counts: dict[str, int] = {}
    for name, tree in shapes["params"].items():
        group = re.sub(r"_\d+$", "", name)
        counts[group] = counts.get(group, 0) + _size(tree)
    counts[BATCH_STATS] = _size(shapes.get("batch_stats", {}))
    return counts


def _size(tree) -> int:
    return sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree))


def summary_rows(configs: dict[str, AgentConfig], obs_shape: tuple[int, int]) -> dict[str, dict[str, int]]:
    """{config name: parameter_counts} for each named config."""
    return {name: parameter_counts(cfg, obs_shape) for name, cfg in configs.items()}


def format_table(rows: dict[str, dict[str, int]]) -> str:
    """Submodules as rows, configs as columns, with a trainable total."""
    names = list(rows)
    parts = list(dict.fromkeys(p for counts in rows.values() for p in counts if p != BATCH_STATS))
    width = max(len(p) for p in parts + ["trainable total", BATCH_STATS])
    cols = [max(len(n), 12) for n in names]
    line = lambda label, cells: f"{label:<{width}}  " + "  ".join(f"{c:>{w}}" for c, w in zip(cells, cols))
    out = [line("submodule", names), "-" * (width + 2 + sum(w + 2 for w in cols))]
    for part in parts:
        out.append(line(part, [f"{rows[n][part]:,}" if part in rows[n] else "-" for n in names]))
    out.append(line("trainable total", [f"{sum(v for k, v in rows[n].items() if k != BATCH_STATS):,}"
                                        for n in names]))
    out.append(line(BATCH_STATS, [f"{rows[n].get(BATCH_STATS, 0):,}" for n in names]))
    return "\n".join(out)


def _parse_override(text: str) -> tuple[str, object]:
    key, _, value = text.partition("=")
    fields = {f.name: f for f in AgentConfig.__dataclass_fields__.values()}
    if key not in fields or not value:
        raise SystemExit(f"--override needs FIELD=VALUE with FIELD an AgentConfig field, got {text!r}")
    default = fields[key].default
    if isinstance(default, bool):
        return key, value.lower() in ("1", "true", "yes")
    if isinstance(default, tuple):
        return key, tuple(int(v) for v in value.split(","))
    return key, type(default)(value)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obs", type=int, nargs=2, default=(64, 252), metavar=("H", "W"))
    parser.add_argument("--ablations", action="store_true", help="also list every ablation preset")
    parser.add_argument("--override", nargs="*", default=(), help="AgentConfig FIELD=VALUE for all configs")
    args = parser.parse_args(argv)
    over = dict(_parse_override(o) for o in args.override)
    configs = {name: variant_config(name, **over) for name in VARIANTS}
    if args.ablations:
        configs.update({name: ablation_config(name, **over) for name in ABLATIONS})
    print(f"Parameters per top-level submodule, panorama {args.obs[0]}×{args.obs[1]}")
    print(format_table(summary_rows(configs, tuple(args.obs))))


if __name__ == "__main__":
    main()
