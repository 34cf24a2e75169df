"""The cue-swap test tells a policy that uses the cue from one that cannot."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("mujoco")

from himem.errors import ConfigError
from himem.eval.cue_swap import cue_swap

pytestmark = pytest.mark.sim


class CueBlind:
    """Replays the expert of a shadow episode that always has cue 0: it never looks at the real cue."""

    def __init__(self, env):
        self.task = env.unwrapped.task.name

    def reset(self, seed=None):
        from himem.envs import make_env
        from himem.envs.experts import make_expert

        self.shadow = make_env(self.task, image_size=16, render=False)
        self.shadow.reset(seed=seed, options={"cue": 0})
        self.ex = make_expert(self.shadow)
        self.ex.reset(seed)

    def select_action(self, obs):
        a = self.ex.select_action(None)
        self.shadow.step(a)
        return a


def cue_blind(env):
    return CueBlind(env)


@pytest.mark.parametrize("task", ["observe_and_pick_up", "put_back_block"])
def test_expert_uses_the_cue_and_a_cue_blind_policy_cannot(task):
    r = cue_swap("expert", task, layouts=2, image_size=24)
    assert r["multi_cue_layouts"] == 2 and r["mean_success"] == 1.0
    assert all(len(row["cues"]) >= 3 for row in r["rows"])
    b = cue_swap(f"{__name__}:cue_blind", task, layouts=2, image_size=24)
    assert b["multi_cue_layouts"] == 0
    assert [sum(row["success_per_cue"]) for row in b["rows"]] == [1, 1]  # exactly the cue it replays
    assert b["mean_success"] == pytest.approx(b["cue_blind_bound"])


def test_cue_swap_rejects_markov_tasks():
    with pytest.raises(ConfigError, match="Markov"):
        cue_swap("expert", "pick_place", layouts=1)
