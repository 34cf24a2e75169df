"""Fault probes of ``himem train --resume`` (issue 27 item 3): a resume against a changed store, config or checkpoint.

Every probe trains Stage I of the ``tiny`` preset for 2 steps on its own synthetic store (5 episodes of 8 steps,
32 px, flow cache included) through the real CLI, then changes one thing and resumes, so each takes a few seconds.
The probes use only the CLI and the checkpoint files, so they also run on an older himem, where they show the
defect they were written for.

    python benchmarks/bench_faults.py --only resume --out ''
"""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

from benchmarks.faults import Probe


def _short(text: str, n: int = 170) -> str:
    """One line of at most ``n`` characters, the probe's temporary directory written as TMP."""
    text = re.sub(r"\S*himem-fault-[^/\s]+", "TMP", " ".join(str(text).split()))
    return text if len(text) <= n else text[: n - 3] + "..."


def _cli(argv: list[str]) -> tuple[int, str]:
    """(exit status, stderr) of ``himem ARGV``; an exception the CLI lets escape is reported as 'raised ...'."""
    from himem.cli.main import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except Exception as e:  # noqa: BLE001 (a raw traceback is the defect some probes look for)
            return -1, f"raised {type(e).__name__}: {e}"
    return rc, err.getvalue()


class Run:
    """A store, its flow cache and a Stage I run trained for 2 steps (checkpoints step_000001, step_000002)."""

    def __init__(self, tmp: Path):
        import torch

        from himem.config import get_preset
        from himem.data.synthetic import make_synthetic_store
        from himem.flow.cache import compute_cache

        torch.set_num_threads(1)
        self.store = make_synthetic_store(tmp / "store", episodes=5, T=8, size=32)
        self.run = tmp / "run"
        self.flow_cfg = get_preset("tiny").flow
        compute_cache(self.store, self.run / "flow", self.flow_cfg, progress=False)
        self.options = ["train", "--stage", "1", "--run", str(self.run), "--preset", "tiny", "--store", str(self.store.root)]
        self.overrides = ["data.val_fraction=0.2", "train1.save_every=1", "train1.batch_size=8"]
        rc, err = self.train("train1.steps=2")
        if rc != 0:
            raise RuntimeError(f"the first training failed: {_short(err)}")
        self.ckpts = self.run / "stage1" / "checkpoints"

    def train(self, *extra: str) -> tuple[int, str]:
        """``himem train`` with the run's options, then ``extra``'s flags (``--x``, ``--a.b V``), then every
        ``a.b=v``: the order an older argparse-only parser accepts, so the probe sees the defect, not the parser."""
        flags, overrides, i = [], [], 0
        while i < len(extra):
            if extra[i].startswith("--") and "." in extra[i] and "=" not in extra[i]:
                flags += extra[i : i + 2]
                i += 2
                continue
            (flags if extra[i].startswith("--") else overrides).append(extra[i])
            i += 1
        return _cli([*self.options, *flags, *self.overrides, *overrides])

    def recorded(self, name: str) -> dict:
        """config.json's _stage1_inputs and norm_stats.json of a checkpoint."""
        c = self.ckpts / name
        return {"inputs": json.loads((c / "config.json").read_text()).get("_stage1_inputs"),
                "stats": json.loads((c / "norm_stats.json").read_text())}

    def grow(self, n: int = 2) -> None:
        """Append ``n`` episodes and bring the flow cache up to date (as `himem flow` would)."""
        from himem.data.synthetic import make_episode
        from himem.flow.cache import compute_cache

        for k in range(n):
            self.store.append(make_episode(T=8, size=32, seed=70 + k))
        compute_cache(self.store, self.run / "flow", self.flow_cfg, progress=False)


def _gist(err: str, n: int = 170) -> str:
    """The informative part of a resume error: the differences it lists, or what cannot load (else the whole text)."""
    m = re.search(r"checkpoint \S+ in (.*?)\. Restore", err) or re.search(r"cannot resume from \S+: (.*?)\. A resume", err)
    return _short(m.group(1) if m else err, n)


def _named(rc: int, err: str) -> bool:
    """A one-line named error from the CLI (exit 1), not a traceback."""
    return rc == 1 and "error:" in err and "Traceback" not in err and err.count("\n") <= 1


# ---- the data changed -----------------------------------------------------------------------------------------------
def probe_store_gained_episodes(tmp: Path) -> tuple[bool, str]:
    r = Run(tmp)
    r.grow()
    rc, err = r.train("--resume", "train1.steps=4")
    ok = _named(rc, err) and "train episodes: 4 -> 6" in err and "store fingerprint" in err
    return ok, f"exit {rc}, refused: {_gist(err)}" if rc else f"exit 0: resumed on {len(r.store.episode_indices())} episodes, no word"


