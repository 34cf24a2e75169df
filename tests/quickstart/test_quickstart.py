"""The quickstart main job end to end on the tiny preset: every stage, every variant, the report."""

import json
from pathlib import Path

import pytest

from himem import constants as C
from himem.config import apply_overrides, get_preset
from himem.data.synthetic import make_synthetic_store
from himem.errors import ConfigError
from himem.quickstart.ablations import (
    dense_labels,
    expert_segment_labels,
    fixed_interval_labels,
    variant_config,
    variant_run,
)
from himem.quickstart.report import results_table
from himem.quickstart.run import QuickstartOptions, run_quickstart


def test_ablation_labels_and_configs(tmp_path):
    store = make_synthetic_store(tmp_path / "s", episodes=1, T=10, size=16)
    src = fixed_interval_labels(store, every=4, skill_dim=3)
    assert src[C.BOUNDARY].read(0, 0, 20).tolist() == [1, 0, 0, 0, 1, 0, 0, 0, 1]  # T-1 = 9 transitions
    assert src[C.LATENT_H].read(0, 2, 5).shape == (3, 3)
    assert dense_labels(store)[C.BOUNDARY].read(0, 0, 20).sum() == 9
    cfg = get_preset("tiny")
    assert variant_config(cfg, "no_memory").memory.enabled is False
    ns = variant_config(cfg, "no_stage2")
    assert ns.finetune.init_from_stage2 is False and ns.finetune.alpha_h == 0.0
    assert variant_config(cfg, "dense_history").memory.teacher_warmup_steps == cfg.train3.steps
    assert variant_run(tmp_path / "run", "no_stage2").name == "run_no_stage2"
    # the robustness variants: the full model and w/o Stage II on augmented frames, nothing else changed
    aug, ns_aug = variant_config(cfg, "augmented"), variant_config(cfg, "no_stage2_augmented")
    assert (aug.data.aug_shift, aug.data.aug_brightness, aug.data.aug_hue) == (2, 0.2, 0.0)
    assert aug.finetune == cfg.finetune and aug.memory == cfg.memory
    assert ns_aug.data == aug.data and ns_aug.finetune == ns.finetune
    # ... and with the frozen sentence encoder for the instruction: only the policy's text encoder changes
    lm, ns_lm = variant_config(cfg, "minilm"), variant_config(cfg, "no_stage2_minilm")
    assert lm.policy.text_kind == ns_lm.policy.text_kind == "minilm" and lm.tokenizer == cfg.tokenizer
    assert lm.finetune == cfg.finetune and ns_lm.finetune == ns.finetune and lm.data == cfg.data


def test_oracle_boundaries_are_the_expert_segment_starts(tmp_path):
    import numpy as np

    from himem.data.schema import Episode
    from himem.data.store import EpisodeStore
    from himem.errors import DataError

    store = EpisodeStore.create(tmp_path / "s", cameras={"front": (8, 8)}, proprio_dim=2, action_dim=2)
    seg = [0, 0, 0, 1, 1, 2, 2, 2, 3, 3]  # segments start at steps 3, 5, 8 (and 0)
    ep = {"images": {"front": np.zeros((10, 8, 8, 3), np.uint8)}, "proprio": np.zeros((10, 2), np.float32),
          "action": np.zeros((10, 2), np.float32)}
    store.append(Episode(**ep, metadata={"segment": seg, "phase": [0] * 10}))
    store.append(Episode(**ep))
    rows = expert_segment_labels(store)[C.BOUNDARY]
    assert rows.read(0, 0, 20).tolist() == [1, 0, 0, 1, 0, 1, 0, 0, 1]  # T-1 = 9 transitions, from the segments
    assert rows.read(0, 4, 6).tolist() == [0, 1]
    with pytest.raises(DataError, match=r"metadata\['segment'\].*himem collect"):
        rows.read(1, 0, 9)
    cfg = get_preset("tiny")
    assert variant_config(cfg, "oracle_boundaries") == cfg  # the full model; only its write labels change
    assert variant_run(tmp_path / "run", "oracle_boundaries").name == "run_oracle_boundaries"


@pytest.mark.parametrize("variant", ["himem", "no_memory", "no_stage2", "dense_history", "oracle_boundaries"])
def test_every_variant_keeps_the_conv_stem_cache_under_the_main_run(tmp_path, monkeypatch, variant):
    """dense_history trains under its own root but starts from the same Stage II encoder: it reads the main run's
    conv stem cache (RUN/cache) instead of redoing the pass."""
    from himem.quickstart import ablations
    from himem.stages import stage3

    store = make_synthetic_store(tmp_path / "s", episodes=1, T=10, size=16)
    cfg = get_preset("tiny")
    cfg.data.store = str(store.root)
    calls = []
    monkeypatch.setattr(stage3, "default_sources", lambda *a, **k: {})
    monkeypatch.setattr(stage3, "train", lambda vcfg, root, **kw: calls.append((root, kw.get("cache_dir", root / "cache"))))
    run = tmp_path / "run"
    ablations.train_variant(cfg, run, variant, progress=False)
    (root, cache), = calls
    assert root == variant_run(run, variant) and cache == run / "cache"


