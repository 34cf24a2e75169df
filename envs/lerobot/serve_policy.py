"""Serve a LeRobot pretrained policy (ACT, Diffusion Policy, ...) with himem's PolicyServer, in openpi's protocol.

Runs in the LeRobot peer environment (``make env-lerobot``)::

    .venv-lerobot/bin/python envs/lerobot/serve_policy.py --policy-dir OUT/checkpoints/last/pretrained_model --port 8001
    .venv/bin/himem eval --policy ws://127.0.0.1:8001 --task pick_place --episodes 20      # from the main environment

``--policy-dir`` is what ``lerobot-train`` writes under ``OUTPUT_DIR/checkpoints/<step>/pretrained_model``:
``config.json``, ``model.safetensors`` and the processor pipelines (``policy_preprocessor.json``,
``policy_postprocessor.json`` and their state files: the dataset's normalization stats). The policy and its
processors are loaded with LeRobot's own API (``PreTrainedConfig.from_pretrained``, the policy class's
``from_pretrained``, ``make_pre_post_processors(pretrained_path=...)``) and each step goes through LeRobot's own
``predict_action`` (numpy HWC uint8 frames -> float CHW in [0, 1] with a batch dimension, the preprocessor, the
policy's ``select_action``, the postprocessor), as ``lerobot-record`` runs a policy on a robot.

The adapter maps himem's observation ``{"images": {cam: (H, W, 3) uint8}, "proprio": (P,), "instruction": str}`` to
LeRobot's keys (``observation.images.<cam>``, ``observation.state``, ``task``) and answers one action a step
(``chunk: 1`` in the metadata), so the client sends every step's observation. The chunking stays LeRobot's: ACT's
action queue (``n_action_steps`` of each predicted chunk, or its temporal ensemble) and Diffusion Policy's queues of
the last ``n_obs_steps`` observations and of actions live inside the policy, and ``reset(seed)`` (each episode's
``episode_start``) empties them, resets the processors and seeds torch's generator (Diffusion Policy's sampling).

Every connection gets its own policy: one copy of the module per session whose parameters and buffers are the
loaded ones (shared, read-only under inference mode) and whose queues are its own, so sessions never share state.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import os
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("lerobot-serve")

IMAGE_PREFIX = "observation.images."
STATE = "observation.state"
ACTION = "action"


class LoadedPolicy:
    """The weights and processors, loaded once; ``session()`` gives one connection its own policy over them."""

    def __init__(self, policy_dir: str | Path, device: str = "cpu"):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        self.dir = Path(policy_dir)
        missing = [f for f in ("config.json", "model.safetensors") if not (self.dir / f).is_file()]
        if missing:
            raise FileNotFoundError(f"--policy-dir {self.dir}: no {', '.join(missing)}; expected a LeRobot pretrained_model "
                                    "folder (lerobot-train's OUTPUT_DIR/checkpoints/last/pretrained_model)")
        self.device = torch.device(device)
        cfg = PreTrainedConfig.from_pretrained(self.dir)
        cfg.device = device
        if cfg.type == "lingbot_va" and getattr(cfg, "attn_mode", None) == "flex":
            # LingBot-VA trains with FlexAttention's block masks (attn_mode "flex", LeRobot's "training only") and
            # infers with SDPA over its KV cache ("torch"); the attention modules hold no weights, so the checkpoint
            # loads the same under either.
            cfg.attn_mode = "torch"
        self.cfg = cfg
        self.policy = get_policy_class(cfg.type).from_pretrained(self.dir, config=cfg)
        self.policy.to(self.device).eval()
        self.pre, self.post = make_pre_post_processors(
            cfg, pretrained_path=str(self.dir), preprocessor_overrides={"device_processor": {"device": device}})
        self.cameras = [k[len(IMAGE_PREFIX):] for k in cfg.input_features if k.startswith(IMAGE_PREFIX)]
        if not self.cameras:
            raise ValueError(f"{self.dir}: the policy reads no camera (no observation.images.* input feature)")
        self.image_shapes = {c: tuple(cfg.input_features[IMAGE_PREFIX + c].shape) for c in self.cameras}  # (3, H, W)
        self.proprio_dim = int(cfg.input_features[STATE].shape[0]) if STATE in cfg.input_features else 0
        self.action_dim = int(cfg.output_features[ACTION].shape[0])
        self._shared = {id(t): t for t in [*self.policy.parameters(), *self.policy.buffers()]}
        self._lock = threading.Lock()

    def session(self) -> LeRobotServedPolicy:
        with self._lock:  # deepcopy walks the module; the memo keeps every parameter and buffer shared
            policy = copy.deepcopy(self.policy, memo=dict(self._shared))
            pre, post = copy.deepcopy(self.pre), copy.deepcopy(self.post)
        return LeRobotServedPolicy(self, policy, pre, post)

    def metadata(self) -> dict[str, Any]:
        import lerobot
        import torch

        H, W = self.image_shapes[self.cameras[0]][1:]
        policy_cfg = json.loads((self.dir / "config.json").read_text())
        train = {}
        tc = self.dir / "train_config.json"
        if tc.is_file():
            t = json.loads(tc.read_text())
            ds = t.get("dataset") or {}
            train = {k: t.get(k) for k in ("steps", "batch_size", "seed", "num_workers")} | {
                "dataset": {k: ds.get(k) for k in ("repo_id", "root", "video_backend")}}
        n_params = sum(p.numel() for p in self.policy.parameters())
        return {
            "cameras": self.cameras, "image_size": int(H), "image_shape": [int(H), int(W)],
            "proprio_dim": self.proprio_dim, "action_dim": self.action_dim,
            "chunk": 1, "action_horizon": 1, "n_action_steps": 1, "temporal_ensemble": None, "update_memory": "every_step",
            "memory": False, "policy_type": self.cfg.type, "framework": "lerobot",
            "config": {"kind": "lerobot", "policy_type": self.cfg.type, "lerobot": lerobot.__version__, "torch": torch.__version__,
                       "params": n_params, "policy": policy_cfg, "train": train, "policy_dir": str(self.dir.resolve())},
        }


class LeRobotServedPolicy:
    """One session's policy: ``reset(seed)`` and ``select_action(himem obs) -> (A,) float32``."""

    def __init__(self, loaded: LoadedPolicy, policy, pre, post):
        self.loaded, self.policy, self.pre, self.post = loaded, policy, pre, post
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        import torch

        self.policy.reset()  # ACT's action queue / temporal ensembler, Diffusion Policy's observation and action queues
        self.pre.reset()
        self.post.reset()
        if seed is not None:
            torch.manual_seed(int(seed))

    def to_lerobot(self, obs: dict[str, Any]) -> tuple[dict[str, np.ndarray], str]:
        from himem.errors import DataError  # the server sends its message to the client as written

        L = self.loaded
        images = obs.get("images")
        if not isinstance(images, dict):
            raise DataError(f"observation: expected 'images' {{camera: (H, W, 3) uint8}}, got keys {sorted(obs)}")
        out: dict[str, np.ndarray] = {}
        for c in L.cameras:
            if c not in images:
                raise DataError(f"observation 'images': no camera {c!r}; this policy reads {L.cameras}, got {sorted(images)}")
            im = np.asarray(images[c])
            _, H, W = L.image_shapes[c]
            if im.shape != (H, W, 3) or im.dtype != np.uint8:
                raise DataError(f"observation 'images[{c!r}]': expected ({H}, {W}, 3) uint8 (the training frames), "
                                 f"got {im.shape} {im.dtype}; render at image_size {H}")
            out[IMAGE_PREFIX + c] = np.ascontiguousarray(im)
        if L.proprio_dim:
            s = np.asarray(obs.get("proprio"), np.float32).reshape(-1)
            if s.shape != (L.proprio_dim,):
                raise DataError(f"observation 'proprio': expected ({L.proprio_dim},), got {s.shape}")
            out[STATE] = s
        return out, str(obs.get("instruction") or "")

    def select_action(self, obs: dict[str, Any]) -> np.ndarray:
        from lerobot.common.control_utils import predict_action

        lr_obs, task = self.to_lerobot(obs)
        action = predict_action(lr_obs, self.policy, self.loaded.device, self.pre, self.post, use_amp=False, task=task)
        a = action.detach().to("cpu").float().numpy().reshape(-1)
        if a.shape != (self.loaded.action_dim,):
            raise RuntimeError(f"the policy returned an action of shape {a.shape}, expected ({self.loaded.action_dim},)")
        return a.astype(np.float32)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--policy-dir", required=True, type=Path,
                   help="a LeRobot pretrained_model folder (lerobot-train: OUTPUT_DIR/checkpoints/last/pretrained_model)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8001, help="0: any free port (printed, and written to --port-file)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: as the evaluations on this machine)")
    p.add_argument("--api-key", default=os.environ.get("HIMEM_API_KEY"), help="required off loopback (or HIMEM_API_KEY)")
    p.add_argument("--max-sessions", type=int, default=8)
    p.add_argument("--port-file", type=Path, help="write the bound port here once serving (for scripts)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

    import torch

    from himem.serve.server import PolicyServer, public_metadata

    torch.set_num_threads(a.threads)
    loaded = LoadedPolicy(a.policy_dir, a.device)
    meta = loaded.metadata()
    log.info("metadata: %s", json.dumps(meta, default=str))
    server = PolicyServer(loaded.session, metadata=public_metadata(meta), host=a.host, port=a.port, api_key=a.api_key,
                          max_sessions=a.max_sessions)
    server.start()
    print(f"serving LeRobot {meta['policy_type']} ({meta['config']['params'] / 1e6:.2f}M params, cameras {meta['cameras']}, "
          f"{meta['image_size']} px, proprio {meta['proprio_dim']}, action {meta['action_dim']}) on ws://{a.host}:{server.port}",
          flush=True)
    if a.port_file:
        a.port_file.write_text(f"{server.port}\n")
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
