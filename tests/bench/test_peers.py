"""``himem bench peers``: the budget arithmetic, the log parsing, the results and report assembly, the markers and the
errors (fast); and (slow) the whole command with --tiny on a fake quickstart directory, which needs .venv-lerobot
(`make env-lerobot`) and fails, with that fix named, where it is missing."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from himem.bench import peers as P
from himem.errors import ConfigError, DataError

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_ENV = ROOT / ".venv-lerobot"
TASK = "observe_and_pick_up"


def _results(tasks=(TASK,), episodes=1, step_seconds=None, extra_tasks=None) -> dict:
    secs = {"stage1": 100.0, "extract_latents": 50.0, "stage2": 300.0, "stage3_himem": 1000.0, "stage3_no_memory": 700.0,
            "flow": 60.0} if step_seconds is None else step_seconds
    t = {"memory": "M1", "episodes": episodes, "demonstrations": 2, "success": {"himem": 1.0, "no_memory": 0.0},
         "ci95": {"himem": [0.2, 1.0], "no_memory": [0.0, 0.8]}, "mean_length": {"himem": 30.0, "no_memory": 40.0},
         "latency_ms": {"himem": 12.0, "no_memory": 10.0},
         "cue_swap": {"himem": {"layouts": 1, "multi_cue_layouts": 1, "mean_success": 1.0, "cue_blind_bound": 0.25},
                      "no_memory": {"layouts": 1, "multi_cue_layouts": 0, "mean_success": 0.25, "cue_blind_bound": 0.25}}}
    return {"tasks": {name: json.loads(json.dumps(t)) for name in tasks} | (extra_tasks or {}), "wall_seconds": 99.0,
            "config": {"preset": "quickstart", "data": {"image_size": 32, "cameras": ["front", "wrist"]}},
            "quickstart": {"tasks": list(tasks), "eval_episodes": episodes, "cue_swap_layouts": 1, "videos": 0,
                           "variants": ["himem", "no_memory"]},
            "step_seconds": secs}


def _fake_dirs(qdir: Path, results: dict | None = None) -> Path:
    """The files read_quickstart looks at, without a real store or checkpoint."""
    (qdir / "data").mkdir(parents=True)
    (qdir / "data" / "store.json").write_text("{}")
    _fake_checkpoint(qdir)
    (qdir / "results.json").write_text(json.dumps(_results() if results is None else results))
    return qdir


def _fake_checkpoint(qdir: Path, step: int = 7) -> Path:
    c = qdir / "run" / "stage3" / "checkpoints" / f"step_{step:06d}"
    c.mkdir(parents=True)
    for f in ("model.safetensors", "train_state.json"):
        (c / f).write_text("{}")
    return c


def _fake_env(path: Path) -> Path:
    (path / "bin").mkdir(parents=True)
    for x in ("python", "lerobot-train"):
        (path / "bin" / x).write_text("")
    return path


# ---- the inputs ---------------------------------------------------------------------------------------------------------
def test_a_directory_that_is_not_a_finished_quickstart_is_named_with_the_fix(tmp_path):
    with pytest.raises(ConfigError, match="no such directory.*make quickstart"):
        P.read_quickstart(tmp_path / "nope")
    (tmp_path / "q").mkdir()
    with pytest.raises(ConfigError, match=r"no results.json, so the quickstart has not finished; re-run `himem quickstart"):
        P.read_quickstart(tmp_path / "q")
    (tmp_path / "q" / "results.json").write_text(json.dumps({"tasks": {}, "config": {}, "metaworld": {}}))
    with pytest.raises(ConfigError, match=r"no 'quickstart' field; expected a `himem quickstart` results.json"):
        P.read_quickstart(tmp_path / "q")
    r = _results()
    del r["config"]["data"]["image_size"]
    (tmp_path / "q" / "results.json").write_text(json.dumps(r))
    with pytest.raises(ConfigError, match=r"no config.data.image_size"):
        P.read_quickstart(tmp_path / "q")
    (tmp_path / "q" / "results.json").write_text(json.dumps(_results()))
    with pytest.raises(ConfigError, match=r"no store at .*data"):
        P.read_quickstart(tmp_path / "q")
    (tmp_path / "q" / "data").mkdir()
    (tmp_path / "q" / "data" / "store.json").write_text("{}")
    with pytest.raises(ConfigError, match=r"no himem Stage III checkpoint in .*run/stage3"):
        P.read_quickstart(tmp_path / "q")
    ck = _fake_checkpoint(tmp_path / "q")
    q = P.read_quickstart(tmp_path / "q")
    assert q.checkpoint == ck  # the newest complete one, without a marker
    newer = _fake_checkpoint(tmp_path / "q", step=9)
    assert P.read_quickstart(tmp_path / "q").checkpoint == newer
    (tmp_path / "q" / ".done").mkdir()
    (tmp_path / "q" / ".done" / "stage3_himem").write_text(json.dumps("runs/elsewhere/run/stage3/checkpoints/step_000007"))
    assert P.read_quickstart(tmp_path / "q").checkpoint == ck  # the one it evaluated, under QDIR when recorded elsewhere
    assert q.tasks == [TASK] and q.eval_episodes == 1 and q.cue_swap_layouts == 1 and q.image_size == 32
    assert q.cameras == ["front", "wrist"] and q.train_seconds == {"stage1": 100.0, "extract_latents": 50.0,
                                                                  "stage2": 300.0, "stage3_himem": 1000.0}


def test_himem_training_time_is_stage1_latents_stage2_and_stage3_of_himem(tmp_path):
    q = P.read_quickstart(_fake_dirs(tmp_path / "q"))
    b = P.himem_train_seconds(q, None)
    assert b["seconds"] == 1450.0  # not the flow (60), not the no_memory variant (700)
    assert "stage1 + extract_latents + stage2 + stage3_himem" in b["source"]
    assert P.himem_train_seconds(q, 123.0)["seconds"] == 123.0
    q2 = P.read_quickstart(_fake_dirs(tmp_path / "q2", _results(step_seconds={"stage3_himem": 5.0})))
    with pytest.raises(ConfigError, match=r"no stage1, extract_latents, stage2 .*--train-seconds S"):
        P.himem_train_seconds(q2, None)


def test_a_missing_lerobot_env_names_make_env_lerobot(tmp_path):
    with pytest.raises(ConfigError, match=r"--lerobot-env .*nope: no LeRobot environment there.*`make env-lerobot`"):
        P.lerobot_env(tmp_path / "nope")
    env = P.lerobot_env(_fake_env(tmp_path / "env"))
    assert env.train.name == "lerobot-train" and (env.scripts / "serve_policy.py").is_file()
    # the command itself refuses before it creates anything under --out
    opts = P.PeersOptions(quickstart=_fake_dirs(tmp_path / "q"), out=tmp_path / "out", lerobot_env=tmp_path / "nope")
    with pytest.raises(ConfigError, match="make env-lerobot"):
        P.run(opts)
    assert not (tmp_path / "out").exists()


def test_options_are_checked_by_name():
    q = Path("q")
    with pytest.raises(ConfigError, match=r"unknown policy 'dp'"):
        P.PeersOptions(quickstart=q, out=q, policies=("act", "dp"))
    with pytest.raises(ConfigError, match=r"did you mean 'diffusion'"):
        P.PeersOptions(quickstart=q, out=q, policies=("difusion",))
    with pytest.raises(ConfigError, match=r"--multipliers"):
        P.PeersOptions(quickstart=q, out=q, multipliers=(1.0, 0.0))
    with pytest.raises(ConfigError, match=r"--probe-warmup 5: expected 0 <= warmup < --probe-steps \(5\)"):
        P.PeersOptions(quickstart=q, out=q, probe_steps=5, probe_warmup=5)
    with pytest.raises(ConfigError, match=r"--parallel: expected >= 1"):
        P.PeersOptions(quickstart=q, out=q, parallel=0)
    with pytest.raises(ConfigError, match=r"--sizes: unknown sizes 'cpus'.*did you mean 'cpu'"):
        P.PeersOptions(quickstart=q, out=q, sizes="cpus")
    with pytest.raises(ConfigError, match=r"--tiny with --sizes cpu"):
        P.PeersOptions(quickstart=q, out=q, sizes="cpu", tiny=True)
    assert P.PeersOptions(quickstart=q, out=q).batch() == 8 and P.PeersOptions(quickstart=q, out=q, tiny=True).batch() == 2
    assert [P.key_of("act", 1.0), P.key_of("act", 4.0), P.key_of("diffusion", 0.5)] == ["act", "act_4x", "diffusion_0.5x"]


# ---- lerobot-train: the log, the probe, the plan -------------------------------------------------------------------------
LOG = """INFO 2026-12-16 17:27:16 ot_train.py:447 num_learnable_params=11320852 (11M)
Training:  25%|##5  | 1/4 [00:01<00:05,  1.72s/step]INFO 2026-12-16 17:27:18 ot_train.py:641 step:1 smpl:2 ep:0 epch:0.04 loss:30.399 grdn:221.466 lr:1.0e-05 updt_s:1.600 data_s:0.400 smp/s:1 l1_loss:1.060 kld_loss:2.934
INFO 2026-12-16 17:27:18 ot_train.py:641 step:2 smpl:4 ep:0 epch:0.07 loss:32.347 grdn:306.919 lr:1.0e-05 updt_s:0.450 data_s:0.050 smp/s:4 l1_loss:0.566 kld_loss:3.178
INFO 2026-12-16 17:27:18 ot_train.py:687 Checkpoint policy after step 2
INFO 2026-12-16 17:27:20 ot_train.py:641 step:3 smpl:6 ep:0 epch:0.11 loss:27.983 grdn:232.832 lr:1.0e-05 updt_s:0.550 data_s:0.050 smp/s:4 l1_loss:1.181 kld_loss:2.680
INFO 2026-12-16 17:27:20 ot_train.py:641 step:1K smpl:8 ep:0 epch:0.14 loss:2.5e-01 grdn:209.560 lr:1.0e-05 updt_s:0.650 data_s:0.050 smp/s:4
"""


def test_the_probe_gives_seconds_a_step_after_warmup_and_the_startup():
    rows = P.parse_train_log(LOG)
    assert [r["updt_s"] for r in rows] == [1.6, 0.45, 0.55, 0.65] and rows[-1]["loss"] == 0.25
    r = P.probe_result(LOG, wall_s=20.0, warmup=1)
    assert r["s_per_step"] == pytest.approx(0.6) and r["timed_steps"] == 3  # (0.5 + 0.6 + 0.7) / 3
    assert r["startup_s"] == pytest.approx(20.0 - 4 * 0.6)  # the process's wall less 4 steps at that rate
    with pytest.raises(DataError, match="logged 4 steps.*more than the 4 warm-up"):
        P.probe_result(LOG, wall_s=20.0, warmup=4)


def test_steps_fill_the_budget_after_the_startup():
    probe = {"s_per_step": 2.0, "startup_s": 30.0}
    p = P.plan_steps(1450.0, probe)
    assert p["steps"] == 710 and p["planned_wall_s"] == 30.0 + 710 * 2.0 <= 1450.0 < 30.0 + 711 * 2.0
    assert P.plan_steps(4 * 1450.0, probe)["steps"] == 2885
    assert P.plan_steps(10.0, probe)["steps"] == 1  # a budget shorter than the start-up still trains a step
    capped = P.plan_steps(1450.0, probe, max_steps=3)
    assert capped["steps"] == 3 and capped["capped_by_max_steps"]
    assert P.dp_warmup(150, tiny=False) == 15 and P.dp_warmup(20_000, tiny=False) == 500 and P.dp_warmup(150, tiny=True) == 0
    assert P.save_freq(700, 2.0, 30.0) == 700 and P.save_freq(3000, 2.0, 30.0) == 900 and P.save_freq(5, 100.0, 0.001) == 1


def test_train_argv_carries_every_changed_flag_and_the_users_last(tmp_path):
    env = P.lerobot_env(_fake_env(tmp_path / "env"))
    o = P.PeersOptions(quickstart=tmp_path, out=tmp_path, extra_flags={"act": ["--policy.n_action_steps=20"]})
    a = P.train_argv(env, o, "act", tmp_path / "lr", tmp_path / "o", 700, log_freq=10, save_freq=350)
    assert a[0] == str(env.train) and "--policy.type=act" in a and "--batch_size=8" in a and "--steps=700" in a
    assert set(P.COMMON_FLAGS) <= set(a) and "--save_freq=350" in a and a[-1] == "--policy.n_action_steps=20"
    d = P.train_argv(env, o, "diffusion", tmp_path / "lr", tmp_path / "o", 5, log_freq=1, save_freq=None)
    assert "--policy.use_group_norm=true" in d and "--policy.resize_shape=[96,96]" in d and "--save_checkpoint=false" in d
    t = P.train_argv(env, P.PeersOptions(quickstart=tmp_path, out=tmp_path, tiny=True), "act", tmp_path, tmp_path, 3,
                     log_freq=1, save_freq=3)
    assert "--policy.dim_model=64" in t and "--batch_size=2" in t
    cpu = P.PeersOptions(quickstart=tmp_path, out=tmp_path, sizes="cpu")
    c = P.train_argv(env, cpu, "act", tmp_path, tmp_path, 3, log_freq=1, save_freq=3)
    assert {"--policy.chunk_size=20", "--policy.n_action_steps=10", "--policy.optimizer_lr=1e-4"} <= set(c)
    assert "--batch_size=8" in c and set(P.COMMON_FLAGS) <= set(c)
    c = P.train_argv(env, cpu, "diffusion", tmp_path, tmp_path, 3, log_freq=1, save_freq=3)
    assert "--policy.resize_shape=[64,64]" in c and "--policy.resize_shape=[96,96]" not in c and "--policy.horizon=16" in c


def test_only_the_newest_lerobot_checkpoint_is_kept(tmp_path):
    c = tmp_path / "checkpoints"
    for s in ("000100", "000200", "000300"):
        (c / s / "pretrained_model").mkdir(parents=True)
    assert P.checkpoint_steps(c) == (None, [])
    (c / "last").symlink_to("000200")  # 000300 is being written: newer than last, kept
    P.prune_checkpoints(c)
    assert sorted(x.name for x in c.iterdir()) == ["000200", "000300", "last"]


def test_a_training_started_again_from_step_0_drops_the_wall_time_it_throws_away(tmp_path):
    pe = P.Peers.__new__(P.Peers)  # only what _train_job reads: no quickstart needed
    pe.o = P.PeersOptions(quickstart=tmp_path / "q", out=tmp_path / "out", progress=False)
    pe.out, pe.dataset, pe.lr = pe.o.out, tmp_path / "lerobot", P.lerobot_env(_fake_env(tmp_path / "env"))
    plan = {"steps": 100, "save_freq": 10, "planned_wall_s": 60.0}
    wall = pe.out / "train" / "act.wall.json"
    (pe.out / "train" / "act").mkdir(parents=True)  # a training killed before its first checkpoint
    wall.write_text(json.dumps({"segments": [{"start": "earlier", "from_step": 0, "seconds": 300.0}]}))
    pe._train_job("act", "act", plan, 1).on_poll(5.0)
    assert [s["seconds"] for s in json.loads(wall.read_text())["segments"]] == [5.0]
    assert not (pe.out / "train" / "act").exists()  # LeRobot refuses an existing output_dir
    # one killed after a checkpoint resumes from it: the segment that trained those steps is kept
    ck = pe.out / "train" / "act" / "checkpoints"
    (ck / "000010" / "pretrained_model").mkdir(parents=True)
    (ck / "last").symlink_to("000010")
    job = pe._train_job("act", "act", plan, 1)
    job.on_poll(7.0)
    assert "--resume=true" in job.argv
    assert [(s["from_step"], s["seconds"]) for s in json.loads(wall.read_text())["segments"]] == [(0, 5.0), (10, 7.0)]


def test_the_open_loop_check_counts_the_actions_that_would_break_the_opening_hold():
    import importlib.util

    import numpy as np

    spec = importlib.util.spec_from_file_location("open_loop_check", ROOT / "envs" / "lerobot" / "open_loop_check.py")
    ol = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ol)  # lerobot is imported inside main() only
    true = np.zeros((6, 4))
    true[:, 3] = -1.0  # gripper open
    true[4:, 0] = 0.02  # the demonstration stands still for 4 steps, then moves
    pred = true.copy()
    pred[1, 1] = 0.011  # a motion above 1 cm during the hold
    pred[3, 3] = 0.5  # a grip change during the hold
    pred[5, 3] = 0.5  # after the hold: not counted
    assert ol.opening_hold(pred, true, 0.01) == {"hold_steps": 4, "hold_broken_motion": 1, "hold_broken_grip": 1,
                                                 "hold_first_break": 1}
    assert ol.opening_hold(true, true, 0.01)["hold_first_break"] is None


# ---- markers and the experiment --------------------------------------------------------------------------------------------
def test_markers_skip_finished_steps_and_a_changed_experiment_is_refused(tmp_path, monkeypatch):
    calls = []
    s = P.Steps(tmp_path / "out")
    assert s.step("a", lambda: calls.append(1) or {"x": 1}) == {"x": 1}
    s2 = P.Steps(tmp_path / "out")  # a re-run: "a" is not run again, its result is read back
    assert s2.step("a", lambda: calls.append(2) or {"x": 2}) == {"x": 1} and calls == [1]
    assert set(s2.seconds()) == {"a"} and float((tmp_path / "out" / ".done" / "wall_seconds").read_text()) > 0
    o = P.PeersOptions(quickstart=tmp_path / "q", out=tmp_path / "out")
    P.check_same_experiment(s2, o)
    P.check_same_experiment(s2, P.PeersOptions(quickstart=tmp_path / "q", out=tmp_path / "out", parallel=1,
                                               policies=("act",), multipliers=(1.0, 2.0)))  # scheduling, more keys: fine
    with pytest.raises(ConfigError, match=r"another experiment \(batch_size: None -> 4\).*new --out"):
        P.check_same_experiment(s2, P.PeersOptions(quickstart=tmp_path / "q", out=tmp_path / "out", batch_size=4))
    with pytest.raises(ConfigError, match=r"another experiment \(sizes: 'lerobot' -> 'cpu'\)"):
        P.check_same_experiment(s2, P.PeersOptions(quickstart=tmp_path / "q", out=tmp_path / "out", sizes="cpu"))
    # a run started before --sizes existed recorded no sizes: it trained LeRobot's, and resumes with the default
    f = tmp_path / "out" / ".done" / "experiment.json"
    f.write_text(json.dumps({k: v for k, v in json.loads(f.read_text()).items() if k != "sizes"}))
    P.check_same_experiment(s2, o)


def test_a_failed_job_is_named_with_the_end_of_its_log(tmp_path):
    done = []
    ok = P.Job("ok", [sys.executable, "-c", "print('fine')"], tmp_path / "ok.log", dict(os.environ),
               on_done=lambda rc, s: done.append("ok"))
    bad = P.Job("bad", [sys.executable, "-c", "import sys; print('it broke here'); sys.exit(3)"], tmp_path / "bad.log",
                dict(os.environ), on_done=lambda rc, s: done.append("bad"))
    with pytest.raises(DataError, match=r"(?s)bad failed.*it broke here"):
        P.run_jobs([ok, bad], parallel=2, poll=0.05)
    assert done == ["ok"] and "fine" in (tmp_path / "ok.log").read_text()


# ---- results and report ------------------------------------------------------------------------------------------------------
def _eval(k, n):
    from himem.eval.rollout import wilson_interval

    return {"episodes": n, "successes": k, "success_rate": k / n, "ci95": list(wilson_interval(k, n)), "mean_length": 50.0,
            "latency_ms": {"mean": 3.0}}


def _swap(mean):
    return {"layouts": 8, "multi_cue_layouts": 2, "mean_success": mean, "cue_blind_bound": 0.25, "rows": []}


def test_results_take_the_quickstarts_shape_with_every_policy():
    q = _results(tasks=(TASK, "pick_place"), episodes=30)
    q["tasks"]["pick_place"].update(memory="markov")
    del q["tasks"]["pick_place"]["cue_swap"]
    del q["tasks"][TASK]["ci95"]["no_memory"]  # an older results.json without an interval: Wilson from the rate
    keys = ["act", "diffusion", "act_4x", "diffusion_4x"]
    evals = {k: {TASK: _eval(i + 1, 30), "pick_place": _eval(30 - i, 30)} for i, k in enumerate(keys)}
    swaps = {k: {TASK: _swap(0.25 + 0.1 * i)} for i, k in enumerate(keys)}
    r = P.assemble_results(q, [TASK, "pick_place"], keys, evals, swaps, {"budgets": {}, "wall_seconds": 5.0})
    t = r["tasks"][TASK]
    assert list(t["success"]) == ["himem", "no_memory", "act", "diffusion", "act_4x", "diffusion_4x"]
    assert t["success"]["act"] == pytest.approx(1 / 30) and t["success"]["diffusion_4x"] == pytest.approx(4 / 30)
    assert t["ci95"]["himem"] == [0.2, 1.0] and t["ci95"]["no_memory"] == [0.0, pytest.approx(0.1135, abs=1e-3)]
    assert t["episodes"] == 30 and t["memory"] == "M1" and t["latency_ms"]["act"] == 3.0
    assert set(t["cue_swap"]) == {"himem", "no_memory", *keys} and "rows" not in t["cue_swap"]["act"]
    assert "cue_swap" not in r["tasks"]["pick_place"] and r["wall_seconds"] == 5.0
    evals["act"][TASK] = _eval(1, 20)  # evaluated on other episode counts than the quickstart's: refused
    with pytest.raises(DataError, match=r"20 episodes, the quickstart's 30"):
        P.assemble_results(q, [TASK, "pick_place"], keys, evals, swaps, {})


def test_the_report_has_every_table(tmp_path):
    q = _results(episodes=30)
    keys = ["act", "diffusion", "act_4x", "diffusion_4x"]
    evals = {k: {TASK: _eval(3, 30)} for k in keys}
    swaps = {k: {TASK: _swap(0.25)} for k in keys}
    run = {"policy": "act", "multiplier": 1.0, "budget_s": 1450.0, "s_per_step": 2.0, "startup_s": 30.0, "planned_steps": 710,
           "planned_wall_s": 1450.0, "actual_wall_s": 1500.0, "actual_s_per_step": 2.05, "final_loss": 0.5}
    budgets = {"himem_train_s": 1450.0, "himem_source": "QDIR", "probe_steps": 20, "probe_warmup": 5, "parallel": 2,
               "threads": 1, "runs": {"act": run, "act_4x": run | {"multiplier": 4.0, "budget_s": 5800.0}}}
    lat = P.latency_summary(
        {"all": {"n": 10, "mean": 10.0, "p50": 9.0, "p95": 12.0, "max": 13.0}, "model_steps": {"n": 10, "mean": 10.0},
         "params": 2_000_000},
        {"threads": 1, "observations": 10, "episodes": 1, "policies": {
            "act": {"all": {"n": 10, "mean": 25.0, "p50": 3.0, "p95": 200.0, "max": 220.0},
                    "model_steps": {"n": 1, "mean": 220.0}, "params": 51_600_000}}})
    assert lat["ratio_mean"]["act/himem"] == 2.5 and lat["ratio_p50"]["act/himem"] == pytest.approx(3 / 9)
    r = P.assemble_results(q, [TASK], keys, evals, swaps, {"budgets": budgets, "latency": lat, "wall_seconds": 600.0,
                                                           "config": {"quickstart": {"dir": "runs/quickstart"}}})
    text = P.write_report(tmp_path, r).read_text()
    assert "| task | memory | episodes | HiMem-WAM | w/o memory | ACT | Diffusion Policy | ACT (4x) | Diffusion Policy (4x) |" in text
    assert f"| {TASK} | M1 | 30 | 100% [20, 100] | 0% [0, 80] | 10% [3, 26] |" in text
    assert "| *mean M1* |" in text and "## Cue swap" in text and "| 25% (2/8) |" in text
    assert "| ACT | 1x = 24.2 min | 2.00 s | 30 s | 710 | 24.2 min | 25.0 min | 2.05 s | 0.500 |" in text
    assert "| ACT (4x) | 4x = 96.7 min |" in text
    assert "| HiMem-WAM | 2.0M | 10.00 ms | 9.00 ms | 12.00 ms | 10 (10.0 ms) | 1.00x |" in text
    assert "| ACT | 51.6M | 25.00 ms | 3.00 ms | 200.00 ms | 1 (220.0 ms) | 2.50x |" in text
    assert "Wall time of this command: 10.0 min." in text
    assert "Peer sizes: LeRobot's defaults (`--sizes lerobot`)" in text
    r["config"]["peers"] = {"sizes": "cpu", "tiny": False}
    assert "Peer sizes: sized for a 2-core CPU (`--sizes cpu`)" in P.write_report(tmp_path, r).read_text()


# ---- the whole command, --tiny --------------------------------------------------------------------------------------------
def make_fake_quickstart(qdir: Path, task: str = TASK, episodes: int = 2) -> Path:
    """A quickstart directory as `himem quickstart` leaves it, without training: 2 collected demonstrations of one task,
    a random-init himem Stage III checkpoint of the quickstart preset, and a results.json with stage seconds."""
    import numpy as np

    from himem.config import apply_overrides, get_preset, to_dict
    from himem.data.store import EpisodeStore
    from himem.envs.record import collect
    from himem.models.himem_wam import HiMemWAM, ModelSpec
    from himem.policies.himem_policy import HiMemPolicy

    cfg = apply_overrides(get_preset("quickstart"), [f"data.store={qdir / 'data'}"])
    collect(task, episodes, qdir / "data", workers=1, progress=False, image_size=cfg.data.image_size,
            cameras=list(cfg.data.cameras))
    store = EpisodeStore(qdir / "data")
    spec = ModelSpec(store.proprio_dim, store.action_dim, cfg.tokenizer.latent_dim, cfg.skills.skill_dim)
    stats = {k: {"mean": np.zeros(d).tolist(), "std": np.ones(d).tolist()}
             for k, d in (("proprio", store.proprio_dim), ("action", store.action_dim))}
    ck = HiMemPolicy(HiMemWAM(cfg, spec), cfg, stats).save_pretrained(qdir / "run" / "stage3" / "checkpoints" / "step_000001")
    (ck / "train_state.json").write_text(json.dumps({"step": 1}))  # what makes a checkpoint complete
    (qdir / ".done").mkdir()
    (qdir / ".done" / "stage3_himem").write_text(json.dumps(str(ck)))
    r = _results(tasks=(task,), episodes=1)
    r["config"] = to_dict(cfg)
    r["tasks"][task]["demonstrations"] = episodes
    (qdir / "results.json").write_text(json.dumps(r))
    return qdir


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.lerobot
def test_tiny_peers_end_to_end_and_resume(tmp_path):
    """Export, probe, train ACT and Diffusion Policy at 1x and 4x for 3 steps, serve and evaluate them (1 episode, the cue
    swap on 1 layout), time them beside himem, write results.json and report.md; then a re-run resumes (nothing redone).
    Without .venv-lerobot this fails and says to run `make env-lerobot` (`make test-lerobot` builds it and runs this;
    `make test` leaves it out)."""
    assert (LEROBOT_ENV / "bin" / "lerobot-train").exists(), (
        f"{LEROBOT_ENV}: no LeRobot environment; this test needs it: run `make env-lerobot` (Python 3.12, lerobot 0.6.1)")
    qdir = make_fake_quickstart(tmp_path / "qs")
    out = tmp_path / "peers"
    argv = [sys.executable, "-m", "himem.cli.main", "bench", "peers", "--quickstart", str(qdir), "--out", str(out), "--tiny",
            "--max-steps", "3", "--probe-steps", "3", "--probe-warmup", "1", "--lerobot-env", str(LEROBOT_ENV),
            "--no-progress"]
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    r = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=tmp_path, check=False)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    t = res["tasks"][TASK]
    keys = ["act", "diffusion", "act_4x", "diffusion_4x"]
    assert list(t["success"]) == ["himem", "no_memory", *keys] and t["episodes"] == 1
    assert all(0.0 <= t["success"][k] <= 1.0 and len(t["ci95"][k]) == 2 for k in keys)
    assert set(t["cue_swap"]) == {"himem", "no_memory", *keys} and all(t["cue_swap"][k]["layouts"] == 1 for k in keys)
    b = res["budgets"]
    assert b["himem_train_s"] == 1450.0 and [b["runs"][k]["steps"] for k in keys] == [3, 3, 3, 3]
    assert b["runs"]["act_4x"]["budget_s"] == 4 * 1450.0 and all(b["runs"][k]["capped_by_max_steps"] for k in keys)
    lat = res["latency"]
    assert set(lat["policies"]) == {"himem", "act", "diffusion"} and lat["ratio_mean"]["act/himem"] > 0
    assert lat["policies"]["act"]["steps"] == lat["policies"]["himem"]["steps"] == lat["observations"] > 0
    cfg = res["config"]
    assert cfg["versions"]["peer"]["lerobot"] == "0.6.1" and "--policy.dim_model=64" in cfg["lerobot"]["argv"]["act"]
    assert cfg["lerobot"]["policy_configs"]["diffusion"]["type"] == "diffusion" and cfg["quickstart"]["options"]["tasks"] == [TASK]
    report = (out / "report.md").read_text()
    assert "ACT (4x)" in report and "## Inference latency" in report and "## Cue swap" in report
    # no trainer or server outlives the command, and only the final checkpoint (without optimizer state) is kept
    ckpts = sorted(p.name for p in (out / "train" / "act" / "checkpoints").iterdir())
    assert ckpts == ["000003", "last"] and not (out / "train" / "act" / "checkpoints" / "last" / "training_state").exists()
    # a re-run resumes: every step is skipped, the same results come out
    r2 = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=tmp_path, check=False)
    assert r2.returncode == 0, r2.stdout[-3000:] + r2.stderr[-3000:]
    assert "train_act: done" not in r2.stdout and r2.stdout.count("done already, skipping") >= 3
    again = json.loads((out / "results.json").read_text())
    assert again["tasks"] == res["tasks"] and again["budgets"]["runs"] == res["budgets"]["runs"]
    # the open-loop check runs on a trained checkpoint and its export: one row per episode, an error per action dim
    oj = tmp_path / "open_loop.json"
    r3 = subprocess.run([str(LEROBOT_ENV / "bin" / "python"), str(ROOT / "envs" / "lerobot" / "open_loop_check.py"),
                         "--policy-dir", str(out / "train" / "act" / "checkpoints" / "last" / "pretrained_model"),
                         "--dataset", str(out / "lerobot"), "--episodes", "0,1", "--steps", "5", "--json", str(oj)],
                        capture_output=True, text=True, env=env, cwd=tmp_path, check=False)
    assert r3.returncode == 0, r3.stdout[-3000:] + r3.stderr[-3000:]
    ol = json.loads(oj.read_text())
    assert [e["episode"] for e in ol["episodes"]] == [0, 1] and len(ol["mae"]) == len(ol["mean_action_mae"]) > 0
    assert all(0 <= e["hold_steps"] <= 5 and e["hold_broken_motion"] + e["hold_broken_grip"] <= 2 * e["hold_steps"]
               for e in ol["episodes"])


def test_the_served_policys_reply_timeout_comes_from_the_environment(monkeypatch):
    from himem.policies.registry import reply_timeout

    monkeypatch.delenv("HIMEM_REPLY_TIMEOUT", raising=False)
    assert reply_timeout() == 30.0
    monkeypatch.setenv("HIMEM_REPLY_TIMEOUT", "600")
    assert reply_timeout() == 600.0
    monkeypatch.setenv("HIMEM_REPLY_TIMEOUT", "soon")
    with pytest.raises(ConfigError, match=r"HIMEM_REPLY_TIMEOUT='soon': expected seconds > 0"):
        reply_timeout()