def test_options_validate():
    with pytest.raises(ConfigError, match="did you mean 'no_memory'"):
        QuickstartOptions(out="x", variants=("himem", "no_memroy"))
    with pytest.raises(ConfigError, match="must include himem and no_memory"):
        QuickstartOptions(out="x", variants=("himem",))
    with pytest.raises(ConfigError, match="--parallel-variants"):
        QuickstartOptions(out="x", parallel_variants=0)
    with pytest.raises(ConfigError, match="did you mean 'pick_place'"):
        QuickstartOptions(out="x", task_episodes={"pick_plac": 800})
    with pytest.raises(ConfigError, match=">= 2 demonstrations"):
        QuickstartOptions(out="x", task_episodes={"pick_place": 1})
    o = QuickstartOptions(out="x", episodes=50, task_episodes={"pick_place": 800})
    assert o.episodes_of("pick_place") == 800 and o.episodes_of("press_button") == 50
    assert o.episodes_of("observe_and_pick_up") == 150 and o.episodes_of("put_back_block") == 100  # DEFAULT_TASK_SCALE
    assert QuickstartOptions(out="x", task_episodes={"observe_and_pick_up": 40}).episodes_of("observe_and_pick_up") == 40
    assert QuickstartOptions(out="x", task_scale={}).episodes_of("observe_and_pick_up") == 200  # {} = episodes everywhere
    assert QuickstartOptions(out="x", episodes=2, task_scale={"pick_place": 0.1}).episodes_of("pick_place") == 2
    with pytest.raises(ConfigError, match="task_scale"):
        QuickstartOptions(out="x", task_scale={"pick_place": 0.0})
    with pytest.raises(ConfigError, match="did you mean 'observe_and_pick_up'"):
        QuickstartOptions(out="x", task_scale={"observe_and_pickup": 3.0})  # a typo is not silently ignored
    assert QuickstartOptions(out="x", tasks=("pick_place",)).episodes_of("pick_place") == 200  # the default's other keys are fine


def test_episodes_flag_parses_per_task_counts():
    from himem.cli.quickstart import parse_episodes

    assert parse_episodes("200") == (200, {})
    assert parse_episodes("200,pick_place=800") == (200, {"pick_place": 800})
    assert parse_episodes("pick_place=800, observe_and_pick_up=600") == (None, {"pick_place": 800, "observe_and_pick_up": 600})
    with pytest.raises(ConfigError, match="not N or TASK=N"):
        parse_episodes("200,pick_place=many")
    with pytest.raises(ConfigError, match="two default counts"):
        parse_episodes("200,300")


