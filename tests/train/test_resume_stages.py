"""A stage's --resume against a store that gained episodes and a config that changed the model's shapes."""

import json

import pytest
import torch

from himem.config import apply_overrides, get_preset
from himem.data.synthetic import make_episode, make_synthetic_store
from himem.errors import ConfigError
from himem.flow.cache import compute_cache
from himem.stages import stage1


@pytest.fixture()
def setup(tmp_path):
    torch.set_num_threads(1)
    store = make_synthetic_store(tmp_path / "store", episodes=5, T=8, size=32)
    cfg = apply_overrides(get_preset("tiny"), [f"data.store={store.root}", "train1.steps=2", "train1.save_every=1",
                                                "train1.batch_size=8", "data.val_fraction=0.2"])
    run = tmp_path / "run"
    compute_cache(store, run / "flow", cfg.flow, progress=False)
    return store, cfg, run


def test_stage1_resume_refuses_a_grown_store_and_keeps_the_split_and_stats_when_accepted(setup, capsys):
    store, cfg, run = setup
    ck = stage1.train(cfg, run, progress=False)
    before = json.loads((ck / "config.json").read_text())["_stage1_inputs"]
    stats = json.loads((ck / "norm_stats.json").read_text())
    for s in (70, 71):
        store.append(make_episode(T=8, size=32, seed=s))
    compute_cache(store, run / "flow", cfg.flow, progress=False)  # the flow cache follows the store
    cfg4 = apply_overrides(cfg, ["train1.steps=4"])  # extending is allowed; the data is not
    with pytest.raises(ConfigError) as e:
        stage1.train(cfg4, run, resume=True, progress=False)
    msg = str(e.value)
    assert msg.startswith("stage1: --resume refused") and "\n" not in msg
    assert "train episodes: 4 -> 6 episodes (added" in msg and "store fingerprint" in msg and "train1.steps" not in msg
    ck4 = stage1.train(cfg4, run, resume=True, progress=False, allow_changes=True)
    assert ck4.name == "step_000004" and "keeping the checkpoint's normalisation stats" in capsys.readouterr().err
    after = json.loads((ck4 / "config.json").read_text())["_stage1_inputs"]
    assert after["train_episodes"] == before["train_episodes"] and after["val_episodes"] == before["val_episodes"]
    assert after["store_fingerprint"] == store.fingerprint() != before["store_fingerprint"]
    assert json.loads((ck4 / "norm_stats.json").read_text()) == stats  # not the grown store's


def test_stage1_latent_dim_change_is_a_named_error(setup):
    _store, cfg, run = setup
    stage1.train(cfg, run, progress=False)
    wider = apply_overrides(cfg, [f"tokenizer.latent_dim={2 * cfg.tokenizer.latent_dim}"])
    d = cfg.tokenizer.latent_dim
    with pytest.raises(ConfigError, match=rf"tokenizer\.latent_dim: {d} -> {2 * d}"):
        stage1.train(wider, run, resume=True, progress=False)
    with pytest.raises(ConfigError) as e:
        stage1.train(wider, run, resume=True, progress=False, allow_changes=True)
    msg = str(e.value)
    assert "in the checkpoint but" in msg and f"likely from tokenizer.latent_dim ({d} -> {2 * d})" in msg
    assert f"set tokenizer.latent_dim={d} to resume" in msg