def probe_allow_changes_keeps_split_and_stats(tmp: Path) -> tuple[bool, str]:
    r = Run(tmp)
    before = r.recorded("step_000002")
    r.grow()
    rc, err = r.train("--resume-allow-changes", "train1.steps=4")
    if rc != 0:
        return False, f"exit {rc}: {_short(err)}"
    after = r.recorded("step_000004")
    same_split = after["inputs"]["train_episodes"] == before["inputs"]["train_episodes"]
    same_stats = after["stats"] == before["stats"]
    return (same_split and same_stats and "warning" in err,
            (f"exit 0; split {'kept' if same_split else 'recomputed'} ({len(after['inputs']['train_episodes'])} train "
             f"episodes), stats {'kept' if same_stats else 'recomputed'}; warned: {'warning' in err}"))


# ---- the config changed ---------------------------------------------------------------------------------------------
def probe_changed_optimisation_config(tmp: Path) -> tuple[bool, str]:
    r = Run(tmp)
    rc, err = r.train("--resume", "train1.steps=4", "train1.batch_size=4", "train1.lr=1e-3", "seed=1")
    want = ("train1.batch_size: 8 -> 4", "train1.lr: 0.0003 -> 0.001", "seed: 0 -> 1")
    ok = _named(rc, err) and all(w in err for w in want)
    return ok, f"exit {rc}, refused: {_gist(err)}" if rc else "exit 0: batch_size, lr and seed changed without a word"


def probe_extend_steps(tmp: Path) -> tuple[bool, str]:
    r = Run(tmp)
    rc, err = r.train("--resume", "train1.steps=4", "train1.log_every=2", "train1.keep_last=3")
    ok = rc == 0 and (r.ckpts / "step_000004").is_dir()
    return ok, f"exit {rc}; step_000004 written: {(r.ckpts / 'step_000004').is_dir()}" + (f"; {_short(err)}" if rc else "")


def probe_latent_dim(tmp: Path) -> tuple[bool, str]:
    r = Run(tmp)
    rc1, err1 = r.train("--resume", "train1.steps=4", "tokenizer.latent_dim=16")
    rc2, err2 = r.train("--resume-allow-changes", "train1.steps=4", "tokenizer.latent_dim=16")
    ok = (_named(rc1, err1) and "tokenizer.latent_dim: 8 -> 16" in err1 and _named(rc2, err2.splitlines()[-1])
          and "in the checkpoint but" in err2 and "likely from tokenizer.latent_dim (8 -> 16)" in err2)
    last = err2.strip().splitlines()[-1] if err2.strip() else ""
    return ok, f"--resume: exit {rc1}, refused: {_gist(err1, 60)}; allowed: exit {rc2}: {_gist(last, 220)}"


# ---- the checkpoint is damaged ----------------------------------------------------------------------------------------
def _damaged_newest(tmp: Path, what: str) -> tuple[bool, str]:
    r = Run(tmp)
    f = r.ckpts / "step_000002" / what
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    rc, err = r.train("--resume", "train1.steps=3")
    ts = r.ckpts / "step_000003" / "train_state.json"
    step = json.loads(ts.read_text())["step"] if ts.exists() else None
    ok = rc == 0 and step == 3 and "skipping damaged checkpoint" in err and "step_000002" in err
    return ok, f"exit {rc}: {_short(err)}" if rc else f"exit 0, reached step {step}: {_short(err)}"


def probe_truncated_train_state(tmp: Path) -> tuple[bool, str]:
    return _damaged_newest(tmp, "train_state.json")


def probe_truncated_model(tmp: Path) -> tuple[bool, str]:
    return _damaged_newest(tmp, "model.safetensors")


# ---- the CLI -----------------------------------------------------------------------------------------------------------
def probe_space_form_override(tmp: Path) -> tuple[bool, str]:
    r = Run(tmp)
    rc, err = r.train("--resume", "--train1.steps", "3")
    ok = rc == 0 and (r.ckpts / "step_000003").is_dir()
    return ok, f"exit {rc}" + (f": {_short(err)}" if rc else "; step_000003 written")


PROBES = [
    Probe("resume/store-gained-episodes", "--resume after the store grew 5 -> 7 episodes: named error listing the "
          "fingerprint and the split (4 -> 6 train episodes)", probe_store_gained_episodes),
    Probe("resume/allow-changes-keeps-split", "--resume-allow-changes on the grown store: trains on, keeping the "
          "checkpoint's split and normalisation stats, with a warning", probe_allow_changes_keeps_split_and_stats),
    Probe("resume/changed-batch-lr-seed", "--resume with another batch_size, lr and seed: named error listing each, "
          "old -> new", probe_changed_optimisation_config),
    Probe("resume/extend-steps", "--resume with train1.steps 2 -> 4 (and other log/keep settings): no flag needed",
          probe_extend_steps),
    Probe("resume/latent-dim", "--resume with another latent_dim: named error; with --resume-allow-changes a named "
          "error naming the parameter, both shapes and tokenizer.latent_dim", probe_latent_dim),
    Probe("resume/truncated-train-state", "newest train_state.json truncated: one-line warning naming it, resumes "
          "from the older checkpoint", probe_truncated_train_state),
    Probe("resume/truncated-model", "newest model.safetensors truncated: one-line warning naming it, resumes from "
          "the older checkpoint", probe_truncated_model),
    Probe("resume/space-form-override", "`--train1.steps 3` (space form) overrides like train1.steps=3",
          probe_space_form_override),
]