@pytest.mark.sim
@pytest.mark.slow
def test_tiny_quickstart_end_to_end_and_resume(tmp_path):
    """Every step, the four variants trained two at a time in worker processes (parallel_variants=2), then a resume."""
    opts = QuickstartOptions(out=tmp_path / "qs", preset="tiny", tasks=("observe_and_pick_up", "pick_place"),
                             variants=("himem", "no_memory", "no_stage2", "dense_history"), episodes=3,
                             task_episodes={"pick_place": 4}, eval_episodes=1, videos=1, workers=2, progress=False,
                             cue_swap_layouts=1)
    report = run_quickstart(opts)
    res = json.loads((tmp_path / "qs" / "results.json").read_text())
    assert set(res["tasks"]) == {"observe_and_pick_up", "pick_place"}
    from himem.data.store import EpisodeStore

    store = EpisodeStore(tmp_path / "qs" / "data")
    per_task = [store.info(i).task for i in store.episode_indices()]
    # pick_place: its exception; observe_and_pick_up: episodes x its default scale (DEFAULT_TASK_SCALE, 3)
    assert per_task.count("observe_and_pick_up") == 9 and per_task.count("pick_place") == 4
    assert res["tasks"]["pick_place"]["demonstrations"] == 4 and res["tasks"]["observe_and_pick_up"]["demonstrations"] == 9
    for t in res["tasks"].values():
        assert set(t["success"]) == {"himem", "no_memory", "no_stage2", "dense_history"}
        assert all(0.0 <= v <= 1.0 for v in t["success"].values()) and t["episodes"] == 1
    assert res["tasks"]["observe_and_pick_up"]["memory"] == "M1" and res["tasks"]["pick_place"]["memory"] == "markov"
    assert res["wall_seconds"] > 0 and res["config"]["preset"] == "tiny"
    m = res["machine"]  # what decides the floats: the CPU, torch's kernel set, the threads
    assert m["cores"] >= 1 and m["torch_cpu_capability"] and m["torch"].startswith("2.") and m["cpu"]
    cs = res["tasks"]["observe_and_pick_up"]["cue_swap"]  # the memory task gets the cue-swap test, the Markov one not
    assert set(cs) == set(res["tasks"]["observe_and_pick_up"]["success"]) and "cue_swap" not in res["tasks"]["pick_place"]
    assert all(c["layouts"] == 1 and 0 < c["cue_blind_bound"] <= 1 / 3 for c in cs.values())
    text = report.read_text()
    assert "cue swap" in text
    cfg = res["config"]
    assert f"Stage III {cfg['train3']['steps']} ({cfg['memory']['teacher_warmup_steps']} teacher-forced); budget scale 1." in text
    assert f"cores of {m['cpu']} (torch {m['torch']}, CPU kernels {m['torch_cpu_capability']})" in text
    assert "One training seed (config `seed` 0)" in text and "--seeds 3" in text  # the default says it is one seed
    assert "| observe_and_pick_up | M1 |" in text and (tmp_path / "qs" / "plots" / "success.png").exists()
    assert list((tmp_path / "qs" / "videos").rglob("*.mp4"))
    assert (tmp_path / "qs" / "run_no_stage2" / "stage3").exists() and (tmp_path / "qs" / "run" / "stage3_no_memory").exists()
    # Stage I's held-out metrics, written by an evaluation unit after Stage I (stage1.write_val_metrics)
    assert (tmp_path / "qs" / ".done" / "stage1_metrics").exists()
    assert json.loads((tmp_path / "qs" / "run" / "stage1" / "val_metrics.json").read_text())["val_transitions"] > 0
    # a second invocation resumes: every step is skipped, the results are the same
    run_quickstart(opts)
    again = json.loads((tmp_path / "qs" / "results.json").read_text())
    assert again["tasks"] == res["tasks"]
    # resumed with a larger count, the collection is not redone: the results report the store's demonstrations
    import dataclasses

    run_quickstart(dataclasses.replace(opts, episodes=5))
    bigger = json.loads((tmp_path / "qs" / "results.json").read_text())
    assert bigger["tasks"]["observe_and_pick_up"]["demonstrations"] == 9 and bigger["quickstart"]["episodes"] == 5
    # resumed as another experiment (a config field that changes training, or another task list): a named error
    # before any step runs; a scheduling field (threads) may change
    mtime = (tmp_path / "qs" / "results.json").stat().st_mtime
    with pytest.raises(ConfigError, match=r"train3\.steps: \d+ -> 7.*new --out"):
        run_quickstart(dataclasses.replace(opts, overrides=["train3.steps=7"]))
    with pytest.raises(ConfigError, match=r"tasks: \['observe_and_pick_up', 'pick_place'\] -> \['pick_place'\]"):
        run_quickstart(dataclasses.replace(opts, tasks=("pick_place",), task_episodes={}))
    assert (tmp_path / "qs" / "results.json").stat().st_mtime == mtime
    run_quickstart(dataclasses.replace(opts, overrides=["train3.threads=1"]))


class _FakeJob:
    """An AsyncResult stand-in that becomes ready after ``polls`` calls of ready()."""

    def __init__(self, polls, value, log=None, name=None):
        self.polls, self.value, self.log, self.name = polls, value, log, name

    def ready(self):
        self.polls -= 1
        return self.polls < 0

    def get(self):
        if self.log is not None:
            self.log.append(f"done {self.name}")
        return self.value


def test_variant_workers_keep_every_stage_to_their_share_of_the_cores():
    """Two workers on 2 cores: each trains its own Stage II and its Stage III on 1 thread (not the machine's 2 each)."""
    from himem.quickstart.run import worker_config

    cfg = apply_overrides(get_preset("tiny"), [f"train{n}.threads=0" for n in (1, 2, 3)])  # 0 = every core
    wcfg, threads = worker_config(cfg, par=2, cores=2)
    assert threads == 1 and (wcfg.train1.threads, wcfg.train2.threads, wcfg.train3.threads) == (1, 1, 1)
    wcfg, threads = worker_config(apply_overrides(cfg, ["train3.threads=8"]), par=3, cores=2)  # the field's budget wins
    assert threads == 2 and wcfg.train2.threads == 2
    assert cfg.train2.threads == 0  # the parent's config is not changed


