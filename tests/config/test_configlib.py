"""Tests of memonav_jax.configlib on a sample nested config defined here."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

import pytest
import yaml

from memonav_jax.cli import entry_point, error_exit, refusing
from memonav_jax.configlib import (
    ConfigError,
    apply_overrides,
    from_dict,
    load_yaml,
    save_yaml,
    to_dict,
)


@dataclasses.dataclass(frozen=True)
class PanoramaConfig:
    height: int = 64
    width: int = 252
    max_depth: float = 10.0

    def __post_init__(self):
        if self.width % 12:
            raise ValueError(f"width must be a multiple of 12 (one per camera), got {self.width}")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    batch: int = 16
    panorama: PanoramaConfig = dataclasses.field(default_factory=PanoramaConfig)


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    lr: float = 2.5e-4
    epochs: int = 2
    clip: Optional[float] = 0.2
    normalise_advantage: bool = True


@dataclasses.dataclass(frozen=True)
class ForgetConfig:
    ratio: float = 0.2


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    variant: Literal["memonav", "vgm", "cnnlstm"] = "memonav"
    hidden_sizes: tuple[int, ...] = (512, 512)
    forget: ForgetConfig | None = None


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    agent: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    run_name: str = "run"
    seed: int = 0
    tags: list[str] = dataclasses.field(default_factory=list)
    weights: dict[str, float] = dataclasses.field(default_factory=dict)
    eval_point: tuple[int, float] = (1, 0.5)

    def __post_init__(self):
        if self.seed < 0:
            raise ValueError(f"seed must be non-negative, got {self.seed}")


@dataclasses.dataclass(frozen=True)
class NeedsName:
    name: str
    size: int = 1


def config_error(call, *args) -> str:
    """Runs ``call(*args)``, requires a one-line ConfigError and returns its message."""
    with pytest.raises(ConfigError) as info:
        call(*args)
    message = str(info.value)
    assert "\n" not in message
    return message


# ----------------------------------------------------------------------------- from_dict


def test_from_dict_empty_gives_defaults():
    assert from_dict(ExperimentConfig, {}) == ExperimentConfig()


def test_from_dict_builds_nested_and_widens_types():
    cfg = from_dict(ExperimentConfig, {
        "env": {"panorama": {"width": 120, "max_depth": 8}},
        "ppo": {"lr": 1, "clip": None},
        "agent": {"hidden_sizes": [64, 32], "forget": {"ratio": 0.3}},
        "tags": ("a", "b"),
        "eval_point": [2, 3],
    })
    assert cfg.env == EnvConfig(batch=16, panorama=PanoramaConfig(height=64, width=120, max_depth=8.0))
    assert isinstance(cfg.ppo.lr, float) and cfg.ppo.lr == 1.0 and cfg.ppo.clip is None
    assert isinstance(cfg.env.panorama.max_depth, float)
    assert cfg.agent.hidden_sizes == (64, 32) and isinstance(cfg.agent.hidden_sizes, tuple)
    assert cfg.agent.forget == ForgetConfig(ratio=0.3)
    assert cfg.tags == ["a", "b"] and isinstance(cfg.tags, list)
    assert cfg.eval_point == (2, 3.0) and isinstance(cfg.eval_point[1], float)


def test_unknown_key_names_dotted_path_and_closest_key():
    message = config_error(from_dict, ExperimentConfig, {"env": {"panorama": {"widht": 120}}})
    assert message == "unknown key 'env.panorama.widht'; did you mean 'env.panorama.width'?"
    assert "did you mean 'ppo'?" in config_error(from_dict, ExperimentConfig, {"pop": {}})


def test_unknown_key_without_close_match_lists_valid_keys():
    message = config_error(from_dict, ExperimentConfig, {"ppo": {"zzzz": 1}})
    assert message == ("unknown key 'ppo.zzzz'; valid keys under 'ppo': "
                       "lr, epochs, clip, normalise_advantage")


@pytest.mark.parametrize("data, expected", [
    ({"ppo": {"lr": "fast"}}, "'ppo.lr' expects float, got 'fast' (str)"),
    ({"ppo": {"lr": True}}, "'ppo.lr' expects float, got True (bool)"),
    ({"ppo": {"epochs": 2.0}}, "'ppo.epochs' expects int, got 2.0 (float)"),
    ({"ppo": {"epochs": True}}, "'ppo.epochs' expects int, got True (bool)"),
    ({"ppo": {"normalise_advantage": 1}}, "'ppo.normalise_advantage' expects bool, got 1 (int)"),
    ({"ppo": {"normalise_advantage": "true"}},
     "'ppo.normalise_advantage' expects bool, got 'true' (str)"),
    ({"ppo": {"clip": "none"}}, "'ppo.clip' expects float or null, got 'none' (str)"),
    ({"run_name": 5}, "'run_name' expects str, got 5 (int)"),
    ({"agent": {"hidden_sizes": [1, "x"]}}, "'agent.hidden_sizes[1]' expects int, got 'x' (str)"),
    ({"agent": {"hidden_sizes": 5}}, "'agent.hidden_sizes' expects list of int, got 5 (int)"),
    ({"eval_point": [1, 2, 3]}, "'eval_point' expects list of 2 items (int, float), got 3 items"),
    ({"weights": {"a": "heavy"}}, "'weights.a' expects float, got 'heavy' (str)"),
    ({"env": 3}, "'env' expects mapping (EnvConfig section), got 3 (int)"),
    ({"agent": {"forget": {"ratioo": 1}}}, "unknown key 'agent.forget.ratioo'; did you mean"),
])
def test_wrong_types_name_key_expected_type_and_value(data, expected):
    assert config_error(from_dict, ExperimentConfig, data).startswith(expected)


def test_literal_error_suggests_closest_option():
    message = config_error(from_dict, ExperimentConfig, {"agent": {"variant": "vgn"}})
    assert message == ("'agent.variant' must be one of 'memonav', 'vgm', 'cnnlstm', "
                       "got 'vgn' (str); did you mean 'vgm'?")


def test_post_init_errors_are_reraised_with_the_dotted_path():
    with pytest.raises(ConfigError) as info:
        from_dict(ExperimentConfig, {"env": {"panorama": {"width": 100}}})
    assert str(info.value) == ("invalid 'env.panorama': width must be a multiple of 12 "
                               "(one per camera), got 100")
    assert info.value.__cause__ is None and info.value.__suppress_context__
    top = config_error(from_dict, ExperimentConfig, {"seed": -1})
    assert top == "invalid ExperimentConfig: seed must be non-negative, got -1"


def test_missing_required_key_and_bad_arguments():
    assert config_error(from_dict, NeedsName, {"size": 2}) == "missing required key 'name'"
    assert from_dict(NeedsName, {"name": "x"}) == NeedsName("x", 1)
    assert "dataclass type" in config_error(from_dict, dict, {})
    assert config_error(from_dict, PPOConfig, {"lrr": 1}, "ppo").startswith("unknown key 'ppo.lrr'")


def test_config_error_is_a_one_line_value_error():
    error = ConfigError("first\nsecond")
    assert isinstance(error, ValueError) and str(error) == "first second"


# ----------------------------------------------------------------------------- overrides


def test_apply_overrides_example_from_the_brief():
    base = ExperimentConfig()
    cfg = apply_overrides(base, ["ppo.lr=3e-4", "env.batch=64", "agent.variant=vgm"])
    assert cfg.ppo.lr == 3e-4 and isinstance(cfg.ppo.lr, float)
    assert cfg.env.batch == 64 and cfg.agent.variant == "vgm"
    assert base == ExperimentConfig()  # the input is not modified
    assert cfg.env.panorama == base.env.panorama and cfg.ppo.epochs == base.ppo.epochs


@pytest.mark.parametrize("override, attribute, expected", [
    ("ppo.lr=1e5", ("ppo", "lr"), 100000.0),  # YAML 1.2 float; PyYAML's 1.1 rules give a str
    ("ppo.lr=-1.5E-3", ("ppo", "lr"), -1.5e-3),
    ("ppo.lr=2", ("ppo", "lr"), 2.0),
    ("env.batch=0x10", ("env", "batch"), 16),
    ("env.batch=010", ("env", "batch"), 10),  # decimal, not YAML 1.1 octal
    ("ppo.clip=null", ("ppo", "clip"), None),
    ("ppo.clip=~", ("ppo", "clip"), None),
    ("ppo.normalise_advantage=false", ("ppo", "normalise_advantage"), False),
    ("agent.hidden_sizes=[8, 4]", ("agent", "hidden_sizes"), (8, 4)),
    ("run_name=2024", ("run_name",), "2024"),  # a str field keeps the raw text
    ("run_name=true", ("run_name",), "true"),
    ("run_name=yes", ("run_name",), "yes"),
    ("tags=[a, 'b c']", ("tags",), ["a", "b c"]),
    ("weights={x: 1, y: 0.5}", ("weights",), {"x": 1.0, "y": 0.5}),
    ("agent.forget.ratio=0.5", ("agent", "forget"), ForgetConfig(ratio=0.5)),
])
def test_override_values_follow_yaml_scalar_rules(override, attribute, expected):
    value = apply_overrides(ExperimentConfig(), [override])
    for name in attribute:
        value = getattr(value, name)
    assert value == expected and type(value) is type(expected)


def test_later_overrides_win_and_sections_merge_with_current_values():
    cfg = apply_overrides(ExperimentConfig(), ["ppo.epochs=5", "ppo.lr=1", "ppo.lr=0.5"])
    assert (cfg.ppo.epochs, cfg.ppo.lr) == (5, 0.5)
    replaced = apply_overrides(cfg, ["ppo={lr: 1e-3}"])
    assert replaced.ppo == PPOConfig(lr=1e-3, epochs=5)
    assert apply_overrides(cfg, []) == cfg


@pytest.mark.parametrize("overrides, expected", [
    (["ppo.lrr=1"], "unknown key 'ppo.lrr'; did you mean 'ppo.lr'?"),
    (["pop.lr=1"], "unknown key 'pop'; did you mean 'ppo'?"),
    (["agent.varient=vgm"], "unknown key 'agent.varient'; did you mean 'agent.variant'?"),
    (["ppo.lr.x=1"], "'ppo.lr' is a float value, not a section; cannot set 'ppo.lr.x'"),
    (["ppo.lr=abc"], "'ppo.lr' expects float, got 'abc' (str)"),
    (["ppo.epochs=1.5"], "'ppo.epochs' expects int, got 1.5 (float)"),
    (["ppo.lr=.nan"], "'ppo.lr' must be a finite number, got nan"),
    (["ppo.lr=-.inf"], "'ppo.lr' must be a finite number, got -inf"),
    (["ppo.clip=.inf"], "'ppo.clip' must be a finite number, got inf"),
    (["ppo.normalise_advantage=yes"], "'ppo.normalise_advantage' expects bool, got 'yes' (str)"),
    (["ppo.normalise_advantage=1"], "'ppo.normalise_advantage' expects bool, got 1 (int)"),
    (["agent.variant=vgn"], "'agent.variant' must be one of"),
    (["env.panorama.width=100"], "invalid 'env.panorama': width must be a multiple of 12"),
    (["ppo.lr"], "override 'ppo.lr' must look like key=value"),
    (["ppo..lr=1"], "override 'ppo..lr=1' has a malformed key"),
    (["ppo=null", "ppo.lr=1"], "override of 'ppo.lr' conflicts with an earlier override"),
    ("ppo.lr=1", "overrides must be a list of 'key=value' strings"),
])
def test_override_errors(overrides, expected):
    assert config_error(apply_overrides, ExperimentConfig(), overrides).startswith(expected)


# ----------------------------------------------------------------------------- YAML files


TRICKY = ExperimentConfig(
    env=EnvConfig(batch=4, panorama=PanoramaConfig(height=8, width=24, max_depth=1e300)),
    ppo=PPOConfig(lr=1e-10, clip=None),
    agent=AgentConfig(variant="vgm", hidden_sizes=(3,), forget=ForgetConfig(0.25)),
    run_name="1e5",
    tags=["yes", "null", "010", "2024-01-01", "x: y"],
    weights={"on": 1.5},
)


def test_to_dict_is_plain_yaml_ready_data():
    data = to_dict(TRICKY)
    assert data["agent"] == {"variant": "vgm", "hidden_sizes": [3], "forget": {"ratio": 0.25}}
    assert data["eval_point"] == [1, 0.5] and data["ppo"]["clip"] is None
    assert from_dict(ExperimentConfig, data) == TRICKY


def test_save_and_load_yaml_round_trip(tmp_path):
    path = save_yaml(TRICKY, tmp_path / "sub" / "cfg.yaml")
    assert load_yaml(ExperimentConfig, path) == TRICKY
    # strings that YAML 1.1 readers would turn into other types are quoted in the file
    assert yaml.safe_load(path.read_text())["tags"] == TRICKY.tags
    assert yaml.safe_load("a: yes") == {"a": True}  # PyYAML's global rules are untouched


def test_load_yaml_follows_base_chain_and_applies_overrides(tmp_path):
    (tmp_path / "base.yaml").write_text("seed: 3\nppo:\n  lr: 0.001\n  epochs: 4\nenv:\n  batch: 8\n")
    (tmp_path / "mid").mkdir()
    (tmp_path / "mid" / "mid.yaml").write_text("base: ../base.yaml\nppo:\n  epochs: 6\n")
    (tmp_path / "mid" / "top.yaml").write_text("base: mid.yaml\nenv:\n  batch: 32\n")
    cfg = load_yaml(ExperimentConfig, tmp_path / "mid" / "top.yaml", overrides=["seed=9"])
    assert cfg.ppo == PPOConfig(lr=0.001, epochs=6)  # the section merges across files
    assert (cfg.env.batch, cfg.seed) == (32, 9)


def test_load_yaml_empty_file_gives_defaults(tmp_path):
    (tmp_path / "empty.yaml").write_text("# nothing set\n")
    assert load_yaml(ExperimentConfig, tmp_path / "empty.yaml") == ExperimentConfig()


@pytest.mark.parametrize("files, expected", [
    ({}, "config file not found: {d}/cfg.yaml"),
    ({"cfg.yaml": "ppo:\n  lr: [1, 2\n"}, "{d}/cfg.yaml: invalid YAML at line 3"),
    ({"cfg.yaml": "- 1\n- 2\n"}, "{d}/cfg.yaml: the top level must be a mapping"),
    ({"cfg.yaml": "base: nowhere.yaml\n"}, "config file not found: {d}/nowhere.yaml"),
    ({"cfg.yaml": "base: 3\n"}, "{d}/cfg.yaml: 'base' must be a YAML file name"),
    ({"cfg.yaml": "base: b.yaml\n", "b.yaml": "base: cfg.yaml\n"},
     "{d}/cfg.yaml: the 'base' chain loops back to this file"),
    ({"cfg.yaml": "ppo:\n  lrr: 1\n"},
     "{d}/cfg.yaml: unknown key 'ppo.lrr'; did you mean 'ppo.lr'?"),
])
def test_load_yaml_errors_name_the_file(tmp_path, files, expected):
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    message = config_error(load_yaml, ExperimentConfig, tmp_path / "cfg.yaml")
    assert message.startswith(expected.format(d=tmp_path))


def test_error_exit_prints_one_line_and_exits_2(capsys):
    with pytest.raises(SystemExit) as info:
        error_exit(ConfigError("unknown key 'ppo.lrr'\nsecond line"))
    assert info.value.code == 2
    captured = capsys.readouterr()
    assert captured.err == "error: unknown key 'ppo.lrr' second line\n" and captured.out == ""


def test_refusing_turns_the_named_errors_into_the_exit_and_lets_others_through(capsys):
    with pytest.raises(SystemExit) as info:
        with refusing(ConfigError, status=3):
            raise ConfigError("bad key")
    assert info.value.code == 3 and capsys.readouterr().err == "error: bad key\n"
    with pytest.raises(KeyError):
        with refusing(ConfigError):
            raise KeyError("not a config problem")


def test_entry_point_returns_the_status_of_an_error_exit(capsys):
    @entry_point
    def main(argv=None) -> int:
        if argv:
            error_exit(f"bad argument {argv[0]}")
        return 0

    assert main([]) == 0 and main(["--x"]) == 2
    assert capsys.readouterr().err == "error: bad argument --x\n"
