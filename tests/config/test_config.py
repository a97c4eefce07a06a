"""The composed `Config`: variant presets, choices as Literal, finite floats, the shipped files."""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Literal, Union, get_args, get_origin

import pytest

from memonav_jax import configlib
from memonav_jax.agent.agent_config import _VARIANT_PRESETS, VARIANTS, AgentConfig, variant_config
from memonav_jax.config import Config, EpisodeKind, load_config
from memonav_jax.configlib import ConfigError
from memonav_jax.env.episodes import KINDS

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
PRESET_KEYS = ("variant", "graph", "ltm", "forgetting")


def config_fields(cls=Config, prefix=""):
    """(dotted key, annotation) of every leaf field of the config tree."""
    for name, annotation in typing.get_type_hints(cls).items():
        if dataclasses.is_dataclass(annotation):
            yield from config_fields(annotation, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", annotation


def arms(annotation):
    if get_origin(annotation) in (Union, types.UnionType):
        return [a for a in get_args(annotation) if a is not type(None)]
    return [annotation]


FLOAT_KEYS = [key for key, annotation in config_fields() if float in arms(annotation)]


def preset_of(agent: AgentConfig) -> tuple:
    return tuple(getattr(agent, k) for k in PRESET_KEYS)


# ----------------------------------------------------------------------------- variant presets


@pytest.mark.parametrize("variant", VARIANTS)
def test_a_variant_override_applies_its_preset(variant):
    agent = load_config(None, [f"agent.variant={variant}"]).agent
    assert preset_of(agent) == preset_of(variant_config(variant))
    assert agent == variant_config(variant)


def test_the_readme_example_agent_variant_vgm_works_on_every_shipped_config():
    for path in sorted(CONFIGS.glob("*.yaml")):
        agent = load_config(str(path), ["agent.variant=vgm"]).agent
        assert preset_of(agent) == ("vgm", "gcn", "none", False), path.name


def test_keys_next_to_the_variant_override_its_preset():
    agent = load_config(None, ["agent.variant=memonav", "agent.graph=gcn", "agent.forgetting=false"]).agent
    assert preset_of(agent) == ("memonav", "gcn", "embedding", False)
    agent = load_config(None, ["agent.graph=gatv2", "agent.variant=vgm"]).agent  # the order does not matter
    assert preset_of(agent) == ("vgm", "gatv2", "none", False)


def test_yaml_keys_next_to_the_variant_override_its_preset_and_overrides_override_both(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text(f"base: {CONFIGS / 'quick.yaml'}\nagent: {{variant: vgm, graph: gatv2}}\n")
    cfg = load_config(str(path))
    assert preset_of(cfg.agent) == ("vgm", "gatv2", "none", False)
    assert cfg.agent.embed_dim == load_config(str(CONFIGS / "quick.yaml")).agent.embed_dim
    assert load_config(str(path), ["agent.graph=gcn"]).agent.graph == "gcn"


def test_an_explicit_key_that_contradicts_the_variant_is_refused_with_the_keys_named():
    with pytest.raises(ConfigError, match=r"agent.variant='vgm' has no global node: drop agent.ltm"):
        load_config(None, ["agent.variant=vgm", "agent.ltm=embedding"])


def test_the_shipped_variant_files_name_only_the_variant_and_equal_the_preset():
    memonav = load_config(str(CONFIGS / "memonav.yaml"))
    for variant in ("vgm", "cnnlstm"):
        cfg = load_config(str(CONFIGS / f"{variant}.yaml"))
        assert cfg.agent == dataclasses.replace(variant_config(variant), forget_fraction=memonav.agent.forget_fraction)
        assert cfg == load_config(str(CONFIGS / "memonav.yaml"), [f"agent.variant={variant}"] +
                                  (["run.stages=[bc, ppo]"] if variant == "cnnlstm" else []))
    assert memonav.agent == variant_config("memonav")


def test_the_goal_match_recipe_is_the_ppo_recipe_with_goal_match_only():
    ppo = load_config(str(CONFIGS / "memonav_ppo.yaml"))
    assert not ppo.agent.goal_match and ppo.ppo.stop_coef > 0 and ppo.run.stages[-1] == "ppo"
    assert load_config(str(CONFIGS / "memonav_goal_match.yaml")) == load_config(
        str(CONFIGS / "memonav_ppo.yaml"), ["agent.goal_match=true"])
    paper = load_config(str(CONFIGS / "memonav.yaml")).agent
    assert preset_of(ppo.agent) == preset_of(paper) and ppo.agent.embed_dim == paper.embed_dim


def test_the_near_recipe_is_the_ppo_recipe_with_the_near_pretraining_target_only():
    near = load_config(str(CONFIGS / "memonav_near.yaml"))
    assert near == load_config(str(CONFIGS / "memonav_ppo.yaml"),
                               ["vis_pretrain.near_coef=1.0", "vis_pretrain.near_share=0.5"])
    assert not near.agent.direction_input and not near.agent.goal_match  # the policy reads F_vis only


def test_a_variant_override_of_a_built_config_applies_the_preset_only_when_the_variant_changes():
    ablated = configlib.apply_overrides(Config(), ["agent.ltm=recurrent"])
    assert configlib.apply_overrides(ablated, ["agent.variant=memonav"]).agent.ltm == "recurrent"
    assert preset_of(configlib.apply_overrides(ablated, ["agent.variant=cnnlstm"]).agent) == preset_of(
        variant_config("cnnlstm"))


def test_the_presets_name_only_real_fields():
    fields = {f.name for f in dataclasses.fields(AgentConfig)}
    assert set(_VARIANT_PRESETS) == set(VARIANTS)
    for preset in _VARIANT_PRESETS.values():
        assert set(preset) <= fields


# ----------------------------------------------------------------------------- choices


PATHS = {"run.encoders_from"}  # free text by nature: a directory, not a choice


def test_every_string_choice_of_the_config_is_a_literal():
    plain = [key for key, annotation in config_fields() if str in arms(annotation) and key not in PATHS]
    assert plain == [], f"use typing.Literal for these choices: {plain}"
    assert all(str in arms(annotation) for key, annotation in config_fields() if key in PATHS)


def test_the_episode_kind_literal_lists_the_sampler_kinds():
    assert get_args(EpisodeKind) == KINDS


@pytest.mark.parametrize("key, annotation", [(k, a) for k, a in config_fields() if get_origin(a) is Literal])
def test_a_bad_choice_names_the_key_and_every_valid_choice(key, annotation):
    with pytest.raises(ConfigError) as info:
        load_config(None, [f"{key}=not_a_choice"])
    message = str(info.value)
    assert message.startswith(f"'{key}' must be one of ")
    for option in get_args(annotation):
        assert repr(option) in message


def test_a_bad_choice_in_python_names_the_section_key_and_choices():
    with pytest.raises(ValueError, match=r"agent.graph must be one of 'gatv2', 'gcn', got 'gat'"):
        AgentConfig(graph="gat")


# ----------------------------------------------------------------------------- finite floats


def test_the_config_has_the_float_keys_this_test_iterates_over():
    assert len(FLOAT_KEYS) >= 40 and "ppo.lr" in FLOAT_KEYS and "env.panorama.max_depth" in FLOAT_KEYS


@pytest.mark.parametrize("value", [".nan", ".inf", "-.inf"])
def test_every_float_key_refuses_non_finite_overrides(value):
    for key in FLOAT_KEYS:
        with pytest.raises(ConfigError, match=rf"^'{key}' must be a finite number"):
            load_config(None, [f"{key}={value}"])


def test_every_float_key_refuses_non_finite_yaml_values(tmp_path):
    for n, key in enumerate(FLOAT_KEYS):
        *sections, leaf = key.split(".")
        text = "".join(f"{'  ' * depth}{name}:\n" for depth, name in enumerate(sections))
        path = tmp_path / f"nan{n}.yaml"
        path.write_text(text + f"{'  ' * len(sections)}{leaf}: {('.nan', '.inf', '-.inf')[n % 3]}\n")
        with pytest.raises(ConfigError, match=rf"^{path}: '{key}' must be a finite number"):
            load_config(str(path))
