"""himem.eval.robustness_grid.relative_drops: LIBERO-Plus's relative drop on hand-made grids."""

from __future__ import annotations

import pytest

from himem.errors import ConfigError
from himem.eval.robustness_grid import drops_table, relative_drops


def _grid(clean, camera1, light1):
    return {"clean": {"0": clean}, "camera": {"0": clean, "1": camera1}, "light": {"0": clean, "1": light1}}


def test_relative_drop_is_taken_on_the_task_mean():
    grids = {"a": {"t1": _grid(1.0, 0.5, 1.0), "t2": _grid(0.0, 0.0, 0.5)}, "b": {"t1": _grid(0.0, 0.0, 0.0), "t2": _grid(0.0, 0.0, 0.0)}}
    d = relative_drops(grids, ["t1", "t2"], ["camera", "light"], [1])
    assert d["a"]["clean"] == 0.5
    assert d["a"]["camera"]["1"] == {"success": 0.25, "drop": 0.5}  # mean first (0.25), then 1 - 0.25 / 0.5
    assert d["a"]["light"]["1"]["drop"] == pytest.approx(-0.5)  # a gain is a negative drop
    assert d["b"]["camera"]["1"]["drop"] is None  # 0% clean: no ratio
    one = relative_drops(grids, ["t1"], ["camera"], [1])
    assert one["a"]["camera"]["1"]["drop"] == 0.5 and "light" not in one["a"]
    text = drops_table(d, ["camera", "light"], 1)
    assert "25 (-50%)" in text and "75 (+50%)" in text and "n/a" in text


def test_a_missing_task_or_level_is_named():
    grids = {"a": {"t1": _grid(1.0, 0.5, 1.0)}}
    with pytest.raises(ConfigError, match=r"no task 't2'.*\['t1'\]"):
        relative_drops(grids, ["t1", "t2"], ["camera"], [1])
    with pytest.raises(ConfigError, match=r"t1 / camera at level\(s\) \['2'\].*--levels 2"):
        relative_drops(grids, ["t1"], ["camera"], [2])
