"""benchmarks/bench_boundaries.py: boundary F1 per task against the expert's segments, beside chance, on artifacts
written by hand (a store, its latents and skill labels)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from himem.artifacts.common import file_hash
from himem.artifacts.latents import LatentWriter
from himem.artifacts.skills import write_skills
from himem.data.schema import Episode
from himem.data.store import EpisodeStore

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location("bench_boundaries", ROOT / "benchmarks" / "bench_boundaries.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


B = _load()
T = 31  # 30 transitions
SEGMENT_STARTS = [6, 14, 22]  # expert segments start here (and at 0)


def _segments() -> list[int]:
    return [int(np.searchsorted(SEGMENT_STARTS, t, side="right")) for t in range(T)]


def _run(tmp_path: Path, shift: int) -> tuple[Path, EpisodeStore]:
    store = EpisodeStore.create(tmp_path / "store", cameras={"front": (8, 8)}, proprio_dim=2, action_dim=2)
    rng = np.random.default_rng(0)
    for e, task in enumerate(["a", "a", "b"]):
        store.append(Episode(images={"front": rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8)},
                             proprio=np.zeros((T, 2), np.float32), action=np.zeros((T, 2), np.float32),
                             task=task, metadata={"segment": _segments(), "phase": _segments()}))
    run = tmp_path / "run"
    writer = LatentWriter(run / "latents", tokenizer_hash="t")
    labels = {}
    for i in store.episode_indices():
        seg = np.asarray(_segments()[: T - 1])
        z = np.eye(4, dtype=np.float32)[seg % 4] * 5 + rng.normal(0, 0.01, (T - 1, 4)).astype(np.float32)  # jumps at segments
        writer.write(i, torch.from_numpy(z), store.info(i).content_hash)
        b = np.zeros(T - 1, np.float32)
        b[0] = 1
        shift_e = shift if store.info(i).task == "a" else 0  # task b's boundaries are exact
        b[[s + shift_e for s in SEGMENT_STARTS]] = 1
        labels[i] = {"b_bar": torch.from_numpy(b), "z_h_bar": torch.zeros(T - 1, 2), "kappa": torch.zeros(T - 1),
                     "stage_boundaries": torch.from_numpy(b)[None]}
    writer.finish(store, tmp_path / "tok", 4, {i: T - 1 for i in store.episode_indices()})
    write_skills(run / "skills", labels, discovery_checkpoint="d", discovery_hash="h",
                 latents_hash=file_hash(run / "latents" / "manifest.json"), store_fingerprint=store.fingerprint(),
                 skill_dim=2, stages=1)
    return run, store


def test_exact_and_shifted_boundaries_score_as_they_should(tmp_path):
    run, store = _run(tmp_path, shift=2)
    both = B.evaluate(run, store, tols=[1, 3], draws=20)
    res = both["tasks"]
    a, b = res["a"], res["b"]
    kinds = both["recall_by_transition"]  # phases 0 -> 1 -> 2 -> 3, each boundary found by both (within +-3)
    assert {k: v["count"] for k, v in kinds.items()} == {"0 -> 1": 3, "1 -> 2": 3, "2 -> 3": 3}
    assert all(v["chunker_recall"] == 1.0 and v["latent_change_recall"] == 1.0 for v in kinds.values())
    assert a["episodes"] == 2 and b["episodes"] == 1
    assert b["tol1"]["f1"] == pytest.approx(1.0) and b["tol3"]["f1"] == pytest.approx(1.0)
    assert a["tol1"]["f1"] == pytest.approx(0.0)  # 2 steps off: outside +-1
    assert a["tol3"]["f1"] == pytest.approx(1.0)  # inside +-3
    for t in (a, b):
        assert t["boundary_rate"] == pytest.approx(3 / 30) and t["expert_rate"] == pytest.approx(3 / 30)
        assert 0.0 < t["tol1"]["chance"] < t["tol3"]["chance"] < 1.0  # random placement: wider tolerance, more hits
        assert t["tol3"]["margin"] == pytest.approx(t["tol3"]["f1"] - t["tol3"]["chance"])
        assert t["tol1"]["latent_change"] == pytest.approx(1.0)  # the latents jump exactly at the segments
    assert a["mean_segment_len"] == pytest.approx(30 / 4)


def test_change_peaks_takes_the_largest_steps_and_never_two_adjacent():
    z = np.zeros((10, 1))
    z[3:] += 5.0
    z[4:] += 4.0  # the step at 4 is large but adjacent to 3
    z[8:] += 1.0
    assert B.change_peaks(z, 2) == [3, 8]
    assert B.change_peaks(z, 0) == []


def test_cli_writes_json_with_the_run_config(tmp_path, capsys):
    run, store = _run(tmp_path, shift=0)
    out = tmp_path / "b.json"
    assert B.main(["--run", str(run), "--store", str(store.root), "--out", str(out), "--draws", "5"]) == 0
    doc = json.loads(out.read_text())
    assert doc["tolerances"] == [1, 3] and set(doc["tasks"]) == {"a", "b"}
    assert doc["skills_manifest"]["stages"] == 1
    assert "| a | 2 |" in capsys.readouterr().out


def test_a_store_without_expert_segments_is_refused(tmp_path):
    run, store = _run(tmp_path, shift=0)
    for i in store.episode_indices():
        store.info(i).metadata.clear()
    with pytest.raises(SystemExit, match="metadata"):
        B.evaluate(run, store, tols=[3], draws=2)


def test_matched_true_follows_the_one_to_one_matching():
    assert B.matched_true([5], [4, 6], tol=1) == {4}  # one prediction pairs with one boundary (the first nearest)
    assert B.matched_true([4, 9], [4, 6], tol=1) == {4}
    assert B.matched_true([], [4], tol=3) == set()