def test_a_free_worker_evaluates_a_finished_variant_while_others_train():
    from himem.quickstart.run import overlap_training_and_eval

    log = []
    training = {"himem": _FakeJob(10, ("ck_h", 10.0), log, "train himem"), "no_memory": _FakeJob(1, ("ck_n", 1.0), log, "train no_memory"),
                "no_stage2": _FakeJob(3, ("ck_s", 3.0), log, "train no_stage2")}
    units = {"no_memory": ["eval_a__no_memory", "eval_b__no_memory", "eval_c__no_memory"], "no_stage2": ["eval_a__no_stage2"],
             "himem": ["eval_a__himem"]}

    def submit(unit):
        log.append(f"start {unit}")
        return _FakeJob(2, {unit: 2.0}, log, unit)

    timings = overlap_training_and_eval(training, lambda v, r: log.append(f"trained {v} {r[1]}"), lambda v, ck: units[v],
                                        submit, workers=2, poll=0)
    # 3 variants on 2 workers: no_memory's finish frees no worker (no_stage2 was queued behind it), no_stage2's does;
    # from then on one unit at a time runs beside himem's training, no_memory's first (it finished first)
    assert log.index("trained no_memory 1.0") < log.index("trained no_stage2 3.0") < log.index("start eval_a__no_memory")
    assert log.index("done eval_a__no_memory") < log.index("start eval_b__no_memory") < log.index("trained himem 10.0")
    # once the last variant has trained, only the running unit is waited for; the rest are left for run_units
    started = [x for x in log if x.startswith("start")]
    assert "start eval_a__himem" not in started and "start eval_a__no_stage2" not in started
    assert set(timings) == {x.removeprefix("start ") for x in started} and len(started) == 3
    assert log.index("start eval_c__no_memory") < log.index("trained himem 10.0") < log.index("done eval_c__no_memory")
    assert overlap_training_and_eval({"himem": _FakeJob(0, ("ck", 0.0))}, lambda v, r: None, lambda v, ck: ["u"], submit,
                                     workers=2, poll=0) == {}


def test_wall_time_of_a_killed_invocation_counts(tmp_path, monkeypatch):
    """The run's wall time is recorded after every finished step, so a resumed run's report includes the time of the
    invocations that were killed before writing a report."""
    from himem.quickstart import run as qrun

    clock = [1000.0]
    monkeypatch.setattr(qrun.time, "time", lambda: clock[0])
    p = qrun.Pipeline(QuickstartOptions(out=tmp_path / "q", preset="tiny"))
    clock[0] += 30.0
    p.step("a", lambda: None)  # 30 s, then the process is "killed": no report, no final write
    clock[0] += 500.0  # the unfinished step's time is lost
    p2 = qrun.Pipeline(QuickstartOptions(out=tmp_path / "q", preset="tiny"))
    clock[0] += 12.0
    assert p2.step("a", lambda: 1 / 0) is None  # skipped: done already
    assert p2.wall_seconds() == 42.0
    p2.step("b", lambda: None)
    assert float((tmp_path / "q" / ".done" / "wall_seconds").read_text()) == 42.0


def test_step_seconds_survive_a_resume(tmp_path, monkeypatch):
    """A resumed run's step_seconds still hold the steps an earlier (killed) invocation finished."""
    from himem.quickstart import run as qrun

    clock = [1000.0]
    monkeypatch.setattr(qrun.time, "time", lambda: clock[0])
    p = qrun.Pipeline(QuickstartOptions(out=tmp_path / "q", preset="tiny"))
    clock[0] += 30.0
    p.step("a", lambda: clock.__setitem__(0, clock[0] + 7.0))  # 7 s, then the process is "killed"
    p2 = qrun.Pipeline(QuickstartOptions(out=tmp_path / "q", preset="tiny"))
    p2.step("a", lambda: 1 / 0)  # skipped
    p2.step("b", lambda: clock.__setitem__(0, clock[0] + 5.0))
    assert p2.step_seconds() == {"a": 7.0, "b": 5.0}
    (tmp_path / "q" / ".done" / "step_seconds.json").write_text("{not json")
    assert p2.step_seconds() == {"b": 5.0}  # a damaged record loses the earlier steps, not the run


def test_each_invocation_records_the_code_that_ran(tmp_path, monkeypatch):
    """A run killed and resumed under another commit says which commit started it and which resumed it, and how
    many steps were done before each; the record is not mistaken for a step marker."""
    from himem.quickstart import run as qrun
    from himem.train import seed as tseed

    commit = ["a" * 40]
    monkeypatch.setattr(tseed, "code_version", lambda: {"himem": "x", "commit": commit[0], "dirty": False})
    p = qrun.Pipeline(QuickstartOptions(out=tmp_path / "q", preset="tiny"))
    p.step("a", lambda: None)
    commit[0] = "b" * 40
    p2 = qrun.Pipeline(QuickstartOptions(out=tmp_path / "q", preset="tiny"))
    rows = p2.invocations()
    assert [r["commit"] for r in rows] == ["a" * 40, "b" * 40]
    assert [r["steps_done_before"] for r in rows] == [0, 1]  # wall_seconds and the record itself are not steps
    (tmp_path / "q" / ".done" / qrun.INVOCATIONS).write_text("{not json")
    assert qrun.Pipeline(QuickstartOptions(out=tmp_path / "q", preset="tiny")).invocations()[-1]["commit"] == "b" * 40


