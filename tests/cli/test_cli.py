"""The CLI frame: subcommand dispatch and one-line errors with suggestions."""

import subprocess
import sys

from himem.cli.main import main


def test_unknown_command_suggests(capsys):
    assert main(["trian"]) == 2
    assert "did you mean 'train'" in capsys.readouterr().err


def test_misspelt_flag_and_preset(capsys):
    assert main(["train", "--stage", "1", "--run", "x", "--stroe", "y"]) == 2
    assert "did you mean '--store'" in capsys.readouterr().err
    assert main(["train", "--stage", "1", "--run", "x", "--preset", "cpuu"]) == 1
    err = capsys.readouterr().err
    assert "did you mean 'cpu'" in err and "Traceback" not in err
    assert main(["train", "--stage", "1", "--run", "x", "--train1.lrr=3"]) == 1
    assert "did you mean 'train1.lr'" in capsys.readouterr().err


def test_store_info_and_check(tmp_path, capsys):
    from himem.data.synthetic import make_synthetic_store

    make_synthetic_store(tmp_path / "s", episodes=2, T=8, size=16)
    assert main(["store", "info", str(tmp_path / "s")]) == 0
    assert '"episodes": 2' in capsys.readouterr().out
    assert main(["store", "check", str(tmp_path / "s")]) == 0


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "himem.cli.main", "--version"], capture_output=True, text=True, check=False)
    assert r.returncode == 0 and r.stdout.strip()
