"""``himem bench libero``: its options, the results and the report assembled from the clients' episode logs (here,
without LIBERO), and (in the LIBERO venv, `make env-libero`) the whole command on a tiny config, then its resume."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from himem.bench import libero as B
from himem.errors import ConfigError, DataError
from himem.eval.rollout import wilson_interval

ROOT = Path(__file__).resolve().parents[2]
ENV_PY = ROOT / ".venv-libero" / "bin" / "python"
SOUP = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"


@pytest.mark.parametrize("change, message", [
    ({"suites": ("libero_10",)}, (r"--suites: 'libero_10' is not a suite this benchmark collects \(LIBERO's, but "
                                  r"the scripted expert covers only libero_object, libero_spatial, libero_goal\)")),
    ({"suites": ("libero_objet",)}, r"--suites: 'libero_objet'.*did you mean 'libero_object'"),
    ({"suites": ("libero_object", "libero_object")}, r"--suites: expected distinct suites"),
    ({"tasks": (0, 10)}, r"--tasks: expected distinct task indices 0-9 .*got \[0, 10\]"),
    ({"episodes": 1}, r"--episodes: expected >= 2 demonstrations per task"),
    ({"eval_episodes": 51}, r"--eval-episodes: expected 1-50 \(episode i starts from init state i"),
    ({"size": 8}, r"--size: expected a frame side >= 16 px"),
    ({"max_steps": 0}, r"--max-steps: expected >= 1 \(or leave it out"),
    ({"eval_workers": 0}, r"--eval-workers / --eval-parallel: expected >= 1, got 0, 2"),
    ({"budget_scale": 0.0}, r"--budget-scale: expected > 0"),
    ({"variants": ("himem", "no_memry")}, r"--variants: unknown variant 'no_memry'.*did you mean 'no_memory'"),
    ({"variants": ("himem", "no_stage2")}, r"--variants: expected himem and no_memory .*--variants himem,no_memory,no_stage2"),
    ({"plus_variants": ("himem", "no_stage2")}, (r"--plus-variants: expected some of the trained variants \(himem, "
                                                r"no_memory\), got \['himem', 'no_stage2'\]")),
    ({"plus_level": 4}, r"--plus-level: expected one of 1, 2, 3 \(LIBERO-Plus's levels.*leave it out to skip LIBERO-Plus"),
    ({"plus_level": 1, "plus_episodes": 0}, r"--plus-episodes: expected 1-50 per task and perturbation"),
])
def test_options_name_the_flag_the_value_expected_and_the_fix(tmp_path, change, message):
    with pytest.raises(ConfigError, match=message):
        B.LiberoOptions(out=tmp_path, **change)


def test_options_become_the_stages_options_and_a_missing_env_is_named(tmp_path):
    o = B.LiberoOptions(out=tmp_path, suites=("libero_spatial",), tasks=(3, 1), size=64, overrides=["train3.steps=5"],
                        variants=("himem", "no_memory", "no_stage2"))
    q = o.quickstart()
    assert q.tasks == ("libero_spatial/3", "libero_spatial/1") and q.variants == ("himem", "no_memory", "no_stage2")
    assert q.overrides == [*B.LIBERO_OVERRIDES, "data.image_size=64", "train3.steps=5"]  # the user's come last and win
    assert "subgoal.gripper_dims=6" in q.overrides and "data.cameras=agentview,wrist" in q.overrides
    with pytest.raises(ConfigError, match=r"--env-python .*make env-libero"):
        B._env_python(B.LiberoOptions(out=tmp_path, env_python=str(tmp_path / "nope" / "python")))
    args = B._eval_args(B.LiberoOptions(out=tmp_path, tasks=(0, 2), max_steps=30), "libero_object", "expert", tmp_path, 0)
    assert args[args.index("--tasks") + 1] == "0,2" and args[args.index("--max-steps") + 1] == "30"
    assert "--workers" not in args  # the client's --workers only when asked for
    args = B._eval_args(B.LiberoOptions(out=tmp_path, eval_workers=3), "libero_object", "expert", tmp_path, 0)
    assert args[args.index("--workers") + 1] == "3" and "--max-steps" not in args


def test_a_task_the_expert_gave_too_few_demonstrations_is_named_with_the_tasks_that_leave_it_out(tmp_path):
    summary = tmp_path / "summary.json"
    tasks = {f"goal_task_{t}": {"task": t, "episodes": 20, "attempts": 21} for t in range(10)}
    tasks["goal_task_5"] = {"task": 5, "episodes": 0, "attempts": 40}
    summary.write_text(json.dumps({"suite": "libero_goal", "tasks": tasks}))
    goal = B.LiberoOptions(out=tmp_path, suites=("libero_goal",))
    assert goal.suites == ("libero_goal",)
    with pytest.raises(DataError, match=r"libero_goal task 5 \(goal_task_5\) has 0 demonstrations after 40 attempts.*"
                                        r"expected >= 2.*run libero_goal with --tasks 0,1,2,3,4,6,7,8,9, in its own --out"):
        B.check_demonstrations(goal, {"libero_goal": summary})
    B.check_demonstrations(B.LiberoOptions(out=tmp_path, suites=("libero_goal",), tasks=(0, 4, 9)), {"libero_goal": summary})
    with pytest.raises(DataError, match=r"task 5 .* leave libero_goal out of --suites"):
        B.check_demonstrations(B.LiberoOptions(out=tmp_path, suites=("libero_goal",), tasks=(5,)), {"libero_goal": summary})
    assert B.LiberoOptions(out=tmp_path).suites == ("libero_object", "libero_spatial")  # the default: no Goal
    assert "300 (goal)" in B.PROTOCOL


def test_the_cli_refuses_bad_values_before_any_step(tmp_path, capsys):
    from himem.cli.main import main

    assert main(["bench", "libero", "--out", str(tmp_path / "x"), "--suites", "libero_10"]) == 1
    assert "--suites: 'libero_10' is not a suite this benchmark collects" in capsys.readouterr().err
    assert main(["bench", "libero", "--out", str(tmp_path / "x"), "--tasks", "0,soup"]) == 1
    assert "--tasks '0,soup': expected 'all' or a comma list of task indices" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def _rows(suite: str, task: int, successes: list[bool], served: bool) -> list[dict]:
    return [{"suite": suite, "task": task, "task_name": f"{suite}_task_{task}", "instruction": f"do task {task}",
             "episode": e, "success": ok, "steps": 50 + e, "seconds": 2.0, "video": f"v{e}.mp4" if e == 0 else None,
             "roundtrip_ms": 20.0 + task if served else None, "infer_ms": 10.0 if served else None}
            for e, ok in enumerate(successes)]


def _write_logs(out: Path) -> None:
    """expert: every episode; himem: spatial 3/6, object 5/6; no_memory: spatial 1/6, object 6/6 (3 episodes a task)."""
    wins = {"expert": {"libero_spatial": [[1, 1, 1], [1, 1, 1]], "libero_object": [[1, 1, 1], [1, 1, 1]]},
            "himem": {"libero_spatial": [[1, 1, 0], [0, 1, 0]], "libero_object": [[1, 1, 1], [1, 0, 1]]},
            "no_memory": {"libero_spatial": [[0, 0, 0], [0, 1, 0]], "libero_object": [[1, 1, 1], [1, 1, 1]]}}
    for pol, per in wins.items():
        for suite, tasks in per.items():
            log = out / "eval" / pol / suite / "episodes.jsonl"
            log.parent.mkdir(parents=True)
            rows = [r for t, ok in enumerate(tasks) for r in _rows(suite, t, [bool(x) for x in ok], pol != "expert")]
            log.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"suite": "libero_object", "ta')  # a kill


def test_results_per_task_suite_and_average_with_wilson_intervals_and_the_papers_table(tmp_path):
    _write_logs(tmp_path)
    demos = {f"{s}_task_{t}": 20 for s in B.SUITES for t in (0, 1)}
    res = B.assemble_results(tmp_path, ("libero_object", "libero_spatial"), (0, 1), 3, ("expert", "himem", "no_memory"), demos)
    assert list(res["suites"]) == ["libero_spatial", "libero_object"]  # the paper's order, whatever the options' order
    t = res["tasks"]["libero_spatial/libero_spatial_task_0"]
    assert (t["suite"], t["task"], t["episodes"], t["demonstrations"], t["instruction"]) == ("libero_spatial", 0, 3, 20, "do task 0")
    assert t["success"] == {"expert": 1.0, "himem": 2 / 3, "no_memory": 0.0}
    assert t["ci95"]["himem"] == list(wilson_interval(2, 3)) and t["videos"]["himem"] == ["v0.mp4"]
    assert t["mean_length"]["himem"] == 51.0 and t["roundtrip_ms"] == {"expert": None, "himem": 20.0, "no_memory": 20.0}
    sp, ob = res["suites"]["libero_spatial"], res["suites"]["libero_object"]
    assert sp["success"]["himem"] == 0.5 and sp["ci95"]["himem"] == list(wilson_interval(3, 6))
    assert (sp["episodes"], sp["tasks"], sp["demonstrations"], ob["success"]["no_memory"]) == (6, 2, 40, 1.0)
    avg = res["average"]
    assert avg["success"]["himem"] == pytest.approx((3 / 6 + 5 / 6) / 2)  # the mean over suites, as the paper's
    assert avg["ci95"]["himem"] == list(wilson_interval(8, 12)) and avg["episodes"] == 12
    assert res["latency_ms"] == {"himem": {"roundtrip": 20.5, "infer": 10.0}, "no_memory": {"roundtrip": 20.5, "infer": 10.0}}
    assert res["eval_seconds"]["himem"]["libero_object"] == 12.0

    view = B.suite_view(res, "libero_object")
    assert view["suite"] == "libero_object" and view["success"] == ob["success"] and len(view["tasks"]) == 2
    assert all(r["suite"] == "libero_object" for r in view["tasks"].values()) and view["latency_ms"] == res["latency_ms"]

    res.update(step_seconds={"collect_libero_object": 61.0, "stage1": 12.0}, wall_seconds=600.0)
    text = B.write_report(tmp_path, res).read_text()
    assert "| policy | LIBERO-Spatial | LIBERO-Object | Average |" in text
    assert f"| HiMem-WAM | 50.0% [{100 * wilson_interval(3, 6)[0]:.0f}, {100 * wilson_interval(3, 6)[1]:.0f}] | 83.3% [" in text
    assert "| w/o memory | 16.7% [" in text and "| **58.3% [" in text  # no_memory's average: (1/6 + 1) / 2
    assert "## LIBERO-Object" in text and "| 1: do task 1 | 20 | 100.0% [" in text
    assert "not comparable with numbers on LIBERO's human demonstrations, such as the paper's 97.7%" in text
    assert "| collect_libero_object | 61 |" in text and "Total wall time: 10.0 min." in text
    assert "- HiMem-WAM: round trip 20.5 ms per served call (client-measured), server infer_ms 10.0 ms" in text


def test_a_missing_episode_is_named_and_a_stale_marker_is_dropped(tmp_path):
    _write_logs(tmp_path)
    with pytest.raises(DataError, match=r"libero_object task 1 has 3 of 4 episodes; re-run the command"):
        B.assemble_results(tmp_path, ("libero_object",), (1,), 4, ("himem",), {})
    log = tmp_path / "eval" / "himem" / "libero_object" / "episodes.jsonl"
    assert B.missing_episodes(log, (0, 1), 3) == 0 and B.missing_episodes(log, (0, 1, 2), 4) == 2 + 4
    done = tmp_path / ".done"
    done.mkdir()
    (done / "eval_himem_libero_object").write_text(json.dumps(str(log)))
    p = SimpleNamespace(done=done)
    assert B._finished(p, B.LiberoOptions(out=tmp_path, tasks=(0, 1), eval_episodes=3), "eval_himem_libero_object")
    # more --eval-episodes on a re-run: the marker goes, so the client is run again for the missing episodes
    assert not B._finished(p, B.LiberoOptions(out=tmp_path, tasks=(0, 1), eval_episodes=4), "eval_himem_libero_object")
    assert not (done / "eval_himem_libero_object").exists()


def _plus_rows(suite: str, wins: dict[str, list[list[int]]]) -> list[dict]:
    """Grid rows: {perturb: [[success per episode] per task]}."""
    return [{"suite": suite, "task": t, "episode": e, "perturb": k, "success": bool(ok), "steps": 40}
            for k, tasks in wins.items() for t, eps in enumerate(tasks) for e, ok in enumerate(eps)]


def _write_plus(out: Path, level: int = 1) -> None:
    """himem: clean 4/4 in each suite, camera 2/4 (object) and 1/4 (spatial), every other dimension 3/4;
    no_stage2: clean 2/4, every dimension 1/4. Two tasks, two episodes; a line cut by a kill at the end."""
    dims = ("camera", "robot_init", "language", "light", "background", "noise", "layout")
    for pol in ("himem", "no_stage2"):
        for suite in ("libero_object", "libero_spatial"):
            if pol == "himem":
                wins = {"clean": [[1, 1], [1, 1]], **{f"{d}:{level}": [[1, 1], [1, 0]] for d in dims}}
                wins[f"camera:{level}"] = [[1, 0], [1, 0]] if suite == "libero_object" else [[1, 0], [0, 0]]
            else:
                wins = {"clean": [[1, 0], [1, 0]], **{f"{d}:{level}": [[1, 0], [0, 0]] for d in dims}}
            log = out / "liberoplus" / pol / suite / "episodes.jsonl"
            log.parent.mkdir(parents=True)
            log.write_text("".join(json.dumps(r) + "\n" for r in _plus_rows(suite, wins)) + '{"suite": "lib')


def test_liberoplus_drops_per_suite_and_pooled_then_the_report_and_a_stale_marker(tmp_path):
    _write_plus(tmp_path)
    res = B.assemble_plus(tmp_path, ("libero_object", "libero_spatial"), (0, 1), 2, 1, ("himem", "no_stage2"))
    assert (res["level"], res["episodes"], res["tasks"]) == (1, 2, [0, 1])
    ob = res["suites"]["libero_object"]["himem"]
    assert ob["clean_success_rate"] == 1.0 and ob["rows"]["camera:1"]["relative_drop"] == pytest.approx(0.5)
    assert res["suites"]["libero_spatial"]["himem"]["rows"]["camera:1"]["relative_drop"] == pytest.approx(0.75)
    pooled = res["pooled"]["himem"]["rows"]["camera:1"]  # 3 of 8 against clean's 8 of 8
    assert (pooled["episodes"], pooled["successes"], pooled["relative_drop"]) == (8, 3, pytest.approx(5 / 8))
    assert res["pooled"]["no_stage2"]["rows"]["light:1"]["relative_drop"] == pytest.approx(0.5)  # 2/8 against 4/8
    assert list(res["pooled"]["himem"]["rows"]) == ["clean"] + [f"{d}:1" for d in ("camera", "robot_init", "language",
                                                                                   "light", "background", "noise", "layout")]
    # another level's or another task's rows do not count, and one missing episode is named
    with pytest.raises(DataError, match=r"libero_object task 0 has no episode 0 under camera:2 .*re-run the command"):
        B.assemble_plus(tmp_path, ("libero_object",), (0, 1), 2, 2, ("himem",))
    with pytest.raises(DataError, match=r"libero_spatial task 0 has no episode 2 under clean \(16 missing\)"):
        B.assemble_plus(tmp_path, ("libero_spatial",), (0, 1), 3, 1, ("himem",))

    _write_logs(tmp_path)
    demos = {f"{s}_task_{t}": 20 for s in B.SUITES for t in (0, 1)}
    results = B.assemble_results(tmp_path, ("libero_object", "libero_spatial"), (0, 1), 3, ("expert", "himem"), demos)
    results["liberoplus"] = res
    text = B.write_report(tmp_path, results).read_text()
    assert "## LIBERO-Plus, level 1" in text and "Pooled over the 2 suites:" in text and "### LIBERO-Object" in text
    assert "| HiMem-WAM: success | HiMem-WAM: rel. drop | w/o Stage II: success | w/o Stage II: rel. drop |" in text
    assert "| camera:1 | liberoplus | 37.5% (3/8) | 62.5% | 25.0% (2/8) | 50.0% |" in text

    done = tmp_path / ".done"
    done.mkdir()
    log = tmp_path / "liberoplus" / "himem" / "libero_object" / "episodes.jsonl"
    (done / "liberoplus1_himem_libero_object").write_text(json.dumps(str(log)))
    p = SimpleNamespace(done=done)
    o = B.LiberoOptions(out=tmp_path, tasks=(0, 1), plus_level=1, plus_episodes=2)
    assert o.plus_variants == ("himem", "no_memory")  # every trained variant unless told
    assert B._plus_finished(p, o, "liberoplus1_himem_libero_object")
    o = B.LiberoOptions(out=tmp_path, tasks=(0, 1), plus_level=1, plus_episodes=3)  # more episodes on a re-run
    assert not B._plus_finished(p, o, "liberoplus1_himem_libero_object")
    assert not (done / "liberoplus1_himem_libero_object").exists()
    args = B._plus_args(B.LiberoOptions(out=tmp_path, tasks=(0, 2), plus_level=2, plus_episodes=3, max_steps=30),
                        "libero_object", "ws://h:1", tmp_path)
    assert args[:1] == ["grid"] and args[args.index("--level") + 1] == "2" and args[args.index("--episodes") + 1] == "3"
    assert args[args.index("--tasks") + 1] == "0,2" and args[args.index("--max-steps") + 1] == "30"


class _Steps:
    """The parts of the bench's Pipeline that ``_side_by_side`` uses."""

    def __init__(self, done: Path):
        self.done, self.timings, self.recorded = done, {}, {}
        done.mkdir(parents=True, exist_ok=True)

    def step(self, name, fn):
        self.recorded[name] = fn()
        (self.done / name).write_text(json.dumps(self.recorded[name]))

    def record_step(self, name, result):
        self.step(name, lambda: result)


