import json

import numpy as np
import pytest
import torch

from himem import constants as C
from himem.artifacts.latents import LatentSource
from himem.cli.main import main as cli
from himem.config import apply_overrides, get_preset
from himem.data.store import EpisodeStore
from himem.data.synthetic import make_episode, make_synthetic_store
from himem.errors import StaleCacheError
from himem.flow.cache import compute_cache
from himem.models.tokenizer import load_flow_decoder, load_tokenizer
from himem.stages import stage1


@pytest.fixture()
def setup(tmp_path):
    torch.set_num_threads(1)
    store = make_synthetic_store(tmp_path / "store", episodes=5, T=10, size=32, action_free=2)  # mixed store
    cfg = apply_overrides(get_preset("tiny"), [f"data.store={store.root}", "train1.steps=2", "train1.save_every=1",
                                                "train1.batch_size=8", "data.val_fraction=0.2"])
    return store, cfg, tmp_path / "run"


def test_training_refuses_a_missing_or_stale_flow_cache(setup):
    store, cfg, run = setup
    with pytest.raises(StaleCacheError) as e:
        stage1.train(cfg, run, progress=False)
    msg = str(e.value)
    assert "\n" not in msg and f"himem flow --store {store.root} --run {run} --preset tiny" in msg
    compute_cache(store, run / "flow", cfg.flow, progress=False)
    changed = apply_overrides(cfg, ["flow.size=8"])
    with pytest.raises(StaleCacheError, match="flow.size=8"):
        stage1.train(changed, run, progress=False)
    store.append(make_episode(T=10, size=32, seed=77))
    with pytest.raises(StaleCacheError, match="store's episodes changed"):
        stage1.train(cfg, run, progress=False)


def test_val_metrics_written_later_equal_those_written_at_the_end_of_training(setup):
    """``write_val_metrics`` (the quickstart runs it beside Stage III) gives the file ``train`` writes at its end."""
    store, cfg, run = setup
    compute_cache(store, run / "flow", cfg.flow, progress=False)
    stage1.train(cfg, run, progress=False)
    at_end = json.loads((run / "stage1" / "val_metrics.json").read_text())
    (run / "stage1" / "val_metrics.json").unlink()
    stage1.train(apply_overrides(cfg, ["train1.steps=3"]), run, resume=True, progress=False, evaluate_after=False)
    assert not (run / "stage1" / "val_metrics.json").exists()
    later = run / "later"
    compute_cache(store, later / "flow", cfg.flow, progress=False)
    stage1.train(cfg, later, progress=False, evaluate_after=False)
    assert not (later / "stage1" / "val_metrics.json").exists()
    assert stage1.write_val_metrics(cfg, later) == later / "stage1" / "val_metrics.json"
    assert json.loads((later / "stage1" / "val_metrics.json").read_text()) == at_end
    assert at_end["val_transitions"] == 9


