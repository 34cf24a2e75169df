"""What reading a store's episodes and a palette encoder's first frames cost: the direct chunk reader against zarr,
and the palette lookup table filled as colours are seen against the whole 256^3 table.

    python benchmarks/bench_store_read.py --store runs/quickstart/data [--episodes 300] [--out FILE]

- **store**: ``EpisodeStore.read_episode`` of ``--episodes`` episodes (every camera, proprio, action, mask), once
  through ``_EpisodeGroup`` / ``_ChunkFiles`` (the default: the store's own layout read straight from its files) and
  once with zarr opening the group and every array, each on a fresh store object; checks the two give equal arrays.
- **palette**: the first ``PixelQuery.nearest`` call on a batch of the store's frames, filling the table as colours
  are seen, against building all 16.7M entries first (what every process building an encoder did before); checks
  the entries agree.

One thread. Prints a table and writes JSON (default benchmarks/results/store_read.json) with the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from himem.data import store as S
from himem.data.store import EpisodeStore
from himem.data.transforms import frames_to_tensor
from himem.models.encoder import PixelQuery, _rgb8_at


class _ZarrGroup:
    """An episode opened by zarr itself (the group and every array), as the store did before its chunk reader."""

    def __init__(self, path: Path):
        import zarr

        self._g = zarr.open_group(str(path), mode="r")
        self.attrs = dict(self._g.attrs)

    def __getitem__(self, key: str):
        return self._g[key]


def read_all(root: Path, episodes: list[int], direct: bool) -> tuple[float, list]:
    keep = S._EpisodeGroup
    if not direct:
        S._EpisodeGroup = _ZarrGroup
    try:
        st = EpisodeStore(root)
        t = time.perf_counter()
        eps = [st.read_episode(i) for i in episodes]
        return time.perf_counter() - t, eps
    finally:
        S._EpisodeGroup = keep


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--palette", type=int, default=16, help="palette entries (the cpu preset's policy.spatial_palette)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "store_read.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    st = EpisodeStore(args.store)
    eps = st.episode_indices()[: args.episodes]
    if not eps:
        raise SystemExit(f"{args.store}: no episodes")
    zarr_s, a = read_all(args.store, eps, direct=False)
    direct_s, b = read_all(args.store, eps, direct=True)
    same = all(all(np.array_equal(x.images[c], y.images[c]) for c in x.images) and np.array_equal(x.proprio, y.proprio)
               and np.array_equal(x.action, y.action) and np.array_equal(x.action_mask, y.action_mask) for x, y in zip(a, b))
    steps = sum(len(e.proprio) for e in b)

    cams = list(st.cameras)
    size = b[0].images[cams[0]].shape[1]
    frames = torch.cat([frames_to_tensor(np.asarray(e.images[c]), size) for e in b[:8] for c in cams])  # (N, 3, H, W)
    pq = PixelQuery(dim=8, queries=1, cameras=1, image_size=size, palette=args.palette)
    pq.init_palette(frames)
    t = time.perf_counter()
    lazy = pq.nearest(frames.flatten(2))
    lazy_s = time.perf_counter() - t
    t = time.perf_counter()
    every = torch.arange(1 << 24)
    whole = torch.cat([pq._nearest_direct(_rgb8_at(every[s : s + (1 << 20)])) for s in range(0, 1 << 24, 1 << 20)])
    whole_s = time.perf_counter() - t
    q = (frames.flatten(2).clamp(0, 1) * 255 + 0.5).long()
    agree = bool(torch.equal(lazy, whole[(q[:, 0] << 16) | (q[:, 1] << 8) | q[:, 2]]))
    filled = int((pq._lut >= 0).sum())

    res = {
        "store": {"episodes": len(eps), "steps": steps, "cameras": cams, "image_size": size,
                  "zarr_ms_per_episode": round(1000 * zarr_s / len(eps), 2),
                  "direct_ms_per_episode": round(1000 * direct_s / len(eps), 2),
                  "speedup": round(zarr_s / max(direct_s, 1e-9), 1), "equal": same},
        "palette": {"frames": int(frames.shape[0]), "entries": args.palette, "colours_seen": filled,
                    "lazy_first_call_s": round(lazy_s, 3), "whole_table_s": round(whole_s, 2), "agree": agree},
        "config": {"store": str(args.store), "episodes": args.episodes, "palette": args.palette, "threads": 1},
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "loadavg": os.getloadavg(), "python": platform.python_version(), "torch": torch.__version__},
    }
    print(f"| read | per episode | {len(eps)} episodes ({steps} steps, {len(cams)} cameras at {size} px) |")
    print("|---|---:|---:|")
    print(f"| zarr | {res['store']['zarr_ms_per_episode']} ms | {zarr_s:.1f} s |")
    print(f"| chunk files (default) | {res['store']['direct_ms_per_episode']} ms | {direct_s:.2f} s |")
    print(f"equal arrays: {same}; speedup {res['store']['speedup']}x")
    print(f"\npalette lookup, first call on {frames.shape[0]} frames: {lazy_s * 1000:.0f} ms filling {filled} colours, "
          f"against {whole_s:.1f} s for the whole 256^3 table (entries agree: {agree})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(res, indent=2))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0 if same and agree else 1


if __name__ == "__main__":
    sys.exit(main())
