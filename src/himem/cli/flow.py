"""``himem flow``: compute the optical-flow cache of a store (Stage I preprocessing).

    himem flow --store STORE --run RUN [--preset cpu] [flow.backend=dis flow.size=32 ...] [--visualize DIR]

Writes RUN/flow/ (one file per episode, then manifest.json). A killed run resumes where it stopped
(finished episodes are not redone); a store that grew recomputes only the new episodes.
"""

from __future__ import annotations

import argparse

HELP = "compute the optical-flow cache of a store (Stage I preprocessing)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--store", required=True, help="episode store directory")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--run", help="experiment root: the cache goes to RUN/flow")
    g.add_argument("--out", help="write the cache to this directory instead of RUN/flow")
    p.add_argument("--preset", default="cpu", help="config preset the flow settings start from (tiny | cpu | paper)")
    p.add_argument("--workers", type=int, default=None, help="parallel processes over episodes (overrides flow.workers)")
    p.add_argument("--visualize", default=None, metavar="DIR", help="also write frame | colour-wheel flow PNGs under DIR")
    p.add_argument("--visualize-episodes", type=int, default=2, help="how many episodes --visualize renders")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("overrides", nargs="*", help="config overrides, e.g. flow.backend=dis flow.size=32")


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from himem.config import apply_overrides, get_preset
    from himem.flow.cache import compute_cache

    overrides = list(args.overrides) + [f"data.store={args.store}"]
    if args.workers is not None:
        overrides.append(f"flow.workers={args.workers}")
    cfg = apply_overrides(get_preset(args.preset), overrides)
    out = Path(args.out) if args.out else Path(args.run) / "flow"
    m = compute_cache(args.store, out, cfg.flow, visualize=args.visualize, visualize_episodes=args.visualize_episodes,
                      progress=not args.no_progress)
    print(f"flow cache {out}: {len(m['episodes'])} episodes, cameras {m['cameras']}, {m['size']}x{m['size']} "
          f"({m['settings']['backend']}), key {m['key']}")
    if args.visualize:
        print(f"visualizations in {args.visualize}")
    return 0
