"""Merge `himem eval --out` JSONs into one results file: per label and task, the success rate, its 95% Wilson
interval, the failures by reason and the policy's full config, with the machine that ran it.

    python benchmarks/probes/collect_evals.py --out OUT.json LABEL=EVAL.json [LABEL=EVAL.json ...]

Prints a table (label x task); per-episode rows stay in the eval JSONs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def read_evals(items: list[str], keys: tuple[str, ...]) -> list[tuple[str, str, dict]]:
    """(label, path, the eval JSON) per ``LABEL=EVAL.json`` item; a malformed item, or a JSON without one of ``keys``,
    exits with what was expected."""
    out = []
    for item in items:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            raise SystemExit(f"{item!r}: expected LABEL=EVAL.json, e.g. null_slot=runs/exp/press_button.json")
        res = json.loads(Path(path).read_text())
        for key in keys:
            if key not in res:
                raise SystemExit(f"{path}: no {key!r}; expected the JSON that `himem eval --out` writes")
        out.append((label, path, res))
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("evals", nargs="+", metavar="LABEL=EVAL.json")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)

    from himem.data.store import atomic_write_text
    from himem.train.seed import numerics_info

    merged: dict[str, dict] = {}
    for label, _, res in read_evals(args.evals, ("task", "success_rate", "ci95", "episodes", "failures", "policy_config")):
        entry = merged.setdefault(label, {"policy": res.get("policy"), "config": res["policy_config"], "tasks": {}})
        entry["tasks"][res["task"]] = {k: res[k] for k in ("success_rate", "ci95", "episodes", "successes", "failures",
                                                           "seeds") if k in res}
    out = {"results": merged, "machine": numerics_info()}
    atomic_write_text(args.out, json.dumps(out, indent=1))
    tasks = list(dict.fromkeys(t for e in merged.values() for t in e["tasks"]))
    print("| variant | " + " | ".join(tasks) + " |\n|---|" + "---:|" * len(tasks))
    for label, e in merged.items():
        cells = [f"{100 * e['tasks'][t]['success_rate']:.0f}%" if t in e["tasks"] else "-" for t in tasks]
        print(f"| {label} | " + " | ".join(cells) + " |")
    print(f"wrote {args.out}")
    return out


if __name__ == "__main__":
    main()
