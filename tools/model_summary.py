"""Parameter counts of the agents per top-level submodule, at paper sizes, as a table on stdout.

Shapes only (`jax.eval_shape`): nothing is allocated or computed, so it is instant.

    python -m tools.model_summary                      # memonav, vgm, cnnlstm at 64×252
    python -m tools.model_summary --ablations          # also every ablation preset
    python -m tools.model_summary --obs 32 128 agent.embed_dim=256 agent.hidden=256

Overrides are dotted `agent.*` config keys, applied to every listed agent.
"""

from __future__ import annotations

import argparse
import math
import re
import sys

import jax

from memonav_jax import configlib
from memonav_jax.agent import policy
from memonav_jax.agent.agent_config import ABLATIONS, VARIANTS, AgentConfig, ablation_config, variant_config
from memonav_jax.cli import entry_point, error_exit, parse_with_overrides, refusing
from memonav_jax.config import Config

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


def with_agent_overrides(cfg: AgentConfig, overrides: list[str]) -> AgentConfig:
    """`cfg` with dotted ``agent.*=value`` overrides applied (ConfigError on a bad key or value)."""
    return configlib.apply_overrides(Config(agent=cfg), overrides).agent


@entry_point
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="tools/model_summary.py", description=__doc__.splitlines()[0])
    parser.add_argument("--obs", type=int, nargs=2, default=(64, 252), metavar=("H", "W"))
    parser.add_argument("--ablations", action="store_true", help="also list every ablation preset")
    parser.add_argument("overrides", nargs="*", metavar="agent.key=value",
                        help="dotted agent config overrides for all listed agents, e.g. agent.embed_dim=256")
    args = parse_with_overrides(parser, argv)
    others = [o for o in args.overrides if not o.startswith("agent.")]
    if others:
        error_exit(f"model_summary takes only agent.* overrides, got {', '.join(others)}")
    presets = {name: variant_config(name) for name in VARIANTS}
    if args.ablations:
        presets.update({name: ablation_config(name) for name in ABLATIONS})
    with refusing(configlib.ConfigError):
        configs = {name: with_agent_overrides(cfg, args.overrides) for name, cfg in presets.items()}
    print(f"Parameters per top-level submodule, panorama {args.obs[0]}×{args.obs[1]}")
    print(format_table(summary_rows(configs, tuple(args.obs))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
