"""Stage I: train the latent-action tokenizer, then extract Z^l = (z^l_1 ... z^l_{T-1}) per episode.

Run layout (one experiment root RUN)::

    RUN/flow/                   flow cache (``himem flow``), checked fresh before training/extraction
    RUN/stage1/checkpoints/     tokenizer checkpoints (+ the flow_decoder artifact Stage II loads frozen)
    RUN/stage1/val_metrics.json held-out flow L1 (vs zero / mean flow) and linear-probe R^2
    RUN/latents/000000.safetensors   z (T-1, D_l) posterior means, float32
    RUN/latents/manifest.json   tokenizer checkpoint + hash, store fingerprint, latent_dim, episodes
                                (written and read through ``himem.artifacts.latents``)

Train/val: ``data.val_fraction`` of the episodes (a seeded choice) are held out of training and
used for the validation metrics; extraction covers every episode. A resumed run keeps the split and the
normalisation stats its checkpoint recorded (``himem.train.resume``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from himem import constants as C
from himem.artifacts.common import file_hash, require_store, split_episodes
from himem.artifacts.flow import check_flow, flow_refresh_command
from himem.artifacts.latents import LatentWriter
from himem.config import HiMemConfig, to_dict
from himem.config.base import from_dict
from himem.config.data import DataConfig
from himem.config.flow import FlowConfig
from himem.data.normalize import load_or_compute_stats
from himem.data.sampler import WindowDataset
from himem.data.store import EpisodeStore, atomic_write_text
from himem.errors import DataError
from himem.flow.cache import FlowSource, check_cache
from himem.models.tokenizer import FLOW_DECODER_ARTIFACT, LatentActionTokenizer, load_tokenizer, pool_flow
from himem.train.loop import Trainer
from himem.train.resume import ResumeRules, run_data
from himem.train.seed import seed_everything


# ---- helpers ---------------------------------------------------------------------------------
def _dataset(store, cameras, image_size, stats, episodes, flow_src, in_memory=True):
    ds = WindowDataset(store, cameras, length=2, image_size=image_size, stats=stats, episodes=episodes,
                       sources={C.FLOW: flow_src}, in_memory=in_memory)
    # Stage I works on transitions: drop the window starting at the last step (it has no o_{t+1}).
    # The model masks such items anyway; dropping them keeps every batch slot useful.
    ds.index = [(i, s) for i, s in ds.index if s < ds.lengths[i] - 1]
    return ds


def _from_checkpoint(cfg: HiMemConfig, run: Path, store, flow_in_memory: bool | None = None):
    """What the newest Stage I checkpoint was trained on: (tokenizer, its config dict, checkpoint dir, its DataConfig,
    the run's FlowSource checked fresh against its flow config, its normalisation stats). ``flow_in_memory``: None
    holds the flow in RAM as the checkpoint's ``data.in_memory`` says."""
    model, cfg_dict, ckpt = load_tokenizer(run / "stage1")
    tdata = from_dict(DataConfig, cfg_dict["data"], "data")
    check_cache(run / "flow", store, from_dict(FlowConfig, cfg_dict["flow"], "flow"), flow_refresh_command(cfg, run))
    flow_src = FlowSource(run / "flow", cameras=tdata.cameras,
                          in_memory=tdata.in_memory if flow_in_memory is None else flow_in_memory)
    stats = json.loads((ckpt / "norm_stats.json").read_text())
    return model, cfg_dict, ckpt, tdata, flow_src, stats


def _batches(ds, batch_size: int):
    from torch.utils.data import DataLoader

    return DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=0)


# ---- training --------------------------------------------------------------------------------
def build_model(cfg: HiMemConfig, store: EpisodeStore, flow_size: int) -> tuple[LatentActionTokenizer, dict]:
    kw = {"views": len(cfg.data.cameras), "proprio_dim": store.proprio_dim, "action_dim": store.action_dim,
          "image_size": cfg.data.image_size, "flow_size": flow_size}
    return LatentActionTokenizer(cfg.tokenizer, **kw), kw


# what a resume of Stage I must find unchanged (himem.train.resume)
RESUME_RULES = ResumeRules(compare=("data", "flow", "tokenizer"), train_key="train1")


