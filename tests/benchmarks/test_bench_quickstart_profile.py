"""benchmarks/bench_quickstart_profile.py: py-spy's raw stacks parsed and charged to jobs and activities, the
phases read from a quickstart log, and a real py-spy capture of a training step."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load():
    spec = importlib.util.spec_from_file_location("bench_quickstart_profile", ROOT / "benchmarks" / "bench_quickstart_profile.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # (dataclasses look their module up)
    spec.loader.exec_module(mod)
    return mod


P = _load()

STAGE3 = ('process 11:"python -B -c from multiprocessing.spawn import spawn_main; spawn_main(tracker_fd=6)";'
          "<module> (<string>:1);worker (multiprocessing/pool.py:125);_train_variant_job (himem/quickstart/run.py:382);"
          "train (himem/stages/stage3.py:199);Trainer.fit (himem/train/loop.py:368)")


def _raw(*lines: str) -> str:
    return "\n".join(lines) + "\n"


def test_parse_raw_keeps_a_semicolon_inside_the_command_line():
    s = P.parse_raw(_raw(STAGE3 + ";Tensor.backward (torch/_tensor.py:625) 7"))
    assert len(s) == 1 and s[0].pid == 11 and s[0].count == 7
    assert s[0].frames[0] == ("<module>", "<string>") and s[0].frames[-1] == ("Tensor.backward", "torch/_tensor.py")
    with pytest.raises(ValueError, match="sample count"):
        P.parse_raw("main (x.py:1);f (y.py:2)\n")


@pytest.mark.parametrize("inner,activity", [
    (";Tensor.backward (torch/_tensor.py:625);_engine_run_backward (torch/autograd/graph.py:9)", "backward"),
    (";Trainer._run (himem/train/loop.py:416);Adam.step (torch/optim/adam.py:9)", "optimizer"),
    (";Trainer._run (himem/train/loop.py:416);HiMemWAM.forward (himem/models/himem_wam.py:369);Linear.forward (torch/nn/modules/linear.py:1)", "forward"),
    (";WindowDataset.__init__ (himem/data/sampler.py:44);EpisodeStore._read (himem/data/store.py:676);Array.__getitem__ (zarr/core/array.py:2683)", "store i/o"),
    (";Trainer._run (himem/train/loop.py:416);trim_collate (himem/data/collate.py:9)", "data pipeline"),
    (";Trainer.save (himem/train/loop.py:279);write_checkpoint (himem/train/checkpoint.py:179)", "checkpoints"),
    (";_find_and_load (<frozen importlib._bootstrap>:1176);<module> (torch/__init__.py:1)", "imports"),
])
def test_activity_is_the_innermost_frame_a_rule_knows(inner, activity):
    s = P.parse_raw(_raw(STAGE3 + inner + " 1"))[0]
    assert P.job_of(s.frames) == "stage III"
    assert P.activity_of(s.frames) == activity


def test_the_job_is_the_outermost_entry_and_waits_are_left_out():
    ev = ('process 12:"python";_units_job (himem/quickstart/run.py:389);Pipeline.run_unit (himem/quickstart/run.py:300);'
          "cue_swap (himem/eval/cue_swap.py:50);evaluate (himem/eval/runner.py:10);MemSuiteEnv._render_cam (himem/envs/memsuite/core.py:9);"
          "Renderer.render (mujoco/rendering/classic/renderer.py:1)")
    st2 = ('process 10:"python -m himem";main (himem/cli/main.py:90);Pipeline.stage2 (himem/quickstart/run.py:230);'
           "train (himem/stages/stage2.py:191);load (himem/stages/stage1.py:5);train (himem/stages/stage1.py:30)")
    wait = 'process 10:"python -m himem";Thread._bootstrap (threading.py:1002);Thread.run (threading.py:9);_worker (concurrent/futures/thread.py:81)'
    samples = P.parse_raw(_raw(ev + " 5", st2 + " 3", wait + " 50", STAGE3 + ";Linear.forward (torch/nn/modules/linear.py:1) 20"))
    assert P.job_of(samples[0].frames) == "cue swap" and P.activity_of(samples[0].frames) == "render"
    assert P.job_of(samples[1].frames) == "stage II"  # Stage II calling into stage1.py stays Stage II
    assert P.is_wait(samples[2].frames) and not P.is_wait(samples[3].frames)
    w = P.work_table(samples, rate=10)
    assert w["waiting_s"] == 5.0 and w["cpu_s"] == 2.8
    assert w["jobs"]["stage III"] == {"cpu_s": 2.0, "activities": {"forward": 2.0}}
    assert list(w["jobs"]) == ["stage II", "stage III", "cue swap"]  # in pipeline order


LOG = """\
[quickstart 23:58:00] collect_a ...
[quickstart 23:58:10] collect_a: finished in 10 s
[quickstart 23:58:10] collect_b ...
[quickstart 23:58:30] collect_b: finished in 20 s
[quickstart 23:58:30] flow ...
[quickstart 23:59:00] flow: finished in 30 s
[quickstart 23:59:00] stage1 ...
[quickstart 00:00:40] stage1: finished in 100 s
# segment 1 started (killed, resumed)
[quickstart 00:10:00] collect_a: done already, skipping
[quickstart 00:10:00] stage1: done already, skipping
[quickstart 00:10:00] extract_latents ...
[quickstart 00:10:05] extract_latents: finished in 5 s
[quickstart 00:10:05] stage2 ...
[quickstart 00:15:05] stage2: finished in 300 s
[quickstart 00:15:05] stage3: himem, no_memory, 2 at a time (1 thread(s) each) ...
[quickstart 00:25:05] stage3_no_memory: finished in 600 s
[quickstart 00:25:05] stage3: eval_x__no_memory on the free worker, beside the training of the others
[quickstart 00:25:06] eval_x__no_memory ...
[quickstart 00:30:05] stage3_himem: finished in 900 s
[quickstart 00:30:05] evaluate: 4 units, 2 at a time ...
[quickstart 00:31:05] report: /x/report.md
"""


def test_phases_follow_the_log_across_midnight_and_a_resume():
    ph = P.phases_from_log(LOG)
    assert ph["collection"] == 30 and ph["flow"] == 30 and ph["stage I"] == 100
    assert ph["latents"] == 5 and ph["stage II"] == 300
    assert ph["stage III"] == 900  # to the last variant's end, the free worker's eval included
    assert ph["evaluation"] == 60
    assert "report" not in ph or ph["report"] == 0


def test_analyze_writes_the_tables_and_json(tmp_path, capsys):
    out = tmp_path / "prof"
    (out / "pyspy").mkdir(parents=True)
    (out / "pyspy" / "segment-0.txt").write_text(_raw(STAGE3 + ";Linear.forward (torch/nn/modules/linear.py:1) 40"))
    (out / "quickstart.log").write_text(LOG)
    (out / "segments.json").write_text(json.dumps([{"segment": "segment-0.txt", "rate": 20, "seconds": 2000.0, "rc": 0,
                                                    "machine": {"cpu": "test cpu", "cores": 2}, "command": ["himem"]}]))
    (out / "quickstart").mkdir()
    (out / "quickstart" / "results.json").write_text(json.dumps({"wall_seconds": 1900.0, "config": {"seed": 0}, "tasks": {}}))
    dest = tmp_path / "p.json"
    assert P.main(["--out", str(out), "--analyze", "--rate", "20", "--json", str(dest)]) == 0
    r = json.loads(dest.read_text())
    assert r["work"]["jobs"]["stage III"]["cpu_s"] == 2.0 and r["config"] == {"seed": 0}
    assert r["phases_wall_s"]["before the first step / after the last"] == 2000.0 - sum(
        v for k, v in r["phases_wall_s"].items() if k != "before the first step / after the last")
    text = capsys.readouterr().out
    assert "| stage III | 2 | 100% |" in text  # the work table: Stage III's 2 CPU s, all forward
    assert "| stage II | 300 | 15% |" in text and "| total | 2000 | |" in text  # 300 of the command's 2000 s
    with pytest.raises(SystemExit, match="no py-spy segments"):
        P.main(["--out", str(tmp_path / "empty"), "--analyze", "--json", str(dest)])


@pytest.mark.skipif(sys.platform != "linux", reason="py-spy samples another process through /proc (Linux)")
def test_py_spy_samples_a_training_step(tmp_path):
    """A real capture: py-spy (the profile extra) on a process that trains a small model; its stacks parse, and
    the forward and backward passes show up as such."""
    exe = P.py_spy()
    code = ("import torch\nm = torch.nn.Sequential(*[torch.nn.Linear(256, 256) for _ in range(8)])\n"
            "opt = torch.optim.Adam(m.parameters())\nx = torch.randn(512, 256)\n"
            "for _ in range(150):\n    loss = m(x).pow(2).mean(); opt.zero_grad(); loss.backward(); opt.step()\n")
    raw = tmp_path / "raw.txt"
    r = subprocess.run([exe, "record", "--rate", "100", "--format", "raw", "--output", str(raw), "--",
                        sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, (f"py-spy record exited {r.returncode}; it reads its child's memory through ptrace, which "
                               "a kernel.yama.ptrace_scope of 2 or 3, or a container's seccomp profile, forbids (run "
                               f"the tests with ptrace allowed, e.g. docker --cap-add SYS_PTRACE):\n{r.stderr[-2000:]}")
    samples = P.parse_raw(raw.read_text())
    acts = {P.activity_of(s.frames) for s in samples if not P.is_wait(s.frames)}
    assert {"forward", "backward"} <= acts, acts


def test_without_py_spy_the_error_names_the_extra(monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda *a, **k: None)
    with pytest.raises(SystemExit, match=r"\.\[profile\]"):
        P.py_spy()
