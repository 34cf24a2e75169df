"""A broken offscreen-GL stack gives one line naming the system packages; those packages are the ones we document."""

import re
import subprocess
import sys
import textwrap
from pathlib import Path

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