def train(cfg: HiMemConfig, run: str | os.PathLike, resume: bool = False, progress: bool = True, stop_at: int | None = None,
          allow_changes: bool = False, evaluate_after: bool = True) -> Path:
    """Train the tokenizer into RUN/stage1; returns the final checkpoint directory.

    ``resume`` refuses a checkpoint whose config or data differ from this run's unless ``allow_changes``; a
    resumed run keeps the checkpoint's normalisation stats and train/val split. ``evaluate_after``: write
    RUN/stage1/val_metrics.json once training has finished (False: leave it to ``write_val_metrics``, which the
    quickstart runs on a core that would otherwise idle).
    """
    run = Path(run)
    store = require_store(cfg)
    flow_src = check_flow(cfg, run, store)  # refuses a stale or missing cache
    seed_everything(cfg.seed)
    data = run_data(run / "stage1", store, split_episodes(store.episode_indices(), cfg.data.val_fraction, cfg.seed),
                    lambda: load_or_compute_stats(store), resume=resume, config=to_dict(cfg), train=cfg.train1,
                    rules=RESUME_RULES, seed=cfg.seed, allow_changes=allow_changes, desc="stage1")
    train_eps, val_eps, stats, inputs, point = data.train_episodes, data.val_episodes, data.stats, data.inputs, data.point
    ds = _dataset(store, cfg.data.cameras, cfg.data.image_size, stats, train_eps, flow_src, cfg.data.in_memory)
    model, kw = build_model(cfg, store, flow_src.size)
    full = to_dict(cfg)
    full["_stage1"] = kw
    full["_stage1_inputs"] = {"store_fingerprint": store.fingerprint(), "flow_key": flow_src.manifest["key"],
                              "train_episodes": train_eps, "val_episodes": val_eps}
    trainer = Trainer(model, ds, cfg.train1, run / "stage1", full, norm_stats=stats, seed=cfg.seed,
                      extra_artifacts=lambda: {FLOW_DECODER_ARTIFACT: model.flow_decoder.state_dict()},
                      progress=progress, desc="stage1", inputs=inputs, resume_rules=RESUME_RULES)
    ckpt = trainer.fit(resume=point or False, stop_at=stop_at)
    if evaluate_after and val_eps and (stop_at is None or trainer.step >= cfg.train1.steps):
        val = _dataset(store, cfg.data.cameras, cfg.data.image_size, stats, val_eps, flow_src, cfg.data.in_memory)
        metrics = evaluate(trainer.module.to("cpu").eval(), ds, val)
        atomic_write_text(run / "stage1" / "val_metrics.json", json.dumps(metrics, indent=2))
    return ckpt


def write_val_metrics(cfg: HiMemConfig, run: str | os.PathLike) -> Path | None:
    """RUN/stage1/val_metrics.json from the newest Stage I checkpoint, as ``train`` writes it at the end: the same
    episodes (the checkpoint's train/val split), normalisation stats and flow cache. None when nothing is held out."""
    run = Path(run)
    store = require_store(cfg)
    model, cfg_dict, _, tdata, flow_src, stats = _from_checkpoint(cfg, run, store)
    inputs = cfg_dict["_stage1_inputs"]
    if not inputs["val_episodes"]:
        return None
    sets = [_dataset(store, tdata.cameras, tdata.image_size, stats, inputs[k], flow_src, tdata.in_memory)
            for k in ("train_episodes", "val_episodes")]
    out = run / "stage1" / "val_metrics.json"
    atomic_write_text(out, json.dumps(evaluate(model, *sets), indent=2))
    return out


# ---- evaluation ------------------------------------------------------------------------------
@torch.no_grad()
def collect(model: LatentActionTokenizer, ds, batch_size: int = 64) -> dict[str, np.ndarray]:
    """Posterior means, decoded flow, pooled target flow, actions and masks over every valid transition."""
    model.eval()
    d = model.cfg.decode_size
    out = {k: [] for k in ("mu", "flow_hat", "flow", "action", "labelled")}
    for batch in _batches(ds, batch_size):
        mu, valid = model.encode(batch)
        if not valid.any():
            continue
        it = batch[C.OBS_IMAGES][:, 0]
        out["mu"].append(mu[valid])
        out["flow_hat"].append(model.flow_decoder(mu, it)[valid])
        out["flow"].append(pool_flow(batch[C.FLOW][:, 0], d)[valid])
        out["action"].append(batch[C.ACTIONS][:, 0][valid])
        out["labelled"].append(batch[C.ACTIONS_MASK][:, 0][valid])
    return {k: torch.cat(v).numpy() for k, v in out.items()}


