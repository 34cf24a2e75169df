"""Check the served LeRobot policy against the same policy in-process, and time its steps.

Runs in the LeRobot peer environment: ``.venv-lerobot/bin/python envs/lerobot/check_serving.py --policy-dir DIR``.
It serves DIR with ``serve_policy.py``'s adapter on a free loopback port (``PolicyServer`` in a thread) and drives it
with himem's own client (``himem.serve.client.PolicyClient``, the one ``himem eval --policy ws://`` uses) over
``2 * n_action_steps + 3`` steps of seeded random observations:

- **served = in-process**: every action the client gets equals, bit for bit, what a session of the same adapter
  returns in-process for the same observations after ``reset(seed=0)``;
- **reset empties LeRobot's queues**: a second episode after ``reset(seed=0)`` replays the first exactly (the run
  stops mid-chunk, so a queue that survived the reset would hand out the old chunk's actions);
- **sessions are separate** (deterministic policies: ACT): two connections stepped in turn, on different
  observations, each get their own in-process actions. Diffusion Policy and LingBot-VA sample from torch's global
  generator, which the sessions share, so this part is skipped for them;
- **latency**: the server's ``infer_ms`` on the steps that run the model (LeRobot's queue is empty) and on those
  served from the queue, and the client's round trip.

Prints a report (``--json PATH`` writes it) and exits 1 on any mismatch.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from serve_policy import LoadedPolicy


def observations(loaded: LoadedPolicy, n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        images = {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c, (_, h, w) in loaded.image_shapes.items()}
        out.append({"images": images, "proprio": rng.normal(size=loaded.proprio_dim).astype(np.float32),
                    "instruction": "pick up the block"})
    return out


def queue_empty(policy) -> bool:
    """Whether the next select_action runs the model: ACT's and LingBot-VA's ``_action_queue`` or Diffusion Policy's
    action queue is empty (LingBot-VA's first chunk is shorter than the others, so a fixed period would misfile it)."""
    q = getattr(policy, "_action_queue", None)
    if q is None and isinstance(getattr(policy, "_queues", None), dict):
        q = policy._queues.get("action")
    return q is None or len(q) == 0


def in_process(loaded: LoadedPolicy, obs: list[dict], seed: int = 0) -> tuple[list[np.ndarray], list[bool]]:
    """The actions of one in-process session after ``reset(seed)``, and which steps ran the model."""
    s = loaded.session()
    s.reset(seed=seed)
    actions, model_steps = [], []
    for o in obs:
        model_steps.append(queue_empty(s.policy))
        actions.append(s.select_action(o))
    return actions, model_steps


def ms(xs: list[float]) -> dict:
    return {"n": len(xs), "mean": round(statistics.fmean(xs), 2), "p50": round(statistics.median(xs), 2)} if xs else {"n": 0}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy-dir", required=True, type=Path)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)

    import torch

    from himem.serve.client import PolicyClient
    from himem.serve.server import PolicyServer, public_metadata

    torch.set_num_threads(1)
    loaded = LoadedPolicy(a.policy_dir, a.device)
    meta = loaded.metadata()
    n_act = int(getattr(loaded.cfg, "n_action_steps", 1) or 1)
    n = 2 * n_act + 3
    obs_a, obs_b = observations(loaded, n, 1), observations(loaded, n, 2)
    (ref_a, model_steps), (ref_b, _) = in_process(loaded, obs_a), in_process(loaded, obs_b)
    deterministic = loaded.cfg.type not in ("diffusion", "lingbot_va")
    problems: list[str] = []
    report: dict = {"policy_type": loaded.cfg.type, "n_action_steps": n_act, "steps": n}

    def compare(name: str, got: list[np.ndarray], ref: list[np.ndarray]) -> None:
        bad = [t for t, (g, r) in enumerate(zip(got, ref, strict=True)) if not np.array_equal(g, r)]
        report[name] = "equal" if not bad else f"differs at steps {bad}"
        if bad:
            problems.append(f"{name}: served actions differ from in-process at steps {bad}")

    with PolicyServer(loaded.session, metadata=public_metadata(meta), port=0) as srv:
        with PolicyClient("127.0.0.1", srv.port) as c:
            m = c.metadata
            for k, v in (("chunk", 1), ("image_size", meta["image_size"]), ("cameras", loaded.cameras),
                         ("action_dim", loaded.action_dim), ("policy_type", loaded.cfg.type)):
                if m.get(k) != v:
                    problems.append(f"metadata {k!r}: {m.get(k)!r}, expected {v!r}")
            model_ms, queue_ms, rtt = [], [], []
            got = []
            c.reset(seed=0)
            for t, o in enumerate(obs_a):
                got.append(c.select_action(o))
                (model_ms if model_steps[t] else queue_ms).append(c.last_timing["infer_ms"])
                rtt.append(c.last_timing["roundtrip_ms"])
            compare("served_vs_in_process", got, ref_a)
            c.reset(seed=0)
            compare("after_reset", [c.select_action(o) for o in obs_a], ref_a)
        if deterministic:
            with PolicyClient("127.0.0.1", srv.port) as c1, PolicyClient("127.0.0.1", srv.port) as c2:
                c1.reset(seed=0)
                c2.reset(seed=0)
                g1, g2 = [], []
                for o1, o2 in zip(obs_a, obs_b, strict=True):
                    g1.append(c1.select_action(o1))
                    g2.append(c2.select_action(o2))
                compare("session_1_of_2", g1, ref_a)
                compare("session_2_of_2", g2, ref_b)
        else:
            report["sessions"] = f"skipped: {loaded.cfg.type} samples from torch's global generator, shared by the sessions"
    report["latency_ms"] = {"model_step_infer": ms(model_ms), "queue_step_infer": ms(queue_ms), "roundtrip": ms(rtt)}
    report["problems"] = problems
    report["ok"] = not problems
    lat = report["latency_ms"]
    print(f"served LeRobot {loaded.cfg.type} ({meta['config']['params'] / 1e6:.2f}M params, n_action_steps {n_act}), {n} steps: "
          f"served = in-process: {report['served_vs_in_process']}; after reset: {report['after_reset']}; "
          f"sessions: {report.get('sessions', (report.get('session_1_of_2'), report.get('session_2_of_2')))}")
    print(f"  server infer_ms: model steps {lat['model_step_infer']}, queue steps {lat['queue_step_infer']}; "
          f"client round trip {lat['roundtrip']}")
    for msg in problems:
        print(f"  PROBLEM: {msg}")
    print("OK" if not problems else f"FAILED: {len(problems)} problem(s)")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())
