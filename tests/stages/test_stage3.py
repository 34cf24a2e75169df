"""Stage III entry point: trains for 2 steps, resumes, writes a loadable policy, inits from Stage II by name."""

import dataclasses
import itertools

import numpy as np
import pytest
import torch

from himem import constants as C
from himem.artifacts.caches import FeatureSource, StemSource
from himem.config import get_preset
from himem.data.collate import trim_collate
from himem.data.synthetic import make_synthetic_store
from himem.errors import DataError
from himem.stages import stage3
from himem.testing.standins import standin_submodules


class FakeSource:
    """Deterministic per-episode rows, like LatentSource / SkillLabelSource (T-1 rows)."""

    def __init__(self, dim: int | None, T: int, boundary: bool = False):
        self.dim, self.T, self.boundary = dim, T, boundary

    def read(self, ep, start, stop):
        rng = np.random.default_rng(ep)
        if self.boundary:
            rows = (np.arange(self.T - 1) % 5 == 0).astype(np.float32)
        else:
            rows = rng.normal(size=(self.T - 1, self.dim)).astype(np.float32)
        return rows[max(0, start) : max(0, stop)]


def setup(tmp_path, enabled=True, window=8):
    T = 20
    store = make_synthetic_store(tmp_path / "store", episodes=3, T=T, size=32)
    cfg = get_preset("tiny")
    cfg.data = dataclasses.replace(cfg.data, store=str(store.root), window=window)
    cfg.memory = dataclasses.replace(cfg.memory, enabled=enabled, teacher_warmup_steps=1)
    cfg.train3 = dataclasses.replace(cfg.train3, steps=2, save_every=1, batch_size=2)
    sources = {C.LATENT_L: FakeSource(cfg.tokenizer.latent_dim, T), C.LATENT_H: FakeSource(cfg.skills.skill_dim, T),
               C.BOUNDARY: FakeSource(None, T, boundary=True)}
    return cfg, sources


def _stage2_from(model, run):
    """RUN/stage2 as Stage II leaves it, holding ``model``'s encoder, planner and executor: their state dict."""
    from himem.train.checkpoint import save_safetensors

    s2 = {k: v for k, v in model.state_dict().items() if k.startswith(stage3.STAGE_PREFIXES)}
    save_safetensors(run / "stage2" / "model.safetensors", s2)
    (run / "stage2" / "config.json").write_text("{}")
    return s2


@pytest.mark.parametrize("enabled", [True, False])
def test_train_resume_and_load_policy(tmp_path, enabled):
    from himem.policies.himem_policy import HiMemPolicy
    from himem.train.checkpoint import latest_checkpoint

    cfg, sources = setup(tmp_path, enabled)
    run = tmp_path / "run"
    ck = stage3.train(cfg, run, progress=False, stop_at=1, sources=sources, submodules_fn=standin_submodules)
    out = run / ("stage3" if enabled else "stage3_no_memory")
    assert ck.parent.parent == out and ck.name == "step_000001"
    ck2 = stage3.train(cfg, run, resume=True, progress=False, sources=sources, submodules_fn=standin_submodules)
    assert ck2.name == "step_000002" and latest_checkpoint(out) == ck2
    pol = HiMemPolicy.from_pretrained(out, submodules_fn=standin_submodules)
    assert (pol.model.memory is not None) == enabled
    rng = np.random.default_rng(0)
    obs = {"images": {c: rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for c in cfg.data.cameras},
           "proprio": np.zeros(4, np.float32), "instruction": "reach"}
    a = pol.select_action(obs)
    assert a.shape == (2,) and np.all(np.isfinite(a))


def test_whole_episode_windows(tmp_path):
    cfg, sources = setup(tmp_path, window=0)
    from himem.data.store import EpisodeStore

    store = EpisodeStore(cfg.data.store)
    ds = stage3.build_dataset(cfg, store, None, store.episode_indices(), sources)
    assert len(ds) == 3 and ds.L == 20 + cfg.data.chunk - 1
    item = ds[0]
    assert item[C.OBS_IMAGES].shape[0] == ds.L and item[C.LATENT_L_MASK].sum() == 19
    # the bank starts empty at every window (no carried state): the Trainer's own shuffled batches, windows from any step
    assert stage3.window_starts(cfg) == "episode" and stage3.batch_order(cfg, ds) is None
    assert stage3.window_starts(get_preset("cpu")) == "all" and stage3.window_starts(get_preset("paper")) == "consecutive"


