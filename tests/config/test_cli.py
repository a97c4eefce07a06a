"""memonav_jax.cli.parse_with_overrides: one override spelling, read from anywhere on the line."""

from __future__ import annotations

import argparse

import pytest

from memonav_jax.cli import parse_with_overrides


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", nargs="+")
    p.add_argument("--out")
    p.add_argument("overrides", nargs="*")
    return p


def test_overrides_after_a_many_valued_flag_are_not_taken_as_its_values():
    args = parse_with_overrides(parser(), ["--episodes", "a.json", "b.json", "env.max_steps=3", "--out=x=1.json",
                                           "ppo.lr=1e-4"])
    assert args.episodes == ["a.json", "b.json"] and args.out == "x=1.json"
    assert args.overrides == ["env.max_steps=3", "ppo.lr=1e-4"]


def test_a_word_that_is_no_override_reaches_the_parser(capsys):
    args = parse_with_overrides(parser(), ["not_an_override"])
    assert args.overrides == ["not_an_override"]  # the config loader refuses it with "must look like key=value"
    with pytest.raises(SystemExit):
        parse_with_overrides(parser(), ["--episodes"])
