"""benchmarks/bench_stage3_step.py on a tiny run (a synthetic store, stand-in latents, Stage II trained here): it
times the teacher-forced and the later steps, charges forward time to the modules, leaves the run as it was and
writes its JSON."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import torch

from himem.config import apply_overrides, get_preset
from himem.data.synthetic import make_synthetic_store
from himem.stages import stage2
from himem.testing.latents import write_fake_latents

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location("bench_stage3_step", ROOT / "benchmarks" / "bench_stage3_step.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_step_times_and_module_shares_on_a_tiny_run(tmp_path):
    torch.set_num_threads(1)
    q = tmp_path / "q"
    store = make_synthetic_store(q / "data", episodes=4, T=14, size=32)
    cfg = apply_overrides(get_preset("tiny"), [f"data.store={store.root}", "skills.motion_loss=false", "train2.threads=1"])
    write_fake_latents(q / "run", store, cfg.tokenizer.latent_dim)
    stage2.train(cfg, q / "run", progress=False)
    before = sorted(str(p.relative_to(q)) for p in q.rglob("*"))
    out = tmp_path / "step.json"
    _load().main(["--quickstart", str(q), "--preset", "tiny", "--steps", "3", "--warm", "2", "--out", str(out),
                  "memory.fixed_point_iters=2"])
    r = json.loads(out.read_text())
    assert r["timed_steps"] == 3 and r["teacher_step_s"] > 0 and r["step_after_warmup_s"] > 0
    assert r["overrides"] == ["memory.fixed_point_iters=2"] and r["config"]["memory"]["fixed_point_iters"] == 2
    fwd = r["forward_ms_per_step"]
    assert {"encoder", "planner", "executor", "memory.read_parallel", "model forward (all)"} <= set(fwd)
    assert fwd["model forward (all)"] >= fwd["planner"] + fwd["executor"]
    assert r["calls_per_step"]["encoder"] == 1 and r["calls_per_step"]["planner"] == 2 + 2  # 2 no-grad + 2 grad passes
    assert sorted(str(p.relative_to(q)) for p in q.rglob("*")) == before  # the quickstart's run is left as it was
