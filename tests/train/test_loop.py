"""The shared training loop: exact resume, schedule, checkpoint contents, torchrun DDP."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from himem.config.train import TrainConfig
from himem.train import checkpoint as ckpt
from himem.train import seed_everything
from himem.train.loop import ResumableBatches, Trainer, lr_factor


class Tiny(torch.nn.Module):
    """Linear regression with dropout, so the RNG state matters for exact resume."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(3, 1)
        self.drop = torch.nn.Dropout(0.3)

    def forward(self, batch):
        y = self.lin(self.drop(batch["x"])).squeeze(-1)
        loss = ((y - batch["y"]) ** 2).mean()
        return loss, {"mse": loss.detach()}


class DS(torch.utils.data.Dataset):
    def __init__(self, n=37):
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(n, 3, generator=g)
        self.y = self.x @ torch.tensor([1.0, -2.0, 0.5]) + 0.3

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"x": self.x[i], "y": self.y[i]}


def _cfg(**kw):
    base = {"steps": 8, "batch_size": 8, "warmup_steps": 2, "save_every": 3, "log_every": 1, "lr": 0.05}
    base.update(kw)
    return TrainConfig(**base)


def _run(run_dir, stop_at=None, resume=False, **kw):
    seed_everything(0)
    t = Trainer(Tiny(), DS(), _cfg(**kw), run_dir, {"preset": "test"}, norm_stats={"s": 1}, seed=0, progress=False)
    t.fit(resume=resume, stop_at=stop_at)
    return t


def test_resume_reproduces_uninterrupted_losses(tmp_path):
    full = [h["loss"] for h in _run(tmp_path / "a").history]
    first = [h["loss"] for h in _run(tmp_path / "b", stop_at=4).history]
    second = [h["loss"] for h in _run(tmp_path / "b", resume=True).history]
    assert len(first) == 4 and len(second) == 4
    assert first + second == full  # exact: weights, optimizer, schedule, RNG and data position restored


def test_resume_with_grad_accum(tmp_path):
    full = [h["loss"] for h in _run(tmp_path / "a", grad_accum=2).history]
    part = [h["loss"] for h in _run(tmp_path / "b", stop_at=5, grad_accum=2).history]
    part += [h["loss"] for h in _run(tmp_path / "b", resume=True, grad_accum=2).history]
    assert part == full


def test_loss_falls_and_checkpoint_contents(tmp_path):
    t = _run(tmp_path, steps=60, batch_size=16, save_every=25)
    losses = [h["loss"] for h in t.history]
    assert sum(losses[-5:]) / 5 < 0.2 * sum(losses[:5]) / 5
    last = ckpt.latest_checkpoint(tmp_path)
    assert last.name == "step_000060"
    names = {p.name for p in last.iterdir()}
    assert {"model.safetensors", "config.json", "norm_stats.json", "optimizer.safetensors", "rng.safetensors", "train_state.json"} <= names
    state, config, stats = ckpt.load_checkpoint(tmp_path)
    assert config["preset"] == "test" and stats == {"s": 1}
    assert torch.equal(state["lin.weight"], t.module.lin.weight.detach())
    # keep_last=2: only the two newest checkpoints survive; no temporary directories remain
    kept = sorted(p.name for p in (tmp_path / "checkpoints").iterdir() if p.name.startswith("step_"))
    assert kept == ["step_000050", "step_000060"]
    assert not list((tmp_path / "checkpoints").glob(".*tmp*"))
    assert (tmp_path / "tb").exists()


def test_lr_schedule_warmup_then_cosine():
    cfg = TrainConfig(steps=100, warmup_steps=10, min_lr_ratio=0.1)
    assert lr_factor(0, cfg) == pytest.approx(0.1)
    assert lr_factor(9, cfg) == pytest.approx(1.0)
    assert lr_factor(10, cfg) == pytest.approx(1.0)
    assert lr_factor(100, cfg) == pytest.approx(0.1)
    assert lr_factor(55, cfg) == pytest.approx(0.55)


def test_batches_cover_each_epoch_and_shard_disjointly():
    b0 = ResumableBatches(20, 5, seed=3, rank=0, world=2)
    b1 = ResumableBatches(20, 5, seed=3, rank=1, world=2)
    it0, it1 = iter(b0), iter(b1)
    e0 = [i for _ in range(2) for i in next(it0)]
    e1 = [i for _ in range(2) for i in next(it1)]
    assert sorted(e0 + e1) == list(range(20))


