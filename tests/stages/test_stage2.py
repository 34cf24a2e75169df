"""Stage II end to end on a tiny synthetic store with stand-in latents: discovery, unfolding, pretraining, resume."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from himem import constants as C
from himem.artifacts.latents import LatentSource
from himem.artifacts.skills import SkillLabelSource
from himem.config import apply_overrides, get_preset
from himem.data.synthetic import make_synthetic_store
from himem.errors import StaleCacheError
from himem.models.latent_policy import LatentPolicy
from himem.testing.latents import write_fake_latents
from himem.train.checkpoint import latest_checkpoint, load_checkpoint

torch.set_num_threads(1)


@pytest.fixture()
def setup(tmp_path):
    store = make_synthetic_store(tmp_path / "store", episodes=4, T=14, size=32)
    cfg = get_preset("tiny")
    cfg = apply_overrides(cfg, [f"data.store={store.root}", "skills.motion_loss=false", "train2.threads=1"])
    run = tmp_path / "run"
    write_fake_latents(run, store, cfg.tokenizer.latent_dim)
    return cfg, run, store


def test_stage2_trains_then_resumes(setup):
    from himem.stages import stage2

    cfg, run, store = setup
    # discovery stops after 2 steps (as if interrupted): nothing unfolded yet
    ck = stage2.train(cfg, run, progress=False, discovery_stop_at=2)
    assert ck.name == "step_000002" and not (run / "skills" / "manifest.json").exists()
    # resume: discovery finishes, labels are unfolded, pretraining stops after 2 steps
    ck = stage2.train(cfg, run, resume=True, progress=False, stop_at=2)
    assert latest_checkpoint(run / "stage2" / "discovery").name == "step_000004"
    assert ck.name == "step_000002" and ck.parent == run / "stage2" / "checkpoints"
    labels = SkillLabelSource(run / "skills")
    labels.check(store)
    for i in store.episode_indices():
        d = labels.episode(i)
        T = store.info(i).length
        assert d["b_bar"].shape == (T - 1,) and d["b_bar"][0] == 1
        assert d["z_h_bar"].shape == (T - 1, cfg.skills.skill_dim)
        assert (d["kappa"] == np.cumsum(d["b_bar"])).all()
        assert d["stage_boundaries"].shape == (cfg.skills.stages, T - 1)
    mtime = (run / "skills" / "manifest.json").stat().st_mtime_ns
    # resume again: discovery is done and labels are fresh (not rewritten); pretraining goes 2 -> 4
    ck = stage2.train(cfg, run, resume=True, progress=False)
    assert ck.name == "step_000004"
    assert (run / "skills" / "manifest.json").stat().st_mtime_ns == mtime
    state, _conf, stats = load_checkpoint(run / "stage2")
    prefixes = {k.split(".")[0] for k in state}
    assert prefixes == {"encoder", "planner", "executor"}  # what Stage III loads by submodule name
    assert stats is not None


def test_stale_labels_are_refused(setup):
    from himem.stages import stage2

    cfg, run, store = setup
    stage2.train(cfg, run, progress=False, stop_at=1)
    labels = SkillLabelSource(run / "skills")
    labels.check(store)
    m = json.loads((run / "latents" / "manifest.json").read_text())
    m["tokenizer_hash"] = "changed"
    (run / "latents" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(StaleCacheError, match="re-extracted"):
        labels.check(store)
    with pytest.raises(StaleCacheError, match="missing"):
        SkillLabelSource(run / "nothing")


def test_policy_window_masks(setup):
    """Through the real sampler: the last frame has no transition, chunks past T-2 are masked."""
    from himem.data.normalize import load_or_compute_stats
    from himem.stages import stage2

    cfg, run, store = setup
    stage2.train(cfg, run, progress=False, stop_at=1)
    ds = stage2.policy_dataset(cfg, store, load_or_compute_stats(store), store.episode_indices(), LatentSource(run / "latents"),
                               SkillLabelSource(run / "skills"))
    T = store.info(0).length
    item = ds[ds.index.index((0, T - 2))]  # window starting at the last transition
    assert item[C.LATENT_L_MASK].tolist() == [True] + [False] * (ds.L - 1)
    assert item[C.BOUNDARY_MASK][0] and not item[C.BOUNDARY_MASK][1:].any()


def test_stage2_on_real_stage1_outputs_with_motion_loss(tmp_path):
    """Stage I (tiny) -> extracted Z^l -> Stage II with the motion loss through the frozen D_flow."""
    from himem.flow.cache import compute_cache
    from himem.stages import stage1, stage2

    store = make_synthetic_store(tmp_path / "store", episodes=4, T=14, size=32)
    cfg = apply_overrides(get_preset("tiny"), [f"data.store={store.root}", "skills.motion_loss=true", "train1.threads=1"])
    run = tmp_path / "run"
    compute_cache(store, run / "flow", cfg.flow, progress=False)
    stage1.train(cfg, run, progress=False)
    stage1.extract_latents(cfg, run, progress=False)
    model, ds = stage2.build_discovery(cfg, run, store, LatentSource(run / "latents"), store.episode_indices())
    from torch.utils.data import default_collate

    batch = default_collate([ds[0], ds[1]])
    M, V = cfg.skills.motion_steps, len(cfg.data.cameras)
    assert batch["motion.images"].shape == (2, M, V, 3, cfg.data.image_size, cfg.data.image_size)
    loss, met = model(batch)
    assert met["motion"] > 0
    loss.backward()
    assert model.predictor[-1].weight.grad.abs().sum() > 0
    assert not any("flow_decoder" in k for k in model.state_dict())
    ck = stage2.train(cfg, run, progress=False)
    assert ck.parent == run / "stage2" / "checkpoints"


def test_stage2_subgoal_loss_trains_the_head_stage3_starts_from(setup):
    """policy.lambda_sub > 0: Stage II also fits the subgoal targets; Stage III loads its subgoal head by name."""
    from himem.data.store import EpisodeStore
    from himem.errors import ConfigError
    from himem.stages import stage2, stage3

    cfg, run, store = setup
    with pytest.raises(ConfigError, match="subgoal.events"):
        LatentPolicy(apply_overrides(cfg, ["policy.lambda_sub=1.0"]), proprio_dim=4)
    cfg = apply_overrides(cfg, ["policy.lambda_sub=1.0", "subgoal.events=1", "subgoal.gripper_dims=1",
                                "subgoal.position_dims=0,1"])
    stage2.train(cfg, run, progress=False, stop_at=2)
    state, _conf, _ = load_checkpoint(run / "stage2")
    assert {k.split(".")[0] for k in state} == {"encoder", "planner", "executor", "subgoal"}
    from torch.utils.data import default_collate

    from himem.data.normalize import load_or_compute_stats

    ds = stage2.policy_dataset(cfg, store, load_or_compute_stats(store), store.episode_indices(), LatentSource(run / "latents"),
                               SkillLabelSource(run / "skills"))
    pol = LatentPolicy(cfg, proprio_dim=4)
    loss, metrics = pol(default_collate([ds[i] for i in range(4)]))
    loss.backward()
    assert metrics["subgoal"] > 0 and pol.subgoal.net[0].weight.grad.abs().sum() > 0
    model = stage3.build_model(cfg, EpisodeStore(cfg.data.store))
    keys = stage3.init_from_stage2(model, run / "stage2")
    assert any(k.startswith("subgoal.") for k in keys)
    torch.testing.assert_close(model.state_dict()["subgoal.net.0.weight"], state["subgoal.net.0.weight"])


def test_padded_steps_skip_the_encoder_without_changing_the_loss(setup):
    """Windows at an episode's end are padded; their frames skip the conv encoder, the loss and gradients are those
    of encoding every frame."""
    from torch.utils.data import default_collate

    from himem.data.normalize import load_or_compute_stats
    from himem.stages import stage2

    cfg, run, store = setup
    stage2.train(cfg, run, progress=False, stop_at=1)
    ds = stage2.policy_dataset(cfg, store, load_or_compute_stats(store), store.episode_indices(), LatentSource(run / "latents"),
                               SkillLabelSource(run / "skills"))
    T = store.info(0).length
    batch = default_collate([ds[ds.index.index((0, T - 3))], ds[ds.index.index((1, 0))]])
    assert not batch[C.IN_EPISODE_MASK].all()  # the first window runs past the episode's end
    torch.manual_seed(0)
    pol = LatentPolicy(cfg, proprio_dim=4)
    frames = []
    hook = pol.encoder.vision.stages[0].register_forward_hook(lambda m, inp, out: frames.append(inp[0].shape[0]))
    loss, _ = pol(batch)
    hook.remove()
    grads = torch.autograd.grad(loss, list(pol.parameters()), allow_unused=True)
    encode = pol.encoder.forward
    pol.encoder.forward = lambda *a, mask=None, **k: encode(*a, **k)  # the encoder before: every frame
    loss_all, _ = pol(batch)
    grads_all = torch.autograd.grad(loss_all, list(pol.parameters()), allow_unused=True)
    W = ds.L - cfg.data.chunk + 1
    assert frames == [int(batch[C.IN_EPISODE_MASK][:, :W].sum()) * len(cfg.data.cameras)] and frames[0] < 2 * W * len(cfg.data.cameras)
    torch.testing.assert_close(loss, loss_all)
    for a, b in zip(grads, grads_all, strict=True):
        if a is not None:
            torch.testing.assert_close(a, b)


def test_policy_pretraining_sees_augmented_frames(setup, monkeypatch):
    """data.aug_*: the LatentPolicy trains on shifted frames; the same seed without augmentation draws the same
    batches unshifted (so the difference is the augmentation alone)."""
    import shutil

    from himem.stages import stage2

    cfg, run, _store = setup
    got = []
    forward = LatentPolicy.forward

    def spy(self, batch):
        got.append(batch[C.OBS_IMAGES].clone())
        return forward(self, batch)

    monkeypatch.setattr(LatentPolicy, "forward", spy)
    stage2.train(cfg, run, progress=False, stop_at=2)  # discovery, labels, then 2 plain pretraining steps
    plain, got[:] = list(got), []
    other = run.parent / "aug"
    for part in ("latents", "skills"):
        shutil.copytree(run / part, other / part)
    stage2.pretrain(apply_overrides(cfg, ["data.aug_shift=2"]), other, progress=False, stop_at=2)
    assert len(got) == len(plain) == 2
    for a, p in zip(got, plain):
        assert a.shape == p.shape and not torch.equal(a, p)
        # a shift copies pixels: every augmented value is one of the plain batch's values
        assert bool(torch.isin(a.unique(), p.unique()).all())


def test_pretraining_reads_the_frozen_pixel_querys_readout_from_a_cache(setup):
    """With policy.ground_freeze the pixel query's attention keeps the warmup's weights, so pretraining computes its
    readout once per frame (artifacts.caches.ReadoutSource): the loss and gradients on a cached batch are those of the
    live encoder, and the readout MLP still trains."""
    from torch.utils.data import default_collate

    from himem.artifacts.caches import ReadoutSource
    from himem.data.normalize import load_or_compute_stats
    from himem.stages import stage2

    cfg, run, store = setup
    cfg = apply_overrides(cfg, ["policy.spatial_source=pixels", "policy.spatial_queries=2", "policy.spatial_palette=4",
                                "policy.ground_steps=2", "policy.ground_freeze=true", "subgoal.gripper_dims=1"])
    assert stage2.use_readout_cache(cfg) and not stage2.use_readout_cache(apply_overrides(cfg, ["finetune.cache_features=false"]))
    ck = stage2.train(cfg, run, progress=False)
    _, full, _ = load_checkpoint(ck)
    assert full["_stage2"]["readout_cache"] is True
    ds = stage2.policy_dataset(cfg, store, load_or_compute_stats(store), store.episode_indices(), LatentSource(run / "latents"),
                               SkillLabelSource(run / "skills"))
    torch.manual_seed(0)
    pol = LatentPolicy(cfg, proprio_dim=4)
    ro = ReadoutSource(pol.encoder, store, cfg.data.cameras, cfg.data.image_size, store.episode_indices())
    batch = default_collate([ds[0], ds[7]])
    ds.sources.update(ro.sources())
    cached = default_collate([ds[0], ds[7]])
    assert C.OBS_SPATIAL_READOUT in cached and C.OBS_SPATIAL_READOUT not in batch
    params = [p for p in pol.parameters() if p.requires_grad]
    loss, _ = pol(batch)
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    loss_c, _ = pol(cached)
    grads_c = torch.autograd.grad(loss_c, params, allow_unused=True)
    torch.testing.assert_close(loss_c, loss)
    for a, b in zip(grads_c, grads, strict=True):
        if a is not None or b is not None:
            torch.testing.assert_close(a, b)
    out_w = pol.encoder.spatial.out[0].weight
    assert grads_c[next(i for i, p in enumerate(params) if p is out_w)].abs().sum() > 0
