"""Load a ``himem export-lerobot`` dataset with LeRobot's own reader and iterate it as ``lerobot-train`` would.

Runs in the LeRobot peer environment (``make env-lerobot``; ``.venv-lerobot/bin/python envs/lerobot/check_dataset.py
ROOT``). The reader is LeRobot 0.6.1's ``LeRobotDataset(repo_id, root=ROOT, video_backend="pyav")``, not ours. For
each policy type named (``--policies act,diffusion``) the observation and action windows come from LeRobot's own
``resolve_delta_timestamps`` on that policy's default config, as ``lerobot-train`` builds them (ACT: an action chunk
of ``chunk_size``; Diffusion Policy: ``n_obs_steps`` frames of every observation and a ``horizon`` of actions), and a
torch ``DataLoader`` iterates batches. Checked:

- the metadata: codebase version, fps, totals against the data, the features a policy reads (cameras, state, action)
  and their stats (mean/std/min/max, image stats per channel);
- every batch: keys, dtypes and shapes (images float32 (B, [T,] 3, H, W) in [0, 1], state and action float32,
  ``*_is_pad`` bool, ``task`` strings that are the dataset's tasks);
- the windows: every action a chunk holds (not padded) is the action of that frame in the data parquet, and padding
  starts exactly at the episode's end;
- the decoded frames: each camera's per-channel mean over the dataset is close to ``meta/stats.json`` (the stats are
  computed on the frames before encoding, so this catches swapped channels, wrong scaling or another episode's frames).

Prints a short report (``--json PATH`` also writes it) and exits 1 on any problem.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

CHANNEL_MEAN_TOL = 0.03  # decoded AV1 frames (crf 30) against the pre-encoding stats, per channel, in [0, 1] units


class Problems:
    def __init__(self) -> None:
        self.items: list[str] = []

    def check(self, ok: bool, msg: str) -> bool:
        if not ok:
            self.items.append(msg)
        return ok


def check_meta(ds, probs: Problems) -> dict:
    meta = ds.meta
    info = meta.info
    feats = meta.features
    cams = list(meta.camera_keys)
    probs.check(info.get("codebase_version") == "v3.0", f"meta/info.json: codebase_version {info.get('codebase_version')!r}, expected 'v3.0'")
    probs.check(isinstance(meta.fps, int) and meta.fps > 0, f"fps {meta.fps!r}: expected a positive integer")
    probs.check(len(ds) == meta.total_frames == ds.num_frames, f"frames: len(dataset) {len(ds)}, info total_frames {meta.total_frames}")
    probs.check(ds.num_episodes == meta.total_episodes, f"episodes: {ds.num_episodes} loaded, info says {meta.total_episodes}")
    probs.check(len(cams) > 0, "no camera features (observation.images.*)")
    for key in ("observation.state", "action"):
        probs.check(key in feats and feats[key]["dtype"] == "float32", f"feature {key!r}: missing or not float32")
    stats = meta.stats or {}
    for key in cams + ["observation.state", "action"]:
        st = stats.get(key)
        if not probs.check(st is not None, f"meta/stats.json: no stats for {key!r}"):
            continue
        for s in ("mean", "std", "min", "max"):
            probs.check(s in st, f"meta/stats.json[{key!r}]: no {s!r}")
        if key in cams and "mean" in st:
            probs.check(tuple(st["mean"].shape) == (3, 1, 1), f"meta/stats.json[{key!r}].mean shape {tuple(st['mean'].shape)}, expected (3, 1, 1)")
    shapes = {k: list(feats[k]["shape"]) for k in cams + ["observation.state", "action"] if k in feats}
    return {"fps": meta.fps, "episodes": meta.total_episodes, "frames": meta.total_frames, "tasks": len(meta.tasks),
            "cameras": cams, "shapes": shapes, "robot_type": meta.robot_type}


def check_batches(root: Path, policy_type: str, batch_size: int, max_batches: int, probs: Problems, expected_tasks: set[str],
                  actions: dict[int, object], ep_bounds: dict[int, tuple[int, int]]) -> dict:
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy_config

    ds_meta = LeRobotDatasetMetadata("local/x", root=root)
    cfg = make_policy_config(policy_type, device="cpu")
    delta = resolve_delta_timestamps(cfg, ds_meta)
    ds = LeRobotDataset("local/x", root=root, delta_timestamps=delta, video_backend="pyav")
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=0,
                                         generator=torch.Generator().manual_seed(0))
    fps = ds_meta.fps
    cams = list(ds_meta.camera_keys)
    n_obs = len(delta.get("observation.state", [0])) if delta else 1
    act_deltas = [round(d * fps) for d in delta["action"]] if delta and "action" in delta else [0]
    P = ds_meta.features["observation.state"]["shape"][0]
    A = ds_meta.features["action"]["shape"][0]
    t0, n_batches, n_items, checked_actions = time.perf_counter(), 0, 0, 0
    chan_sum = {c: torch.zeros(3, dtype=torch.float64) for c in cams}
    chan_n = dict.fromkeys(cams, 0)
    for batch in loader:
        B = len(batch["index"])
        obs_shape = (B, n_obs) if delta and "observation.state" in delta else (B,)
        for c in cams:
            x = batch.get(c)
            if not probs.check(x is not None, f"{policy_type}: batch has no {c!r}"):
                continue
            H, W = ds_meta.features[c]["shape"][:2]
            probs.check(x.dtype == torch.float32, f"{policy_type}: {c} dtype {x.dtype}, expected float32")
            probs.check(tuple(x.shape) == (*obs_shape, 3, H, W), f"{policy_type}: {c} shape {tuple(x.shape)}, expected {(*obs_shape, 3, H, W)}")
            lo, hi = float(x.min()), float(x.max())
            probs.check(0.0 <= lo and hi <= 1.0, f"{policy_type}: {c} values in [{lo:.3f}, {hi:.3f}], expected [0, 1]")
            cur = x[:, -1] if x.ndim == 5 else x  # the current frame of each item
            chan_sum[c] += cur.double().sum(dim=(0, 2, 3))
            chan_n[c] += cur.shape[0] * cur.shape[2] * cur.shape[3]
        s = batch["observation.state"]
        probs.check(s.dtype == torch.float32 and tuple(s.shape) == (*obs_shape, P),
                    f"{policy_type}: observation.state {s.dtype} {tuple(s.shape)}, expected float32 {(*obs_shape, P)}")
        a = batch["action"]
        K = len(act_deltas)
        want = (B, K, A) if delta and "action" in delta else (B, A)
        probs.check(a.dtype == torch.float32 and tuple(a.shape) == want, f"{policy_type}: action {a.dtype} {tuple(a.shape)}, expected float32 {want}")
        for k in [k for k in batch if k.endswith("_is_pad")]:
            probs.check(batch[k].dtype == torch.bool, f"{policy_type}: {k} dtype {batch[k].dtype}, expected bool")
        probs.check(isinstance(batch.get("task"), list) and len(batch["task"]) == B and set(batch["task"]) <= expected_tasks,
                    f"{policy_type}: task {batch.get('task')!r}: expected {B} of the dataset's tasks")
        for key in ("index", "episode_index", "frame_index"):
            probs.check(batch[key].dtype == torch.int64, f"{policy_type}: {key} dtype {batch[key].dtype}, expected int64")
        probs.check(batch["timestamp"].dtype == torch.float32, f"{policy_type}: timestamp dtype {batch['timestamp'].dtype}")
        # the action window against the data parquet, and padding exactly past the episode's ends
        if a.ndim == 3:
            pad = batch["action_is_pad"]
            for i in range(B):
                idx, ep = int(batch["index"][i]), int(batch["episode_index"][i])
                lo_i, hi_i = ep_bounds[ep]
                for j, d in enumerate(act_deltas):
                    inside = lo_i <= idx + d < hi_i
                    probs.check(bool(pad[i, j]) == (not inside), f"{policy_type}: action_is_pad[{i},{j}] at frame {idx}{d:+d} of "
                                f"episode {ep} [{lo_i}, {hi_i}) is {bool(pad[i, j])}")
                    if inside and probs.check(torch.equal(a[i, j], actions[idx + d]), f"{policy_type}: action window of frame {idx} "
                                              f"step {d:+d} is not the parquet's action of frame {idx + d}"):
                        checked_actions += 1
        n_batches += 1
        n_items += B
        if max_batches and n_batches >= max_batches:
            break
    dt = time.perf_counter() - t0
    means = {c: (chan_sum[c] / max(chan_n[c], 1)).tolist() for c in cams}
    stats = ds_meta.stats
    worst = 0.0
    if not max_batches or n_items >= len(ds):  # the whole dataset: its channel means are the stats' means
        for c in cams:
            ref = stats[c]["mean"].reshape(3).tolist()
            err = max(abs(m - r) for m, r in zip(means[c], ref, strict=True))
            worst = max(worst, err)
            probs.check(err <= CHANNEL_MEAN_TOL, f"{policy_type}: {c} decoded channel means {[round(m, 4) for m in means[c]]} vs "
                        f"stats.json {[round(r, 4) for r in ref]}: off by {err:.4f} > {CHANNEL_MEAN_TOL}")
    return {"delta_timestamps": {k: [round(x, 4) for x in v] for k, v in (delta or {}).items()}, "batches": n_batches,
            "items": n_items, "seconds": round(dt, 2), "ms_per_item": round(1e3 * dt / max(n_items, 1), 1),
            "actions_checked_against_parquet": checked_actions,
            "decoded_channel_means": {c: [round(m, 4) for m in v] for c, v in means.items()},
            "channel_mean_max_error": round(worst, 4)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", type=Path, help="the LeRobot dataset folder (himem export-lerobot STORE --out ROOT)")
    p.add_argument("--policies", default="act,diffusion", help="policy types whose default windows to load (comma list)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--max-batches", type=int, default=0, help="stop after this many batches per policy (0: the whole dataset)")
    p.add_argument("--json", type=Path, help="also write the report here")
    a = p.parse_args(argv)

    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a local dataset: LeRobot must never fetch a missing file from the hub
    import lerobot
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    torch.set_num_threads(1)
    probs = Problems()
    report: dict = {"root": str(a.root), "lerobot": lerobot.__version__, "torch": torch.__version__}
    try:
        if not (a.root / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"{a.root}: no meta/info.json; expected a LeRobot dataset (himem export-lerobot STORE --out ROOT)")
        meta = LeRobotDatasetMetadata("local/x", root=a.root)
        missing = sorted({str(p) for ep in range(meta.total_episodes)
                          for p in [meta.get_data_file_path(ep)] + [meta.get_video_file_path(ep, k) for k in meta.video_keys]
                          if not (a.root / p).is_file()})
        if missing:  # LeRobot would try the hub for them
            raise FileNotFoundError(f"{a.root}: files the episodes table names are missing: {', '.join(missing)}")
        t0 = time.perf_counter()
        ds = LeRobotDataset(repo_id="local/x", root=a.root, video_backend="pyav")
        report["load_seconds"] = round(time.perf_counter() - t0, 2)
        report["meta"] = check_meta(ds, probs)
        item = ds[0]
        report["item_keys"] = sorted(item)
        for c in ds.meta.camera_keys:
            H, W = ds.meta.features[c]["shape"][:2]
            probs.check(tuple(item[c].shape) == (3, H, W), f"ds[0][{c!r}] shape {tuple(item[c].shape)}, expected (3, {H}, {W})")
        hf = ds.hf_dataset
        index = [int(i) for i in hf["index"]]
        acts = torch.stack(list(hf["action"]))
        actions = dict(zip(index, acts, strict=True))
        ep_bounds = {int(e["episode_index"]): (int(e["dataset_from_index"]), int(e["dataset_to_index"])) for e in ds.meta.episodes}
        probs.check(sum(hi - lo for lo, hi in ep_bounds.values()) == len(ds), "episode ranges do not cover the frames")
        tasks = set(ds.meta.tasks.index)
        report["policies"] = {}
        for t in [s.strip() for s in a.policies.split(",") if s.strip()]:
            report["policies"][t] = check_batches(a.root, t, a.batch_size, a.max_batches, probs, tasks, actions, ep_bounds)
    except Exception as e:  # noqa: BLE001 - LeRobot's reader refusing the dataset is the finding
        if not isinstance(e, FileNotFoundError):
            import traceback

            traceback.print_exc()
        probs.items.append(f"{type(e).__name__}: {e}")
    report["problems"] = probs.items
    report["ok"] = not probs.items
    m = report.get("meta", {})
    print(f"LeRobot {report['lerobot']} (torch {report['torch']}) read {a.root}: {m.get('episodes')} episodes, {m.get('frames')} "
          f"frames at {m.get('fps')} fps, {m.get('tasks')} tasks, cameras {m.get('cameras')}, shapes {m.get('shapes')}")
    for t, r in report.get("policies", {}).items():
        win = ", ".join(f"{k} {len(v)} x [{v[0]:+g}, {v[-1]:+g}] s" for k, v in r["delta_timestamps"].items()) or "none"
        print(f"  {t}: windows {win}; {r['batches']} batches / {r['items']} items in {r['seconds']} s "
              f"({r['ms_per_item']} ms/item); {r['actions_checked_against_parquet']} chunk actions equal the parquet's; "
              f"decoded channel means within {r['channel_mean_max_error']} of stats.json")
    for msg in probs.items:
        print(f"  PROBLEM: {msg}")
    print("OK" if report["ok"] else f"FAILED: {len(probs.items)} problem(s)")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
