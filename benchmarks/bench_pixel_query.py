"""What the cpu preset's spatial readout costs: the observation encoder's forward + backward with each kind of query.

    OMP_NUM_THREADS=1 python benchmarks/bench_pixel_query.py [--B 8] [--T 88] [--valid 0.83] [--repeats 7]

One Stage III batch of the cpu quickstart (as benchmarks/bench_encoder.py: B whole episodes padded to T steps, two
32 px views, the padded steps masked), through the ``ObservationEncoder`` of the cpu preset with its spatial readout
switched between: none; 2 queries over the stage map (the preset until the seventh session); 2 pixel queries with
the linear colour key; 2 or 4 pixel queries with the 16-colour palette key (policy.spatial_palette=16); 4 pixel
queries with the palette and 4 stage-map queries beside them (policy.spatial_source=both). Rows are medians of
``--repeats`` interleaved runs (the numbers in the name: queries per view). Prints a table, writes JSON (default benchmarks/results/pixel_query.json).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from bench_encoder import interleaved_medians, stage3_batch, write_result  # a sibling script (benchmarks/ is sys.path[0])

ROOT = Path(__file__).resolve().parents[1]

STAGE2 = ["policy.spatial_palette=0", "policy.ground_steps=0", "policy.spatial_source=stage", "policy.spatial_queries=2"]
VARIANTS = {  # name -> policy overrides on the cpu preset (explicit, so the rows do not move with the preset)
    "no spatial readout": ["policy.spatial_queries=0", "policy.spatial_palette=0", "policy.ground_steps=0"],
    "stage-map query, 2": STAGE2,
    "pixel query, linear key, 2": [*STAGE2, "policy.spatial_source=pixels"],
    "pixel query, palette key, 2": [*STAGE2, "policy.spatial_source=pixels", "policy.spatial_palette=16"],
    "pixel query, palette key, 4": [*STAGE2, "policy.spatial_source=pixels", "policy.spatial_palette=16", "policy.spatial_queries=4"],
    "pixel + stage-map, palette, 4": [*STAGE2, "policy.spatial_source=both", "policy.spatial_palette=16", "policy.spatial_queries=4"],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--B", type=int, default=8, help="episodes per batch")
    ap.add_argument("--T", type=int, default=88, help="padded steps per episode")
    ap.add_argument("--valid", type=float, default=0.83, help="share of the B x T steps inside an episode")
    ap.add_argument("--image-size", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "pixel_query.json"))
    args = ap.parse_args()

    from himem.config import apply_overrides, get_preset
    from himem.models.encoder import ObservationEncoder

    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    base = get_preset("cpu")
    V = len(base.data.cameras)
    images, proprio, instr, mask = stage3_batch(args.B, args.T, V, args.image_size, args.valid)

    def runner(overrides):
        cfg = apply_overrides(base, overrides)
        enc = ObservationEncoder(cfg.policy, V, proprio_dim=8, image_size=args.image_size)
        if getattr(enc.spatial, "palette_size", 0):
            enc.spatial.init_palette(images[:2].flatten(0, 2))

        def fn():
            x = enc(images, proprio, instr, mask=mask)
            (x[mask] ** 2).sum().backward()
            enc.zero_grad(set_to_none=True)
        return fn

    rows = {k: runner(v) for k, v in VARIANTS.items()}
    for fn in rows.values():
        fn()  # warm-up
    med, times = interleaved_medians(rows, args.repeats)
    ref = med["stage-map query, 2"]
    print(f"ObservationEncoder fwd+bwd (cpu preset), B={args.B} x T={args.T} x V={V} frames at {args.image_size} px, "
          f"{int(mask.sum()) * V} inside the episodes; {torch.get_num_threads()} thread(s), median of {args.repeats}")
    print(f"| {'spatial readout':<32} | {'seconds':>8} | {'vs stage-map query':>18} |")
    print(f"|{'-' * 34}|{'-' * 10}|{'-' * 20}|")
    for k in rows:
        print(f"| {k:<32} | {med[k]:8.3f} | {med[k] / ref:17.2f}x |")
    write_result(args.out, {"args": vars(args), "variants": VARIANTS, "seconds": med, "all_seconds": times})


if __name__ == "__main__":
    main()
