"""The README's examples: every `opal` line in its command blocks names a real command and parses
(options and arguments), so the documentation cannot drift from the CLI unseen. Parsing only, no
command runs (running them in order is a slower, manual check: see the README's order). And its
Artifacts section: every Parquet artifact's columns and types as its declared schema has them
(actions.json's keys are checked against a written file in tests/stages/test_learn_actions_cli.py)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer

import opal_cli.main  # noqa: F401  (registers the commands)
from opal_cli.app import app
from stages.artifacts import ARTIFACTS, declared_schema, type_name

README = Path(__file__).resolve().parents[1] / "README.md"


def _example_lines() -> list[str]:
    # a block may name its language (```toml): its fence still closes it, and only shell blocks hold commands
    blocks = re.findall(r"^```(\w*)\n(.*?)^```", README.read_text(), re.S | re.M)
    lines = [ln.split("  #")[0].strip() for lang, b in blocks if lang in ("", "sh", "bash", "console")
             for ln in b.splitlines()]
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


# --- the artifacts' columns ---------------------------------------------------------------------

def _artifact_tables() -> dict[str, list[tuple[str, str]]]:
    """``#### `NAME` `` heading → the (column, type) rows of the table under it, in the Artifacts section."""
    text = README.read_text()
    assert "\n## Artifacts\n" in text, "the README has no Artifacts section"
    section = text.split("\n## Artifacts\n", 1)[1].split("\n## ", 1)[0]
    out = {}
    for m in re.finditer(r"^#### `([\w.]+)`\n(.*?)(?=^#### |\Z)", section, re.M | re.S):
        rows = []
        for ln in m.group(2).splitlines():
            cells = [c.strip() for c in ln.strip().strip("|").split("|")]
            if ln.startswith("| `") and len(cells) >= 3:
                rows.append((cells[0].strip("`"), cells[1]))
        out[m.group(1)] = rows
    return out


@pytest.mark.parametrize("artifact", sorted(ARTIFACTS))
def test_the_readme_documents_every_column_of_every_artifact(artifact: str):
    """The Artifacts section lists each declared artifact's columns in schema order with their Arrow
    types (as ``opal inspect`` prints them), so the README cannot fall behind a schema unseen."""
    schema = declared_schema(artifact)
    documented = _artifact_tables().get(f"{artifact}.parquet")
    assert documented is not None, f"no table for {artifact}.parquet in the README's Artifacts section"
    assert [c for c, _ in documented] == schema.names
    assert [t for _, t in documented] == [type_name(f.type) for f in schema]
