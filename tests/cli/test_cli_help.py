"""Every subcommand's --help works, and its one-line help is written once (``himem.cli.main.COMMANDS``)."""

import ast
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from himem.cli.main import COMMANDS, main


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_subcommand_help_works_and_shows_the_one_line_help(name, capsys):
    module, one_line = COMMANDS[name]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not in this install")
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps the description
    assert out.startswith(f"usage: himem {name}") and " ".join(one_line.split()) in out, out


def test_the_top_level_help_lists_every_command_without_importing_them():
    code = ("import sys, io, contextlib; from himem.cli.main import main; buf = io.StringIO()\n"
            "with contextlib.redirect_stdout(buf): rc = main(['--help'])\n"
            "import json; print(json.dumps({'rc': rc, 'out': buf.getvalue(), "
            "'loaded': sorted(m for m in sys.modules if m.startswith('himem.cli.') or m == 'torch')}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["rc"] == 0
    out = " ".join(res["out"].split())
    for name, (_, one_line) in COMMANDS.items():
        assert name in out and " ".join(one_line.split()) in out, name
    assert res["loaded"] == ["himem.cli.main"], res["loaded"]  # no subcommand module, no torch


def test_no_subcommand_module_keeps_its_own_copy_of_the_help():
    """The one-line help lives in COMMANDS only: a module-level HELP would drift from it."""
    for name, (module, _) in COMMANDS.items():
        spec = importlib.util.find_spec(module)
        if spec is None or spec.origin is None:
            continue
        tree = ast.parse(Path(spec.origin).read_text())
        names = {t.id for node in tree.body if isinstance(node, (ast.Assign, ast.AnnAssign))
                 for t in (node.targets if isinstance(node, ast.Assign) else [node.target]) if isinstance(t, ast.Name)}
        assert "HELP" not in names, f"{module} defines HELP; the one-line help of `himem {name}` is COMMANDS[{name!r}]"
