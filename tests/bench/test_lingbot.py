"""LeRobot's LingBot-VA at a reduced size (docs/peers.md, "LingBot-VA"), slow: random-init frozen modules from
envs/lerobot/lingbot_reduced.py, 2 steps of LeRobot's trainer on the CPU (envs/lerobot/lingbot_train_cpu.py) on 2
exported pick_place demonstrations, and the checkpoint served by serve_policy.py's adapter (check_serving.py). It
needs .venv-lerobot with LeRobot's lingbot-va extra (`make env-lerobot-lingbot`) and fails, with that fix named, where
it is missing."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_ENV = ROOT / ".venv-lerobot"
LEROBOT_PY = LEROBOT_ENV / "bin" / "python"
# The reduced transformer (2 layers, 2 heads x 32, ffn 128, text_dim 32: lingbot_reduced.py's default text encoder)
# on the export's two 32 px cameras and 4-d actions; ACTION quantile-normalised in training, as the postprocessor
# unnormalises it.
LINGBOT_FLAGS = ["--policy.type=lingbot_va", "--policy.device=cpu", "--policy.push_to_hub=false", "--policy.attn_mode=flex",
                 "--policy.text_dim=32", "--policy.num_layers=2", "--policy.num_attention_heads=2",
                 "--policy.attention_head_dim=32", "--policy.ffn_dim=128", "--policy.height=32", "--policy.width=32",
                 '--policy.obs_cam_keys=["observation.images.front","observation.images.wrist"]',
                 "--policy.used_action_channel_ids=[0,1,2,3]",
                 '--policy.normalization_mapping={"VISUAL":"IDENTITY","STATE":"IDENTITY","ACTION":"QUANTILES"}']


def _run(argv: list, env: dict, cwd: Path) -> subprocess.CompletedProcess:
    r = subprocess.run([str(a) for a in argv], capture_output=True, text=True, env=env, cwd=cwd, check=False)
    assert r.returncode == 0, f"{argv[:3]} failed (rc {r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.mark.lerobot
@pytest.mark.slow
def test_reduced_lingbot_va_trains_two_steps_and_its_checkpoint_serves(tmp_path):
    assert (LEROBOT_ENV / "bin" / "lerobot-train").exists(), (
        f"{LEROBOT_ENV}: no LeRobot environment; this test needs it with the LingBot-VA extra: run `make env-lerobot-lingbot`")
    probe = subprocess.run([str(LEROBOT_PY), "-c", "import diffusers, transformers"], capture_output=True, text=True, check=False)
    assert probe.returncode == 0, (f"{LEROBOT_ENV}: no LingBot-VA extra (transformers, diffusers); run `make env-lerobot-lingbot`\n"
                                   f"{probe.stderr[-500:]}")
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1", WANDB_MODE="disabled",
               MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=str(ROOT / "src"))
    store, lr, wan, out = tmp_path / "store", tmp_path / "lerobot", tmp_path / "wan", tmp_path / "train"
    _run([sys.executable, "-m", "himem.cli.main", "collect", "--task", "pick_place", "--episodes", "2", "--out", store,
          "--image-size", "32", "--workers", "1"], env, tmp_path)
    _run([sys.executable, "-m", "himem.cli.main", "export-lerobot", store, "--out", lr, "--no-progress"], env, tmp_path)

    _run([LEROBOT_PY, ROOT / "envs/lerobot/lingbot_reduced.py", "--out", wan, "--json", tmp_path / "wan.json"], env, tmp_path)
    built = json.loads((tmp_path / "wan.json").read_text())
    assert built["vae"]["z_dim"] == 48 and built["text_encoder"]["d_model"] == 32
    assert built["tokenizer"]["example"]["pick up the red cube"][-1] == 1  # T5's </s> closes every prompt
    assert all((wan / s).is_dir() for s in ("vae", "text_encoder", "tokenizer"))

    _run([LEROBOT_PY, ROOT / "envs/lerobot/lingbot_train_cpu.py", "--dataset.repo_id=local/x", f"--dataset.root={lr}",
          "--dataset.video_backend=pyav", f"--policy.wan_pretrained_path={wan}", *LINGBOT_FLAGS, "--wandb.enable=false",
          "--num_workers=0", "--steps=2", "--batch_size=2", "--log_freq=1", "--save_freq=2", f"--output_dir={out}"],
         env, tmp_path)
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["type"] == "lingbot_va" and cfg["attn_mode"] == "flex" and cfg["num_layers"] == 2
    assert (ckpt / "model.safetensors").is_file() and (ckpt / "policy_postprocessor.json").is_file()

    # serve_policy.py's adapter loads it (attn_mode torch for inference), serves 35 steps (three chunks: the first one
    # 12 actions, then 16) equal to in-process, and replays them after a reset
    r = _run([LEROBOT_PY, ROOT / "envs/lerobot/check_serving.py", "--policy-dir", ckpt, "--json", tmp_path / "serving.json"],
             env, tmp_path)
    rep = json.loads((tmp_path / "serving.json").read_text())
    assert rep["ok"], r.stdout[-2000:]
    assert rep["policy_type"] == "lingbot_va" and rep["served_vs_in_process"] == "equal" and rep["after_reset"] == "equal"
    assert rep["sessions"].startswith("skipped") and rep["latency_ms"]["model_step_infer"]["n"] == 3