def test_carried_windows_train_in_streams_and_resume_exactly(tmp_path, monkeypatch):
    """memory.carry_across_windows: each episode is cut into windows 0, 8, 16, each batch row plays one episode's windows
    in order and starts each from the bank its previous window ended with; the checkpoints keep the carried banks, so a
    run stopped and resumed trains exactly as one that never stopped (it could not go on at all without them)."""
    from himem.models.himem_wam import HiMemWAM
    from himem.train.checkpoint import latest_checkpoint, load_safetensors

    cfg, sources = setup(tmp_path, window=8)
    cfg.memory = dataclasses.replace(cfg.memory, carry_across_windows=True, max_tokens=8, teacher_warmup_steps=3)
    cfg.train3 = dataclasses.replace(cfg.train3, steps=5, save_every=5)
    seen = []
    forward = HiMemWAM.forward

    def spy(self, batch):
        st = getattr(self.carry, "state", None)
        before = None if st is None else st.count.tolist()
        seen.append((batch[C.EPISODE_INDEX].tolist(), batch[C.TIMESTEP][:, 0].tolist(), before))
        return forward(self, batch)

    monkeypatch.setattr(HiMemWAM, "forward", spy)
    a = stage3.train(cfg, tmp_path / "a", progress=False, sources=sources, submodules_fn=standin_submodules)
    assert all(s in (0, 8, 16) for _, starts, _ in seen for s in starts)
    for (ep0, s0, _), (ep1, s1, counts) in itertools.pairwise(seen):
        for r in range(2):  # a row goes on with its episode's next window (and its bank), or starts one at step 0
            assert (ep1[r] == ep0[r] and s1[r] == s0[r] + 8) or s1[r] == 0
            if s1[r] > 0 and s0[r] == 0 and len(seen) <= 3:
                assert counts[r] > 0  # the bank its first window wrote (teacher-forced: a boundary every 5 steps)
    seen_a = list(seen)
    carry = load_safetensors(a / "carry.safetensors")
    assert carry["rank0.tokens"].shape == (2, 8, cfg.memory.token_dim) and set(carry["rank0.next_start"].tolist()) <= {8, 16, 24}
    stop = 2
    assert any(s > 0 for s in seen[stop][1])  # the step after the stop goes on with an episode: it needs the carried bank
    seen.clear()
    stage3.train(cfg, tmp_path / "b", progress=False, stop_at=stop, sources=sources, submodules_fn=standin_submodules)
    b = stage3.train(cfg, tmp_path / "b", resume=True, progress=False, sources=sources, submodules_fn=standin_submodules)
    assert seen[stop][2] is not None and seen[stop][2] == seen_a[stop][2]  # the resumed run starts from the saved banks
    assert latest_checkpoint(tmp_path / "b" / "stage3") == b
    wa, wb = load_safetensors(a / "model.safetensors"), load_safetensors(b / "model.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # the --no-memory ablation trains on the same streams, with nothing to carry
    cfg.memory = dataclasses.replace(cfg.memory, enabled=False)
    cfg.train3 = dataclasses.replace(cfg.train3, steps=2, save_every=2)
    ck = stage3.train(cfg, tmp_path / "a", progress=False, sources=sources, submodules_fn=standin_submodules)
    assert ck.parent.parent.name == "stage3_no_memory" and not (ck / "carry.safetensors").exists()


def test_init_from_stage2_by_submodule_name(tmp_path):
    from himem.data.store import EpisodeStore
    from himem.train.checkpoint import save_safetensors

    cfg, sources = setup(tmp_path)
    store = EpisodeStore(cfg.data.store)
    torch.manual_seed(1)
    donor = stage3.build_model(cfg, store, standin_submodules)
    s2 = {k: v for k, v in donor.state_dict().items() if k.startswith(stage3.STAGE_PREFIXES)}
    s2["skill_head.weight"] = torch.zeros(3)  # Stage II extras are ignored
    d = tmp_path / "run" / "stage2"
    save_safetensors(d / "model.safetensors", s2)
    (d / "config.json").write_text("{}")
    torch.manual_seed(2)
    model = stage3.build_model(cfg, store, standin_submodules)
    keys = stage3.init_from_stage2(model, d)
    assert "encoder.img.weight" in keys
    for k in ("encoder.img.weight", "planner.net.0.weight", "executor.net.2.bias"):
        assert torch.equal(model.state_dict()[k], donor.state_dict()[k])
    assert not torch.equal(model.state_dict()["action_decoder.head.weight"], donor.state_dict()["action_decoder.head.weight"])
    # train() picks RUN/stage2 up by itself
    ck = stage3.train(cfg, tmp_path / "run", progress=False, stop_at=1, sources=sources, submodules_fn=standin_submodules)
    assert ck.exists()
    # a mismatching Stage II checkpoint is a clear error
    save_safetensors(d / "model.safetensors", {"encoder.other": torch.zeros(1)})
    with pytest.raises(DataError, match="does not match"):
        stage3.init_from_stage2(model, d)


def test_frozen_encoder_feature_cache_matches_the_live_encoder(tmp_path):
    from torch.utils.data import default_collate

    from himem.data.normalize import load_or_compute_stats
    from himem.data.store import EpisodeStore
    from himem.train.checkpoint import load_checkpoint

    cfg, sources = setup(tmp_path)
    cfg.finetune = dataclasses.replace(cfg.finetune, freeze_encoder=True, cache_features=True)
    assert stage3.use_feature_cache(cfg)
    store = EpisodeStore(cfg.data.store)
    stats = load_or_compute_stats(store)
    torch.manual_seed(0)
    model = stage3.build_model(cfg, store, standin_submodules).eval()
    feats = FeatureSource(model.encoder, store, cfg.data.cameras, cfg.data.image_size, stats, store.episode_indices())
    ds_img = stage3.build_dataset(cfg, store, stats, store.episode_indices(), sources)
    ds_feat = stage3.build_dataset(cfg, store, stats, store.episode_indices(), {**sources, **feats.sources()}, load_images=False)
    idx = [0, 5, 25]
    b_img = default_collate([ds_img[i] for i in idx])
    b_feat = default_collate([ds_feat[i] for i in idx])
    assert C.OBS_IMAGES not in b_feat and C.OBS_FEATURES in b_feat
    with torch.no_grad():
        for teacher in (True, False):
            p1, _, _ = model.run_parallel(b_img, teacher=teacher)
            p2, _, _ = model.run_parallel(b_feat, teacher=teacher)
            torch.testing.assert_close(p1.act.actions, p2.act.actions, atol=1e-5, rtol=1e-5)
    # stage3.train with a frozen encoder: needs RUN/stage2, trains on the cache, leaves the encoder untouched
    run = tmp_path / "run"
    with pytest.raises(DataError, match="freeze_encoder"):
        stage3.train(cfg, run, progress=False, sources=sources, submodules_fn=standin_submodules)
    s2 = _stage2_from(model, run)
    ck = stage3.train(cfg, run, progress=False, sources=sources, submodules_fn=standin_submodules)
    state, config, _ = load_checkpoint(ck)
    assert config["_stage3"]["feature_cache"] is True
    for k, v in s2.items():
        if k.startswith("encoder."):
            assert torch.equal(state[k], v), k
    assert not torch.equal(state["action_decoder.head.weight"], model.state_dict()["action_decoder.head.weight"])


@pytest.mark.parametrize("teacher", [True, False])
def test_trimmed_batches_give_the_untrimmed_loss(tmp_path, teacher):
    """Length-grouped Stage III batches are cut after their own longest episode; the loss must not change."""
    from torch.utils.data import default_collate

    from himem.data.synthetic import make_episode

    cfg, _ = setup(tmp_path, window=0)
    from himem.data.store import EpisodeStore

    store = EpisodeStore(cfg.data.store)  # 3 episodes of T = 20
    store.append(make_episode(T=34, size=32, cameras=cfg.data.cameras, seed=9))
    sources = {C.LATENT_L: FakeSource(cfg.tokenizer.latent_dim, 34), C.LATENT_H: FakeSource(cfg.skills.skill_dim, 34),
               C.BOUNDARY: FakeSource(None, 34, boundary=True)}
    sources = {k: _Clip(v, store) for k, v in sources.items()}
    ds = stage3.build_dataset(cfg, store, None, store.episode_indices(), sources)
    assert ds.L == 34 + cfg.data.chunk - 1 and ds.item_lengths() == [20, 20, 20, 34]
    items = [ds[k] for k in range(3)]
    full, cut = default_collate(items), trim_collate(cfg.data.chunk)(items)
    assert cut[C.OBS_IMAGES].shape[1] == 20 + cfg.data.chunk - 1 < full[C.OBS_IMAGES].shape[1]
    assert cut[C.OBS_INSTRUCTION] == full[C.OBS_INSTRUCTION]
    torch.manual_seed(0)
    model = stage3.build_model(cfg, store, standin_submodules).eval()
    model.on_step(0 if teacher else 10)
    with torch.no_grad():
        l_full, m_full = model(full)
        l_cut, m_cut = model(cut)
    assert torch.allclose(l_full, l_cut, atol=1e-5), (l_full, l_cut)
    assert torch.allclose(m_full["loss/act"], m_cut["loss/act"], atol=1e-6)
    # the long episode's batch keeps its length
    assert trim_collate(cfg.data.chunk)([ds[3]])[C.OBS_IMAGES].shape[1] == ds.L


@pytest.mark.parametrize("window", [0, 8])
def test_items_cut_at_their_tail_give_the_same_batches(tmp_path, window):
    """build_dataset(trim=True), what training uses: each item ends K - 1 rows after its last valid step and
    trim_collate pads the batch back to its longest; every key of every batch equals the full-length items' batch
    (images and proprio repeat their last row, the timestep stays at the episode's end, the rest are zeros)."""
    from himem.data.synthetic import make_episode

    cfg, _ = setup(tmp_path, window=window)
    from himem.data.store import EpisodeStore

    store = EpisodeStore(cfg.data.store)  # 3 episodes of T = 20
    store.append(make_episode(T=34, size=32, cameras=cfg.data.cameras, seed=9))
    sources = {C.LATENT_L: FakeSource(cfg.tokenizer.latent_dim, 34), C.LATENT_H: FakeSource(cfg.skills.skill_dim, 34),
               C.BOUNDARY: FakeSource(None, 34, boundary=True)}
    sources = {k: _Clip(v, store) for k, v in sources.items()}
    full = stage3.build_dataset(cfg, store, None, store.episode_indices(), sources)
    cut = stage3.build_dataset(cfg, store, None, store.episode_indices(), sources, trim=True)
    K = cfg.data.chunk
    lengths = [cut[k][C.IN_EPISODE_MASK].shape[0] for k in range(len(cut))]
    assert max(lengths) == full.L and min(lengths) < full.L
    assert all(n == min(full.L, v + K - 1) for n, v in zip(lengths, cut.item_lengths()))
    collate = trim_collate(K)
    rng = np.random.default_rng(0)
    groups = [[0, 1, 2], [0, 3], [3], *[rng.choice(len(cut), size=3, replace=False).tolist() for _ in range(6)]]
    for g in groups:
        a, b = collate([full[k] for k in g]), collate([cut[k] for k in g])
        assert a.keys() == b.keys()
        for key in a:
            if torch.is_tensor(a[key]):
                assert a[key].shape == b[key].shape and torch.equal(a[key], b[key]), (g, key)
            else:
                assert a[key] == b[key], (g, key)


class _Clip:
    """FakeSource rows cut to each episode's own T - 1 transitions."""

    def __init__(self, src, store):
        self.src, self.store = src, store

    def read(self, ep, start, stop):
        T = self.store.info(ep).length
        return self.src.read(ep, start, min(stop, T - 1))


def test_freeze_conv_stages_keeps_the_first_stages_and_trains_the_rest(tmp_path):
    """finetune.freeze_conv_stages=1: stage 0 of the ConvEncoder keeps its Stage II weights (and gets no gradient),
    stage 1, the projection and the heads still train; too many stages is a named config error."""
    from himem.data.store import EpisodeStore
    from himem.errors import ConfigError
    from himem.train.checkpoint import load_checkpoint

    cfg, sources = setup(tmp_path)
    cfg.finetune = dataclasses.replace(cfg.finetune, freeze_conv_stages=1)
    store = EpisodeStore(cfg.data.store)
    torch.manual_seed(0)
    model = stage3.build_model(cfg, store)
    frozen = {n for n, p in model.named_parameters() if not p.requires_grad}
    assert frozen and all(n.startswith("encoder.vision.stages.0.") for n in frozen)
    assert all(p.requires_grad for n, p in model.named_parameters() if n.startswith("encoder.vision.stages.1."))
    run = tmp_path / "run"
    with pytest.raises(DataError, match="freeze_conv_stages=1 keeps Stage II weights"):  # random stages are not kept
        stage3.train(cfg, run, progress=False, sources=sources)
    s2 = _stage2_from(model, run)
    ck = stage3.train(cfg, run, progress=False, sources=sources)
    state, config, _ = load_checkpoint(ck)
    assert config["finetune"]["freeze_conv_stages"] == 1
    for k, v in s2.items():
        if k.startswith("encoder.vision.stages.0."):
            assert torch.equal(state[k], v), k
    changed = [k for k in s2 if k.startswith("encoder.vision.stages.1.") and not torch.equal(state[k], s2[k])]
    assert changed, "the unfrozen conv stage did not train"
    bad = dataclasses.replace(cfg.finetune, freeze_conv_stages=len(cfg.policy.image_widths) + 1)
    cfg.finetune = bad
    with pytest.raises(ConfigError, match="finetune.freeze_conv_stages"):
        stage3.build_model(cfg, store)


def test_conv_stem_cache_matches_the_live_encoder_and_is_used_by_train(tmp_path):
    """With finetune.freeze_conv_stages, the frozen stages run once per frame before training (himem.artifacts.caches.StemSource, float16);
    a pass on the cached stem agrees with the pass on the frames, and stage3.train trains on it."""
    from torch.utils.data import default_collate

    from himem.data.normalize import load_or_compute_stats
    from himem.data.store import EpisodeStore
    from himem.train.checkpoint import load_checkpoint

    cfg, sources = setup(tmp_path)
    cfg.finetune = dataclasses.replace(cfg.finetune, freeze_conv_stages=1)
    assert not stage3.use_stem_cache(cfg)  # the tiny preset's spatial query reads stage 0's map, which would be frozen
    cfg.policy = dataclasses.replace(cfg.policy, spatial_stage=-1)
    assert stage3.use_stem_cache(cfg)
    store = EpisodeStore(cfg.data.store)
    stats = load_or_compute_stats(store)
    torch.manual_seed(0)
    model = stage3.build_model(cfg, store).eval()
    stem = StemSource(model.encoder, store, cfg.data.cameras, cfg.data.image_size, 1, store.episode_indices())
    T, V = store.info(0).length, len(cfg.data.cameras)
    assert stem.rows[0].shape == (T, V, cfg.policy.image_widths[0], 16, 16) and stem.rows[0].dtype == np.float16
    ds_img = stage3.build_dataset(cfg, store, stats, store.episode_indices(), sources)
    ds_stem = stage3.build_dataset(cfg, store, stats, store.episode_indices(), {**sources, **stem.sources()})
    # the frames the dataset holds in RAM give the same stem as a fresh read of the store
    stem_ram = StemSource(model.encoder, store, cfg.data.cameras, cfg.data.image_size, 1, store.episode_indices(),
                                 frames_of=ds_img.frames)
    assert all(np.array_equal(stem_ram.rows[i], stem.rows[i]) for i in store.episode_indices())
    idx = [0, 5, 25]
    b_img, b_stem = default_collate([ds_img[i] for i in idx]), default_collate([ds_stem[i] for i in idx])
    assert C.OBS_CONV_STEM in b_stem
    with torch.no_grad():
        p1, _, _ = model.run_parallel(b_img, teacher=True)
        p2, _, _ = model.run_parallel(b_stem, teacher=True)
    torch.testing.assert_close(p2.act.actions, p1.act.actions, atol=2e-3, rtol=2e-3)
    assert not torch.equal(p2.act.actions, model.run_parallel(b_stem | {C.OBS_CONV_STEM: b_stem[C.OBS_CONV_STEM] * 0},
                                                              teacher=True)[0].act.actions)  # the stem is what is read
    # a stem of the wrong depth is a named error, not a shape mismatch inside a conv
    cfg2 = dataclasses.replace(cfg, finetune=dataclasses.replace(cfg.finetune, freeze_conv_stages=2))
    with pytest.raises(DataError, match="freeze_conv_stages"):
        stage3.build_model(cfg2, store).run_parallel(b_stem, teacher=True)
    run = tmp_path / "run"
    s2 = _stage2_from(model, run)
    ck = stage3.train(cfg, run, progress=False, stop_at=1, sources=sources)
    ck = stage3.train(cfg, run, resume=True, progress=False, sources=sources)
    state, config, _ = load_checkpoint(ck)
    assert config["_stage3"]["stem_cache"] is True and ck.name == "step_000002"
    assert all(torch.equal(state[k], s2[k]) for k in s2 if k.startswith("encoder.vision.stages.0."))
    # the pass was kept on disk under RUN/cache/stem, one file per training episode, for a resume to read back
    files = list((run / "cache" / "stem").glob("*/*.npz"))
    assert len(files) == len(config["_stage3"]["train_episodes"])


def test_pixel_query_readout_cache_matches_the_live_encoder_and_trains_without_frames(tmp_path):
    """With policy.ground_freeze the pixel query's attention is fixed: Stage III computes its readout once per frame
    (himem.artifacts.caches.ReadoutSource). A pass on it equals the pass on the frames, the readout MLP after it still
    trains, and with the conv stem cached too the batches carry no frames."""
    from torch.utils.data import default_collate

    from himem.artifacts.caches import ReadoutSource
    from himem.data.normalize import load_or_compute_stats
    from himem.data.store import EpisodeStore
    from himem.train.checkpoint import load_checkpoint

    cfg, sources = setup(tmp_path)
    cfg.finetune = dataclasses.replace(cfg.finetune, freeze_conv_stages=1)
    cfg.policy = dataclasses.replace(cfg.policy, spatial_source="pixels", spatial_queries=2, spatial_palette=4,
                                     ground_steps=1, ground_freeze=True)
    assert stage3.use_readout_cache(cfg) and stage3.use_stem_cache(cfg) and not stage3.needs_frames(cfg)
    unfrozen = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, ground_freeze=False, ground_steps=0))
    assert not stage3.use_readout_cache(unfrozen) and stage3.needs_frames(unfrozen)  # a training attention: live
    store = EpisodeStore(cfg.data.store)
    stats = load_or_compute_stats(store)
    torch.manual_seed(0)
    model = stage3.build_model(cfg, store).eval()
    eps = store.episode_indices()
    stem = StemSource(model.encoder, store, cfg.data.cameras, cfg.data.image_size, 1, eps)
    readout = ReadoutSource(model.encoder, store, cfg.data.cameras, cfg.data.image_size, eps)
    T, V = store.info(0).length, len(cfg.data.cameras)
    assert readout.rows[0].shape == (T, V, 2 * 5) and readout.rows[0].dtype == np.float32
    ds_img = stage3.build_dataset(cfg, store, stats, eps, {**sources, **stem.sources()})
    ds_cached = stage3.build_dataset(cfg, store, stats, eps, {**sources, **stem.sources(), **readout.sources()})
    ds_cached.drop_images()
    idx = [0, 5, 25]
    b_img, b_cached = default_collate([ds_img[i] for i in idx]), default_collate([ds_cached[i] for i in idx])
    assert C.OBS_IMAGES not in b_cached and C.OBS_SPATIAL_READOUT in b_cached
    with torch.no_grad():
        p1, _, _ = model.run_parallel(b_img, teacher=True)
        p2, _, _ = model.run_parallel(b_cached, teacher=True)
    torch.testing.assert_close(p2.x, p1.x, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(p2.act.actions, p1.act.actions, atol=1e-5, rtol=1e-5)
    shifted = b_cached | {C.OBS_SPATIAL_READOUT: b_cached[C.OBS_SPATIAL_READOUT] + 1}
    with torch.no_grad():
        assert not torch.equal(p2.x, model.run_parallel(shifted, teacher=True)[0].x)  # the readout is what is read
    # the readout MLP gets gradient on the cached pass; the frozen attention and text encoder get none
    model.train()
    loss, _ = model(b_cached)
    loss.backward()
    sp = model.encoder.spatial
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in sp.out.parameters())
    assert sp.query.weight.grad is None and all(p.grad is None for p in model.encoder.text.parameters())
    # a readout in a batch of a model whose attention trains is a named error
    with pytest.raises(DataError, match="ground_freeze"):
        stage3.build_model(unfrozen, store).run_parallel(b_cached, teacher=True)
    # stage3.train trains on the caches, without frames, and resumes
    run = tmp_path / "run"
    s2 = _stage2_from(model, run)
    stage3.train(cfg, run, progress=False, stop_at=1, sources=sources)
    ck = stage3.train(cfg, run, resume=True, progress=False, sources=sources)
    state, config, _ = load_checkpoint(ck)
    assert config["_stage3"]["readout_cache"] is True and config["_stage3"]["frames_in_batches"] is False
    assert ck.name == "step_000002"
    assert torch.equal(state["encoder.spatial.query.weight"], s2["encoder.spatial.query.weight"])
    assert not torch.equal(state["encoder.spatial.out.0.weight"], s2["encoder.spatial.out.0.weight"])


