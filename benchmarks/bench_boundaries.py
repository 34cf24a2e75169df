"""Skill boundaries of a trained run against the scripted experts' phase changes, per task, beside chance.

    python benchmarks/bench_boundaries.py --run RUN --store STORE [--tol 1,3] [--draws 50] [--out FILE]
    python benchmarks/bench_boundaries.py --run runs/quickstart/run --store runs/quickstart/data

RUN is a run root whose Stage II has finished (``RUN/skills``, ``RUN/latents``); STORE the store it was trained on,
recorded by ``himem collect`` (each episode's ``metadata["segment"]``: a counter that increases at every new expert
primitive, so two presses in a row are two segments; ``metadata["phase"]`` where a store has no segments).

Transition t starts a skill when ``b_bar[t] = 1``; the expert starts a segment at t when ``segment[t] != segment[t-1]``.
Step 0 (a boundary in both) is left out. A discovered boundary matches an expert boundary within +-tol steps,
one to one (``himem.models.skills.boundary_f1``). Per task and tolerance it reports:

- ``f1`` (precision, recall): the discovered boundaries, the final stage of the chunker's hierarchy;
- ``chance``: the same number of boundaries per episode placed uniformly at random (mean of ``--draws`` draws), the
  baseline at the chunker's boundary rate; ``margin`` = f1 - chance;
- ``latent_change``: the same number of boundaries per episode at the largest steps of ||Z^l_t - Z^l_{t-1}|| (peaks,
  no two adjacent): what a change detector on the chunker's input scores without any training;
- ``at_expert_rate``: chance and the latent-change detector with as many boundaries as the expert has, which
  separates the rate from the placement;
- ``recall_by_transition`` (all tasks pooled, at the largest tolerance): for each kind of expert boundary
  (``phase_names[before] -> phase_names[after]``, e.g. ``observe -> wait``), how many there are and the share the
  chunker and the latent-change detector find, which says which boundaries the input shows at all.

Prints a table per tolerance and writes JSON (default benchmarks/results/boundaries.json) with the run's config.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np

from himem.artifacts.latents import LatentSource
from himem.artifacts.skills import SkillLabelSource
from himem.data.store import EpisodeStore
from himem.models.skills import boundary_f1


def expert_boundaries(meta: dict, n: int) -> list[int] | None:
    seq = meta.get("segment", meta.get("phase"))
    if seq is None:
        return None
    s = np.asarray(seq)[:n]
    return [int(t) for t in np.nonzero(s[1:] != s[:-1])[0] + 1]


def random_f1(k: int, n: int, true: list[int], tol: int, rng: np.random.Generator, draws: int) -> float:
    """Mean F1 of k boundaries placed uniformly at random among transitions 1..n-1."""
    k = min(k, n - 1)
    if k <= 0:
        return boundary_f1([], true, tol)[2]
    return float(np.mean([boundary_f1(rng.choice(np.arange(1, n), size=k, replace=False).tolist(), true, tol)[2]
                          for _ in range(draws)]))


def change_peaks(z: np.ndarray, k: int) -> list[int]:
    """The k transitions t >= 1 with the largest ||z_t - z_{t-1}||, greedily, no two adjacent."""
    score = np.r_[0.0, np.linalg.norm(np.diff(z, axis=0), axis=1)]
    score[0] = -np.inf
    out: list[int] = []
    for t in np.argsort(-score, kind="stable"):
        if len(out) == k or not np.isfinite(score[t]):
            break
        if all(abs(int(t) - u) > 1 for u in out):
            out.append(int(t))
    return sorted(out)


def matched_true(pred: list[int], true: list[int], tol: int) -> set[int]:
    """The expert boundaries that ``boundary_f1``'s one-to-one greedy matching (by distance) pairs with a prediction."""
    pairs = sorted((abs(p - t), i, j) for i, p in enumerate(pred) for j, t in enumerate(true) if abs(p - t) <= tol)
    used_p, used_t = set(), set()
    for _, i, j in pairs:
        if i not in used_p and j not in used_t:
            used_p.add(i)
            used_t.add(j)
    return {true[j] for j in used_t}


def transition_name(meta: dict, t: int) -> str:
    names = meta.get("phase_names")
    phase = meta.get("phase")
    if phase is None or t >= len(phase):
        return "?"
    a, b = int(phase[t - 1]), int(phase[t])
    name = (lambda k: names[k] if names and 0 <= k < len(names) else str(k))
    return f"{name(a)} -> {name(b)}"


