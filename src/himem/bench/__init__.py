"""Benchmarks whose simulators live in their own environments: the policy is served from ours, the benchmark runs
as a thin client in its own venv (``make env-<benchmark>``), and the two talk openpi's protocol (``himem serve``)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from himem.errors import ConfigError, DataError


def client_env() -> dict[str, str]:
    """A benchmark client's environment: offscreen MuJoCo (EGL unless MUJOCO_GL says otherwise), one OpenMP thread
    (the clients run beside training), and no warnings from the benchmark's own pins."""
    return dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")


def env_python(path: str | os.PathLike, name: str, build: str) -> str:
    """The python of a benchmark's venv, or a ConfigError naming the benchmark (``name``) and how to build it
    (``build``, e.g. "run `make env-libero` (it creates .venv-libero ...)")."""
    py = Path(path)
    if not py.exists():
        raise ConfigError(f"--env-python {py}: the {name} environment is not built; {build}, or pass its python")
    return str(py)


def run_client(python: str, module: str, args: list[str], name: str, progress: bool) -> None:
    """``python -m MODULE ARGS`` in a benchmark's venv, its output streaming through; a failure is a DataError."""
    cmd = [python, "-m", module, *args, *([] if progress else ["--no-progress"])]
    r = subprocess.run(cmd, env=client_env(), check=False)
    if r.returncode != 0:
        raise DataError(f"the {name} client failed (exit {r.returncode}): {' '.join(cmd)}")