def test_results_table_means():
    r = {"tasks": {"a": {"memory": "M1", "episodes": 2, "success": {"himem": 1.0, "no_memory": 0.5}},
                   "b": {"memory": "M1", "episodes": 2, "success": {"himem": 0.5, "no_memory": 0.0}}}}
    t = results_table(r)
    assert "| *mean M1* | M1 | | **75%** | **25%** |" in t


def test_report_links_are_relative_to_the_report(tmp_path, monkeypatch):
    """``--out runs/quickstart`` (a relative path): media links in report.md must resolve from the report's folder."""
    import re

    from himem.quickstart.report import write_report

    monkeypatch.chdir(tmp_path)
    out = Path("runs") / "qs"
    (out / "videos" / "t__himem").mkdir(parents=True)
    (out / "videos" / "t__himem" / "t_seed1.mp4").write_bytes(b"")
    r = {"tasks": {"t": {"memory": "M1", "episodes": 1, "success": {"himem": 1.0, "no_memory": 0.0}}}, "wall_seconds": 1.0,
         "config": {"preset": "tiny"}}
    report = write_report(out, r, {"Rollout videos": [str(out / "videos" / "t__himem" / "t_seed1.mp4")]})
    links = re.findall(r"\]\(([^)]+)\)", report.read_text())
    assert links and all((report.parent / link).exists() for link in links), links


def test_user_overrides_beat_the_quickstart_budget(tmp_path):
    from himem.quickstart.run import Pipeline

    assert QuickstartOptions(out=tmp_path).preset == "quickstart" and get_preset("quickstart").train3.steps == 1000
    p = Pipeline(QuickstartOptions(out=tmp_path / "q", overrides=["train3.steps=5"]))
    assert p.cfg.preset == "quickstart"
    assert p.cfg.train3.steps == 5 and p.cfg.data.image_size == 32 and p.cfg.data.store == str(tmp_path / "q" / "data")
    # --preset cpu is the cpu preset itself now (64 px, Stage III on windows), not the quickstart's experiment
    cpu = Pipeline(QuickstartOptions(out=tmp_path / "c", preset="cpu")).cfg
    assert cpu.preset == "cpu" and cpu.data.image_size == 64 and cpu.train3.steps == get_preset("cpu").train3.steps


def _train_config(argv: list[str], monkeypatch) -> "object":
    """The config `himem train ARGV` hands its stage's train(), captured instead of training."""
    import importlib

    from himem.cli.main import main as cli_main

    stage = int(argv[argv.index("--stage") + 1])
    seen = []
    mod = importlib.import_module(f"himem.stages.stage{stage}")
    monkeypatch.setattr(mod, "train", lambda cfg, run, **kw: seen.append(cfg) or run)
    assert cli_main(["train", *argv]) == 0
    return seen[0]


@pytest.mark.parametrize("budget_scale", [1.0, 2.5])
def test_himem_train_preset_quickstart_builds_the_quickstarts_config(tmp_path, monkeypatch, budget_scale):
    """`himem train --stage N --preset quickstart`, as the README runs it stage by stage, trains the config that
    `himem quickstart` trains and records in .done/experiment.json (Stage III's no_memory variant: --no-memory)."""
    import json

    from himem.config import to_dict
    from himem.quickstart.ablations import variant_config
    from himem.quickstart.run import Pipeline

    out = tmp_path / "qs"
    p = Pipeline(QuickstartOptions(out=out, budget_scale=budget_scale))
    p.check_same_experiment()
    recorded = json.loads((out / ".done" / "experiment.json").read_text())["config"]
    assert recorded == json.loads(json.dumps(to_dict(p.cfg)))
    args = ["--preset", "quickstart", "--store", str(out / "data"), "--run", str(out / "run")]
    if budget_scale != 1.0:
        args += ["--budget-scale", str(budget_scale)]
    for stage in (1, 2, 3):
        cfg = _train_config(["--stage", str(stage), *args], monkeypatch)
        assert to_dict(cfg) == to_dict(p.cfg), stage
        assert json.loads(json.dumps(to_dict(cfg))) == recorded, stage
    no_memory = _train_config(["--stage", "3", *args, "--no-memory"], monkeypatch)
    assert to_dict(no_memory) == to_dict(variant_config(p.cfg, "no_memory"))
    # overrides win over the scaled budget in both
    q = Pipeline(QuickstartOptions(out=tmp_path / "o", budget_scale=budget_scale, overrides=["train2.steps=7"])).cfg
    t = _train_config(["--stage", "2", *args, "train2.steps=7", "--store", str(tmp_path / "o" / "data")], monkeypatch)
    assert to_dict(t) == to_dict(q) and t.train2.steps == 7


