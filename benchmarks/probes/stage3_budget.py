"""Stage III retrained on a finished quickstart's Stage I and II with other settings (a step budget, a learning rate),
then evaluated as the quickstart evaluates: what a Stage III budget gives, without training Stage I and II again.

    python benchmarks/probes/stage3_budget.py QS_DIR LABEL train3.steps=1000 memory.teacher_warmup_steps=200 \
        [--variant himem] [--tasks observe_and_pick_up,put_back_block] [--episodes 30]

Run it from the directory the quickstart ran in (its config names the store relative to it). QS_DIR is a
quickstart's ``--out`` (or one of its ``seeds/N``); the probe makes ``QS_DIR/probes/LABEL``: links to the run's Stage I
and II artifacts and its caches, Stage III trained there at one thread (as the quickstart's workers train it) from
the run's own Stage III config with the overrides applied, then ``evaluate`` on the quickstart's evaluation seeds with
its image size, one JSON per task, and ``summary.json`` (success per task, seconds, the overrides, the full config).
A killed probe resumes: Stage III from its checkpoint, and finished tasks are not evaluated again.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

SHARED = ("flow", "stage1", "latents", "skills", "stage2", "cache")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("qs_dir", type=Path)
    ap.add_argument("label")
    ap.add_argument("overrides", nargs="*", help="KEY=VALUE config overrides for Stage III, e.g. train3.steps=1000")
    ap.add_argument("--variant", default="himem", choices=("himem", "no_memory"))
    ap.add_argument("--tasks", default="observe_and_pick_up,put_back_block,press_button,pick_place")
    ap.add_argument("--episodes", type=int, default=30)
    a = ap.parse_args(argv)

    import torch

    from himem.config import HiMemConfig, apply_overrides, to_dict
    from himem.config.base import from_dict
    from himem.data.store import atomic_write_text
    from himem.eval.runner import evaluate
    from himem.quickstart.ablations import _share, train_variant
    from himem.train.checkpoint import resolve_checkpoint

    run = a.qs_dir / "run"
    stage = "stage3" if a.variant == "himem" else "stage3_no_memory"
    raw = json.loads((resolve_checkpoint(run / stage) / "config.json").read_text())
    cfg = from_dict(HiMemConfig, {k: v for k, v in raw.items() if not k.startswith("_")})
    cfg = apply_overrides(cfg, [f"train{n}.threads=1" for n in (1, 2, 3)] + list(a.overrides))
    out = a.qs_dir / "probes" / a.label
    prun = out / "run"
    prun.mkdir(parents=True, exist_ok=True)
    _share(run, prun, SHARED)  # the run's Stage I and II artifacts and caches, linked, only read

    torch.set_flush_denormal(True)  # as the quickstart's workers
    torch.set_num_threads(1)
    t0 = time.time()
    ck = train_variant(cfg, prun, a.variant, progress=True)
    train_s = time.time() - t0
    image_size = cfg.data.image_size
    success, eval_s = {}, {}
    for task in a.tasks.split(","):
        path = out / f"eval_{task}.json"
        if not path.exists():
            t1 = time.time()
            r = evaluate(str(ck), task, a.episodes, workers=1, trace=True, progress=True, image_size=image_size)
            r["eval_seconds"] = time.time() - t1
            atomic_write_text(path, json.dumps(r, indent=2, default=str))
        r = json.loads(path.read_text())
        success[task], eval_s[task] = r["success_rate"], r.get("eval_seconds")
    summary = {"label": a.label, "variant": a.variant, "overrides": a.overrides, "checkpoint": str(ck),
               "train_seconds": train_s, "success": success, "eval_seconds": eval_s, "episodes": a.episodes,
               "config": to_dict(cfg)}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    print(json.dumps({k: summary[k] for k in ("label", "overrides", "train_seconds", "success")}, indent=1))
    return summary


if __name__ == "__main__":
    main()
