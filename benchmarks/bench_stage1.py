"""Stage I benchmark: flow throughput per backend, held-out flow reconstruction, linear-probe R^2.

    OMP_NUM_THREADS=1 python benchmarks/bench_stage1.py [--store STORE] [--preset cpu] [--steps N] [--out FILE]

With --suite TASKS it collects scripted-expert demos of those built-in suite tasks (some kept as
action-free videos); without --store or --suite it builds a synthetic store (``himem.data.synthetic``: a square moved by its actions,
two cameras) at the preset's image size. It then
1. times every flow backend on frame pairs at 64 and 128 px (ptlflow backends only with the extra
   ``dpflow`` installed and ``--ptlflow-ckpt NAME=PATH``);
2. computes the flow cache, trains the tokenizer (``himem.stages.stage1.train``) on the training split
   and reports, on held-out episodes, the L1 of D_flow(mu, o_t) against a zero-flow and a mean-flow
   predictor (goal: >= 3x lower than both) and the R^2 of a linear probe z^l -> a (goal >= 0.8).
Prints a table and writes JSON (default benchmarks/results/stage1.json).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def time_backend(make, size: int, pairs: int, seed: int = 0) -> float:
    from himem.data.synthetic import make_episode

    ep = make_episode(T=pairs + 1, size=size, cameras=("front",), seed=seed)
    frames = ep.images["front"]
    backend = make()
    backend(frames[:2], frames[1:3])  # warm-up
    best = float("inf")
    for _ in range(3):  # best of 3: the machine is shared
        t = time.perf_counter()
        backend(frames[:-1], frames[1:])
        best = min(best, time.perf_counter() - t)
    return pairs / best


def suite_store(path: Path, tasks: list[str], episodes: int, action_free: int, size: int) -> str:
    """Scripted-expert demos from the built-in suite (``himem collect``), the last ``action_free`` stored without actions."""
    import subprocess

    from himem.data.store import EpisodeStore

    raws = []
    for task in tasks:
        raw = path.parent / f"raw_{task}"
        if not (raw / "store.json").exists():
            subprocess.run([sys.executable, "-m", "himem.cli.main", "collect", "--task", task, "--episodes", str(episodes),
                            "--out", str(raw), "--image-size", str(size)], check=True)
        raws.append(EpisodeStore(raw))
    if (path / "store.json").exists():
        return str(path)
    first = raws[0]
    dst = EpisodeStore.create(path, cameras=first.cameras, proprio_dim=first.proprio_dim, action_dim=first.action_dim)
    eps = [(src, i) for src in raws for i in src.episode_indices()]
    order = np.random.default_rng(12345).permutation(len(eps))  # action-free episodes drawn from every task (not the split seed)
    free = set(order[:action_free].tolist())
    for k, (src, i) in enumerate(eps):
        ep = src.read_episode(i)
        if k in free:
            ep.action, ep.action_mask = None, None  # keep the frames as an action-free video
        dst.append(ep)
    return str(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", default=None, help="existing episode store (default: build a synthetic one)")
    ap.add_argument("--suite", default=None, help="comma list of suite tasks to collect demos from (instead of synthetic data)")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--episodes", type=int, default=40, help="synthetic episodes, or demos per suite task (without --store)")
    ap.add_argument("--T", type=int, default=32, help="synthetic episode length")
    ap.add_argument("--action-free", type=int, default=8, help="synthetic episodes without action labels")
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the preset's train1.steps)")
    ap.add_argument("--pairs", type=int, default=200, help="frame pairs per throughput measurement")
    ap.add_argument("--ptlflow-ckpt", action="append", default=[], metavar="NAME=PATH", help="time a ptlflow backend")
    ap.add_argument("--throughput-only", action="store_true", help="only time the flow backends")
    ap.add_argument("--work", default=None, help="working directory (default: a temporary one)")
    ap.add_argument("--out", default="benchmarks/results/stage1.json")
    ap.add_argument("overrides", nargs="*", help="config overrides, e.g. tokenizer.beta=1e-4")
    a = ap.parse_args(argv)
    import cv2

    torch.set_num_threads(1)
    cv2.setNumThreads(1)  # OpenCV's own pool too: the throughput table is per thread

    from himem.config import apply_overrides, get_preset
    from himem.data.store import EpisodeStore
    from himem.data.synthetic import make_synthetic_store
    from himem.flow.backends import DISBackend, PtlflowBackend
    from himem.flow.cache import compute_cache
    from himem.stages import stage1
    from himem.train.checkpoint import latest_checkpoint

    res: dict = {"command": " ".join(["python", "benchmarks/bench_stage1.py"] + (argv if argv is not None else sys.argv[1:])),
                 "machine": f"{platform.processor() or platform.machine()}, torch {torch.__version__}, threads 1"}

    # 1. throughput ------------------------------------------------------------------------------
    thr = []
    for preset in ("ultrafast", "fast", "medium"):
        for size in (64, 128):
            pps = time_backend(lambda p=preset: DISBackend(p), size, a.pairs)
            thr.append({"backend": f"dis-{preset}", "size": size, "pairs_per_s": pps})
    for spec in a.ptlflow_ckpt:
        name, path = spec.split("=", 1)
        for size in (64, 128):
            try:
                pps = time_backend(lambda n=name, p=path: PtlflowBackend(n, p), size, a.pairs)
                thr.append({"backend": name, "size": size, "pairs_per_s": pps})
            except (ImportError, ValueError, RuntimeError) as e:  # missing extra / checkpoint: reported, not fatal
                thr.append({"backend": name, "size": size, "pairs_per_s": None, "error": str(e)})
    res["throughput"] = thr
    if a.throughput_only:
        print_throughput(thr)
        _write(res, a.out)
        return 0

    # 2. reconstruction + probe ------------------------------------------------------------------
    work = Path(a.work or tempfile.mkdtemp(prefix="bench_stage1_"))
    cfg = get_preset(a.preset)
    if a.store:
        store_path = a.store
    elif a.suite:
        store_path = suite_store(work / "store", a.suite.split(","), a.episodes, a.action_free, cfg.data.image_size)
    else:
        store_path = str(work / "store")
        if not (Path(store_path) / "store.json").exists():
            make_synthetic_store(store_path, episodes=a.episodes, T=a.T, size=cfg.data.image_size, action_free=a.action_free, seed=1)
    ov = [f"data.store={store_path}"] + list(a.overrides)
    if a.steps:
        ov.append(f"train1.steps={a.steps}")
    cfg = apply_overrides(cfg, ov)
    if not cfg.data.val_fraction:
        cfg = apply_overrides(cfg, ["data.val_fraction=0.2"])
    store = EpisodeStore(store_path)
    run = work / "run"
    t = time.perf_counter()
    compute_cache(store, run / "flow", cfg.flow, progress=False)
    res["flow_cache_s"] = time.perf_counter() - t
    t = time.perf_counter()
    stage1.train(cfg, run, resume=False, progress=True)
    res["train_s"] = time.perf_counter() - t
    res["train_steps"] = cfg.train1.steps
    ckpt = latest_checkpoint(run / "stage1")
    m = json.loads((run / "stage1" / "val_metrics.json").read_text())
    res["heldout"] = m
    res["data"] = {"store": store_path, "episodes": len(store), "preset": a.preset,
                   "action_free_episodes": int(sum(not store.read_window(i, 0, 1, cameras=[]).action_mask.any() for i in store.episode_indices())),
                   "image_size": cfg.data.image_size, "flow_size": cfg.flow.size, "decode_size": cfg.tokenizer.decode_size}
    res["checkpoint"] = str(ckpt)
    res["goals"] = {"flow_3x_below_zero": m["ratio_vs_zero"] >= 3, "flow_3x_below_mean": m["ratio_vs_mean"] >= 3, "probe_r2_ge_0.8": m["probe_r2"] >= 0.8}

    # table --------------------------------------------------------------------------------------
    print_throughput(thr)
    print(f"\nheld-out ({m['val_transitions']} transitions; {res['data']['episodes']} episodes, preset {a.preset}, {cfg.train1.steps} steps, {res['train_s']:.0f} s)")
    print(f"  flow L1 tokenizer   {m['flow_l1']:.5f}")
    print(f"  flow L1 zero-flow   {m['flow_l1_zero']:.5f}   ({m['ratio_vs_zero']:.2f}x the tokenizer's)")
    print(f"  flow L1 mean-flow   {m['flow_l1_mean']:.5f}   ({m['ratio_vs_mean']:.2f}x the tokenizer's)")
    print(f"  linear probe R^2    {m['probe_r2']:.3f}")
    print(f"  goals: {res['goals']}")
    _write(res, a.out)
    return 0


def print_throughput(thr: list[dict]) -> None:
    print("\nflow throughput (frame pairs / s, 1 thread, best of 3)")
    print(f"{'backend':<16}{'64 px':>10}{'128 px':>10}")
    names = sorted({r["backend"] for r in thr}, key=[r["backend"] for r in thr].index)
    for n in names:
        row = {r["size"]: r["pairs_per_s"] for r in thr if r["backend"] == n}
        cells = "".join(f"{v:10.1f}" if v else f"{'n/a':>10}" for v in (row.get(64), row.get(128)))
        print(f"{n:<16}{cells}")


def _write(res: dict, path: str) -> None:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    sys.exit(main())
