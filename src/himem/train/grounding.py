"""Stage II (a'): the grounding warmup of the encoder's pixel query on single frames (policy.ground_steps > 0).

Where is the thing the instruction (or the scene) says to grasp? A policy learns this from the few steps whose
action depends on it, among thousands that do not; in the cpu quickstart the answer stays at chance after Stage II
and III (docs/stage3.md). This warmup asks the question directly and cheaply, before LatentPolicy pretraining:

    frames  the first policy.ground_frames steps of every episode before its first gripper event (``himem.data.grounding``)
    target  y = p_{s_0}[position dims]: the end-effector position at that event
    model   the encoder's TextEncoder + PixelQuery on every view and a small head G (``himem.models.grounding``)
    loss    L_ground = || G(...) - y ||^2

Only the pixel query and the text encoder are trained here (no conv: 1000 steps of 128 frames took 84 s on one thread),
and they initialise the LatentPolicy's ``encoder.spatial`` / ``encoder.text``; the head is dropped. The targets come
from the demonstrations' own proprio and gripper commands, no labels. Checkpoints in RUN/stage2/ground (resumable).
It converges reliably with the chromaticity palette (``models.encoder.palette_features``) and 4 queries; with an RGB
palette and 2 it depends on the seed (docs/stage3.md "Where the cpu and quickstart settings come from"). The validation episodes'
frames give ``val/within_3cm``: the fraction of held-out predictions within 3 cm (position units are the store's:
metres in the built-in suite).
"""

from __future__ import annotations

import os
from pathlib import Path

from himem.config import to_dict
from himem.data.grounding import GroundingFrames
from himem.data.store import EpisodeStore
from himem.errors import DataError
from himem.models.grounding import GroundingModel, colour_accuracy, within, within_by_task
from himem.train.checkpoint import load_checkpoint
from himem.train.loop import Trainer
from himem.train.resume import ResumeRules

GROUND_DIR = "ground"  # under RUN/stage2 (or RUN/stage3 where no Stage II runs)


def ground(cfg, run: str | os.PathLike, encoder, store: EpisodeStore, train_eps: list[int], val_eps: list[int],
           resume: bool = False, progress: bool = True, allow_changes: bool = False, out: str | os.PathLike | None = None,
           desc: str = "stage2/ground") -> dict:
    """Train ``encoder.spatial`` and ``encoder.text`` in place (policy.ground_steps steps); prints and returns the metrics.

    Checkpoints go to ``out`` (default RUN/stage2/ground; a Stage III without Stage II passes its own).

    ``resume`` refuses a checkpoint trained on other episodes or another config unless ``allow_changes``
    (the caller passes the split it keeps; ``policy.ground_steps`` may grow, as ``train.steps`` may).
    """
    import dataclasses

    p = cfg.policy
    w_col = p.ground_colour_weight
    model = GroundingModel(encoder, len(cfg.subgoal.position_dims), colour_weight=w_col)
    col = {"colour_of": encoder.spatial, "colour_camera": p.ground_colour_camera} if w_col > 0 else {}
    ds = GroundingFrames(store, train_eps, cfg.data.cameras, cfg.data.image_size, cfg.subgoal, p.ground_frames, **col)
    tcfg = dataclasses.replace(cfg.train2, steps=p.ground_steps, batch_size=min(p.ground_batch, len(ds)), lr=p.ground_lr,
                               warmup_steps=min(cfg.train2.warmup_steps, p.ground_steps // 10), group_by_length=0,
                               save_every=min(cfg.train2.save_every, p.ground_steps))
    out = Path(run) / "stage2" / GROUND_DIR if out is None else Path(out)
    params = encoder.grounding_parameters()
    for prm in params:  # policy.ground_freeze keeps them fixed after the warmup, not in it
        prm.requires_grad_(True)
    try:
        inputs = {"store_fingerprint": store.fingerprint(), "train_episodes": list(train_eps), "val_episodes": list(val_eps)}
        rules = ResumeRules(compare=("data", "policy", "subgoal"), exempt=("policy.ground_steps",))
        trainer = Trainer(model, ds, tcfg, out, {**to_dict(cfg), "_stage2": {"part": "ground", "frames": len(ds)}},
                          seed=cfg.seed, progress=progress, desc=desc, inputs=inputs, resume_rules=rules)
        ck = trainer.fit(resume=resume, allow_changes=allow_changes)
    finally:
        for prm in params:
            prm.requires_grad_(not encoder.grounding_frozen)
    state, _, _ = load_checkpoint(ck)  # the final weights (also when fit found the run already finished)
    model.to("cpu").load_state_dict(state)  # the LatentPolicy's own Trainer moves the encoder to its device
    metrics = {"frames": len(ds), "train/within_3cm": within(model, ds)[0]}
    if w_col > 0:
        metrics["train/colour_acc"] = colour_accuracy(model, ds)
    if val_eps:
        try:
            vds = GroundingFrames(store, val_eps, cfg.data.cameras, cfg.data.image_size, cfg.subgoal, p.ground_frames,
                                  (ds.mean.numpy(), ds.std.numpy()), **col)
            metrics["val/within_3cm"], metrics["val/median"] = within(model, vds)
            for t, f in within_by_task(model, vds).items():  # which task's choice the warmup did not learn
                metrics[f"val/within_3cm/{t}"] = f
            if w_col > 0:
                metrics["val/colour_acc"] = colour_accuracy(model, vds)
        except DataError:
            pass  # no validation episode has an event
    print(f"{desc}: " + ", ".join(f"{k} {v:.3g}" for k, v in metrics.items()), flush=True)
    return metrics
