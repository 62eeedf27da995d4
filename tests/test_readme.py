"""Every command the README shows parses with the real CLI, and CI's markers exist."""

import re
import shlex
from pathlib import Path

import pytest

from oamatcher_sfm.cli import build_parser

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_commands() -> list[str]:
    text = README.read_text()
    lines, in_block = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            in_block = not in_block
        elif in_block:
            lines.append(line.strip())
    for cell in re.findall(r"\| `(oamatcher-sfm [^`]*)` \|", text):
        lines.append(cell)
    cmds = []
    for line in lines:
        for part in line.split("&&"):
            part = part.strip()
            for prefix in (".venv/bin/oamatcher-sfm ", "oamatcher-sfm "):
                if part.startswith(prefix):
                    cmds.append(part[len(prefix) :])
    return cmds


def test_readme_has_ci_markers_and_commands():
    text = README.read_text()
    assert "<!-- main-command -->" in text and "<!-- test-command -->" in text
    assert len(readme_commands()) >= 15


@pytest.mark.parametrize("command", readme_commands())
def test_readme_command_parses(command):
    # Placeholders like `oamatcher|sift` mean "one of": try the first choice.
    argv = shlex.split(command.replace("\\|", "|").replace("|sift", ""))
    args = build_parser().parse_args(argv)
    assert callable(args.func)
