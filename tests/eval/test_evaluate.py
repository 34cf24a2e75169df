"""himem eval: parallel workers, latency, traces, videos with the memory overlay, results JSON, robustness grid."""

from __future__ import annotations

import argparse
import json
import os
import typing

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("mujoco")

from himem.errors import ConfigError
from himem.eval.rollout import run_episode
from himem.eval.video import WRITE_RGB, boundaries, render_frames, write_mp4

pytestmark = pytest.mark.sim


class MemoryStandIn:
    """The scripted expert plus a fake memory: writes every 3rd step, a gate ramp, a new chunk every 5 steps."""

    def __init__(self, env):
        from himem.envs.experts import make_expert

        self.ex, self.t = make_expert(env), 0
        self.config_dict = {"kind": "stand_in", "write_every": 3}

    def reset(self, seed=None):
        self.ex.reset(seed)
        self.t = 0

    def select_action(self, obs):
        self.t += 1
        return self.ex.select_action(obs)

    def step_info(self):
        t = self.t - 1
        return {"memory_write": t % 3 == 0, "write_gate": np.float32((t % 10) / 10), "read_gate": 0.5,
                "boundary_prob": float(t % 5 == 0), "bank_size": t // 3 + 1, "new_chunk": t % 5 == 0}


def test_workers_give_identical_results_and_json_fields():
    from himem.eval import evaluate

    kw = {"image_size": 16, "render": False, "progress": False}
    one = evaluate("expert", "press_button", 4, workers=1, **kw)
    two = evaluate("expert", "press_button", 4, workers=2, **kw)
    key = lambda res: [(r["seed"], r["success"], r["length"]) for r in res["per_episode"]]
    assert key(one) == key(two) and two["workers"] == 2
    assert len({r["length"] for r in one["per_episode"]}) > 1  # the cue changes the length: the order matters
    assert one["seeds"] == [1_000_000 + i for i in range(4)] and one["success_rate"] == 1.0
    assert one["policy_config"] == {"kind": "scripted_expert"} and one["env"]["image_size"] == 16
    assert set(one["latency_ms"]) == {"mean", "p50", "p95"} and one["latency_ms"]["p95"] >= one["latency_ms"]["p50"] > 0
    assert {"himem_version", "wall_seconds", "ci95", "env_kwargs"} <= set(one)
    json.dumps(one)


def test_trace_and_overlay_from_step_info(tmp_path):
    from himem.envs import make_env

    env = make_env("press_single_button", image_size=16)
    pol = MemoryStandIn(env)
    frames: list = []
    r = run_episode(pol, env, 3, record=True, frames=frames)
    tr = r.trace
    assert r.success and len(frames) == r.length + 1
    assert all(len(tr[k]) == r.length for k in ("memory_write", "write_gate", "bank_size", "new_chunk", "phase"))
    assert tr["memory_write"][:4] == [True, False, False, True] and isinstance(tr["write_gate"][1], float)
    pics = render_frames(frames, tr, r.success, r.failure_reason)
    assert len(pics) == len(frames) and pics[0].shape[0] % 16 == 0 and pics[0].shape[1] % 16 == 0
    assert pics[0].shape[1] >= 2 * 192  # two cameras side by side, upscaled
    assert tuple(pics[0][1, 1]) == WRITE_RGB and tuple(pics[1][1, 1]) != WRITE_RGB  # border on write steps only
    assert np.any(np.all(pics[0] == WRITE_RGB, axis=-1)[200:])  # write ticks in the timeline strip
    path = write_mp4(tmp_path / "ep.mp4", pics)
    import imageio.v2 as imageio

    got = [f for f in imageio.get_reader(path)]
    assert len(got) == len(pics) and got[0].shape == pics[0].shape


def test_boundaries_from_expert_phases_or_new_chunk():
    assert boundaries({"phase": [0, 0, 1, 1, 2]}, 5).tolist() == [False, False, True, False, True]
    assert boundaries({"phase": [0, 0, 1], "new_chunk": [True, False, None]}, 3).tolist() == [True, False, False]
    assert not boundaries(None, 3).any()


def test_cli_eval_videos_trace_json_and_perturb(tmp_path, capsys):
    from himem.cli import eval as cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    out = tmp_path / "res.json"
    args = p.parse_args(["--policy", "expert", "--task", "press_single_button", "--episodes", "2", "--workers", "1",
                         "--image-size", "16", "--videos", "1", "--perturb", "noise:1", "--out", str(out), "--no-progress"])
    assert cli.main(args) == 0
    res = json.loads(out.read_text())
    assert "p95 ms" in capsys.readouterr().out
    assert len(res["videos"]) == 1 and os.path.getsize(res["videos"][0]) > 0
    assert "trace" in res["per_episode"][0] and "trace" not in res["per_episode"][1]  # traces of video episodes only
    assert res["per_episode"][0]["trace"]["phase"][0] >= 0 and res["env"]["perturb"]["image_noise"] == 4.0
    ev = res["per_episode"][0]["trace"]["events"]  # what each step did: the expert presses its button once (press_single_button: button2)
    assert len(ev) == res["per_episode"][0]["length"] and [e for e in ev if e] == ["press:button2"]
    with pytest.raises(ConfigError, match="video_dir"):
        from himem.eval import evaluate

        evaluate("expert", "press_single_button", 1, workers=1, videos=1, progress=False)


def test_robustness_grid_table():
    from himem.eval import robustness

    res = robustness("expert", tasks=["press_single_button"], dims=["noise", "layout"], levels=[1, 3], episodes=2,
                     workers=1, progress=False, image_size=16)
    g = res["grid"]["press_single_button"]
    assert g["noise"] == {"0": 1.0, "1": 1.0, "3": 1.0} and set(g["layout"]) == {"0", "1", "3"}
    assert len(res["rows"]) == 1 + 2 * 2 and res["rows"][-1]["perturb"]["distractors"] == 5
    assert "level 3" in res["text"] and res["text"].count("\n") == 3
    assert res["policy_config"] == {"kind": "scripted_expert"}  # the result file says what was evaluated
    with pytest.raises(ConfigError, match="did you mean"):
        robustness("expert", tasks=["press_single_button"], dims=["nosie"], episodes=1, workers=1)


def test_module_factory_spec_traces_step_info(tmp_path):
    """A 'module:factory' policy with step_info(): traces and config reach the results, the overlay video is written."""
    from himem.eval import evaluate

    res = evaluate(f"{__name__}:MemoryStandIn", "press_single_button", 2, workers=1, trace=True, videos=1,
                   video_dir=tmp_path, progress=False, image_size=16)
    assert res["policy_config"] == {"kind": "stand_in", "write_every": 3}
    for ep in res["per_episode"]:
        tr = ep["trace"]
        assert len(tr["memory_write"]) == ep["length"] and tr["bank_size"][3] == 2 and tr["new_chunk"][0] is True
    assert res["videos"] == [str(tmp_path / "press_single_button_seed1000000.mp4")]
    with pytest.raises(ConfigError, match="cannot import"):
        evaluate("no_such_module_xyz:Policy", "press_single_button", 1, workers=1, progress=False)


class CumulativeTrace(MemoryStandIn):
    """No step_info: a HiMemPolicy-style cumulative memory_trace, with a model step only every other env step."""

    step_info = None

    @property
    def memory_trace(self):
        n = (self.t + 1) // 2  # model steps so far
        return {"enabled": np.array(True), "written": np.arange(n) % 2 == 0, "alpha_w": np.linspace(0, 1, n),
                "alpha_r": np.full(n, 0.25), "bank_size": np.arange(n) // 2 + 1}


def test_memory_trace_fallback():
    from himem.envs import make_env

    env = make_env("press_single_button", image_size=16, render=False)
    r = run_episode(CumulativeTrace(env), env, 0, record=True)
    tr = r.trace
    # env steps 1, 3, 5, ... run a model step; model steps 0, 2, 4 write
    assert tr["memory_write"][:6] == [True, False, False, False, True, False]
    assert tr["read_gate"][0] == 0.25 and tr["read_gate"][1] is None and tr["bank_size"][:3] == [1, 1, 1]


class HoldStill:
    """A served policy: zero actions, and what it was reset with (one instance per connection)."""

    seeds: typing.ClassVar[list] = []

    def reset(self, seed=None):
        HoldStill.seeds.append(seed)

    def select_action(self, obs):
        assert obs["images"]["front"].shape == (24, 24, 3)  # the env rendered at the size the metadata gave
        return np.zeros(4, np.float32)


def test_policy_served_over_websockets_is_evaluated(tmp_path):
    """--policy ws://HOST:PORT: each worker gets its own session; frame size and config come from the handshake."""
    pytest.importorskip("websockets")
    from himem.eval import evaluate
    from himem.serve.server import PolicyServer

    meta = {"image_size": 24, "config": {"kind": "hold_still"}}
    with PolicyServer(HoldStill, metadata=meta, port=0) as srv:
        res = evaluate(f"ws://127.0.0.1:{srv.port}", "press_single_button", 3, workers=1, progress=False)
        assert res["env"]["image_size"] == 24 and res["policy_config"] == {"kind": "hold_still"}
        assert res["success_rate"] == 0.0 and HoldStill.seeds == [1_000_000, 1_000_001, 1_000_002]
        assert srv.sessions == 1
        two = evaluate(f"ws://127.0.0.1:{srv.port}", "press_single_button", 2, workers=2, progress=False)
        assert two["episodes"] == 2 and srv.sessions == 3  # one more connection per worker
    with pytest.raises(ConfigError, match="cannot reach a policy server"):
        evaluate(f"ws://127.0.0.1:{srv.port}", "press_single_button", 1, workers=1, progress=False)
