"""``himem collect`` and the store (issue 27): concurrent --append runs store each seed once, a resumed run with
nothing to do keeps the summary, and the "already exists" error names the CLI flag."""

from __future__ import annotations

import json
import multiprocessing as mp
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("mujoco")

from himem.cli.main import main as cli
from himem.data.store import EpisodeStore

pytestmark = pytest.mark.sim
KW = {"workers": 1, "append": True, "progress": False, "image_size": 16, "delay": 2}


def _collect_after_barrier(out, barrier, n):
    from himem.cli.collect import collect
    from himem.envs import make_env

    make_env("press_button", image_size=16, delay=2).close()  # imports done: both runs then start together
    barrier.wait(60)
    collect("press_button", n, out, **KW)


def test_concurrent_collect_append_stores_each_seed_once(tmp_path):
    from himem.cli.collect import stored_seeds

    out, n = tmp_path / "store", 6
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(2)
    ps = [ctx.Process(target=_collect_after_barrier, args=(str(out), barrier, n)) for _ in range(2)]
    [p.start() for p in ps]
    [p.join() for p in ps]
    assert [p.exitcode for p in ps] == [0, 0]
    store = EpisodeStore(out)
    seeds = stored_seeds(store, "press_button")
    assert len(store) == n and sorted(set(seeds)) == seeds == list(range(n))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes_stored"] == n and summary["seeds_stored"] == seeds and summary["expert_success_rate"] == 1.0


def test_resumed_collect_with_nothing_to_do_keeps_the_summary(tmp_path):
    from himem.cli.collect import collect

    first = collect("press_button", 2, tmp_path / "s", **KW)
    again = collect("press_button", 2, tmp_path / "s", **KW)
    saved = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert again["attempts"] == 0 and saved == again
    for k in ("episodes_stored", "expert_success_rate", "mean_episode_length", "seconds_per_episode", "seeds_stored"):
        assert saved[k] == first[k], k
    assert first["expert_success_rate"] == 1.0 and first["mean_episode_length"] > 10


def test_collect_into_an_existing_store_names_the_cli_flag(tmp_path, capsys):
    EpisodeStore.create(tmp_path / "s", cameras={"front": (16, 16)}, proprio_dim=4, action_dim=2)
    assert cli(["collect", "--task", "press_button", "--episodes", "1", "--out", str(tmp_path / "s"), "--workers", "1",
                "--image-size", "16"]) == 1
    err = capsys.readouterr().err
    assert "already exists; pass --append" in err and "exist_ok" not in err
