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
# Mesa's llvmpipe renders in the calling thread: its worker threads (one per core by default) cost more than they
# save on the suite's 32-64 px frames, mostly in the read-back (the pixels are the same bytes). Set before EGL starts.
os.environ.setdefault("LP_NUM_THREADS", "0")

from himem._optional import require
from himem.envs.memsuite.tasks import _TASKS, get_task, task_names
from himem.errors import MissingExtraError, SystemLibraryError

TASKS: dict[str, dict[str, Any]] = {
    name: {"memory": cls.memory, "description": cls.description, "arms": cls.arms, "default_delay": cls.default_delay}
    for name, cls in _TASKS.items()
}
MEMORY_TASKS = [n for n, t in TASKS.items() if t["memory"] in ("M1", "Mn")]


RENDER_APT_PACKAGES = ("libegl1", "libgl1-mesa-dri", "libopengl0")  # Debian/Ubuntu; the Makefile's APT_PACKAGES too


def import_mujoco():
    """``import mujoco``, with one-line errors: the ``sim`` extra missing, or the offscreen GL stack not working.

    With ``MUJOCO_GL=egl`` mujoco sets up EGL while it is imported; without the system GL libraries that fails deep in
    PyOpenGL (e.g. ``ctypes.ArgumentError ... 'NoneType' object has no attribute 'glGetError'``).
    """
    try:
        return require("mujoco", "sim", "the built-in suite")
    except MissingExtraError:
        raise
    except Exception as e:  # noqa: BLE001 (any GL failure becomes the named error)
        gl = os.environ.get("MUJOCO_GL", "")
        raise SystemLibraryError(
            f"MuJoCo could not set up offscreen rendering with MUJOCO_GL={gl!r} ({type(e).__name__}: {e}); install the "
            f"system libraries (Debian/Ubuntu: `sudo apt-get install {' '.join(RENDER_APT_PACKAGES)}`, or `sudo make "
            "system-deps`), or use MUJOCO_GL=osmesa with libosmesa6"
        ) from None


def make_env(
    task: str,
    image_size: int = 64,
    cameras: list[str] | None = None,
    delay: int | None = None,
    render: bool = True,
    **kwargs: Any,
):
    """A ``MemSuiteEnv`` for ``task``; kwargs: obs_steps, instruction_split, max_steps, max_step, perturb."""
    import_mujoco()
    require("gymnasium", "sim", "the built-in suite")
    # lazy: imports mujoco and gymnasium, checked just above with a named MissingExtraError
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