def test_a_run_recorded_before_the_quickstart_preset_still_resumes(tmp_path):
    """A run started as `cpu` plus the quickstart's former overrides recorded preset "cpu": the name may differ on
    resume (config.preset is exempt), every other field may not."""
    import json

    from himem.quickstart.run import Pipeline

    out = tmp_path / "qs"
    p = Pipeline(QuickstartOptions(out=out))
    p.check_same_experiment()
    f = out / ".done" / "experiment.json"
    old = json.loads(f.read_text())
    old["config"]["preset"] = "cpu"
    f.write_text(json.dumps(old))
    Pipeline(QuickstartOptions(out=out)).check_same_experiment()  # no error
    old["config"]["data"]["image_size"] = 64
    f.write_text(json.dumps(old))
    with pytest.raises(ConfigError, match=r"config.data.image_size: 64 -> 32"):
        Pipeline(QuickstartOptions(out=out)).check_same_experiment()


def test_full_runs_every_single_arm_task():
    """--full trains every task the quickstart's front + wrist cameras can run (the bimanual task has two wrists)."""
    from himem.cli.quickstart import full_tasks
    from himem.envs import TASKS

    tasks = full_tasks()
    assert "swap_blocks_bimanual" not in tasks and "pick_place" in tasks and "observe_and_pick_up" in tasks
    assert set(tasks) == {t for t, s in TASKS.items() if s["arms"] == 1} and len(tasks) == len(TASKS) - 1


def test_budget_scale_multiplies_every_stage_and_overrides_still_win(tmp_path):
    from himem.config import budget_steps
    from himem.quickstart.run import Pipeline

    base = budget_steps(Pipeline(QuickstartOptions(out=tmp_path / "a")).cfg)
    assert base["train3.steps"] == 1000 and base["policy.ground_steps"] > 0 and all(n > 0 for n in base.values())
    p = Pipeline(QuickstartOptions(out=tmp_path / "b", budget_scale=2.5, overrides=["train2.steps=7"]))
    got = budget_steps(p.cfg)
    assert got == {k: (7 if k == "train2.steps" else round(n * 2.5)) for k, n in base.items()}, got
    assert p.cfg.train3.batch_size == 8 and p.cfg.data.image_size == 32  # only step counts change
    with pytest.raises(ConfigError, match="--budget-scale"):
        QuickstartOptions(out="x", budget_scale=0.0)


def test_full_scales_the_budget_by_its_tasks(tmp_path, monkeypatch):
    """--full trains 10 tasks in one store: with the default's steps each task would get 40% of its updates."""
    import himem.quickstart.run as qrun
    from himem.cli.main import main as cli_main

    seen = []
    monkeypatch.setattr(qrun, "run_quickstart", lambda opts: seen.append(opts) or tmp_path / "report.md")
    assert cli_main(["quickstart", "--full", "--out", str(tmp_path / "f")]) == 0
    assert cli_main(["quickstart", "--full", "--budget-scale", "1", "--out", str(tmp_path / "g")]) == 0
    assert cli_main(["quickstart", "--out", str(tmp_path / "h")]) == 0
    full, one, default = seen
    assert full.budget_scale == len(full.tasks) / 4 == 2.5 and full.eval_episodes == 100
    assert one.budget_scale == 1.0 and default.budget_scale == 1.0 and len(default.tasks) == 4
    assert full.preset == one.preset == default.preset == "quickstart"


def test_a_run_recorded_before_a_field_existed_resumes_at_its_default(tmp_path):
    """A config field added since a run started is absent from its record: at its dataclass default (the behaviour
    before the field existed) the run resumes; at another value it is refused like any change."""
    import json

    from himem.quickstart.run import Pipeline

    out = tmp_path / "qs"
    Pipeline(QuickstartOptions(out=out)).check_same_experiment()
    f = out / ".done" / "experiment.json"
    old = json.loads(f.read_text())
    del old["config"]["memory"]["write_threshold"]  # as if the field were added after this run started
    f.write_text(json.dumps(old))
    Pipeline(QuickstartOptions(out=out)).check_same_experiment()  # the current value is the dataclass default: no error
    with pytest.raises(ConfigError, match=r"config.memory.write_threshold: '<missing>' -> 0.25"):
        Pipeline(QuickstartOptions(out=out, overrides=["memory.write_threshold=0.25"])).check_same_experiment()