def linear_probe_r2(z_tr: np.ndarray, y_tr: np.ndarray, z_te: np.ndarray, y_te: np.ndarray, ridge: float = 1e-3) -> float:
    """R^2 (1 - SS_res / SS_tot, pooled over action dims) of a ridge-regularized linear map z -> a."""
    X = np.concatenate([z_tr, np.ones((len(z_tr), 1))], 1)
    W = np.linalg.solve(X.T @ X + ridge * np.eye(X.shape[1]), X.T @ y_tr)
    pred = np.concatenate([z_te, np.ones((len(z_te), 1))], 1) @ W
    ss_res = ((pred - y_te) ** 2).sum()
    ss_tot = ((y_te - y_te.mean(0)) ** 2).sum()
    return float(1.0 - ss_res / max(ss_tot, 1e-12))


EVAL_TRAIN_TRANSITIONS = 8192  # training transitions (evenly spaced) that fit the mean-flow baseline and the probe


def evaluate(model: LatentActionTokenizer, train_ds, val_ds, batch_size: int = 64,
             max_train: int = EVAL_TRAIN_TRANSITIONS) -> dict[str, float]:
    """Held-out flow L1 of D_flow(mu, o_t) vs a zero-flow and a (training) mean-flow predictor; probe R^2.

    The mean flow and the linear probe are fitted on at most ``max_train`` training transitions, evenly spaced over
    the training set: a pass over all of the quickstart's ~41k costs more than Stage I's training."""
    from torch.utils.data import Subset

    n = len(train_ds)
    fit = train_ds if n <= max_train else Subset(train_ds, np.linspace(0, n - 1, max_train).round().astype(int).tolist())
    tr, te = collect(model, fit, batch_size), collect(model, val_ds, batch_size)
    if len(te["mu"]) == 0:
        raise DataError("evaluate: the validation set has no transitions; use more episodes or a larger data.val_fraction")
    mean_flow = tr["flow"].mean(0, keepdims=True)  # (1, V, 2, d, d)
    res = {
        "val_transitions": len(te["mu"]),
        "fit_transitions": len(tr["mu"]),
        "flow_l1": float(np.abs(te["flow_hat"] - te["flow"]).mean()),
        "flow_l1_zero": float(np.abs(te["flow"]).mean()),
        "flow_l1_mean": float(np.abs(te["flow"] - mean_flow).mean()),
    }
    res["ratio_vs_zero"] = res["flow_l1_zero"] / max(res["flow_l1"], 1e-12)
    res["ratio_vs_mean"] = res["flow_l1_mean"] / max(res["flow_l1"], 1e-12)
    ltr, lte = tr["labelled"].astype(bool), te["labelled"].astype(bool)
    if ltr.sum() > tr["mu"].shape[1] and lte.sum() > 1:
        res["probe_r2"] = linear_probe_r2(tr["mu"][ltr], tr["action"][ltr], te["mu"][lte], te["action"][lte])
    else:
        res["probe_r2"] = float("nan")
    return res


# ---- latents ---------------------------------------------------------------------------------
def extract_latents(cfg: HiMemConfig, run: str | os.PathLike, batch_size: int = 128, progress: bool = True) -> Path:
    """Write RUN/latents/{episode:06d}.safetensors (z: (T-1, D_l) posterior means) + manifest.json.

    Frames, cameras, image size and normalization come from the tokenizer checkpoint (what it was
    trained on), the store from ``cfg.data.store``. Episodes already extracted with the same
    checkpoint are skipped; every file is written atomically and the manifest last.
    """
    from tqdm import tqdm

    run = Path(run)
    store = require_store(cfg)
    model, _, ckpt, tdata, flow_src, stats = _from_checkpoint(cfg, run, store, flow_in_memory=True)
    out = LatentWriter(run / "latents", tokenizer_hash=file_hash(ckpt / "model.safetensors"))
    lengths = {}
    for i in tqdm(store.episode_indices(), desc="extract-latents", unit="ep", disable=not progress):
        T = store.info(i).length
        lengths[i] = T - 1
        if out.is_current(i, store.info(i).content_hash):
            continue
        ds = _dataset(store, tdata.cameras, tdata.image_size, stats, [i], flow_src, in_memory=True)
        zs = []
        for batch in _batches(ds, batch_size):
            mu, valid = model.encode(batch)
            zs.append(mu[valid])
        z = torch.cat(zs)  # (T-1, D_l): rows for s = 0 .. T-2
        if z.shape[0] != T - 1:
            raise DataError(f"extract-latents: episode {i} gave {z.shape[0]} latents, expected T-1 = {T - 1}; the flow cache is inconsistent, recompute it")
        out.write(i, z, store.info(i).content_hash)
    return out.finish(store, ckpt, model.cfg.latent_dim, lengths)
