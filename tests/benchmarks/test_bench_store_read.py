"""benchmarks/bench_store_read.py runs on a small store: both readers give equal arrays, the palette entries agree."""

import importlib.util
import json
import sys
from pathlib import Path

from himem.data.synthetic import make_synthetic_store

ROOT = Path(__file__).resolve().parents[2]


def test_bench_store_read_on_a_synthetic_store(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("bench_store_read", ROOT / "benchmarks" / "bench_store_read.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    store = make_synthetic_store(tmp_path / "s", episodes=4, T=20, size=16)
    out = tmp_path / "r.json"
    assert mod.main(["--store", str(store.root), "--episodes", "4", "--palette", "4", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["store"]["equal"] and r["palette"]["agree"] and r["store"]["episodes"] == 4
    assert 0 < r["palette"]["colours_seen"] < 1 << 24
    assert "chunk files (default)" in capsys.readouterr().out