def evaluate(run: Path, store: EpisodeStore, tols: list[int], draws: int, seed: int = 0) -> dict:
    labels = SkillLabelSource(run / "skills")
    labels.check(store)
    latents = LatentSource(run / "latents")
    latents.check(store)
    rng = np.random.default_rng(seed)
    rows: dict[str, dict[str, list]] = {}
    by_kind: dict[str, list[int]] = {}  # expert transition -> [count, found by the chunker, found by latent change]
    tmax = max(tols)
    for i in store.episode_indices():
        info = store.info(i)
        d = labels.episode(i)
        n = int(d["b_bar"].shape[0])  # T - 1 transitions
        true = expert_boundaries(info.metadata, n)
        if true is None:
            continue
        pred = [int(t) for t in np.nonzero(d["b_bar"])[0] if t > 0]
        z = latents.episode(i)[:n]
        r = rows.setdefault(info.task, {"n": [], "pred": [], "true": []})
        r["n"].append(n), r["pred"].append(len(pred)), r["true"].append(len(true))
        hit_c, hit_l = matched_true(pred, true, tmax), matched_true(change_peaks(z, len(pred)), true, tmax)
        for t in true:
            k = by_kind.setdefault(transition_name(info.metadata, t), [0, 0, 0])
            k[0] += 1
            k[1] += t in hit_c
            k[2] += t in hit_l
        for tol in tols:
            p, rc, f = boundary_f1(pred, true, tol)
            vals = {"f1": f, "precision": p, "recall": rc,
                    "chance": random_f1(len(pred), n, true, tol, rng, draws),
                    "latent_change": boundary_f1(change_peaks(z, len(pred)), true, tol)[2],
                    "chance_at_expert_rate": random_f1(len(true), n, true, tol, rng, draws),
                    "latent_change_at_expert_rate": boundary_f1(change_peaks(z, len(true)), true, tol)[2]}
            for key, v in vals.items():
                r.setdefault(f"{key}@{tol}", []).append(v)
    if not rows:
        raise SystemExit(f"{store.root}: no episode has metadata['segment'] or ['phase']; record the store with `himem collect`")
    out = {}
    for task, r in sorted(rows.items()):
        t = {"episodes": len(r["n"]), "transitions": int(np.sum(r["n"])),
             "boundary_rate": float(np.sum(r["pred"]) / np.sum(r["n"])),
             "expert_rate": float(np.sum(r["true"]) / np.sum(r["n"])),
             "mean_segment_len": float(np.sum(r["n"]) / (np.sum(r["pred"]) + len(r["n"]))),
             "expert_segment_len": float(np.sum(r["n"]) / (np.sum(r["true"]) + len(r["n"])))}
        for tol in tols:
            m = {k.split("@")[0]: float(np.mean(v)) for k, v in r.items() if k.endswith(f"@{tol}")}
            m["margin"] = m["f1"] - m["chance"]
            t[f"tol{tol}"] = m
        out[task] = t
    kinds = {k: {"count": n, "chunker_recall": c / n, "latent_change_recall": lc / n, "tolerance": tmax}
             for k, (n, c, lc) in sorted(by_kind.items(), key=lambda kv: -kv[1][0])}
    return {"tasks": out, "recall_by_transition": kinds}


def transition_table(kinds: dict) -> str:
    lines = ["| expert boundary | count | chunker recall | latent-change recall |", "|---|---:|---:|---:|"]
    lines += [f"| {k} | {v['count']} | {v['chunker_recall']:.2f} | {v['latent_change_recall']:.2f} |" for k, v in kinds.items()]
    return "\n".join(lines)


def table(res: dict, tol: int) -> str:
    lines = [f"+-{tol} steps", "| task | episodes | rate (expert) | F1 | chance | margin | latent change | at expert rate: chance / latent change |",
             "|---|---:|---|---:|---:|---:|---:|---|"]
    for task, t in res.items():
        m = t[f"tol{tol}"]
        lines.append(f"| {task} | {t['episodes']} | {t['boundary_rate']:.2f} ({t['expert_rate']:.2f}) | {m['f1']:.3f} | "
                     f"{m['chance']:.3f} | {m['margin']:+.3f} | {m['latent_change']:.3f} | "
                     f"{m['chance_at_expert_rate']:.3f} / {m['latent_change_at_expert_rate']:.3f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="run root with a finished Stage II (RUN/skills, RUN/latents)")
    ap.add_argument("--store", required=True, help="the store the run was trained on")
    ap.add_argument("--tol", default="1,3", help="tolerances in steps, comma-separated")
    ap.add_argument("--draws", type=int, default=50, help="random placements per episode for the chance baseline")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="benchmarks/results/boundaries.json")
    a = ap.parse_args(argv)
    run, store = Path(a.run), EpisodeStore(a.store)
    tols = [int(x) for x in a.tol.split(",")]
    both = evaluate(run, store, tols, a.draws, a.seed)
    res, kinds = both["tasks"], both["recall_by_transition"]
    for tol in tols:
        print(table(res, tol), end="\n\n")
    print(f"recall by expert boundary, +-{max(tols)} steps, all tasks\n{transition_table(kinds)}\n")
    cfg_path = run / "stage2" / "config.json"
    if not cfg_path.exists():
        cands = sorted((run / "stage2").glob("**/config.json"))
        cfg_path = cands[-1] if cands else None
    doc = {"tasks": res, "recall_by_transition": kinds, "tolerances": tols, "draws": a.draws, "seed": a.seed, "run": str(run), "store": str(store.root),
           "store_fingerprint": store.fingerprint(),
           "config": json.loads(cfg_path.read_text()) if cfg_path else None,
           "skills_manifest": json.loads((run / "skills" / "manifest.json").read_text()),
           "python": sys.version.split()[0], "machine": platform.machine()}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