def test_paper_literal_and_the_additions_remove_what_they_say():
    from himem.quickstart.ablations import ADDITION_VARIANTS, ADDITIONS, OWN_STAGE2

    cfg = get_preset("cpu")
    lit = variant_config(cfg, "paper_literal")
    assert lit.subgoal.events == 0 and lit.policy.lambda_sub == 0 and lit.finetune.chunk_discount == 1.0
    assert lit.policy.spatial_palette == 0 and lit.policy.spatial_source == "stage" and lit.policy.ground_steps == 0
    assert lit.policy.boundary_pos_weight == 1.0 and lit.finetune.gate_pos_weight == 1.0 and lit.skills.ratio_per_sequence
    assert (lit.train2.steps, lit.train3.steps, lit.skills.steps) == (cfg.train2.steps, cfg.train3.steps, cfg.skills.steps)
    assert lit.policy.image_widths == cfg.policy.image_widths  # the same encoder family
    assert cfg.subgoal.events > 0 and cfg.finetune.chunk_discount < 1 and cfg.policy.spatial_palette > 0  # all on in cpu
    from himem.config import to_dict

    full = to_dict(cfg)
    for name in ADDITIONS:  # each minus variant changes only its own fields
        v = to_dict(variant_config(cfg, f"minus_{name}"))
        changed = {f"{s}.{k}" for s in full if isinstance(full[s], dict) for k in full[s] if full[s][k] != v[s][k]}
        assert changed and changed <= {o.split("=")[0] for o in ADDITIONS[name][0]}, (name, changed)
    assert "paper_literal" in OWN_STAGE2 and "minus_palette" in OWN_STAGE2 and "minus_subgoal" not in OWN_STAGE2
    assert set(ADDITION_VARIANTS) == {f"minus_{a}" for a in ADDITIONS}


def test_additions_table_reports_differences_from_the_full_model():
    from himem.quickstart.report import additions_table

    res = {"tasks": {"a": {"memory": "M1", "success": {"himem": 0.9, "no_memory": 0.3, "paper_literal": 0.5, "minus_palette": 0.6}},
                     "b": {"memory": "markov", "success": {"himem": 1.0, "no_memory": 1.0, "paper_literal": 0.9, "minus_palette": 1.0}}}}
    t = additions_table(res)
    assert "| paper-literal | 50% (-40) | 90% (-10) |" in t and "| - palette queries + grounding | 60% (-30) | 100% (+0) |" in t
    assert additions_table({"tasks": {"a": {"memory": "M1", "success": {"himem": 1.0}}}}) == ""


@pytest.mark.slow
def test_paper_literal_and_an_addition_variant_train_end_to_end(tmp_path):
    """paper_literal trains its own Stage II on the main run's Stage I; minus_chunk_discount is a Stage III variant of
    the main run's Stage II; both are evaluated and reported."""
    opts = QuickstartOptions(out=tmp_path / "qs", preset="tiny", tasks=("pick_place",),
                             variants=("himem", "no_memory", "paper_literal", "minus_chunk_discount"), episodes=3,
                             eval_episodes=1, videos=0, workers=1, parallel_variants=2, progress=False, cue_swap_layouts=0)
    report = run_quickstart(opts)
    res = json.loads((tmp_path / "qs" / "results.json").read_text())
    assert set(res["tasks"]["pick_place"]["success"]) == {"himem", "no_memory", "paper_literal", "minus_chunk_discount"}
    lit, minus, main = tmp_path / "qs" / "run_paper_literal", tmp_path / "qs" / "run_minus_chunk_discount", tmp_path / "qs" / "run"
    assert (lit / "stage1").is_symlink() and (lit / "stage1").resolve() == (main / "stage1").resolve()
    assert not (lit / "stage2").is_symlink() and (lit / "skills" / "manifest.json").exists() and (lit / "stage3").exists()
    assert (minus / "stage2").is_symlink() and (minus / "stage3").exists()
    cfg = json.loads(next((lit / "stage3" / "checkpoints").glob("*/config.json")).read_text())
    assert cfg["skills"]["ratio_per_sequence"] is True and cfg["finetune"]["gate_pos_weight"] == 1.0
    assert "paper-literal" in report.read_text() and "- chunk discount" in report.read_text()


def test_a_run_recorded_in_the_old_config_layout_resumes(tmp_path):
    """An experiment.json written before the memory section was split (decoder, inference, subgoal and finetune
    fields under memory) is the same experiment; a changed moved value is named by its new key."""
    import json

    from himem.quickstart.run import Pipeline
    from himem.testing.configs import old_layout

    out = tmp_path / "qs"
    Pipeline(QuickstartOptions(out=out)).check_same_experiment()
    f = out / ".done" / "experiment.json"
    rec = json.loads(f.read_text())
    f.write_text(json.dumps(rec | {"config": old_layout(rec["config"])}))
    assert "chunk_discount" in json.loads(f.read_text())["config"]["memory"]
    Pipeline(QuickstartOptions(out=out)).check_same_experiment()
    with pytest.raises(ConfigError, match=r"config.finetune.chunk_discount: 0.2 -> 0.5"):
        Pipeline(QuickstartOptions(out=out, overrides=["finetune.chunk_discount=0.5"])).check_same_experiment()


