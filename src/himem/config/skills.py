"""Stage II skill-discovery section. OWNED BY the Stage II work; placeholder fields."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SkillConfig:
    stages: int = 2  # H: hierarchy stages


PRESETS = {"tiny": SkillConfig(), "cpu": SkillConfig(), "paper": SkillConfig()}
