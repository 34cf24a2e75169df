"""The `himem` console script's entry point in a fresh interpreter (what `make quickstart` runs first)."""

import subprocess
import sys


def test_entry_point_runs_in_a_fresh_interpreter():
    code = "from himem.cli.main import main; raise SystemExit(main(['--help']))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    for cmd in ("collect", "train", "eval", "quickstart"):
        assert cmd in r.stdout