def test_seed_summary_and_table():
    from himem.quickstart.report import seeds_table
    from himem.quickstart.run import seed_summary

    def res(a, b, c):
        return {"tasks": {"t1": {"memory": "M1", "episodes": 30, "success": {"himem": a, "no_memory": 0.1},
                                 "cue_swap": {"himem": {"mean_success": a}, "no_memory": {"mean_success": 0.2}}},
                          "t2": {"memory": "M1", "success": {"himem": b, "no_memory": 0.3}},
                          "t3": {"memory": "markov", "success": {"himem": c, "no_memory": c}}}}

    s = seed_summary([res(0.9, 0.7, 1.0), res(0.8, 0.5, 0.9), res(1.0, 0.6, 0.8)])
    assert s["n"] == 3
    h1 = s["tasks"]["t1"]["success"]["himem"]
    assert {k: h1[k] for k in ("per_seed", "mean", "min", "max")} == {"per_seed": [0.9, 0.8, 1.0], "mean": pytest.approx(0.9),
                                                                     "min": 0.8, "max": 1.0}
    # the 90 episodes of the three seeds pooled: 81 successes, and the interval of that rate
    assert h1["pooled"]["successes"] == 81 and h1["pooled"]["episodes"] == 90
    assert h1["pooled"]["ci95"][0] == pytest.approx(0.821, abs=1e-3) and h1["pooled"]["ci95"][1] == pytest.approx(0.947, abs=1e-3)
    assert "pooled" not in s["tasks"]["t2"]["success"]["himem"]  # (no episode counts given)
    assert s["tasks"]["t1"]["cue_swap"]["no_memory"]["mean"] == pytest.approx(0.2) and s["tasks"]["t2"]["cue_swap"] == {}
    m1 = s["means"]["M1"]["himem"]  # per seed the mean over M1 tasks (0.8, 0.65, 0.8), then over seeds
    assert m1["per_seed"] == pytest.approx([0.8, 0.65, 0.8]) and m1["min"] == pytest.approx(0.65)
    text = seeds_table({"seeds": s})
    assert "| t1 | M1 | 90% [80-100, CI 82-95] | 10% [10-10, CI 5-18] |" in text and "| *mean M1* | M1 | **75%** [65-80]" in text
    assert seeds_table({"tasks": {}}) == ""


def test_seeds_option_validates():
    with pytest.raises(ConfigError, match="--seeds must be >= 1"):
        QuickstartOptions(out="x", seeds=0)
    with pytest.raises(ConfigError, match="drop the seed=... override"):
        QuickstartOptions(out="x", seeds=2, overrides=["seed=3"])


@pytest.mark.sim
@pytest.mark.slow
def test_tiny_quickstart_over_two_seeds(tmp_path):
    """--seeds 2: seed 1 trains every stage again with config seed 1 on the main run's demonstrations and flow (linked,
    not recollected), and the report gives the mean and range over the two."""
    opts = QuickstartOptions(out=tmp_path / "qs", preset="tiny", tasks=("observe_and_pick_up",), episodes=2,
                             eval_episodes=1, videos=0, workers=1, parallel_variants=1, progress=False,
                             cue_swap_layouts=1, seeds=2, task_scale={})
    report = run_quickstart(opts)
    res = json.loads((tmp_path / "qs" / "results.json").read_text())
    seed1 = tmp_path / "qs" / "seeds" / "1"
    r1 = json.loads((seed1 / "results.json").read_text())
    assert res["config"]["seed"] == 0 and r1["config"]["seed"] == 1
    assert (seed1 / "data").is_symlink() and (seed1 / "run" / "flow").is_symlink()
    assert (seed1 / "run" / "stage1").is_dir() and not (seed1 / "run" / "stage1").is_symlink()  # trained again
    from himem.data.store import EpisodeStore

    assert len(EpisodeStore(tmp_path / "qs" / "data").episode_indices()) == 2  # not recollected for seed 1
    st = res["seeds"]["tasks"]["observe_and_pick_up"]["success"]["himem"]
    assert st["per_seed"] == [res["tasks"]["observe_and_pick_up"]["success"]["himem"],
                              r1["tasks"]["observe_and_pick_up"]["success"]["himem"]]
    assert res["seeds"]["n"] == 2 and "## Over 2 training seeds" in report.read_text()
    assert "One training seed" not in report.read_text()
    # a second invocation resumes every seed: nothing is retrained, the summary is the same
    run_quickstart(opts)
    assert json.loads((tmp_path / "qs" / "results.json").read_text())["seeds"] == res["seeds"]
