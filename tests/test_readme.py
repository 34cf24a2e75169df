"""The README is a front page: set-up and usage on its first screen, and commands that exist."""

from __future__ import annotations

import re
from pathlib import Path

from himem.cli.main import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
FIRST_SCREEN = 60  # lines


def test_first_screen_holds_setup_and_usage():
    lines = README.splitlines()
    first = "\n".join(lines[:FIRST_SCREEN])
    for needle in ("## Set up", "make quickstart", "make test", "## Usage", "himem train --stage 1"):
        assert needle in first, f"README: {needle!r} should be within its first {FIRST_SCREEN} lines"
    # the two set-up commands come before any results
    if "## Results" in README:
        assert README.index("make test") < README.index("## Results")


def test_every_himem_command_in_the_readme_exists():
    used = set(re.findall(r"^\s*(?:\.venv/bin/)?himem ([a-z][a-z0-9-]*)", README, re.MULTILINE))
    assert {"collect", "train", "eval", "serve"} <= used, used
    unknown = sorted(used - set(COMMANDS))
    assert not unknown, f"README runs `himem {unknown[0]}`, which is not a subcommand (have: {sorted(COMMANDS)})"


def test_every_make_target_in_the_readme_exists():
    makefile = (ROOT / "Makefile").read_text()
    targets = set(re.findall(r"^([a-z][a-z0-9-]*):", makefile, re.MULTILINE))
    used = set(re.findall(r"(?<!install )\bmake ([a-z][a-z0-9-]*)", README))  # not apt-get install make ...
    unknown = sorted(used - targets)
    assert not unknown, f"README names `make {unknown[0]}`, which the Makefile does not define"


def test_relative_links_resolve():
    for target in re.findall(r"\]\(((?!https?://|#)[^)#\s]+)(?:#[^)]*)?\)", README):
        assert (ROOT / target).exists(), f"README links to {target}, which does not exist"


def test_design_layout_names_every_top_level_module():
    """docs/design.md's layout lists every package and module directly under src/himem/."""
    layout = (ROOT / "docs" / "design.md").read_text().split("## Layout", 1)[1].split("\n## ", 1)[0]
    src = ROOT / "src" / "himem"
    entries = [p.name + ("/" if p.is_dir() else "") for p in src.iterdir()
               if p.name != "__init__.py" and not p.name.startswith("__") and (p.is_dir() or p.suffix == ".py")]
    missing = [e for e in entries if not re.search(rf"^\s+{re.escape(e)}\s", layout, re.MULTILINE)]
    assert not missing, f"docs/design.md's layout does not list src/himem/{missing[0]}"
