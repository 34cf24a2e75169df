"""Stage II: skill discovery on the frozen Z^l, unfolding, and planner + executor pretraining (memory off).

Run layout (one experiment root RUN)::

    RUN/stage2/discovery/checkpoints/   SkillDiscovery (chunker + P_omega) checkpoints
    RUN/skills/000000.safetensors       b_bar (T-1,), z_h_bar (T-1, D_h), kappa (T-1,), stage_boundaries (H, T-1)
    RUN/skills/manifest.json            discovery checkpoint + hash, latents manifest hash, store fingerprint
    RUN/stage2/checkpoints/             LatentPolicy (encoder.*, planner.*, executor.*) - what Stage III loads

Order of work in ``train``: (a) discovery via the Trainer, (b) unfolding into RUN/skills (skipped when
fresh), (c) LatentPolicy pretraining with L_latent = lambda_h L_plan + lambda_l L_exec + lambda_b L_bd
(Eq. app_latent_loss), c^m = 0 and x~ = x. Each piece resumes on its own.

What the stage reads and writes goes through ``himem.artifacts`` (RUN/latents in, RUN/skills out); the discovery
data is ``himem.data.discovery``, the policy ``himem.models.latent_policy`` (its loss terms, and how Z^l's T-1 rows
mask them, in ``himem.models.latent_loss``), the grounding warmup ``himem.train.grounding``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch
from torch import Tensor

from himem import constants as C
from himem.artifacts.caches import ReadoutSource, readout_cacheable
from himem.artifacts.common import file_hash, require_store, split_episodes
from himem.artifacts.flow import check_flow
from himem.artifacts.latents import open_latents
from himem.artifacts.skills import SkillLabelSource, open_skills, skills_current, write_skills
from himem.config import to_dict
from himem.data.augment import training_transform
from himem.data.discovery import DiscoveryDataset, latent_stats, pad_latents
from himem.data.normalize import load_or_compute_stats
from himem.data.sampler import WindowDataset
from himem.data.store import EpisodeStore
from himem.errors import DataError, StaleCacheError
from himem.models import skills as S
from himem.models.encoder import init_palette_from_store
from himem.models.latent_policy import LatentPolicy
from himem.models.tokenizer import load_flow_decoder
from himem.train.grounding import ground
from himem.train.loop import Trainer
from himem.train.resume import ResumeRules, open_resume, run_data
from himem.train.seed import seed_everything

# what a resume must find unchanged (himem.train.resume): discovery extends with skills.steps as a stage with train.steps
DISCOVERY_RESUME_RULES = ResumeRules(compare=("data", "flow", "tokenizer", "skills"), exempt=("skills.steps",))
POLICY_RESUME_RULES = ResumeRules(compare=("data", "tokenizer", "skills", "policy", "memory", "subgoal"), train_key="train2")


# ---- (b) unfolded labels ----------------------------------------------------------------------------
@torch.no_grad()
def unfold_episodes(model: S.SkillDiscovery, latents, episodes: list[int], batch_size: int = 16) -> dict[int, dict[str, Tensor]]:
    """Run the trained chunker on whole episodes -> {episode: {b_bar, z_h_bar, kappa, stage_boundaries}}."""
    model.eval()
    out = {}
    for a in range(0, len(episodes), batch_size):
        eps = episodes[a : a + batch_size]
        z, mask = pad_latents(latents, eps)  # (N, L, D_l), (N, L)
        h = model.chunk(z, mask).unfold
        for j, i in enumerate(eps):
            n = int(mask[j].sum())
            out[i] = {"b_bar": h.b_bar[j, :n].clone(), "z_h_bar": h.z_h_bar[j, :n].clone(), "kappa": h.kappa[j, :n].clone(),
                      "stage_boundaries": h.stage_boundaries[j, :, :n].to(torch.uint8).clone()}
    return out


# ---- (c) latent policy ---------------------------------------------------------------------------------
def policy_window(cfg) -> int:
    return cfg.policy.window or (cfg.data.chunk + 7)


def use_readout_cache(cfg) -> bool:
    """Pretraining reads the pixel query's readout from ``artifacts.caches.ReadoutSource`` (computed after the grounding
    warmup) wherever it is fixed per frame (``readout_cacheable``)."""
    return readout_cacheable(cfg)


def policy_dataset(cfg, store: EpisodeStore, stats: dict, episodes: list[int], latents, labels: SkillLabelSource):
    L = policy_window(cfg)
    if L < cfg.data.chunk:
        raise DataError(f"policy.window={L} is shorter than data.chunk={cfg.data.chunk}; set policy.window >= data.chunk")
    return WindowDataset(store, cfg.data.cameras, length=L, image_size=cfg.data.image_size, stats=stats, episodes=episodes,
                         sources={C.LATENT_L: latents, **labels.sources()}, in_memory=cfg.data.in_memory)


# ---- the stage ---------------------------------------------------------------------------------------
def build_discovery(cfg, run: Path, store: EpisodeStore, latents, episodes: list[int]):
    """(SkillDiscovery model, DiscoveryDataset) with the motion loss wired when enabled."""
    mean, std = latent_stats(latents, episodes)
    dec, flow = None, None
    if cfg.skills.motion_loss and cfg.skills.lambda_motion > 0:
        try:
            flow = check_flow(cfg, run, store)
            dec = load_flow_decoder(run / "stage1")
        except (StaleCacheError, DataError) as e:
            raise DataError(f"skills.motion_loss=true needs RUN/flow and the Stage-I flow decoder ({e}); "
                            "run Stage I first, or set skills.motion_loss=false") from None
    model = S.SkillDiscovery(cfg.skills, latents.latent_dim, flow_decoder=dec, z_mean=mean, z_std=std)
    model.set_flow_decoder(dec)
    if cfg.skills.calibrate_thresholds:  # seeded init + these latents -> deterministic; a resumed run loads the saved buffers
        model.calibrate_thresholds(*pad_latents(latents, episodes))
    ds = DiscoveryDataset(latents, episodes, crop=cfg.skills.crop, store=store if flow is not None else None, flow=flow,
                          cameras=cfg.data.cameras, image_size=cfg.data.image_size, motion_steps=cfg.skills.motion_steps)
    return model, ds


def discover(cfg, run: str | os.PathLike, resume: bool = False, progress: bool = True, stop_at: int | None = None,
             allow_changes: bool = False) -> tuple[Path, bool]:
    """(a) + (b): train skill discovery in RUN/stage2/discovery, unfold into RUN/skills.

    Returns (discovery checkpoint, finished); unfolding happens only once discovery has finished,
    and is skipped when RUN/skills already matches this checkpoint, these latents and this store.
    A resume keeps the episodes the checkpoint trained on (unfolding still covers the whole store).
    """
    run = Path(run)
    store = require_store(cfg)
    latents = open_latents(run / "latents", store, cfg.tokenizer.latent_dim, in_memory=cfg.data.in_memory)
    seed_everything(cfg.seed)
    episodes = list(store.episode_indices())
    sk = cfg.skills

    def train_config(n: int):
        return dataclasses.replace(cfg.train2, steps=sk.steps, batch_size=min(sk.batch_size, n), lr=sk.lr,
                                   warmup_steps=min(cfg.train2.warmup_steps, sk.steps // 10),
                                   save_every=min(cfg.train2.save_every, sk.steps))

    inputs = {"store_fingerprint": store.fingerprint(), "train_episodes": episodes}
    out, full = run / "stage2" / "discovery", {**to_dict(cfg), "_stage2": {"part": "discovery"}}
    point = open_resume(out, config=full, train=train_config(len(episodes)), rules=DISCOVERY_RESUME_RULES, seed=cfg.seed,
                        inputs=inputs, allow_changes=allow_changes, desc="stage2/discovery") if resume else None
    if point is not None:
        inputs = point.data(inputs, episodes)
    model, ds = build_discovery(cfg, run, store, latents, inputs["train_episodes"])
    trainer = Trainer(model, ds, train_config(len(ds)), out, full, seed=cfg.seed, progress=progress, desc="stage2/discovery",
                      inputs=inputs, resume_rules=DISCOVERY_RESUME_RULES)
    disc_ckpt = trainer.fit(resume=point or False, stop_at=stop_at)
    if trainer.step < sk.steps:
        return disc_ckpt, False
    skills_root = run / "skills"
    disc_hash = file_hash(Path(disc_ckpt) / "model.safetensors")
    lat_hash = file_hash(run / "latents" / "manifest.json")
    if skills_current(skills_root, disc_hash, lat_hash, store.fingerprint()):
        return disc_ckpt, True
    labels = unfold_episodes(trainer.module.to("cpu"), latents, episodes)
    write_skills(skills_root, labels, discovery_checkpoint=disc_ckpt, discovery_hash=disc_hash, latents_hash=lat_hash,
                 store_fingerprint=store.fingerprint(), skill_dim=sk.skill_dim, stages=sk.stages)
    return disc_ckpt, True


def pretrain(cfg, run: str | os.PathLike, resume: bool = False, progress: bool = True, stop_at: int | None = None,
             allow_changes: bool = False) -> Path:
    """(c): LatentPolicy pretraining in RUN/stage2 (checkpoints there are what Stage III loads).

    A resume keeps the checkpoint's normalisation stats and train/val split (``himem.train.resume``).
    """
    run = Path(run)
    store = require_store(cfg)
    latents = open_latents(run / "latents", store, cfg.tokenizer.latent_dim, in_memory=cfg.data.in_memory)
    labels = open_skills(run / "skills", store, cfg.skills.skill_dim, in_memory=cfg.data.in_memory)
    seed_everything(cfg.seed)
    data = run_data(run / "stage2", store, split_episodes(store.episode_indices(), cfg.data.val_fraction, cfg.seed),
                    lambda: load_or_compute_stats(store), resume=resume, config=to_dict(cfg), train=cfg.train2,
                    rules=POLICY_RESUME_RULES, seed=cfg.seed, allow_changes=allow_changes, desc="stage2/policy")
    train_eps, val_eps, stats, inputs, point = data.train_episodes, data.val_episodes, data.stats, data.inputs, data.point
    pds = policy_dataset(cfg, store, stats, train_eps, latents, labels)
    policy = LatentPolicy(cfg, store.proprio_dim, latents.latent_dim, cfg.skills.skill_dim)

    init_palette_from_store(policy.encoder, store, cfg.data.cameras, cfg.data.image_size, train_eps, seed=cfg.seed)  # (a resume loads over it)
    full = {**to_dict(cfg), "_stage2": {"part": "policy", "store_fingerprint": store.fingerprint(), "train_episodes": train_eps,
                                        "val_episodes": val_eps, "window": pds.L, "skills_hash": file_hash(run / "skills" / "manifest.json")}}
    if cfg.policy.ground_steps > 0:  # (a'): the pixel query learns where the next grasp is, on single frames
        gm = ground(cfg, run, policy.encoder, store, train_eps, val_eps, resume=resume, progress=progress, allow_changes=allow_changes)
        full["_stage2"]["grounding"] = gm
    full["_stage2"]["readout_cache"] = use_readout_cache(cfg)
    if use_readout_cache(cfg):  # the pixel query's attention stays as the warmup left it: its readout runs once per frame
        readout = ReadoutSource(policy.encoder, store, cfg.data.cameras, cfg.data.image_size, train_eps, progress=progress,
                                frames_of=pds.frames, desc="stage2/pixel query")
        pds.sources.update(readout.sources())
    pt = Trainer(policy, pds, cfg.train2, run / "stage2", full, norm_stats=stats, seed=cfg.seed, progress=progress, desc="stage2/policy",
                 inputs=inputs, resume_rules=POLICY_RESUME_RULES, batch_transform=training_transform(cfg))
    return pt.fit(resume=point or False, stop_at=stop_at)


def train(cfg, run: str | os.PathLike, resume: bool = False, progress: bool = True, stop_at: int | None = None,
          discovery_stop_at: int | None = None, allow_changes: bool = False) -> Path:
    """Discovery -> unfolding -> LatentPolicy pretraining; returns the policy's final checkpoint directory.

    ``discovery_stop_at`` / ``stop_at`` stop discovery / pretraining early with a checkpoint (as an
    interruption would); a stopped discovery returns its checkpoint before unfolding. ``allow_changes``
    lets ``resume`` go on from checkpoints whose config or data differ (``himem.train.resume``).
    """
    import torch

    torch.set_flush_denormal(True)  # denormal floats make small CPU models 10-30x slower late in training
    disc_ckpt, done = discover(cfg, run, resume=resume, progress=progress, stop_at=discovery_stop_at, allow_changes=allow_changes)
    if not done:
        return disc_ckpt
    return pretrain(cfg, run, resume=resume, progress=progress, stop_at=stop_at, allow_changes=allow_changes)
