"""Training-time augmentation: random shifts and colour jitter, one draw per sequence and view, keyed by the step."""

import dataclasses

import pytest
import torch

from himem import constants as C
from himem.config import get_preset
from himem.config.data import DataConfig
from himem.data.augment import _RGB2YIQ, Augment, batch_transform, training_transform
from himem.errors import ConfigError, DataError


def _frames(B=3, T=4, V=2, H=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randint(0, 256, (B, T, V, 3, H, H), generator=g).float() / 255)


def test_off_by_default_and_bad_values_name_the_field():
    assert Augment.from_config(DataConfig()) is None and training_transform(get_preset("cpu")) is None
    assert Augment.from_config(DataConfig(aug_shift=2)) == Augment(shift=2)
    with pytest.raises(ConfigError, match="data.aug_shift"):
        DataConfig(image_size=32, aug_shift=9)
    with pytest.raises(ConfigError, match="data.aug_brightness"):
        DataConfig(aug_brightness=1.5)
    with pytest.raises(ConfigError, match="data.aug_hue"):
        DataConfig(aug_hue=-0.1)


def test_shift_moves_each_sequence_and_view_by_one_integer_offset():
    x = _frames()
    y = Augment(shift=3)(x, torch.Generator().manual_seed(1))
    assert y.shape == x.shape and y.dtype == x.dtype
    pad = torch.nn.functional.pad(x.flatten(0, 2), (3, 3, 3, 3), mode="replicate").reshape(*x.shape[:3], 3, 22, 22)
    offsets = set()
    for b in range(3):
        for v in range(2):
            found = [(dy, dx) for dy in range(7) for dx in range(7)
                     if torch.equal(y[b, :, v], pad[b, :, v, :, dy : dy + 16, dx : dx + 16])]
            assert found, (b, v)  # every step of the sequence moved by the same offset, pixels copied exactly
            offsets.add(found[0])
    assert len(offsets) > 1  # the sequences and views draw their own


def test_colour_jitter_is_one_draw_per_sequence_and_view():
    x = _frames()
    y = Augment(brightness=0.4)(x * 0.5, torch.Generator().manual_seed(0))  # (x 0.5: nothing clamps)
    f = y / (x * 0.5).clamp(min=1e-6)
    mask = x > 0.05
    for b in range(3):
        for v in range(2):
            vals = f[b, :, v][mask[b, :, v]]
            assert torch.allclose(vals, vals[0].expand_as(vals), atol=1e-4)  # one factor for all steps
            assert 0.6 - 1e-4 <= float(vals[0]) <= 1.4 + 1e-4
    # hue keeps the luma; saturation and contrast stay in [0, 1]
    luma = lambda t: torch.einsum("c,btvchw->btvhw", _RGB2YIQ[0], t)
    mild = x * 0.2 + 0.4  # colours whose rotated chroma stays inside [0, 1] (nothing clamps)
    z = Augment(hue=0.5)(mild, torch.Generator().manual_seed(0))
    assert torch.allclose(luma(z), luma(mild), atol=1e-4) and not torch.allclose(z, mild, atol=1e-3)
    w = Augment(contrast=0.9, saturation=0.9, brightness=0.9)(x, torch.Generator().manual_seed(0))
    assert float(w.min()) >= 0 and float(w.max()) <= 1
    assert Augment(shift=1)(x[:, 0], torch.Generator().manual_seed(0)).shape == x[:, 0].shape  # (B, V, 3, H, W) too
    with pytest.raises(DataError, match="images must be"):
        Augment(shift=1)(x[0, 0], torch.Generator())


def test_batch_transform_is_keyed_by_seed_and_step():
    t = batch_transform(Augment(shift=2, hue=0.1), seed=0)
    batch = {C.OBS_IMAGES: _frames(), "other": torch.ones(2)}
    a, b = t(batch, step=5), t(batch, step=5)
    assert torch.equal(a[C.OBS_IMAGES], b[C.OBS_IMAGES]) and a["other"] is batch["other"]
    assert not torch.equal(t(batch, step=6)[C.OBS_IMAGES], a[C.OBS_IMAGES])
    assert not torch.equal(batch_transform(Augment(shift=2, hue=0.1), seed=1)(batch, step=5)[C.OBS_IMAGES], a[C.OBS_IMAGES])
    assert not torch.equal(t(batch, step=5, micro=1)[C.OBS_IMAGES], a[C.OBS_IMAGES])
    with pytest.raises(DataError, match="data.aug_"):
        t({C.OBS_CONV_STEM: torch.zeros(1)}, step=0)


def test_stage3_trains_on_augmented_frames_and_resumes_exactly(tmp_path, monkeypatch):
    """With data.aug_* on, Stage III drops the conv stem cache (the frozen stages must see the augmented frames), the
    model sees frames that differ from the store's, and a run stopped and resumed trains exactly as one that never
    stopped (the draws are keyed by the step)."""
    from tests.stages.test_stage3 import setup

    from himem.models.himem_wam import HiMemWAM
    from himem.stages import stage3
    from himem.testing.standins import standin_submodules
    from himem.train.checkpoint import load_safetensors

    cfg, sources = setup(tmp_path, window=8)
    cfg.data = dataclasses.replace(cfg.data, aug_shift=2, aug_brightness=0.2, aug_hue=0.05)
    cfg.train3 = dataclasses.replace(cfg.train3, steps=4, save_every=4)
    frozen = dataclasses.replace(cfg, finetune=dataclasses.replace(cfg.finetune, freeze_conv_stages=1),
                                 policy=dataclasses.replace(cfg.policy, spatial_stage=-1))
    plain = dataclasses.replace(frozen, data=dataclasses.replace(cfg.data, aug_shift=0, aug_brightness=0, aug_hue=0))
    assert stage3.use_stem_cache(plain) and not stage3.use_stem_cache(frozen)
    seen = []
    forward = HiMemWAM.forward

    def spy(self, batch):
        seen.append((batch[C.EPISODE_INDEX].tolist(), batch[C.TIMESTEP][:, 0].tolist(), batch[C.OBS_IMAGES].clone()))
        return forward(self, batch)

    monkeypatch.setattr(HiMemWAM, "forward", spy)
    a = stage3.train(cfg, tmp_path / "a", progress=False, sources=sources, submodules_fn=standin_submodules)
    assert len(seen) == 4
    from himem.data.store import EpisodeStore

    ds = stage3.build_dataset(cfg, EpisodeStore(cfg.data.store), None, [seen[0][0][0]], sources, )
    item = next(ds[k] for k in range(len(ds)) if int(ds[k][C.TIMESTEP][0]) == seen[0][1][0])
    assert not torch.equal(seen[0][2][0], item[C.OBS_IMAGES])  # the model saw augmented frames
    stage3.train(cfg, tmp_path / "b", progress=False, stop_at=2, sources=sources, submodules_fn=standin_submodules)
    b = stage3.train(cfg, tmp_path / "b", resume=True, progress=False, sources=sources, submodules_fn=standin_submodules)
    assert torch.equal(seen[2][2], seen[4 + 2][2])  # the resumed run's first batch: the same frames, the same draw
    wa, wb = load_safetensors(a / "model.safetensors"), load_safetensors(b / "model.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
