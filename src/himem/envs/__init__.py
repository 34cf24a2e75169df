"""The built-in benchmark: MuJoCo memory tasks with scripted experts.

``TASKS`` (name -> memory type, description, arms) and ``task_names()`` import nothing heavy;
``make_env`` imports mujoco and gymnasium (extra ``sim``) on first use. Gymnasium ids are
``himem/<task>-v0`` (registered when gymnasium is installed)::

    from himem.envs import make_env
    env = make_env("press_button", image_size=64)
    obs, info = env.reset(seed=0)            # obs: {"images": {"front", "wrist"}, "proprio", "instruction"}
"""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # must precede the first mujoco import (osmesa is the fallback)

from himem.envs.memsuite.tasks import _TASKS, get_task, task_names

TASKS: dict[str, dict[str, Any]] = {
    name: {"memory": cls.memory, "description": cls.description, "arms": cls.arms, "default_delay": cls.default_delay}
    for name, cls in _TASKS.items()
}
MEMORY_TASKS = [n for n, t in TASKS.items() if t["memory"] in ("M1", "Mn")]


def make_env(
    task: str,
    image_size: int = 64,
    cameras: list[str] | None = None,
    delay: int | None = None,
    render: bool = True,
    **kwargs: Any,
):
    """A ``MemSuiteEnv`` for ``task``; kwargs: obs_steps, instruction_split, max_steps, max_step, perturb."""
    from himem._optional import require

    require("mujoco", "sim", "the built-in suite")
    require("gymnasium", "sim", "the built-in suite")
    from himem.envs.memsuite.core import MemSuiteEnv

    get_task(task)  # did-you-mean on a mistyped name
    return MemSuiteEnv(task, image_size=image_size, cameras=cameras, delay=delay, render=render, **kwargs)


def _register() -> None:
    try:
        import gymnasium as gym
    except ImportError:  # pragma: no cover - sim extra not installed
        return
    for name in TASKS:
        gid = f"himem/{name}-v0"
        if gid not in gym.registry:
            gym.register(id=gid, entry_point="himem.envs.memsuite.core:MemSuiteEnv", kwargs={"task": name})


_register()

__all__ = ["MEMORY_TASKS", "TASKS", "get_task", "make_env", "task_names"]
