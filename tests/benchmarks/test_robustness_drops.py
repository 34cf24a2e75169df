"""benchmarks/robustness_drops.py: the side-by-side drop tables from bench_robustness.py results written by hand."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location("robustness_drops", ROOT / "benchmarks" / "robustness_drops.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _result(path: Path, clean: dict, cam: dict) -> Path:
    grid = {t: {"clean": {"0": clean[t]}, "camera": {"0": clean[t], "1": cam[t]}} for t in clean}
    path.write_text(json.dumps({"policy": str(path), "policy_config": {"seed": 0}, "tasks": list(clean),
                                "dimensions": ["camera"], "seeds": [1, 2], "grid": grid}))
    return path


def test_tables_per_task_set_and_json(tmp_path, capsys):
    tasks = ("observe_and_pick_up", "press_button", "put_back_block")
    a = _result(tmp_path / "a.json", dict(zip(tasks, (1.0, 0.4, 0.6))), dict(zip(tasks, (0.5, 0.4, 0.3))))
    b = _result(tmp_path / "b.json", dict(zip(tasks, (0.5, 0.0, 0.5))), dict(zip(tasks, (0.5, 0.0, 0.5))))
    out = tmp_path / "drops.json"
    assert _load().main([f"full={a}", f"w/o Stage II={b}", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "M(1) tasks (observe_and_pick_up, put_back_block)" in text and "40 (-50%)" in text and "50 (+0%)" in text
    res = json.loads(out.read_text())
    assert res["tables"]["all tasks"]["drops"]["full"]["camera"]["1"]["success"] == pytest.approx(0.4)
    assert res["inputs"]["full"]["policy_config"] == {"seed": 0} and res["inputs"]["w/o Stage II"]["episodes"] == 2


def test_bad_argument_is_named(tmp_path, capsys):
    assert _load().main(["no-equals-sign"]) == 2
    assert "expected LABEL=PATH" in capsys.readouterr().err
    assert _load().main([f"x={tmp_path / 'missing.json'}"]) == 2
    assert "does not exist" in capsys.readouterr().err
