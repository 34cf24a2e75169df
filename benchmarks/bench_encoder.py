"""Observation-encoder benchmark: what the two CPU speedups of the training pass buy, forward + backward.

    OMP_NUM_THREADS=1 python benchmarks/bench_encoder.py [--preset cpu] [--B 8] [--T 88] [--valid 0.83] [--repeats 7]

One Stage III batch of the cpu quickstart: B whole episodes padded to T steps, two views at the preset's image size,
of which a fraction ``--valid`` of the steps lies inside an episode (0.83 is the measured share in the quickstart's
length-grouped batches; random batches pad much more). Rows, each the median of ``--repeats`` interleaved runs:

1. ``ObservationEncoder`` on every frame, convs in NCHW layout (the encoder before these changes);
2. the same with the convs channels-last (``ConvEncoder`` on the CPU now);
3. channels-last, and the padded steps' frames skip the encoder (``mask=``, as Stage II and III call it now).

The outputs at the real steps agree across the rows (the max difference is printed). Prints a table, writes JSON
(default benchmarks/results/encoder.json) with the machine, torch version and arguments.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def stage3_batch(B: int, T: int, V: int, image_size: int, valid: float):
    """One padded whole-episode batch: images (B, T, V, 3, S, S), proprio (B, T, 8), instructions, mask (B, T) with episode
    lengths spread evenly so that sum(lengths) = valid * B * T, the longest episode filling the batch."""
    images = torch.rand(B, T, V, 3, image_size, image_size)
    proprio = torch.randn(B, T, 8)
    mean_len = valid * T
    lengths = [max(1, min(T, round(T - (T - (2 * mean_len - T)) * i / max(1, B - 1)))) for i in range(B)]
    mask = torch.arange(T)[None] < torch.tensor(lengths)[:, None]  # (B, T)
    return images, proprio, ["put the red block in the bin"] * B, mask


def interleaved_medians(rows: dict, repeats: int) -> tuple[dict[str, float], dict[str, list[float]]]:
    """Time every row ``repeats`` times, interleaved so that a load change hits every row alike: (medians, all times)."""
    times: dict[str, list[float]] = {k: [] for k in rows}
    for _ in range(repeats):
        for k, fn in rows.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}, times


def write_result(path: str, out: dict) -> None:
    """``out`` plus the machine, torch version and time, as JSON at ``path``."""
    out = {**out, "threads": torch.get_num_threads(), "torch": torch.__version__, "machine": platform.platform(),
           "processor": platform.processor(), "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--B", type=int, default=8, help="episodes per batch")
    ap.add_argument("--T", type=int, default=88, help="padded steps per episode (the batch's longest episode)")
    ap.add_argument("--valid", type=float, default=0.83, help="share of the B x T steps inside an episode")
    ap.add_argument("--image-size", type=int, default=32, help="the quickstart renders 32 px frames")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "encoder.json"))
    args = ap.parse_args()

    from himem.config import apply_overrides, get_preset
    from himem.models.encoder import ObservationEncoder

    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    # the spatial readout as it was measured (the stage-map query); the cpu preset's pixel query since the sixth session
    # has its own benchmark (benchmarks/bench_pixel_query.py)
    cfg = apply_overrides(get_preset(args.preset), ["policy.spatial_source=stage", "policy.spatial_palette=0", "policy.ground_steps=0"])
    V = len(cfg.data.cameras)
    enc = ObservationEncoder(cfg.policy, V, proprio_dim=8, image_size=args.image_size)
    images, proprio, instr, mask = stage3_batch(args.B, args.T, V, args.image_size, args.valid)

    def run(layout: str, masked: bool):
        def fn():
            orig = enc.vision._check
            if layout == "nchw":
                enc.vision._check = lambda x: orig(x).contiguous()
            try:
                x = enc(images, proprio, instr, mask=mask if masked else None)
                (x[mask] ** 2).sum().backward()
            finally:
                enc.vision._check = orig
            enc.zero_grad(set_to_none=True)
            return x.detach()
        return fn

    rows = {"every frame, NCHW": run("nchw", False), "every frame, channels-last": run("cl", False),
            "real frames only, channels-last": run("cl", True)}
    outs = {k: fn() for k, fn in rows.items()}  # warm-up, and the outputs to compare
    ref = outs["every frame, NCHW"][mask]
    diff = {k: float((o[mask] - ref).abs().max()) for k, o in outs.items()}
    med, times = interleaved_medians(rows, args.repeats)
    base = med["every frame, NCHW"]
    frames = args.B * args.T * V
    print(f"ObservationEncoder fwd+bwd, preset {args.preset}: B={args.B} x T={args.T} x V={V} = {frames} frames at "
          f"{args.image_size} px, {int(mask.sum()) * V} inside the episodes ({mask.float().mean():.0%}); "
          f"{torch.get_num_threads()} thread(s), median of {args.repeats}")
    print(f"| {'variant':<34} | {'seconds':>8} | {'speedup':>7} | {'max |dx| at real steps':>22} |")
    print(f"|{'-' * 36}|{'-' * 10}|{'-' * 9}|{'-' * 24}|")
    for k in rows:
        print(f"| {k:<34} | {med[k]:8.3f} | {base / med[k]:6.2f}x | {diff[k]:22.1e} |")
    write_result(args.out, {"args": vars(args), "frames": frames, "real_frames": int(mask.sum()) * V, "seconds": med,
                            "all_seconds": times, "speedup": {k: base / v for k, v in med.items()}, "max_abs_diff": diff})


if __name__ == "__main__":
    main()
