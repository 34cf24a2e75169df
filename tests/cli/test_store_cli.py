"""``himem store info|check|clean`` on damaged stores and leftovers (issue 27)."""

import json
import os
import time

import pytest

from himem.cli.main import main
from himem.data.synthetic import make_synthetic_store


def test_check_reports_damage_by_episode_and_fails(tmp_path, capsys):
    s = make_synthetic_store(tmp_path / "s", episodes=3, T=20, size=16)
    (s.root / "episodes" / "000002" / "zarr.json").unlink()
    chunk = s.root / "episodes" / "000000" / "action" / "c" / "0" / "0"
    chunk.unlink()
    assert main(["store", "check", str(s.root)]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert "episode 0 field 'action'" in out[1] and "000002 has no zarr.json" in out[0]
    assert out[-1] == "2 episodes checked, 2 problems"
    with pytest.warns(RuntimeWarning, match="000002"):
        assert main(["store", "info", str(s.root)]) == 0
    assert json.loads(capsys.readouterr().out)["damaged"] == ["000002"]


def test_clean_keeps_young_ownerless_directories_unless_told(tmp_path, capsys):
    s = make_synthetic_store(tmp_path / "s", episodes=1, T=8, size=16)
    young = s.root / "episodes" / ".tmp-young"
    young.mkdir()
    assert main(["store", "clean", str(s.root)]) == 0
    assert capsys.readouterr().out.startswith("removed 0 ") and young.exists()
    past = time.time() - 120
    os.utime(young, (past, past))
    assert main(["store", "clean", str(s.root), "--older-than", "60"]) == 0
    assert capsys.readouterr().out.startswith("removed 1 ") and not young.exists()
