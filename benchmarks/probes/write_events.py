"""Where does the memory write, against what the episode did? Reads a `himem eval --trace` JSON and puts each
episode's memory writes beside its events (the suite's ``info["events"]``: grasps, releases, presses).

    himem eval --policy CKPT --task press_button --episodes 30 --trace --out press.json
    python benchmarks/probes/write_events.py press.json [--tol 3] [--event press:button] [--capacity 16] [--json OUT]

Per episode: the counted events (``--event``), the writes, the writes within ``--tol`` steps of such an event, the
bank size at the end and the step it first reached ``--capacity`` (memory.max_tokens: from there on, a write merges
tokens). Then, pooled: events with a write near them, writes near an event (the rest are writes the count does not
need), the writes per step between the first and the last counted event, and success by the number of events the
task asked for (``n`` from the failure reason where it names it, else the events of a successful episode).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import defaultdict
from pathlib import Path


def analyse(res: dict, event: str, tol: int, capacity: int) -> dict:
    eps, pooled = [], defaultdict(int)
    by_n = defaultdict(lambda: [0, 0])
    for e in res["per_episode"]:
        tr = e.get("trace")
        if not tr or "events" not in tr:
            raise SystemExit(f"episode {e['seed']} has no events in its trace: re-run `himem eval --trace` with this himem")
        hits = [t for t, x in enumerate(tr["events"]) if event in x.split(",")]
        writes = [t for t, w in enumerate(tr.get("memory_write") or []) if w]
        near = sum(any(abs(t - u) <= tol for u in writes) for t in hits)
        needed = sum(any(abs(t - u) <= tol for t in hits) for u in writes)
        bank = tr.get("bank_size") or [0]
        full = next((t for t, b in enumerate(bank) if b is not None and b >= capacity), None)
        span = (hits[-1] - hits[0] + 1) if hits else 0
        span_writes = sum(hits[0] <= u <= hits[-1] for u in writes) if hits else 0
        m = re.search(r"(?:more than|of) (\d+)", e.get("failure_reason", ""))
        n = int(m[1]) if m else (len(hits) if e["success"] else None)
        if n is not None:
            by_n[n][0] += bool(e["success"])
            by_n[n][1] += 1
        eps.append({"seed": e["seed"], "success": e["success"], "failure": e.get("failure_reason", ""), "n": n,
                    "events": hits, "writes": len(writes), "writes_near_event": needed, "bank_end": bank[-1],
                    "bank_full_at": full})
        for k, v in (("events", len(hits)), ("events_with_write", near), ("writes", len(writes)),
                     ("writes_near_event", needed), ("span_steps", span), ("span_writes", span_writes),
                     ("episodes_bank_full", full is not None)):
            pooled[k] += int(v)
    pooled["episodes"] = len(eps)
    pooled["writes_per_step_in_span"] = round(pooled["span_writes"] / max(pooled["span_steps"], 1), 3)
    return {"episodes": eps, "pooled": dict(pooled),
            "success_by_n": {str(n): {"success": s, "episodes": k} for n, (s, k) in sorted(by_n.items())}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result", type=Path)
    ap.add_argument("--event", default="press:button")
    ap.add_argument("--tol", type=int, default=3)
    ap.add_argument("--capacity", type=int, default=16)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    r = analyse(json.loads(a.result.read_text()), a.event, a.tol, a.capacity)
    print("| seed | success | n | events at | writes | near an event | bank at end | bank full at |")
    print("|---|---|---:|---|---:|---:|---:|---:|")
    for e in r["episodes"]:
        print(f"| {e['seed']} | {'yes' if e['success'] else e['failure'] or 'timed out'} | {e['n'] if e['n'] is not None else '?'} "
              f"| {e['events']} | {e['writes']} | {e['writes_near_event']} | {e['bank_end']} | {e['bank_full_at'] if e['bank_full_at'] is not None else ''} |")
    p = r["pooled"]
    print(f"\n{p['events']} '{a.event}' events, {p['events_with_write']} with a write within {a.tol} steps; {p['writes']} writes, "
          f"{p['writes_near_event']} of them near such an event; {p['writes_per_step_in_span']} writes a step from the first "
          f"event to the last; the bank reached {a.capacity} tokens in {p['episodes_bank_full']} of {p['episodes']} episodes")
    print("success by n: " + ", ".join(f"n={n}: {v['success']}/{v['episodes']}" for n, v in r["success_by_n"].items()))
    if a.json:
        a.json.write_text(json.dumps({**r, "config": {"result": str(a.result), "event": a.event, "tol": a.tol,
                                                       "capacity": a.capacity}}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