def test_corrupt_checkpoint_gives_clear_error(tmp_path):
    _run(tmp_path, steps=2, save_every=2)
    last = ckpt.latest_checkpoint(tmp_path)
    (last / "model.safetensors").write_bytes(b"garbage")
    from himem.errors import DataError

    with pytest.raises(DataError, match="corrupt"):
        ckpt.load_checkpoint(tmp_path)


DDP_SCRIPT = r'''
import sys, json, torch, torch.distributed as dist
sys.path.insert(0, sys.argv[2])
from test_loop import Tiny, DS, _cfg
from himem.train import seed_everything
from himem.train.loop import Trainer
seed_everything(int(sys.argv[3]))  # different init per rank on purpose: DDP must broadcast rank 0's
t = Trainer(Tiny(), DS(), _cfg(steps=6, save_every=6), sys.argv[1], {"p": 1}, seed=0, progress=False)
t.fit()
w = torch.cat([p.detach().flatten() for p in t.module.parameters()])
out = [None] * dist.get_world_size()
dist.all_gather_object(out, w.tolist())
if dist.get_rank() == 0:
    print("WEIGHTS", json.dumps(out))
t.close()  # drop the DDP wrapper before tearing the process group down (gloo exits cleanly then)
dist.barrier()
dist.destroy_process_group()
'''


@pytest.mark.dist
def test_torchrun_ddp_two_ranks_identical_weights(tmp_path):
    script = tmp_path / "ddp_run.py"
    # rank-dependent init seed via env in a wrapper
    script.write_text(DDP_SCRIPT.replace("int(sys.argv[3])", "int(__import__('os').environ['RANK']) + 7"))
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--rdzv-endpoint=127.0.0.1:0", "--rdzv-backend=c10d", str(script), str(tmp_path / "run"), str(Path(__file__).parent), "0"],
        capture_output=True, text=True, env=env, timeout=240, check=False,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("WEIGHTS"))
    w0, w1 = json.loads(line[len("WEIGHTS "):])
    assert w0 == w1
    # rank 0 wrote the checkpoint and it loads
    _, config, _ = ckpt.load_checkpoint(tmp_path / "run")
    assert config["p"] == 1
    assert json.loads((ckpt.latest_checkpoint(tmp_path / "run") / "train_state.json").read_text())["world_size"] == 2


def test_length_grouped_batches_cover_each_epoch_and_resume_exactly():
    lengths = [(7 * i) % 23 + 1 for i in range(40)]
    b = ResumableBatches(40, 4, seed=1, lengths=lengths, group=5)
    it = iter(b)
    epoch = [next(it) for _ in range(10)]
    assert sorted(i for bb in epoch for i in bb) == list(range(40))
    # within a group of 5 batches items are sorted by length, so a batch spans far less than the whole range
    spread = np.mean([max(lengths[i] for i in bb) - min(lengths[i] for i in bb) for bb in epoch])
    plain = ResumableBatches(40, 4, seed=1)
    pit = iter(plain)
    plain_spread = np.mean([max(lengths[i] for i in bb) - min(lengths[i] for i in bb) for bb in (next(pit) for _ in range(10))])
    assert spread < 0.5 * plain_spread
    # deterministic, and a restart from a saved (epoch, offset) continues the same sequence
    again = iter(ResumableBatches(40, 4, seed=1, lengths=lengths, group=5))
    assert [next(again) for _ in range(10)] == epoch
    nxt = [next(it) for _ in range(3)]
    resumed = iter(ResumableBatches(40, 4, seed=1, lengths=lengths, group=5, epoch=1, offset=0))
    assert [next(resumed) for _ in range(3)] == nxt


def test_a_killed_checkpoint_writes_leftover_is_removed_by_the_next_write(tmp_path):
    """kill -9 inside write_checkpoint leaves .step_N.tmp-*/ (a whole model's size); the next write removes it."""
    left = tmp_path / ckpt.CKPT_DIR / ".step_000004.tmp-deadbeef"
    left.mkdir(parents=True)
    (left / "model.safetensors").write_bytes(b"partial")
    final = ckpt.write_checkpoint(tmp_path, 8, {"w": torch.zeros(2)}, {}, None, {}, {}, {"step": 8})
    assert final.name == "step_000008" and not left.exists()
    assert not any(p.name.startswith(".step_") for p in (tmp_path / ckpt.CKPT_DIR).iterdir())