def test_mixed_store_trains_resumes_and_extracts(setup):
    store, cfg, run = setup
    compute_cache(store, run / "flow", cfg.flow, progress=False)
    ck = stage1.train(cfg, run, progress=False)
    assert ck.name == "step_000002"
    assert (ck / "flow_decoder.safetensors").exists()
    m = json.loads((run / "stage1" / "val_metrics.json").read_text())
    assert m["val_transitions"] == 9 and np.isfinite(m["flow_l1"])
    # resume: 2 more steps continue from step 2
    cfg4 = apply_overrides(cfg, ["train1.steps=4"])
    ck4 = stage1.train(cfg4, run, resume=True, progress=False)
    assert ck4.name == "step_000004"
    state = json.loads((ck4 / "train_state.json").read_text())
    assert state["step"] == 4

    # frozen flow decoder for Stage II
    dec = load_flow_decoder(run)
    assert not any(p.requires_grad for p in dec.parameters()) and not dec.training
    out = dec(torch.randn(3, cfg.tokenizer.latent_dim), torch.rand(3, 2, 3, 32, 32))
    assert out.shape == (3, 2, 2, cfg.tokenizer.decode_size, cfg.tokenizer.decode_size)
    tok, _, _ = load_tokenizer(run / "stage1")
    z = torch.randn(2, cfg.tokenizer.latent_dim)
    imgs = torch.rand(2, 2, 3, 32, 32)
    assert torch.allclose(dec(z, imgs), tok.flow_decoder(z, imgs))

    # extraction: posterior means, T-1 rows per episode, keyed to the checkpoint
    out_dir = stage1.extract_latents(cfg4, run, progress=False)
    man = json.loads((out_dir / "manifest.json").read_text())
    assert man["latent_dim"] == cfg.tokenizer.latent_dim and man["episodes"] == [0, 1, 2, 3, 4]
    src = LatentSource(out_dir)
    src.check(store, run / "stage1")
    z0 = src.read(0, 0, 100)
    assert z0.shape == (9, cfg.tokenizer.latent_dim) and z0.dtype == np.float32
    assert src.read(0, 8, 10).shape == (1, cfg.tokenizer.latent_dim)
    # equals the tokenizer's posterior mean on the same transitions
    from himem.data.sampler import WindowDataset
    from himem.flow.cache import FlowSource

    stats = json.loads((ck4 / "norm_stats.json").read_text())
    ds = WindowDataset(store, cfg.data.cameras, 2, 32, stats, episodes=[0], sources={C.FLOW: FlowSource(run / "flow")})
    batch = torch.utils.data.default_collate([ds[t] for t in range(3)])
    mu, _ = tok.encode(batch)
    assert np.allclose(mu.numpy(), z0[:3], atol=1e-5)

    # a second extraction with the same checkpoint skips every episode (files untouched)
    mt = (out_dir / "000000.safetensors").stat().st_mtime_ns
    stage1.extract_latents(cfg4, run, progress=False)
    assert (out_dir / "000000.safetensors").stat().st_mtime_ns == mt

    # stale latents are refused: another checkpoint, or a store that changed
    other = run / "other"
    (other / "checkpoints" / "x").mkdir(parents=True)
    (other / "checkpoints" / "x" / "model.safetensors").write_bytes(b"different")
    with pytest.raises(StaleCacheError, match="another tokenizer checkpoint.*himem extract-latents --run"):
        src.check(store, other / "checkpoints" / "x")
    store.append(make_episode(T=10, size=32, seed=5))
    with pytest.raises(StaleCacheError, match="store's episodes changed"):
        LatentSource(out_dir).check(EpisodeStore(store.root))


def test_cli_flow_and_extract_latents(setup, capsys):
    store, cfg, run = setup
    assert cli(["flow", "--store", str(store.root), "--run", str(run), "--preset", "tiny", "--no-progress"]) == 0
    assert (run / "flow" / "manifest.json").exists()
    stage1.train(cfg, run, progress=False)
    assert cli(["extract-latents", "--run", str(run), "--no-progress"]) == 0
    assert len(list((run / "latents").glob("0*.safetensors"))) == 5
    # a ptlflow backend without the extra: one line naming the extra
    rc = cli(["flow", "--store", str(store.root), "--out", str(run / "f2"), "--preset", "tiny", "flow.backend=dpflow",
              "flow.checkpoint=/nonexistent.ckpt", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    try:
        import ptlflow  # noqa: F401
    except ImportError:
        assert rc == 1 and len(err) == 1 and "pip install -e '.[dpflow]'" in err[0]


def test_linear_probe_r2():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(200, 4))
    y = z @ rng.normal(size=(4, 2))
    assert stage1.linear_probe_r2(z[:150], y[:150], z[150:], y[150:]) > 0.99
    assert stage1.linear_probe_r2(z[:150], rng.normal(size=(150, 2)), z[150:], rng.normal(size=(50, 2))) < 0.2


def test_evaluation_fits_its_baselines_on_a_capped_evenly_spaced_share_of_the_training_transitions(setup):
    """stage1.evaluate fits the mean flow and the probe on at most max_train training transitions (the whole set when
    it is smaller); the held-out metrics still cover every validation transition."""
    from himem.artifacts.flow import check_flow
    from himem.data.normalize import load_or_compute_stats

    store, cfg, run = setup
    compute_cache(store, run / "flow", cfg.flow, progress=False)
    stage1.train(cfg, run, progress=False)
    flow = check_flow(cfg, run, store)
    stats = load_or_compute_stats(store)
    eps = store.episode_indices()
    ds = stage1._dataset(store, cfg.data.cameras, cfg.data.image_size, stats, eps[:4], flow)
    val = stage1._dataset(store, cfg.data.cameras, cfg.data.image_size, stats, eps[4:], flow)
    model = load_tokenizer(run / "stage1")[0]
    whole = stage1.evaluate(model, ds, val)
    capped = stage1.evaluate(model, ds, val, max_train=7)
    assert whole["fit_transitions"] == len(ds) == 36 and capped["fit_transitions"] == 7
    assert capped["val_transitions"] == whole["val_transitions"] == 9
    assert capped["flow_l1"] == whole["flow_l1"] and capped["flow_l1_mean"] != whole["flow_l1_mean"]
