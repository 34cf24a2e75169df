"""benchmarks/gpu_check.py, the prepared GPU check of the paper preset: it imports, its CPU dry run runs every part
(the stages' own train functions with a tiny Qwen3-VL, a torchrun child, DPFlow skipped without ptlflow), it refuses
to run without CUDA unless told --dry-run, and its DPFlow part drives himem's PtlflowBackend (here with a stand-in
for ptlflow, which needs torchvision)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "gpu_check.py"
STAGES = ("stage1", "stage2/discovery", "stage2/policy", "stage3")


def _load():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _env() -> dict:
    return dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


def test_imports_with_the_4b_dimensions():
    gc = _load()
    t, v = gc.QWEN3_VL_4B["text_config"], gc.QWEN3_VL_4B["vision_config"]
    assert (t["hidden_size"], t["num_hidden_layers"], t["num_attention_heads"], t["num_key_value_heads"], t["head_dim"]) == (2560, 36, 32, 8, 128)
    assert (t["intermediate_size"], t["vocab_size"], v["depth"], v["hidden_size"], v["out_hidden_size"]) == (9728, 151936, 24, 1024, 2560)
    assert sum(t["rope_parameters"]["mrope_section"]) == t["head_dim"] // 2
    args = gc.parse_args(["--dry-run"])
    assert args.steps == 3 and args.batch3 == 1 and gc.parse_args([]).steps == 20


def test_without_cuda_it_exits_2_with_one_clear_line(tmp_path):
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    out = tmp_path / "never.json"
    r = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out)], capture_output=True, text=True, env=_env(), timeout=120, check=False)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.strip().splitlines()[-1] == "gpu_check: no CUDA device: run with --dry-run on a CPU"
    assert not out.exists()


@pytest.mark.dist  # the torchrun part starts `python -m torch.distributed.run --nproc_per_node=1`
def test_dry_run_runs_every_stage_and_writes_json(tmp_path):
    pytest.importorskip("transformers")
    pytest.importorskip("peft")
    out = tmp_path / "gpu_check.json"
    r = subprocess.run([sys.executable, str(SCRIPT), "--dry-run", "--out", str(out), "--budget-s", "900"],
                       capture_output=True, text=True, env=_env(), timeout=600, check=False)
    assert r.returncode == 0, (r.stdout + r.stderr)[-6000:]
    rep = json.loads(out.read_text())
    assert rep["format"] == "himem-gpu-check" and rep["ok"] and rep["mode"].startswith("dry-run")
    assert rep["planner"]["qwen3_vl_4b_params_as_expected"] and rep["config"]["preset"] == "paper"
    rows = {p["part"]: p for p in rep["parts"]}
    for part in (*STAGES, "torchrun/stage3"):
        row = rows[part]
        assert row["status"] == "ok", row
        assert row["steps"] == 3 and row["steps_per_s"] > 0 and row["peak_rss_gib_process"] > 0, row
    for part in ("stage2/policy", "stage3", "torchrun/stage3"):  # the Qwen3-VL planner trains, in bf16 weights, with LoRA
        row = rows[part]
        assert row["planner_backbone_params"] > 0 and row["planner_dtype"] == "bfloat16"
        assert 0 < row["trainable_params"] < row["params"]
    assert rows["stage3"]["teacher"] and rows["stage3"]["after_warmup"]  # both phases of Stage III ran
    tr = rows["torchrun/stage3"]
    assert tr["process_group"] == "gloo" and tr["env"]["WORLD_SIZE"] == "1" and tr["wrapper"] == "DistributedDataParallel"
    dp = rows["dpflow"]
    assert dp["status"] in ("ok", "skipped")
    if dp["status"] == "skipped":
        assert dp["note"].startswith("skipped: ptlflow not installed") and rep["skipped"] == ["dpflow"]
    assert "gpu_check ok" in r.stdout and "steps/s" in r.stdout


def _fake_ptlflow(monkeypatch):
    """A stand-in for ptlflow's get_model and IOAdapter, enough for himem.flow.backends.PtlflowBackend."""
    import torch
    from torch import nn

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(6, 2, 3, padding=1)

        def forward(self, inputs):
            im = inputs["images"]  # (B, 2, 3, H, W)
            return {"flows": self.conv(im.flatten(1, 2))[:, None]}

    def get_model(name, ckpt_path=None):
        assert name == "dpflow"
        net = Net()
        if ckpt_path is not None:
            net.load_state_dict(torch.load(ckpt_path, weights_only=True)["state_dict"])
        return net

    class IOAdapter:
        def __init__(self, model, size):
            self.size = size

        def prepare_inputs(self, frames):
            return {"images": torch.stack([torch.from_numpy(f).permute(2, 0, 1).float() / 255 for f in frames])[None]}

        def unpad_and_unscale(self, preds):
            return preds

    pt, utils, io = (types.ModuleType(n) for n in ("ptlflow", "ptlflow.utils", "ptlflow.utils.io_adapter"))
    pt.get_model, pt.__version__, io.IOAdapter = get_model, "fake", IOAdapter
    for name, mod in (("ptlflow", pt), ("ptlflow.utils", utils), ("ptlflow.utils.io_adapter", io)):
        monkeypatch.setitem(sys.modules, name, mod)


