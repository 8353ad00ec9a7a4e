"""Every command's ``--help`` renders every character, and every option and argument has a help line (issue 19)."""

from __future__ import annotations

import re

import pytest
import typer
from typer.testing import CliRunner

from maqp.cli.main import build_app


def _commands(cmd, path: tuple[str, ...] = ()) -> list:
    out = [(path, cmd)]
    if getattr(cmd, "commands", None):  # a group (typer vendors its own click: no isinstance)
        for name in sorted(cmd.commands):
            sub = cmd.commands[name]
            if not sub.hidden:
                out += _commands(sub, path + (name,))
    return out


_ROOT = typer.main.get_command(build_app())
_ALL = _commands(_ROOT)


def test_the_tree_holds_the_long_commands():
    names = {" ".join(p) for p, _ in _ALL}
    for must in ("train", "patch train", "patch evaluate", "evaluate", "safety-eval", "zoo evaluate", "demo", "run"):
        assert must in names, sorted(names)


@pytest.mark.parametrize("path", [p for p, _ in _ALL], ids=[" ".join(p) or "maqp" for p, _ in _ALL])
def test_help_renders_every_character_and_every_option_has_help(path):
    cmd = dict(_ALL)[path]
    res = CliRunner().invoke(build_app(), [*path, "--help"], terminal_width=200, env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    text = res.output
    # brackets eaten as markup leave "in ." / "width ." behind
    assert not re.search(r"\S \.(\s|$)", text), [ln for ln in text.splitlines() if re.search(r"\S \.(\s|$)", ln)]
    assert "  ." not in text
    assert "<bool>" not in text, "flags must not be tagged with a value type"
    assert "list[" not in text, "a repeatable option takes one value per occurrence: name it (metavar)"
    missing = [p.opts[-1] if p.opts else p.name for p in cmd.params
               if not getattr(p, "hidden", False) and not (getattr(p, "help", None) or "").strip()]
    assert not missing, f"maqp {' '.join(path)}: options without help: {missing}"
    # the value type is shown once per option: never "<int> <int>" / "INTEGER <int>"
    for line in text.splitlines():
        assert len(re.findall(r"<[a-z][a-z \[\]]*>", line.split("  ")[0] if line.startswith("  -") else "")) <= 1, line
