"""benchmarks/probes/cue_probe.py's linear probe scores what features hold and nothing else; cue_frames.py renders
one row per cue value, and the rows differ where the cue is drawn."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / "probes" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_probe_finds_a_linearly_coded_cue_and_not_a_missing_one():
    probe = _load("cue_probe").probe_accuracy
    g = torch.Generator().manual_seed(0)
    n, k, f = 200, 4, 32
    y = torch.arange(n) % k
    noise = torch.randn(n, f, generator=g)
    coded = noise + 5.0 * torch.nn.functional.one_hot(y, f).float()  # the cue in 4 of 32 dims, 5 sd apart
    assert probe(coded, y, k) >= 0.95
    assert probe(noise, y, k) <= 0.5  # chance is 0.25; 50 held-out samples


@pytest.mark.sim
def test_cue_frames_draw_one_row_per_cue(tmp_path, monkeypatch):
    from PIL import Image

    mod = _load("cue_frames")
    out = tmp_path / "cue.png"
    monkeypatch.setattr(sys, "argv", ["cue_frames.py", "--task", "press_button", "--size", "32", "--scale", "1",
                                      "--out", str(out)])
    mod.main()
    img = np.asarray(Image.open(out))
    assert img.shape == (4 * 32, 2 * 32, 3)  # 4 cues (1 to 4 dots) x front, wrist
    rows = img.reshape(4, 32, 64, 3).astype(int)
    for a in range(4):
        for b in range(a + 1, 4):
            assert np.abs(rows[a] - rows[b]).sum() > 0, (a, b)  # the same layout; only the dots differ
    monkeypatch.setattr(sys, "argv", ["cue_frames.py", "--task", "nope", "--out", str(out)])
    with pytest.raises(SystemExit, match="press_button"):
        mod.main()


def test_collect_evals_merges_eval_files_by_label_and_names_bad_input(tmp_path, capsys):
    import json

    mod = _load("collect_evals")
    files = []
    for label, task, rate in (("a", "press_button", 0.1), ("a", "pick_place", 0.9), ("b", "press_button", 0.3)):
        p = tmp_path / f"{label}_{task}.json"
        p.write_text(json.dumps({"task": task, "success_rate": rate, "ci95": [0.0, 1.0], "episodes": 10, "successes": int(10 * rate),
                                 "failures": {"timed out": 1}, "policy_config": {"memory": {"null_slot": label == "b"}}}))
        files.append(f"{label}={p}")
    out = mod.main(["--out", str(tmp_path / "m.json"), *files])
    assert json.loads((tmp_path / "m.json").read_text()) == out
    assert out["results"]["a"]["tasks"]["pick_place"]["success_rate"] == 0.9
    assert out["results"]["b"]["config"]["memory"]["null_slot"] is True and "cpu" in out["machine"]
    assert "| b | 30% | - |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="LABEL=EVAL.json"):
        mod.main(["--out", str(tmp_path / "x.json"), str(files[0]).split("=", 1)[1]])
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(SystemExit, match="himem eval --out"):
        mod.main(["--out", str(tmp_path / "x.json"), f"c={tmp_path / 'bad.json'}"])


@pytest.mark.sim
def test_cue_probe_runs_end_to_end_and_writes_every_row(tmp_path, monkeypatch, capsys):
    """cue_probe.py on a tiny untrained policy with press_button's dims: one row per conv stage, the cue-time tokens,
    and the counts in the JSON (the accuracies of an untrained policy on 8 episodes mean nothing; the rows must exist)."""
    import json

    from himem.config import get_preset
    from himem.models.himem_wam import HiMemWAM, ModelSpec
    from himem.policies.himem_policy import HiMemPolicy

    cfg = get_preset("tiny")
    torch.manual_seed(0)
    spec = ModelSpec(proprio_dim=5, action_dim=4, latent_dim=cfg.tokenizer.latent_dim, skill_dim=cfg.skills.skill_dim)
    stats = {"proprio": {"mean": [0.0] * 5, "std": [1.0] * 5}, "action": {"mean": [0.0] * 4, "std": [1.0] * 4}}
    ck = HiMemPolicy(HiMemWAM(cfg, spec), cfg, stats).save_pretrained(tmp_path / "ck")
    out = tmp_path / "probe.json"
    monkeypatch.setattr(sys, "argv", ["cue_probe.py", str(ck), "--episodes", "8", "--json", str(out)])
    _load("cue_probe").main()
    res = json.loads(out.read_text())
    stages = len(cfg.policy.image_widths)
    assert list(res["accuracy"]) == ["pixels at step 0", *[f"conv stage {k} at step 0" for k in range(1, stages + 1)],
                                     "conv features at step 0", "x at step 0", "x~ after event", "c^m after event",
                                     "bank after event", "cue-time tokens after event"]
    assert res["episodes"] + res["episodes_without_event"] == 8 and res["episodes"] >= 4  # the expert presses
    assert res["cue_steps"] == 5 and 0 <= res["episodes_without_cue_time_token"] <= res["episodes"]
    assert all(0.0 <= v <= 1.0 for v in res["accuracy"].values())
    assert "| cue-time tokens after event |" in capsys.readouterr().out
