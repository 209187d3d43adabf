"""The README's examples: every `opal` line in its command blocks names a real command and parses
(options and arguments), so the documentation cannot drift from the CLI unseen. Parsing only, no
command runs (running them in order is a slower, manual check: see the README's order)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer

import opal_cli.main  # noqa: F401  (registers the commands)
from opal_cli.app import app

README = Path(__file__).resolve().parents[1] / "README.md"


def _example_lines() -> list[str]:
    blocks = re.findall(r"^```\n(.*?)^```", README.read_text(), re.S | re.M)
    lines = [ln.split("  #")[0].strip() for b in blocks for ln in b.splitlines()]
    return [ln for ln in lines if ln.startswith("opal ")]


def test_the_readme_has_examples_of_every_command():
    cli = typer.main.get_command(app)
    named = {shlex.split(ln)[1] for ln in _example_lines()}
    missing = set(cli.commands) - named
    assert not missing, f"commands without a README example: {sorted(missing)}"


@pytest.mark.parametrize("line", _example_lines())
def test_each_readme_example_parses(line: str):
    cli = typer.main.get_command(app)
    name, *rest = shlex.split(line)[1:]
    assert name in cli.commands, f"{line}: no command {name!r}"
    cli.commands[name].make_context(name, rest)   # raises on an unknown option or a missing argument
