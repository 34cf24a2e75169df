"""``himem store info|check|clean DIR``: what a store holds, whether it is intact, and removing dead writers' leftovers.

``check`` verifies every episode: each array reads back and matches the CRC32 of its chunks, float arrays hold no
NaN/inf, the recomputed content hash equals the stored one, and no episode directory has lost its ``zarr.json``.
``clean`` removes only the temporary directories of writers that are dead (their owner lock is free), never one a
live ``himem collect`` or import is filling; a directory without an owner file (an older himem's) goes only once
nothing in it changed for ``--older-than`` seconds.
"""

from __future__ import annotations

import argparse
import json
import warnings

from himem.data.store import STALE_TMP_S, EpisodeStore


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["info", "check", "clean"],
                   help="info: summary; check: verify every episode (checksums, content hash, NaN); "
                        "clean: remove the leftovers of dead writers")
    p.add_argument("store", help="store directory")
    p.add_argument("--older-than", type=float, default=STALE_TMP_S, metavar="SECONDS",
                   help="clean: also remove ownerless temporary directories (of an older himem) unchanged this long")


def main(args: argparse.Namespace) -> int:
    s = EpisodeStore(args.store)
    if args.action == "info":
        idx = s.episode_indices()
        infos = [s.info(i) for i in idx]
        lengths = [x.length for x in infos]
        summary = {
            "store": str(s.root), "episodes": len(idx), "steps": int(sum(lengths)),
            "mean_length": (sum(lengths) / len(lengths)) if lengths else 0.0,
            "cameras": s.cameras, "proprio_dim": s.proprio_dim, "action_dim": s.action_dim,
            "tasks": s.task_counts(), "fingerprint": s.fingerprint(),
            "damaged": s.damaged_episodes(),  # episode directories without zarr.json (run `himem store check`)
            "source": s.meta.get("info", {}),  # e.g. the LeRobot dataset and mapping an import came from
        }
        print(json.dumps(summary, indent=2))
        return 0
    if args.action == "clean":
        print(f"removed {s.clean_tmp(older_than_s=args.older_than)} unfinished episode directories of dead writers")
        return 0
    problems = s.check()
    for p in problems:
        print(p)
    with warnings.catch_warnings():  # the damaged directories are among the problems printed above
        warnings.simplefilter("ignore")
        n = len(s)
    print(f"{n} episodes checked, {len(problems)} problems")
    return 1 if problems else 0
