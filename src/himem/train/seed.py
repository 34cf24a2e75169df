from __future__ import annotations

import os
import platform
import random

import numpy as np
import torch


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


# Environment variables that pick the CPU kernels torch and its libraries run (and so the floats they produce):
# torch's own vectorised kernels, MKL's BLAS code path (conditional numerical reproducibility) and oneDNN's ISA.
NUMERICS_ENV = ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "ONEDNN_MAX_CPU_ISA", "OMP_NUM_THREADS")


def numerics_info() -> dict:
    """What decides whether two runs with the same seeds compute the same floats: the CPU, torch and its kernel
    set, the thread count and the environment variables that change the kernels. Runs with the same values here
    have given the same numbers; a CPU with another instruction set (e.g. AVX2 against AVX-512) runs other
    kernels, whose rounding differs, and a training run then diverges from there (docs/quickstart.md)."""
    cpu = ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        pass
    return {"cpu": cpu or platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "torch": torch.__version__, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch_threads": torch.get_num_threads(), "platform": platform.platform(),
            "env": {k: os.environ[k] for k in NUMERICS_ENV if k in os.environ}}


def code_version() -> dict:
    """Which code ran: himem's version and, where himem runs from a git checkout, its commit and whether the work
    tree had uncommitted changes (``dirty``); ``commit`` is None outside a checkout or without git."""
    import subprocess
    from pathlib import Path

    import himem

    root = Path(himem.__file__).resolve().parents[2]
    out = {"himem": himem.__version__, "commit": None, "dirty": None}
    if not (root / ".git").exists():
        return out
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=False)
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return out
    if head.returncode == 0:
        out["commit"] = head.stdout.strip()
        out["dirty"] = bool(status.stdout.strip()) if status.returncode == 0 else None
    return out
