"""A broken offscreen-GL stack gives one line naming the system packages; those packages are the ones we document."""

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from himem.envs import RENDER_APT_PACKAGES

ROOT = Path(__file__).resolve().parents[2]


def test_broken_gl_stack_names_the_packages(tmp_path):
    # a stand-in `mujoco` that fails on import the way the real one does when PyOpenGL finds no GL library
    (tmp_path / "mujoco").mkdir()
    (tmp_path / "mujoco" / "__init__.py").write_text(
        "import ctypes\nraise ctypes.ArgumentError(\"argument 1: AttributeError: 'NoneType' object has no attribute 'glGetError'\")\n")
    code = textwrap.dedent("""
        import sys
        sys.path.insert(0, sys.argv[1])
        from himem.envs import make_env
        from himem.errors import SystemLibraryError
        try:
            make_env("pick_place", image_size=16)
        except SystemLibraryError as e:
            print("MSG", e)
            raise SystemExit(0)
        raise SystemExit("no SystemLibraryError")
    """)
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]
    msg = r.stdout.split("MSG", 1)[1]
    assert "MUJOCO_GL" in msg and "glGetError" in msg and "Traceback" not in r.stdout
    assert all(p in msg for p in RENDER_APT_PACKAGES)


def test_documented_apt_packages_agree():
    make = re.search(r"^APT_PACKAGES := (.+)$", (ROOT / "Makefile").read_text(), re.MULTILINE).group(1).split()
    readme = (ROOT / "README.md").read_text()
    for p in RENDER_APT_PACKAGES:
        assert p in make, f"Makefile APT_PACKAGES lacks {p}"
    assert " ".join(make) in readme, "the README's apt-get line should list the Makefile's APT_PACKAGES"


_FRAMES = textwrap.dedent("""
    import hashlib, os, sys
    import numpy as np
    from himem.envs import make_env
    h = hashlib.sha1()
    for task in ("put_back_block", "press_button"):
        env = make_env(task, image_size=32)
        obs, _ = env.reset(seed=3)
        rng = np.random.default_rng(3)
        for _ in range(15):
            for c in sorted(obs["images"]):
                h.update(np.ascontiguousarray(obs["images"][c]).tobytes())
            obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
    print(os.environ.get("LP_NUM_THREADS"), h.hexdigest())
""")


@pytest.mark.sim
def test_llvmpipe_renders_in_the_calling_thread_by_default_with_the_same_pixels():
    """himem.envs sets LP_NUM_THREADS=0 unless the caller set it (llvmpipe's worker threads cost more than they save on
    the suite's small frames); the frames are the same bytes with Mesa's threads."""
    import os

    def run(lp):
        env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"} | ({} if lp is None else {"LP_NUM_THREADS": lp})
        out = subprocess.run([sys.executable, "-c", _FRAMES], check=False, capture_output=True, text=True, env=env, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return out.stdout.split()

    default, threaded = run(None), run("2")
    assert default[0] == "0" and threaded[0] == "2"
    assert default[1] == threaded[1]