def test_dpflow_part_goes_through_the_ptlflow_backend(tmp_path, monkeypatch):
    gc = _load()
    from himem.config import get_preset

    cfg = get_preset("tiny")
    if importlib.util.find_spec("ptlflow") is None:
        row = gc.dpflow_part(cfg, tmp_path, deadline=float("inf"), cuda=False, pairs=3)
        assert row["status"] == "skipped" and row["note"].startswith("skipped: ptlflow not installed"), row
    _fake_ptlflow(monkeypatch)
    row = gc.dpflow_part(cfg, tmp_path, deadline=float("inf"), cuda=False, pairs=3)
    S = cfg.data.image_size
    assert row["status"] == "ok", row
    assert row["flow_shape"] == [3, S, S, 2] and row["finite"] and row["pairs_per_s"] > 0
    assert (tmp_path / "dpflow_random.ckpt").exists()  # the random weights went through a local checkpoint


def test_probe_times_steps_skips_saves_and_stops_at_the_deadline(tmp_path):
    """The Trainer is watched, not replaced: each step is timed, a skipped save writes nothing, and a part past its
    deadline stops at the start of a step once three steps have started."""
    import torch

    from himem.config.train import TrainConfig
    from himem.train.loop import Trainer

    gc = _load()

    class Lin(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(3, 1)

        def forward(self, batch):
            loss = (self.lin(batch["x"]).squeeze(-1) - batch["y"]).pow(2).mean()
            return loss, {}

    data = [{"x": torch.randn(3), "y": torch.randn(())} for _ in range(16)]
    cfg = TrainConfig(steps=6, batch_size=4, warmup_steps=1, save_every=6, log_every=6, device="cpu")
    probe = gc.Probe(cuda=False)
    with gc.watch_trainer(probe):
        probe.reset("a", float("inf"), 3, skip_save=True)
        Trainer(Lin(), data, cfg, tmp_path / "a", {}, progress=False).fit()
        assert len(probe.starts) == 6 and len(probe.step_times()) == 6 and probe.saves_skipped == 1
        assert not (tmp_path / "a" / "checkpoints").exists() and probe.info["autocast"] == "off"
        probe.reset("b", 0.0, 3, skip_save=False)  # the deadline has passed: stop at the fourth step's start
        with pytest.raises(gc.PastDeadline):
            Trainer(Lin(), data, cfg, tmp_path / "b", {}, progress=False).fit()
        assert len(probe.starts) == 3 and len(probe.step_times()) == 2
    assert (Trainer.__init__.__qualname__, Trainer.save.__qualname__) == ("Trainer.__init__", "Trainer.save")  # patches undone
