"""Every command line in README.md's tables parses with the real parser (or names real flags)."""

from __future__ import annotations

import contextlib
import importlib
import io
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PLACEHOLDERS = {"DIR": "runs/example", "RUN": "runs/example", "N": "2", "SECONDS": "60",
                "key=value": "env.max_steps=50", "agent.key=value": "agent.embed_dim=64"}
ENTRY_MODULES = {"memonav_jax.train": "memonav_jax.train.__main__", "memonav_jax.evaluate": "memonav_jax.evaluate.cli"}


def table_commands() -> list[str]:
    """The backticked `python -m ...` / `bash ...` commands of README.md's table rows."""
    rows = [line for line in (ROOT / "README.md").read_text().splitlines() if line.startswith("| ")]
    spans = [span for row in rows for span in re.findall(r"`([^`]+)`", row)]
    return [span.replace("\\|", "|") for span in spans if span.startswith(("python -m", "bash "))]


def words_of(command: str) -> list[str]:
    """The command's words with optional groups' brackets dropped, `...` removed and placeholders filled."""
    words = shlex.split(command.replace("[", " ").replace("]", " "))
    return [PLACEHOLDERS.get(w, w) for w in words if w != "..."]


COMMANDS = table_commands()


def test_the_readme_has_command_tables():
    modules = {words_of(c)[2] for c in COMMANDS if c.startswith("python -m")}
    assert {"memonav_jax.train", "memonav_jax.evaluate", "memonav_jax.export", "tools.sweep_forgetting",
            "tools.plot_episode", "tools.model_summary"} <= modules


@pytest.mark.parametrize("command", [c for c in COMMANDS if c.startswith("python -m")])
def test_every_readme_python_command_parses(command):
    words = words_of(command)
    module = importlib.import_module(ENTRY_MODULES.get(words[2], words[2]))
    argv = words[3:]
    if hasattr(module, "parse_args"):
        args = module.parse_args(argv)  # argparse exits (status 2) on an unknown flag or a bad value
        overrides = [w for w in argv if re.match(r"^[A-Za-z_]\w*(?:\.\w+)*=", w)]
        assert getattr(args, "overrides", []) == overrides
        return
    help_text = io.StringIO()
    with contextlib.redirect_stdout(help_text), pytest.raises(SystemExit) as info:
        module.main(["--help"])
    assert info.value.code == 0
    for flag in (w for w in argv if w.startswith("--")):
        assert flag in help_text.getvalue(), f"{words[2]} has no flag {flag}"


@pytest.mark.parametrize("command", [c for c in COMMANDS if c.startswith("bash ")])
def test_every_readme_shell_command_names_a_script_and_its_subcommand(command):
    words = words_of(command)
    script = ROOT / words[1]
    assert script.is_file(), script
    assert f"{words[2]})" in script.read_text() or f"{words[2]} " in script.read_text()


def test_the_readme_python_api_call_exists():
    from memonav_jax import exported

    assert callable(exported.load)
