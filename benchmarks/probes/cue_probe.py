"""Does the trained policy know the cue where it needs it? Rolls the scripted expert out on press_button (or another
cued task) while the policy runs beside it on the same observations (its memory writes with its own gates; its actions
are not executed), and fits linear probes for the cue value on what the policy holds:

- ``x at step 0``: the encoder state while the cue is in view (can the encoder see it?);
- ``x~ after event``: the memory-adapted state one step after the expert's first ``--event`` (press_button: the first
  press, where the expert chooses between pressing again and the white button);
- ``c^m after event``: the retrieved memory context at that step;
- ``bank after event``: the mean of the bank's tokens after that step (is the cue in what was written, whatever the read
  attends to?);
- ``cue-time tokens after event``: the mean of the raw tokens in that bank that were written while the cue was in view
  (the env's observation phase, its first ``obs_steps`` steps), zeros in an episode that has none; the JSON counts
  those episodes;
- ``pixels at step 0``: the raw frames (is the cue in the pixels at this frame size?);
- ``conv stage k at step 0`` (k = 1 .. the encoder's stages) and ``conv features at step 0`` (each view's ConvEncoder
  output, before the fusion into x): where inside the encoder the cue is lost, between the pixels and x. The first
  ``finetune.freeze_conv_stages`` stages are Stage II's, frozen in Stage III.

    python benchmarks/probes/cue_probe.py RUN/stage3 --task press_button --episodes 80 [--json OUT]

Probes: multinomial logistic regression (L2, full batch L-BFGS) on standardised features, trained on the first 75% of
the episodes and scored on the rest; the cue cycles over episodes, so chance is 1 / n_cues. Seeds start at 2_000_000,
disjoint from collection and from `himem eval`'s.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def probe_accuracy(feats, labels, n_classes: int, train_frac: float = 0.75, l2: float = 1e-2) -> float:
    """Held-out accuracy of a linear softmax classifier: features (N, F), labels (N,) long."""
    import torch

    n_train = round(train_frac * len(labels))
    xtr, xte, ytr, yte = feats[:n_train], feats[n_train:], labels[:n_train], labels[n_train:]
    mu, sd = xtr.mean(0), xtr.std(0).clamp(min=1e-6)
    xtr, xte = (xtr - mu) / sd, (xte - mu) / sd
    lin = torch.nn.Linear(feats.shape[1], n_classes)
    opt = torch.optim.LBFGS(lin.parameters(), max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(lin(xtr), ytr) + l2 * lin.weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return float((lin(xte).argmax(-1) == yte).float().mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", help="a Stage III checkpoint or run directory")
    ap.add_argument("--task", default="press_button")
    ap.add_argument("--event", default="press:button", help="the info['events'] entry after which x~ is probed")
    ap.add_argument("--episodes", type=int, default=80)
    ap.add_argument("--seed-start", type=int, default=2_000_000)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (more than the free cores makes it crawl)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    import numpy as np
    import torch
    from tqdm import tqdm

    from himem import constants as C
    from himem.config import to_dict
    from himem.data.store import atomic_write_text
    from himem.envs import make_env
    from himem.envs.experts import make_expert
    from himem.envs.memsuite.tasks import _TASKS
    from himem.policies.himem_policy import HiMemPolicy
    from himem.train.seed import numerics_info

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    n_cues = getattr(_TASKS.get(args.task), "n_cues", 0)
    if n_cues < 2:
        raise SystemExit(f"--task {args.task!r}: expected a suite task with 2 or more cues")
    policy = HiMemPolicy.from_pretrained(args.policy)
    if policy.model.memory is None:
        raise SystemExit(f"{args.policy}: a policy without memory (memory.enabled=false) has no x~ or c^m to probe")
    env = make_env(args.task, image_size=policy.image_size)
    vision = policy.model.encoder.vision
    stages = [f"conv stage {k} at step 0" for k in range(1, len(vision.stages) + 1)]
    rows = {"pixels at step 0": [], **{k: [] for k in stages}, "conv features at step 0": [], "x at step 0": [],
            "x~ after event": [], "c^m after event": [], "bank after event": [], "cue-time tokens after event": []}
    if not _TASKS[args.task].cue_at_start:
        raise SystemExit(f"--task {args.task!r}: its cue is not shown from the start; this probe reads the first steps")
    cue_steps = int(env.unwrapped.obs_steps)  # the cue is in view for the observation phase
    no_cue_token = 0
    labels, missing = [], 0
    for i in tqdm(range(args.episodes), desc=f"cue probe {args.task}", unit="ep"):
        seed, cue = args.seed_start + i, i % n_cues
        obs, _ = env.reset(seed=seed, options={"cue": cue})
        expert = make_expert(env)
        expert.reset(seed)
        policy.reset(seed)
        first, after, fired = None, None, False
        for t in range(env.unwrapped.max_steps):
            batch = policy._obs_to_batch(obs)
            with torch.no_grad():
                out = policy.model.step(batch, policy.state)
            if t == 0:
                frames = batch[C.OBS_IMAGES].flatten(0, 2)  # (V, 3, S, S), as the encoder gets them
                with torch.no_grad():
                    inside = [vision.stem(frames, k).flatten() for k in range(1, len(vision.stages) + 1)]
                    conv = vision(frames).flatten()  # (V * D) each view's features before the fusion
                first = (out.x[0, 0].clone(), np.concatenate([np.asarray(obs["images"][k], np.float32).ravel()
                                                             for k in sorted(obs["images"])]), inside, conv)
            if fired:  # the first policy step after the event
                st = policy.state  # the bank after that step (its own write included)
                valid = st.valid_mask()[0]
                bank = st.tokens[0][valid].mean(0) if bool(valid.any()) else torch.zeros(st.tokens.shape[-1])
                at_cue = st.raw_mask()[0] & (st.slot_steps[0] >= 0) & (st.slot_steps[0] < cue_steps)  # (N,)
                cue_tok = st.tokens[0][at_cue].mean(0) if bool(at_cue.any()) else torch.zeros(st.tokens.shape[-1])
                after = (out.x_tilde[0, 0].clone(), out.c_m[0, 0].clone(), bank.clone(), cue_tok.clone(), bool(at_cue.any()))
            obs, _, term, trunc, info = env.step(expert.select_action(obs))
            fired = args.event in info.get("events", [])
            if after is not None or term or trunc:
                break
        if after is None:
            missing += 1
            continue
        rows["x at step 0"].append(first[0])
        rows["pixels at step 0"].append(torch.as_tensor(first[1]))
        for k, f in zip(stages, first[2]):
            rows[k].append(f)
        rows["conv features at step 0"].append(first[3])
        rows["x~ after event"].append(after[0])
        rows["c^m after event"].append(after[1])
        rows["bank after event"].append(after[2])
        rows["cue-time tokens after event"].append(after[3])
        no_cue_token += not after[4]
        labels.append(cue)
    env.close()
    y = torch.tensor(labels)
    result = {"policy": str(args.policy), "task": args.task, "event": args.event, "episodes": len(labels),
              "episodes_without_event": missing, "cue_steps": cue_steps, "episodes_without_cue_time_token": no_cue_token,
              "n_cues": n_cues, "chance": 1.0 / n_cues,
              "accuracy": {k: probe_accuracy(torch.stack(v).float(), y, n_cues) for k, v in rows.items()},
              "policy_config": to_dict(policy.cfg), "machine": numerics_info()}
    print(f"| what is probed ({len(labels)} episodes, held-out 25%) | cue accuracy |\n|---|---:|")
    for k, v in result["accuracy"].items():
        print(f"| {k} | {100 * v:.0f}% |")
    print(f"| chance | {100 / n_cues:.0f}% |")
    print(f"{no_cue_token} of {len(labels)} episodes hold no raw token written in the first {cue_steps} steps after the event")
    if args.json:
        atomic_write_text(args.json, json.dumps(result, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