def _job(x: int) -> int:
    return 2 * x


def test_side_by_side_runs_the_unfinished_steps_in_threads_and_records_each(tmp_path):
    p = _Steps(tmp_path / ".done")
    (p.done / "b").write_text("1")
    B._side_by_side(p, B.LiberoOptions(out=tmp_path, eval_parallel=2), {k: (_job, (i,)) for i, k in enumerate("abc")})
    assert p.recorded == {"a": 0, "c": 4} and set(p.timings) == {"a", "c"}  # b was done; a and c ran side by side
    p = _Steps(tmp_path / ".done2")
    B._side_by_side(p, B.LiberoOptions(out=tmp_path, eval_parallel=1), {"a": (_job, (3,))})
    assert p.recorded == {"a": 6}  # one at a time: the pipeline's own step


def _env():
    return dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")


@pytest.mark.slow
@pytest.mark.libero
def test_in_the_libero_venv_the_whole_benchmark_on_one_task_then_a_resume_that_redoes_nothing(tmp_path):
    """Needs .venv-libero (`make env-libero`; `make test-libero` builds it and runs this test). Two demonstrations of
    LIBERO-Object task 0, the tiny preset, one 20-step evaluation episode per policy."""
    if not ENV_PY.exists():
        pytest.fail(f"no LIBERO venv at {ENV_PY}: run `make env-libero` first (or `make test-libero`, which builds it "
                    "and runs this test)")
    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "himem.cli.main", "bench", "libero", "--out", str(out), "--suites", "libero_object",
           "--tasks", "0", "--episodes", "2", "--eval-episodes", "1", "--max-steps", "20", "--videos", "1",
           "--preset", "tiny", "--plus-level", "1", "--plus-episodes", "1", "--env-python", str(ENV_PY), "--no-progress"]
    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, check=False, timeout=1500)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    res = json.loads((out / "results.json").read_text())
    t = res["tasks"][f"libero_object/{SOUP}"]
    assert (t["episodes"], t["demonstrations"], t["instruction"]) == (1, 2, "pick up the alphabet soup and place it in the basket")
    assert set(t["success"]) == {"expert", "himem", "no_memory"} and all(v in (0.0, 1.0) for v in t["success"].values())
    assert set(res["suites"]) == {"libero_object"} and res["average"]["episodes"] == 1
    assert set(res["latency_ms"]) == {"himem", "no_memory"} and res["latency_ms"]["himem"]["roundtrip"] > 0
    assert res["config"]["preset"] == "tiny" and res["config"]["data"]["cameras"] == ["agentview", "wrist"]
    assert res["config"]["subgoal"]["gripper_dims"] == [6] and res["config"]["options"]["max_steps"] == 20
    assert res["config"]["versions"]["libero"]["robosuite"] == "1.4.0" and res["collection"]["libero_object"][SOUP]["episodes"] == 2
    runs = res["config"]["versions"]["invocations"]  # the code that started the run, not only the one that reported
    assert runs[0]["steps_done_before"] == 0 and res["config"]["versions"]["commit"] == runs[0]["commit"]
    assert json.loads((out / "results_libero_object.json").read_text())["suite"] == "libero_object"
    assert "| policy | LIBERO-Object | Average |" in (out / "report.md").read_text()
    for pol in ("himem", "no_memory"):
        row = json.loads((out / "eval" / pol / "libero_object" / "episodes.jsonl").read_text())
        assert 1 <= row["steps"] <= 20 and row["size"] == 32 and Path(row["video"]).stat().st_size > 0
    plus = res["liberoplus"]  # LIBERO-Plus: clean and the seven dimensions at level 1, one episode each, per variant
    assert (plus["level"], plus["episodes"], plus["tasks"]) == (1, 1, [0]) and set(plus["pooled"]) == {"himem", "no_memory"}
    rows = plus["pooled"]["himem"]["rows"]
    assert list(rows) == ["clean"] + [f"{d}:1" for d in ("camera", "robot_init", "language", "light", "background", "noise",
                                                          "layout")] and all(r["episodes"] == 1 for r in rows.values())
    assert "## LIBERO-Plus, level 1" in (out / "report.md").read_text()
    logs = {p: p.read_bytes() for p in [*out.glob("eval/*/*/episodes.jsonl"), *out.glob("liberoplus/*/*/episodes.jsonl")]}
    assert len(logs) == 5
    seconds = (out / ".done" / "step_seconds.json").read_text()

    r = subprocess.run(cmd, env=_env(), capture_output=True, text=True, check=False, timeout=600)  # resumes: nothing left
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    started = [x for x in r.stdout.splitlines() if re.search(r"^\[(quickstart|bench libero) [\d:]+\] .* \.\.\.$", x)]
    assert not started, started
    for step in ("collect_libero_object", "import_demos", "stage1", "stage2", "stage3_himem", "eval_expert_libero_object",
                 "eval_himem_libero_object", "eval_no_memory_libero_object", "liberoplus_fetch",
                 "liberoplus1_himem_libero_object", "liberoplus1_no_memory_libero_object"):
        assert f"{step}: done already, skipping" in r.stdout
    assert {p: p.read_bytes() for p in [*out.glob("eval/*/*/episodes.jsonl"), *out.glob("liberoplus/*/*/episodes.jsonl")]} == logs
    assert (out / ".done" / "step_seconds.json").read_text() == seconds
    assert json.loads((out / "results.json").read_text())["tasks"] == res["tasks"]
