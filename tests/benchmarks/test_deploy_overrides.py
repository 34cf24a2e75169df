"""benchmarks/probes/deploy_overrides.py: a checkpoint copy with deployment settings changed loads with them and the
same weights; training-shape keys and invalid values are refused by name."""

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from himem.errors import ConfigError
from himem.policies.himem_policy import HiMemPolicy
from himem.testing.policy import make_policy
from himem.testing.standins import standin_submodules

ROOT = Path(__file__).resolve().parents[2]


def _probe():
    spec = importlib.util.spec_from_file_location("deploy_overrides", ROOT / "benchmarks" / "probes" / "deploy_overrides.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_the_copy_loads_with_the_new_settings_and_the_same_weights(tmp_path, capsys):
    mod = _probe()
    src = make_policy().save_pretrained(tmp_path / "ck")
    mod.main([str(src), str(tmp_path / "out"), "memory.write_threshold=0.9", "memory.max_tokens=7"])
    assert "memory.write_threshold=0.9" in capsys.readouterr().out
    a = HiMemPolicy.from_pretrained(src, submodules_fn=standin_submodules)
    b = HiMemPolicy.from_pretrained(tmp_path / "out", submodules_fn=standin_submodules)
    assert (b.cfg.memory.write_threshold, b.cfg.memory.max_tokens) == (0.9, 7)
    assert a.cfg.memory.write_threshold == 0.5 and b.model.mcfg.write_threshold == 0.9 and b.model.memory.cfg.max_tokens == 7
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert a.norm_stats == b.norm_stats


def test_training_keys_and_bad_values_are_refused_by_name(tmp_path):
    mod = _probe()
    src = make_policy().save_pretrained(tmp_path / "ck")
    with pytest.raises(ConfigError, match=r"memory\.token_dim=8.*retrain"):
        mod.deploy_copy(src, tmp_path / "o1", ["memory.token_dim=8"])
    with pytest.raises(ConfigError, match="memory.write_threshold"):
        mod.deploy_copy(src, tmp_path / "o2", ["memory.write_threshold=1.5"])
    with pytest.raises(SystemExit, match="deploy_overrides: override 'policy.hidden_dim=4'"):
        mod.main([str(src), str(tmp_path / "o3"), "policy.hidden_dim=4"])
