"""The top-level config and the named presets (``tiny``, ``cpu``, ``quickstart``, ``paper``, ``rmbench``).

``HiMemConfig`` composes one section per component; each section module owns its dataclass and
its per-preset values (``PRESETS``), so a preset is assembled here without one giant file. ``quickstart`` is the cpu
preset with the changes ``himem quickstart`` trains with, listed in ``_quickstart``; ``rmbench`` is the cpu preset told
about RMBench's dual-arm AgileX Piper (``_rmbench``). The step budget of any config is
scaled in one operation (``himem.config.budget``: ``--budget-scale``).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar

from himem.config import decoder as _decoder
from himem.config import finetune as _finetune
from himem.config import flow as _flow
from himem.config import memory as _memory
from himem.config import policy as _policy
from himem.config import skills as _skills
from himem.config import subgoal as _subgoal
from himem.config import tokenizer as _tok
from himem.config.base import apply_overrides, check, closest, from_dict, to_dict
from himem.config.budget import BUDGET_STEPS, budget_steps, scaled_budget
from himem.config.data import DataConfig
from himem.config.decoder import DecoderConfig
from himem.config.finetune import FinetuneConfig
from himem.config.flow import FlowConfig
from himem.config.inference import InferenceConfig
from himem.config.memory import MemoryConfig
from himem.config.policy import PolicyConfig
from himem.config.skills import SkillConfig
from himem.config.subgoal import SubgoalConfig
from himem.config.tokenizer import TokenizerConfig
from himem.config.train import TrainConfig
from himem.errors import ConfigError

__all__ = [
    "BUDGET_STEPS",
    "MOVED_KEYS",
    "PRESET_NAMES",
    "DataConfig",
    "DecoderConfig",
    "FinetuneConfig",
    "FlowConfig",
    "HiMemConfig",
    "InferenceConfig",
    "MemoryConfig",
    "PolicyConfig",
    "SkillConfig",
    "SubgoalConfig",
    "TokenizerConfig",
    "TrainConfig",
    "apply_overrides",
    "budget_steps",
    "check",
    "check_carry",
    "from_dict",
    "get_preset",
    "scaled_budget",
    "to_dict",
]


# {old key: new key} of the fields that config.json files of older himem versions hold under memory (their memory
# section also held the decoder, inference, subgoal and finetune fields). Such a file loads to the same config
# (``from_dict``); an override that names an old key sets the new one, with a FutureWarning (``apply_overrides``).
MOVED_KEYS: dict[str, str] = {
    "memory.decoder": "decoder.kind",
    "memory.decoder_hidden": "decoder.hidden",
    "memory.decoder_layers": "decoder.layers",
    "memory.gmm_components": "decoder.gmm_components",
    "memory.gmm_min_std": "decoder.gmm_min_std",
    "memory.sample_actions": "inference.sample_actions",
    "memory.n_action_steps": "inference.n_action_steps",
    "memory.temporal_ensemble": "inference.temporal_ensemble",
    "memory.subgoal_events": "subgoal.events",
    "memory.gripper_dims": "subgoal.gripper_dims",
    "memory.position_dims": "subgoal.position_dims",
    **{f"memory.{k}": f"finetune.{k}" for k in (
        "chunk_discount", "alpha_h", "alpha_l", "alpha_b", "alpha_m", "lambda_r", "lambda_w", "gate_pos_weight",
        "subgoal_weight", "init_from_stage2", "freeze_encoder", "cache_features", "freeze_conv_stages")},
}


@dataclass
class HiMemConfig:
    preset: str = "cpu"  # name of the preset this config started from
    seed: int = 0  # global seed (python, numpy, torch; the data order derives from it)
    data: DataConfig = field(default_factory=DataConfig)  # store, cameras, chunk K, image size
    flow: FlowConfig = field(default_factory=FlowConfig)  # Stage I preprocessing: optical flow backend
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)  # Stage I latent-action tokenizer
    skills: SkillConfig = field(default_factory=SkillConfig)  # Stage II dynamic-chunking skill discovery
    policy: PolicyConfig = field(default_factory=PolicyConfig)  # observation encoder, planner, executor (Stage II)
    memory: MemoryConfig = field(default_factory=MemoryConfig)  # memory bank, read/write gates, teacher-forced warmup
    decoder: DecoderConfig = field(default_factory=DecoderConfig)  # Stage III action decoder D_act
    subgoal: SubgoalConfig = field(default_factory=SubgoalConfig)  # subgoal targets: gripper events, end-effector dims
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)  # Stage III loss weights, init, freezing, caching
    inference: InferenceConfig = field(default_factory=InferenceConfig)  # how the policy executes predicted chunks
    train1: TrainConfig = field(default_factory=TrainConfig)  # Stage I optimisation
    train2: TrainConfig = field(default_factory=TrainConfig)  # Stage II optimisation (discovery + pretraining)
    train3: TrainConfig = field(default_factory=TrainConfig)  # Stage III optimisation (fine-tuning)

    MOVED_KEYS: ClassVar[dict[str, str]] = MOVED_KEYS  # read by config.base.from_dict / apply_overrides

    def __post_init__(self):
        check(self.seed >= 0, "seed", f"expected >= 0, got {self.seed}")
        check_carry(self)


def check_carry(cfg: HiMemConfig) -> None:
    """memory.carry_across_windows needs windows to carry the bank across, and batches that come in streams."""
    if not cfg.memory.carry_across_windows:
        return
    check(cfg.data.window > 0, "memory.carry_across_windows",
          "carries the bank across an episode's data.window-step windows, but data.window=0 trains on whole episodes; "
          "set data.window > 0, or memory.carry_across_windows=false")
    check(cfg.train3.group_by_length == 0, "memory.carry_across_windows",
          f"plays each episode's windows in order, so its batches cannot be grouped by length (train3.group_by_length="
          f"{cfg.train3.group_by_length}); set train3.group_by_length=0, or memory.carry_across_windows=false")


def _tiny() -> HiMemConfig:
    t = TrainConfig(steps=4, batch_size=4, warmup_steps=1, save_every=2, log_every=1, threads=1)
    return HiMemConfig(
        preset="tiny",
        data=DataConfig(image_size=32, chunk=4, window=16),
        flow=_flow.PRESETS["tiny"], tokenizer=_tok.PRESETS["tiny"], skills=_skills.PRESETS["tiny"], policy=_policy.PRESETS["tiny"],
        memory=_memory.PRESETS["tiny"], decoder=_decoder.PRESETS["tiny"], subgoal=_subgoal.PRESETS["tiny"],
        finetune=_finetune.PRESETS["tiny"],
        train1=t, train2=dataclasses.replace(t), train3=dataclasses.replace(t),
    )


def _cpu() -> HiMemConfig:
    return HiMemConfig(
        preset="cpu",
        data=DataConfig(image_size=64, chunk=8, window=48),
        flow=_flow.PRESETS["cpu"], tokenizer=_tok.PRESETS["cpu"], skills=_skills.PRESETS["cpu"], policy=_policy.PRESETS["cpu"],
        memory=_memory.PRESETS["cpu"], decoder=_decoder.PRESETS["cpu"], subgoal=_subgoal.PRESETS["cpu"],
        finetune=_finetune.PRESETS["cpu"],
        train1=TrainConfig(steps=1500, batch_size=64, lr=1e-3, warmup_steps=50),
        train2=TrainConfig(steps=1500, batch_size=64, lr=1e-3, warmup_steps=50),
        train3=TrainConfig(steps=2000, batch_size=16, lr=5e-4, warmup_steps=100, group_by_length=16),
    )


def _quickstart() -> HiMemConfig:
    """``himem quickstart``'s experiment: the cpu preset on 32 px frames, Stage III on whole episodes, and a step budget
    that fits the whole quickstart in about 15 min on 2 CPU cores: short Stage I and II, and most of the time in
    Stage III, where the memory tasks are learned. Stage III takes 1000 steps (the first 200 teacher-forced) at twice
    the cpu preset's learning rate, with 2 fixed-point passes after the warmup (how each number was chosen:
    docs/stage3.md "Where the cpu and quickstart settings come from").

    Throughput on 2 cores of an Intel Xeon (denormals flushed, 200 noisy demonstrations per task, observe_and_pick_up
    600): Stage I ~11 it/s (B=32), Stage II pretraining ~5 it/s (B=32), Stage III ~5 it/s teacher-forced and ~3.8 it/s
    after the warmup (himem, one thread beside no_memory), B=8 whole episodes in length-grouped, trimmed batches.
    """
    cpu = _cpu()
    r = dataclasses.replace
    return r(
        cpu,
        preset="quickstart",
        # window=0: Stage III trains on whole episodes. The bank starts empty at every window start, so a window must
        # hold both the cue and the step that needs it (put_back_block spans ~80 steps).
        data=r(cpu.data, image_size=32, window=0),
        train1=r(cpu.train1, steps=300, batch_size=32),
        skills=r(cpu.skills, steps=300),
        train2=r(cpu.train2, steps=600, batch_size=32),
        train3=r(cpu.train3, steps=1000, batch_size=8, lr=1e-3),
        memory=r(cpu.memory, teacher_warmup_steps=200, fixed_point_iters=2),
    )


def _paper() -> HiMemConfig:
    return HiMemConfig(
        preset="paper",
        data=DataConfig(image_size=224, chunk=16, window=64, in_memory=False, num_workers=8),
        flow=_flow.PRESETS["paper"], tokenizer=_tok.PRESETS["paper"], skills=_skills.PRESETS["paper"], policy=_policy.PRESETS["paper"],
        memory=_memory.PRESETS["paper"], decoder=_decoder.PRESETS["paper"], subgoal=_subgoal.PRESETS["paper"],
        finetune=_finetune.PRESETS["paper"],
        train1=TrainConfig(steps=100_000, batch_size=64, lr=1e-4, warmup_steps=2000, save_every=5000),
        train2=TrainConfig(steps=100_000, batch_size=32, lr=5e-5, warmup_steps=2000, save_every=5000),
        # Stage III: 64-step windows of each episode in order, the bank carried across them (memory.carry_across_windows);
        # such batches are not grouped by length
        train3=TrainConfig(steps=50_000, batch_size=8, lr=2e-5, warmup_steps=1000, save_every=5000),
    )


def _rmbench() -> HiMemConfig:
    """The cpu preset for RMBench / RoboTwin episodes imported with ``himem import-hdf5`` (docs/data.md, "RMBench"):
    the dual-arm AgileX Piper, whose 14-D action (the store's action_dim) is the next joint state, [left arm joints 0-5,
    left gripper, right arm joints 0-5, right gripper]; proprio is the importer's default, the joint state (0-13) then
    each arm's end pose (xyz + wxyz quaternion: 14-20 left, 21-27 right).

    - cameras: RoboTwin's head camera and the two wrist cameras, in that order;
    - gripper_dims 6 and 13: the two gripper joints (0 closed, 1 open), whose switches are the events Stage III's
      subgoal targets are built on;
    - position_dims: the two end-effector positions (proprio 14-16, 21-23);
    - the grounding warmup off: it is built for the suite's coloured blocks.
    """
    cpu = _cpu()
    r = dataclasses.replace
    return r(
        cpu,
        preset="rmbench",
        data=r(cpu.data, cameras=["head_camera", "left_camera", "right_camera"]),
        subgoal=r(cpu.subgoal, gripper_dims=[6, 13], position_dims=[14, 15, 16, 21, 22, 23]),
        policy=r(cpu.policy, ground_steps=0, ground_colour_weight=0.0, ground_freeze=False),
    )


_PRESETS = {"tiny": _tiny, "cpu": _cpu, "quickstart": _quickstart, "paper": _paper, "rmbench": _rmbench}
PRESET_NAMES = tuple(_PRESETS)


def get_preset(name: str) -> HiMemConfig:
    """A fresh copy of a named preset; unknown names get a one-line did-you-mean error."""
    if name not in _PRESETS:
        raise ConfigError(f"unknown preset {name!r}{closest(name, PRESET_NAMES)}; valid presets: {', '.join(PRESET_NAMES)}")
    return copy.deepcopy(_PRESETS[name]())  # section PRESETS are shared objects: never hand them out
