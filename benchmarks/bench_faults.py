"""Run every fault probe (``benchmarks/faults/*.py``) and print probe / expected / observed / pass.

    python benchmarks/bench_faults.py [--fast] [--only SUBSTRING] [--out benchmarks/results/faults.json]

Each probe runs in its own temporary directory. The JSON keeps every row and the machine's facts; the exit status
is 1 if any probe fails.
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT.parent))  # `benchmarks.faults` as a package, from any working directory


def load_probes():
    from benchmarks.faults import Probe

    probes: list[Probe] = []
    for path in sorted((ROOT / "faults").glob("*.py")):
        if path.name.startswith("_"):
            continue
        mod = importlib.import_module(f"benchmarks.faults.{path.stem}")
        probes.extend(getattr(mod, "PROBES", []))
    return probes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fast", action="store_true", help="skip the probes marked slow")
    ap.add_argument("--only", default="", help="run only probes whose name contains this")
    ap.add_argument("--out", default=str(ROOT / "results" / "faults.json"), help="results JSON ('' = none)")
    args = ap.parse_args(argv)
    rows = []
    probes = [p for p in load_probes() if args.only in p.name and not (args.fast and p.slow)]
    for p in probes:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="himem-fault-") as tmp:
            try:
                ok, observed = p.run(Path(tmp))
            except Exception as e:  # noqa: BLE001 (a probe that raises is a failed row, not a crashed table)
                ok, observed = False, f"raised {type(e).__name__}: {e}"
                traceback.print_exc()
        rows.append({"probe": p.name, "expected": p.expected, "observed": observed, "passed": bool(ok),
                     "seconds": round(time.perf_counter() - t0, 2)})
        print(f"{'PASS' if ok else 'FAIL'}  {p.name}: {observed}", flush=True)
    print("\n| probe | expected | observed | pass |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['probe']} | {r['expected']} | {r['observed']} | {'yes' if r['passed'] else '**no**'} |")
    n_ok = sum(r["passed"] for r in rows)
    print(f"\n{n_ok} / {len(rows)} probes pass")
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp")
        tmp.write_text(json.dumps({"rows": rows, "passed": n_ok, "total": len(rows),
                                   "machine": {"python": platform.python_version(), "platform": platform.platform()}},
                                  indent=2))
        tmp.replace(out)
    return 0 if n_ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
