"""The step budget: every optimizer-step count of a config, and the one operation that scales them all.

``himem quickstart --budget-scale X`` and ``himem train --budget-scale X`` both multiply these counts of the preset
(or ``--config``) they start from, before the command's ``KEY=VALUE`` overrides, which win.
"""

from __future__ import annotations

from typing import Any

from himem.errors import ConfigError

# Every optimizer-step count (section.field of HiMemConfig): each stage, Stage II's skill discovery and grounding
# warmup, and Stage III's teacher-forced warmup.
BUDGET_STEPS = ("train1.steps", "skills.steps", "policy.ground_steps", "train2.steps", "train3.steps",
                "memory.teacher_warmup_steps")


def budget_steps(cfg: Any) -> dict[str, int]:
    """{section.field: cfg's value} for every BUDGET_STEPS count."""
    out = {}
    for key in BUDGET_STEPS:
        section, name = key.split(".")
        out[key] = getattr(getattr(cfg, section), name)
    return out


def scaled_budget(cfg: Any, scale: float) -> list[str]:
    """Overrides that multiply ``cfg``'s BUDGET_STEPS by ``scale`` (rounded; a step count >= 1 stays >= 1, 0 stays 0).

    ``scale`` 1 gives none, so the config is the unscaled one exactly."""
    if not scale > 0:
        raise ConfigError(f"--budget-scale must be > 0 (a multiple of the preset's training steps), got {scale}")
    if scale == 1.0:
        return []
    return [f"{key}={max(1, round(n * scale)) if n > 0 else 0}" for key, n in budget_steps(cfg).items()]
