"""Wilson interval, summaries, tables, the policy registry, the rollout loop."""

from __future__ import annotations

import os

import numpy as np
import pytest

from himem.errors import ConfigError
from himem.eval.rollout import EpisodeResult, format_table, run_episode, summarize, wilson_interval


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(100, 100)
    assert hi == 1.0 and lo == pytest.approx(0.9630, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_summarize_and_table():
    rs = [EpisodeResult(1, True, "", 10, False, 0.1), EpisodeResult(2, False, "wrong", 4, False, 0.1),
          EpisodeResult(3, False, "", 20, True, 0.2)]
    s = summarize(rs)
    assert s["successes"] == 1 and s["episodes"] == 3 and s["mean_length"] == pytest.approx(34 / 3)
    assert s["failures"] == {"wrong": 1, "truncated": 1}
    t = format_table([{"task": "x", **s}], [("task", "task"), ("success_rate", "success"), ("ci95", "ci")])
    assert "0.333" in t and t.count("\n") == 2


class _Counter:
    """A policy that never moves: it must be failed by nothing and truncated at max_steps."""

    def __init__(self, dim):
        self.dim, self.resets = dim, 0

    def reset(self, seed=None):
        self.resets += 1

    def select_action(self, obs):
        assert set(obs) == {"images", "proprio", "instruction"}
        return np.r_[np.zeros(self.dim - 1), -1.0].astype(np.float32)


@pytest.mark.sim
def test_run_episode_truncates_and_registry():
    os.environ.setdefault("MUJOCO_GL", "egl")
    pytest.importorskip("mujoco")
    from himem.envs import make_env
    from himem.policies.registry import load_policy

    env = make_env("press_single_button", image_size=16, render=False, max_steps=12)
    pol = _Counter(env.action_dim)
    r = run_episode(pol, env, 0)
    assert pol.resets == 1 and r.truncated and not r.success and r.length == 12
    env = make_env("press_single_button", image_size=16, render=False)
    ex = load_policy("expert", env)
    assert run_episode(ex, env, 1).success
    with pytest.raises(ConfigError, match="expert"):
        load_policy("/nonexistent/ckpt", env)


@pytest.mark.sim
def test_eval_dispatches_checkpoint_dirs_to_himem_policy(tmp_path, monkeypatch):
    """A directory spec goes to HiMemPolicy.from_pretrained, and the env renders at the policy's size."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    pytest.importorskip("mujoco")
    hp = pytest.importorskip("himem.policies.himem_policy")
    from himem.cli.eval import evaluate

    seen = {}

    class Still(_Counter):
        image_size = 16

        def select_action(self, obs):
            seen["size"] = obs["images"]["front"].shape[0]
            return super().select_action(obs)

    monkeypatch.setattr(hp.HiMemPolicy, "from_pretrained", classmethod(lambda cls, path, **kw: seen.setdefault("path", path) and Still(4)))
    res = evaluate(str(tmp_path), "press_single_button", 2, progress=False, max_steps=5)
    assert seen["path"] == tmp_path and seen["size"] == 16 and res["env"]["image_size"] == 16
    assert res["success_rate"] == 0.0 and res["seeds"] == [1_000_000, 1_000_001]
