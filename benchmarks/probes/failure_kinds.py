"""Failures by kind: the failure reasons of `himem eval --out` JSONs, with colour words and numbers abstracted.

    python benchmarks/probes/failure_kinds.py [--out OUT.json] LABEL=EVAL.json [LABEL=EVAL.json ...]

A suite task fails with a reason such as "pressed the button 3 times, more than 2" or "uncovered the red block; the
next one should be blue". This script replaces each colour word by ``<colour>`` and each number by ``<n>``, so that
reasons of one kind count together ("pressed the button <n> times, more than <n>"), and prints one table per task:
the kinds, the episodes of each per label, and the successes. ``truncated`` is an episode that reached the task's
step limit. With ``--out`` it writes the counts as JSON, beside each file's raw reasons.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from collect_evals import read_evals

from himem.envs.memsuite.scene import COLORS

_COLOUR = re.compile(r"\b(" + "|".join(sorted(map(re.escape, COLORS), key=len, reverse=True)) + r")\b")
_NUMBER = re.compile(r"\b\d+\b")


def kind(reason: str) -> str:
    """A failure reason with its colour words and numbers abstracted."""
    return _NUMBER.sub("<n>", _COLOUR.sub("<colour>", reason.strip()))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("evals", nargs="+", metavar="LABEL=EVAL.json")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)

    tables: dict[str, dict] = {}
    for label, path, res in read_evals(args.evals, ("task", "episodes", "successes", "failures")):
        kinds: dict[str, int] = {}
        for reason, count in res["failures"].items():
            k = kind(reason)
            kinds[k] = kinds.get(k, 0) + int(count)
        t = tables.setdefault(res["task"], {})
        t[label] = {"episodes": int(res["episodes"]), "successes": int(res["successes"]), "kinds": kinds,
                    "reasons": res["failures"], "file": str(path)}

    for task, labels in tables.items():
        names = list(labels)
        order = sorted({k for e in labels.values() for k in e["kinds"]},
                       key=lambda k: -sum(e["kinds"].get(k, 0) for e in labels.values()))
        print(f"\n{task}\n| kind | " + " | ".join(names) + " |\n|---|" + "---:|" * len(names))
        print("| success | " + " | ".join(f"{labels[n]['successes']}/{labels[n]['episodes']}" for n in names) + " |")
        for k in order:
            print(f"| {k} | " + " | ".join(str(labels[n]["kinds"].get(k, 0)) for n in names) + " |")
    out = {"tasks": tables}
    if args.out is not None:
        from himem.data.store import atomic_write_text

        atomic_write_text(args.out, json.dumps(out, indent=1))
        print(f"wrote {args.out}")
    return out


if __name__ == "__main__":
    main()
