"""``himem store info|check DIR``: what a store holds, and whether every array reads back."""

from __future__ import annotations

import argparse
import json

from himem.data.store import EpisodeStore

HELP = "inspect (info) or verify (check) an episode store"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["info", "check", "clean"], help="info: summary; check: read every array; clean: remove leftovers of killed writers")
    p.add_argument("store", help="store directory")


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
            "source": s.meta.get("info", {}),  # e.g. the LeRobot dataset and mapping an import came from
        }
        print(json.dumps(summary, indent=2))
        return 0
    if args.action == "clean":
        print(f"removed {s.clean_tmp()} unfinished episode directories")
        return 0
    problems = s.check()
    for p in problems:
        print(p)
    print(f"{len(s)} episodes checked, {len(problems)} problems")
    return 1 if problems else 0
