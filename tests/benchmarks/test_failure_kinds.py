"""benchmarks/probes/failure_kinds.py: reasons that differ only in colours and numbers count as one kind; a file
that is not an eval JSON is refused by name."""

import json
from pathlib import Path

import pytest
from test_cue_probes import _load  # tests/benchmarks is on sys.path under pytest


def _probe():
    return _load("failure_kinds")


def _eval(path: Path, failures: dict, successes: int) -> Path:
    path.write_text(json.dumps({"task": "cover_blocks", "episodes": successes + sum(failures.values()),
                                "successes": successes, "failures": failures}))
    return path


def test_colours_and_numbers_are_abstracted_into_kinds(tmp_path, capsys):
    mod = _probe()
    a = _eval(tmp_path / "a.json", {"uncovered the red block; the next one should be blue": 2,
                                    "uncovered the green block; the next one should be red": 3,
                                    "pressed the button 3 times, more than 2": 1, "truncated": 4}, successes=5)
    b = _eval(tmp_path / "b.json", {"truncated": 7}, successes=1)
    out = mod.main([f"himem={a}", f"no_memory={b}", "--out", str(tmp_path / "k.json")])
    t = out["tasks"]["cover_blocks"]
    assert t["himem"]["kinds"] == {"uncovered the <colour> block; the next one should be <colour>": 5,
                                   "pressed the button <n> times, more than <n>": 1, "truncated": 4}
    assert t["no_memory"]["kinds"] == {"truncated": 7}
    assert json.loads((tmp_path / "k.json").read_text()) == out
    text = capsys.readouterr().out
    assert "| success | 5/15 | 1/8 |" in text
    assert "| truncated | 4 | 7 |" in text


def test_a_file_without_failures_is_refused_by_name(tmp_path):
    mod = _probe()
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"task": "cover_blocks", "episodes": 3, "successes": 1}))
    with pytest.raises(SystemExit, match="no 'failures'"):
        mod.main([f"x={p}"])
    with pytest.raises(SystemExit, match="expected LABEL=EVAL.json"):
        mod.main([str(p)])