def test_without_stage2_the_grounding_warmup_runs_in_stage3_and_its_weights_stay(tmp_path):
    """w/o Stage II (finetune.init_from_stage2=false) with policy.ground_freeze: the grounding warmup, an encoder warmup
    that is not the paper's Stage II, runs before Stage III (under RUN/stage3/ground), and Stage III keeps what it
    learned; without it the frozen attention and text encoder would stay at their random init."""
    from himem.config import apply_overrides
    from himem.train.checkpoint import latest_checkpoint, load_checkpoint

    cfg, sources = setup(tmp_path)
    cfg = apply_overrides(cfg, ["finetune.init_from_stage2=false", "finetune.freeze_encoder=false", "finetune.freeze_conv_stages=0",
                                "policy.spatial_source=pixels", "policy.spatial_queries=2", "policy.spatial_palette=4",
                                "policy.ground_steps=3", "policy.ground_lr=0.05", "policy.ground_freeze=true",
                                "subgoal.gripper_dims=1"])
    run = tmp_path / "run"
    ck = stage3.train(cfg, run, progress=False, sources=sources)
    state, full, _ = load_checkpoint(ck)
    assert set(full["_stage3"]["grounding"]) >= {"frames", "train/within_3cm"}
    ground_ck = latest_checkpoint(run / "stage3" / "ground")
    assert ground_ck is not None and ground_ck.name.endswith("3")
    warm, _, _ = load_checkpoint(ground_ck)
    grounded = [k for k in warm if k.startswith(("spatial.query.", "text."))]  # the GroundingModel's names
    assert grounded
    torch.manual_seed(0)
    from himem.data.store import EpisodeStore

    fresh = stage3.build_model(cfg, EpisodeStore(cfg.data.store)).state_dict()
    for k in grounded:  # Stage III holds the warmup's weights, frozen; they moved from the init
        torch.testing.assert_close(state[f"encoder.{k}"], warm[k])
    assert any(not torch.equal(warm[k], fresh[f"encoder.{k}"]) for k in grounded)
    # a resumed run loads the finished warmup instead of training it again
    assert stage3.train(cfg, run, resume=True, progress=False, sources=sources) == ck
