"""Typed configs: presets, overrides, did-you-mean errors, JSON round trips."""

import pytest

from himem.config import PRESET_NAMES, HiMemConfig, apply_overrides, from_dict, get_preset, to_dict
from himem.errors import ConfigError


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_build_and_round_trip(name):
    cfg = get_preset(name)
    assert cfg.preset == name
    assert from_dict(HiMemConfig, to_dict(cfg)) == cfg


def test_unknown_preset_suggests_closest():
    with pytest.raises(ConfigError, match=r"unknown preset 'cpuu' \(did you mean 'cpu'\?\)"):
        get_preset("cpuu")


def test_overrides_are_typed_and_validated():
    cfg = apply_overrides(get_preset("tiny"), ["train1.lr=0.01", "data.cameras=front", "data.in_memory=false", "seed=3"])
    assert cfg.train1.lr == 0.01 and cfg.data.cameras == ["front"] and cfg.data.in_memory is False and cfg.seed == 3
    with pytest.raises(ConfigError, match=r"did you mean 'train1.lr'"):
        apply_overrides(cfg, ["train1.lrr=0.1"])
    with pytest.raises(ConfigError, match=r"train1.steps: expected int"):
        apply_overrides(cfg, ["train1.steps=ten"])
    with pytest.raises(ConfigError, match=r"data.image_size: expected 16..1024"):
        apply_overrides(cfg, ["data.image_size=4"])
    with pytest.raises(ConfigError, match=r"memory.freeze_conv_stages: expected >= 0"):
        apply_overrides(cfg, ["memory.freeze_conv_stages=-1"])
    with pytest.raises(ConfigError, match=r"unknown field 'bogus'"):
        from_dict(HiMemConfig, {"bogus": 1})
