"""Stage II (a'): grounding warmup of the encoder's pixel query on single frames (policy.ground_steps > 0).

Where is the thing the instruction (or the scene) says to grasp? A policy learns this from the few steps whose
action depends on it, among thousands that do not; in the cpu quickstart the answer stays at chance after Stage II
and III (docs/stage3.md). This warmup asks the question directly and cheaply, before LatentPolicy pretraining:

    frames  the first policy.ground_frames steps of every episode (0: every step) that lie before its first gripper
            event (models/subgoal.py: gripper_events): the scene as it starts, before the arm gives the answer away
    target  y = p_{s_0}[position dims]: the end-effector position at that event (minus the training targets' mean,
            over one scale for every dim: their largest std)
    model   the encoder's TextEncoder + PixelQuery (policy.spatial_source=pixels or both) on every view of the frame, and a
            small head G: ((V + 1) * D) -> P on the views' tokens and the instruction embedding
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

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from himem import constants as C
from himem.data.store import EpisodeStore
from himem.errors import ConfigError, DataError

GROUND_DIR = "ground"  # under RUN/stage2


def first_event_frames(store: EpisodeStore, episodes: list[int], mcfg) -> list[tuple[int, int, np.ndarray]]:
    """[(episode, number of frames before its first gripper event, the position there)] for the episodes that have one."""
    from himem.models.subgoal import gripper_events

    out = []
    for i in episodes:
        e = store.read_episode(i, cameras=[])
        grip = torch.as_tensor(np.asarray(e.action)[:, mcfg.gripper_dims], dtype=torch.float32)[None]  # (1, T, G)
        ev = gripper_events(grip, torch.ones(grip.shape[:2], dtype=torch.bool))[0].nonzero()
        if len(ev):
            s0 = int(ev[0, 0])
            out.append((i, s0, np.asarray(e.proprio)[s0, mcfg.position_dims].astype(np.float32)))
    return out


class GroundingFrames(Dataset):
    """One item per frame before a first gripper event: images (V, 3, S, S), instruction, target (P,) normalized."""

    def __init__(self, store: EpisodeStore, episodes: list[int], cameras, image_size: int, mcfg, frames: int = 0,
                 target_stats: tuple[np.ndarray, np.ndarray] | None = None, colour_of=None, colour_camera: str = "wrist"):
        """``colour_of`` (a palette PixelQuery, optional) adds ``colour``: per item, the most common palette entry in the
        centre (S/4 x S/4) of ``colour_camera``'s frame at the episode's first gripper event (what is being grasped)."""
        from himem.data.transforms import frames_to_tensor

        spans = first_event_frames(store, episodes, mcfg)
        if not spans:
            raise DataError("grounding warmup: no episode has a gripper event (memory.gripper_dims); set policy.ground_steps=0")
        if colour_of is not None and colour_camera not in store.cameras:
            raise DataError(f"policy.ground_colour_camera: the store has no camera {colour_camera!r} (it has "
                            f"{', '.join(store.cameras)}); name the camera that sees the grasped object, or set ground_colour_weight=0")
        imgs, instr, tgt, col, tasks = [], [], [], [], []
        for i, s0, pos in spans:
            if colour_of is not None:  # the grasped object's colour, seen at the grasp
                g = store.read_window(i, s0, s0 + 1, cameras=[colour_camera])
                f = frames_to_tensor(np.asarray(g.images[colour_camera]), image_size)[0]  # (3, S, S)
                a, b = image_size * 3 // 8, image_size * 5 // 8
                near = colour_of.nearest(f[:, a:b, a:b].reshape(1, 3, -1))[0]  # (S/4 * S/4,)
                entry = int(torch.bincount(near, minlength=colour_of.palette_size).argmax())
            s0 = min(s0, frames) if frames > 0 else s0
            e = store.read_window(i, 0, s0, cameras=cameras)  # only the frames used (first_event_frames read no images)
            v = torch.stack([frames_to_tensor(np.asarray(e.images[c]), image_size) for c in cameras], 1)  # (s0, V, 3, S, S)
            imgs.append((v * 255).round().to(torch.uint8))
            instr += [e.instruction] * s0
            tasks += [e.task] * s0
            tgt.append(np.repeat(pos[None], s0, 0))
            if colour_of is not None:
                col += [entry] * s0
        self.images = torch.cat(imgs)  # (N, V, 3, S, S) uint8
        self.instructions = instr
        self.tasks = tasks  # (N,) task name of each item's episode ("" where the store has none)
        self.colour = torch.tensor(col, dtype=torch.long) if colour_of is not None else None  # (N,) palette entries
        y = torch.from_numpy(np.concatenate(tgt))  # (N, P)
        if target_stats is None:
            # one scale for every dim (the largest std), so the loss is a squared distance: a per-dim std would blow up
            # a nearly constant dim (the grasp height) into noise that outweighs x and y
            target_stats = (y.mean(0).numpy(), np.full(y.shape[1], float(y.std(0).max()) + 1e-6, dtype=np.float32))
        self.mean, self.std = (torch.as_tensor(s, dtype=torch.float32) for s in target_stats)
        self.target = (y - self.mean) / self.std
        self.raw = y

    def __len__(self) -> int:
        return len(self.target)

    def __getitem__(self, k: int) -> dict:
        item = {C.OBS_IMAGES: self.images[k].float() / 255.0, C.OBS_INSTRUCTION: self.instructions[k], "target": self.target[k]}
        if self.colour is not None:
            item["colour"] = self.colour[k]
        return item


class GroundingModel(nn.Module):
    """The encoder's text encoder + pixel query on every view, then an MLP head on the views' tokens and the instruction."""

    def __init__(self, encoder, position_dim: int, colour_weight: float = 0.0):
        super().__init__()
        from himem.models.encoder import PixelQuery

        if not isinstance(encoder.spatial, PixelQuery):
            raise ConfigError("policy.ground_steps > 0 trains the pixel query: set policy.spatial_source=pixels (or both) and "
                              "policy.spatial_queries >= 1 (or policy.ground_steps=0)")
        self.text, self.spatial, self.cameras = encoder.text, encoder.spatial, encoder.cameras
        d = encoder.dim
        self.head = nn.Sequential(nn.Linear((self.cameras + 1) * d, d), nn.SiLU(), nn.Linear(d, position_dim))
        self.colour_weight = float(colour_weight)
        if self.colour_weight > 0 and not self.spatial.palette_size:
            raise ConfigError("policy.ground_colour_weight > 0 trains pixel query 0's palette distribution: set policy.spatial_palette >= 1")

    def predict(self, images: Tensor, instructions: list[str], return_colour: bool = False):
        """images (B, V, 3, S, S), instructions len B -> (B, P) normalized positions [, (B, V, K) query 0's colour]."""
        B, V = images.shape[:2]
        lang = self.text(list(instructions))  # (B, D)
        cond = lang[:, None].expand(B, V, lang.shape[-1]).reshape(B * V, -1)  # (B*V, D), view index fastest
        out = self.spatial(images.flatten(0, 1), cond, return_colour=return_colour)
        tok, colour = out if return_colour else (out, None)
        pred = self.head(torch.cat([tok.reshape(B, -1), lang], -1))  # the instruction too: what to do with what the query found
        return (pred, colour.reshape(B, V, -1)) if return_colour else pred

    def forward(self, batch: dict) -> tuple[Tensor, dict]:
        use_colour = self.colour_weight > 0 and "colour" in batch
        out = self.predict(batch[C.OBS_IMAGES], list(batch[C.OBS_INSTRUCTION]), return_colour=use_colour)
        pred, colour = out if use_colour else (out, None)
        loss = (pred - batch["target"]).pow(2).mean()
        metrics = {"loss_position": float(loss.detach())}
        if use_colour:  # -log of the share of query 0's attention on the grasped object's palette colour, every view
            c = batch["colour"].to(colour.device)[:, None, None].expand(*colour.shape[:2], 1)  # (B, V, 1)
            lc = -colour.gather(2, c).clamp_min(1e-6).log().mean()
            loss = loss + self.colour_weight * lc
            metrics["loss_colour"] = float(lc.detach())
            metrics["colour_acc"] = float((colour.argmax(-1) == c[..., 0]).float().mean())
        metrics["loss"] = float(loss.detach())
        return loss, metrics


@torch.no_grad()
def within(model: GroundingModel, ds: GroundingFrames, radius: float = 0.03, batch: int = 256) -> tuple[float, float]:
    """(fraction of predictions within ``radius`` of the target in the first two position dims, median distance)."""
    d = distances(model, ds, batch)
    return float((d < radius).float().mean()), float(d.median())


def within_by_task(model: GroundingModel, ds: GroundingFrames, radius: float = 0.03, batch: int = 256) -> dict[str, float]:
    """{task: fraction of its items' predictions within ``radius``} over the tasks of ``ds`` (items without a task left out)."""
    close = (distances(model, ds, batch) < radius).float()
    names = sorted({t for t in ds.tasks if t})
    return {t: float(close[torch.tensor([x == t for x in ds.tasks])].mean()) for t in names}


@torch.no_grad()
def distances(model: GroundingModel, ds: GroundingFrames, batch: int = 256) -> Tensor:
    """(N,) xy distance of every item's prediction from its target, in the store's position units."""
    model.eval()
    d = []
    for s in range(0, len(ds), batch):
        idx = range(s, min(len(ds), s + batch))
        p = model.predict(ds.images[idx.start:idx.stop].float() / 255.0, [ds.instructions[i] for i in idx])
        p = p * ds.std + ds.mean
        d.append((p[:, :2] - ds.raw[idx.start:idx.stop, :2]).norm(dim=-1))
    model.train()
    return torch.cat(d)


@torch.no_grad()
def colour_accuracy(model: GroundingModel, ds: GroundingFrames, batch: int = 256) -> float:
    """Fraction of (item, view) pairs whose query-0 palette distribution peaks at the grasped object's colour."""
    model.eval()
    hits = []
    for s in range(0, len(ds), batch):
        idx = range(s, min(len(ds), s + batch))
        _, colour = model.predict(ds.images[idx.start:idx.stop].float() / 255.0, [ds.instructions[i] for i in idx], True)
        hits.append((colour.argmax(-1) == ds.colour[idx.start:idx.stop, None]).float().flatten())
    model.train()
    return float(torch.cat(hits).mean())


def ground(cfg, run: str | os.PathLike, encoder, store: EpisodeStore, train_eps: list[int], val_eps: list[int],
           resume: bool = False, progress: bool = True, allow_changes: bool = False) -> dict:
    """Train ``encoder.spatial`` and ``encoder.text`` in place (policy.ground_steps steps); returns the metrics.

    ``resume`` refuses a checkpoint trained on other episodes or another config unless ``allow_changes``
    (the caller passes the split it keeps; ``policy.ground_steps`` may grow, as ``train.steps`` may).
    """
    import dataclasses

    from himem.config import to_dict
    from himem.train.checkpoint import load_checkpoint
    from himem.train.loop import Trainer
    from himem.train.resume import ResumeRules

    p = cfg.policy
    w_col = p.ground_colour_weight
    model = GroundingModel(encoder, len(cfg.memory.position_dims), colour_weight=w_col)
    col = {"colour_of": encoder.spatial, "colour_camera": p.ground_colour_camera} if w_col > 0 else {}
    ds = GroundingFrames(store, train_eps, cfg.data.cameras, cfg.data.image_size, cfg.memory, p.ground_frames, **col)
    tcfg = dataclasses.replace(cfg.train2, steps=p.ground_steps, batch_size=min(p.ground_batch, len(ds)), lr=p.ground_lr,
                               warmup_steps=min(cfg.train2.warmup_steps, p.ground_steps // 10), group_by_length=0,
                               save_every=min(cfg.train2.save_every, p.ground_steps))
    out = Path(run) / "stage2" / GROUND_DIR
    params = encoder.grounding_parameters()
    for prm in params:  # policy.ground_freeze keeps them fixed after the warmup, not in it
        prm.requires_grad_(True)
    try:
        inputs = {"store_fingerprint": store.fingerprint(), "train_episodes": list(train_eps), "val_episodes": list(val_eps)}
        rules = ResumeRules(compare=("data", "policy", "memory"), exempt=("policy.ground_steps",))
        trainer = Trainer(model, ds, tcfg, out, {**to_dict(cfg), "_stage2": {"part": "ground", "frames": len(ds)}},
                          seed=cfg.seed, progress=progress, desc="stage2/ground", inputs=inputs, resume_rules=rules)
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
            vds = GroundingFrames(store, val_eps, cfg.data.cameras, cfg.data.image_size, cfg.memory, p.ground_frames,
                                  (ds.mean.numpy(), ds.std.numpy()), **col)
            metrics["val/within_3cm"], metrics["val/median"] = within(model, vds)
            for t, f in within_by_task(model, vds).items():  # which task's choice the warmup did not learn
                metrics[f"val/within_3cm/{t}"] = f
            if w_col > 0:
                metrics["val/colour_acc"] = colour_accuracy(model, vds)
        except DataError:
            pass  # no validation episode has an event
    return metrics
