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
    with pytest.raises(ConfigError, match=r"finetune.freeze_conv_stages: expected >= 0"):
        apply_overrides(cfg, ["finetune.freeze_conv_stages=-1"])
    with pytest.raises(ConfigError, match=r"unknown field 'bogus'"):
        from_dict(HiMemConfig, {"bogus": 1})


def test_the_paper_preset_carries_the_bank_across_its_windows_and_the_others_do_not():
    paper = get_preset("paper")
    assert paper.memory.carry_across_windows and paper.data.window == 64 and paper.train3.group_by_length == 0
    assert not any(get_preset(n).memory.carry_across_windows for n in PRESET_NAMES if n != "paper")
    with pytest.raises(ConfigError, match=r"memory.carry_across_windows: .*data.window=0 trains on whole episodes"):
        apply_overrides(paper, ["data.window=0"])
    with pytest.raises(ConfigError, match=r"memory.carry_across_windows: .*train3.group_by_length=16"):
        apply_overrides(paper, ["train3.group_by_length=16"])
    whole = apply_overrides(paper, ["data.window=0", "memory.carry_across_windows=false"])  # the other fix: whole episodes
    assert whole.data.window == 0 and not whole.memory.carry_across_windows
    assert apply_overrides(paper, ["memory.enabled=false"]).memory.carry_across_windows  # --no-memory: the same batches


# What `himem quickstart` trained before the quickstart preset existed: the cpu preset, then these overrides
# (himem.quickstart.run.PRESET_OVERRIDES["cpu"], removed). The quickstart preset must be this config, value for value.
QUICKSTART_OVERRIDES_BEFORE_THE_PRESET = [
    "data.image_size=32", "data.window=0",
    "train1.steps=300", "train1.batch_size=32",
    "skills.steps=300", "train2.steps=600", "train2.batch_size=32",
    "train3.steps=2400", "train3.batch_size=8", "memory.teacher_warmup_steps=300",
]


# What the quickstart preset has changed since: its Stage III budget (docs/stage3.md, "Where the cpu and quickstart
# settings come from")
QUICKSTART_CHANGES_SINCE = ["train3.steps=1000", "train3.lr=1e-3", "memory.fixed_point_iters=2",
                            "memory.teacher_warmup_steps=200"]


def test_the_quickstart_preset_is_the_cpu_preset_with_the_quickstarts_former_overrides():
    import json

    before = to_dict(apply_overrides(get_preset("cpu"), QUICKSTART_OVERRIDES_BEFORE_THE_PRESET + QUICKSTART_CHANGES_SINCE))
    now = to_dict(get_preset("quickstart"))
    assert (before.pop("preset"), now.pop("preset")) == ("cpu", "quickstart")
    # JSON text, so an int that became a float (300 -> 300.0) or a list that became a tuple is a difference too
    assert json.dumps(now, sort_keys=True) == json.dumps(before, sort_keys=True)
    assert now == before


def test_budget_scale_multiplies_every_step_count_and_nothing_else():
    from himem.config import BUDGET_STEPS, budget_steps, scaled_budget

    cfg = get_preset("quickstart")
    base = budget_steps(cfg)
    assert set(base) == set(BUDGET_STEPS) and base["train3.steps"] == 1000 and all(n > 0 for n in base.values())
    assert scaled_budget(cfg, 1.0) == []
    scaled = apply_overrides(cfg, scaled_budget(cfg, 2.5))
    assert budget_steps(scaled) == {k: round(n * 2.5) for k, n in base.items()}
    a, b = to_dict(cfg), to_dict(scaled)
    for key in BUDGET_STEPS:  # every other field is unchanged
        section, name = key.split(".")
        a[section].pop(name), b[section].pop(name)
    assert a == b
    tiny = get_preset("tiny")
    assert budget_steps(apply_overrides(tiny, scaled_budget(tiny, 0.01)))["train1.steps"] == 1  # >= 1 stays >= 1
    with pytest.raises(ConfigError, match="--budget-scale must be > 0"):
        scaled_budget(cfg, 0.0)


# ---- the memory section's former fields (HiMemConfig.MOVED_KEYS) ------------------------------------------------------
def test_every_moved_key_names_a_field_at_its_new_place_and_none_at_its_old():
    from himem.config import MOVED_KEYS
    from himem.config.base import flat_keys

    keys = set(flat_keys(get_preset("cpu")))
    assert set(MOVED_KEYS.values()) <= keys and not set(MOVED_KEYS) & keys
    assert len(set(MOVED_KEYS.values())) == len(MOVED_KEYS)


@pytest.mark.parametrize("name", ["cpu", "rmbench", "paper"])
def test_a_config_json_in_the_old_layout_loads_to_the_same_config(name, tmp_path):
    """config.json files written before the split hold decoder, inference, subgoal and finetune fields under memory;
    they load (from_dict, `--config`, HiMemPolicy) to the config written now, and are not changed on disk."""
    import argparse
    import json

    from himem.cli.common import load_config
    from himem.testing.configs import old_layout

    cfg = apply_overrides(get_preset(name), ["decoder.kind=gmm", "finetune.chunk_discount=0.3", "inference.n_action_steps=4"])
    old = old_layout(to_dict(cfg))
    assert old["memory"]["decoder"] == "gmm" and old["memory"]["chunk_discount"] == 0.3 and "finetune" not in old
    assert from_dict(HiMemConfig, old) == cfg
    (tmp_path / "config.json").write_text(json.dumps({**old, "_checkpoint": {"step": 3}}))
    args = argparse.Namespace(config=str(tmp_path), preset="cpu", overrides=[], store=None)
    assert load_config(args) == cfg
    assert json.loads((tmp_path / "config.json").read_text())["memory"]["decoder"] == "gmm"


def test_an_old_key_beside_its_new_key_must_agree():
    from himem.testing.configs import old_layout

    d = to_dict(get_preset("tiny"))
    both = old_layout(d) | {"decoder": {"kind": "deterministic"}}
    assert from_dict(HiMemConfig, both) == get_preset("tiny")  # the same value twice
    both["memory"]["decoder"] = "gmm"
    with pytest.raises(ConfigError, match=r"memory.decoder='gmm' \(the older name of decoder.kind\) and "
                                          r"decoder.kind='deterministic' disagree; keep only decoder.kind"):
        from_dict(HiMemConfig, both)


def test_an_override_with_an_old_name_sets_the_new_key_with_a_warning():
    cfg = get_preset("tiny")
    new = apply_overrides(cfg, ["decoder.kind=gmm", "subgoal.gripper_dims=3,7", "finetune.freeze_encoder=true"])
    with pytest.warns(FutureWarning) as rec:
        old = apply_overrides(cfg, ["memory.decoder=gmm", "--memory.gripper_dims=3,7", "memory.freeze_encoder=true"])
    assert old == new
    assert [str(w.message).split(":")[0] for w in rec] == [
        "config key 'memory.decoder' is now 'decoder.kind'", "config key 'memory.gripper_dims' is now 'subgoal.gripper_dims'",
        "config key 'memory.freeze_encoder' is now 'finetune.freeze_encoder'"]
    assert "write decoder.kind=gmm" in str(rec[0].message)
    with pytest.raises(ConfigError, match=r"finetune.chunk_discount: expected in \(0, 1\]"), pytest.warns(FutureWarning):
        apply_overrides(cfg, ["memory.chunk_discount=0"])  # validated as the new key
    with pytest.raises(ConfigError, match=r"unknown config key 'memory.decoder_hiden'"):  # a typo is still an error
        apply_overrides(cfg, ["memory.decoder_hiden=3"])
