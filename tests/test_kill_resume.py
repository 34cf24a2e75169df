"""benchmarks/bench_kill_resume.py on its fastest setting: Stage I killed with SIGKILL twice, resumed, bit-identical;
and what the bench found: a flow manifest write killed half way left its temporary file behind for good.

The bench's chain stops after Stage I (collect -> flow -> stage1), so the reference, the control and both killed runs
take about a minute together; the full bench (every stage, 10 runs) is `python benchmarks/bench_kill_resume.py`.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_kill_resume.py"


def test_flow_removes_a_killed_manifest_write(tmp_path):
    from himem.config import get_preset
    from himem.data.synthetic import make_synthetic_store
    from himem.flow.cache import compute_cache

    store = make_synthetic_store(tmp_path / "store", episodes=2, T=4, size=16)
    root = tmp_path / "flow"
    root.mkdir()
    (root / ".manifest.json.tmp-0badf00d").write_text('{"format": "himem-fl')  # SIGKILL inside atomic_write_text
    compute_cache(store, root, get_preset("tiny").flow, progress=False)
    assert sorted(p.name for p in root.iterdir()) == ["000000.npz", "000001.npz", "manifest.json"]


@pytest.mark.slow
@pytest.mark.sim
def test_killed_stage1_resumes_bit_identical(tmp_path):
    pytest.importorskip("mujoco")
    out = tmp_path / "kill_resume.json"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, str(BENCH), "--runs", "2", "--stages", "stage1", "--seed", "1", "--steps", "30", "--save-every", "3",
                        "--tmp", str(tmp_path),
                        "--out", str(out)], capture_output=True, text=True, env=env, timeout=600, check=False)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["runs"] == 2 and res["equal"] == 2 and res["lost_anything"] == 0 and res["control_equal"] is True
    assert res["config"]["last_stage"] == "stage1"
    killed = [row for row in res["rows"] if row["stage"]]
    assert [row["stage"] for row in killed] == ["stage1", "stage1"]
    assert all(row["ok"] and row["equal"] and not row["differs"] and not row["lost"] for row in killed)
    assert all("--resume" in row["resume_command"] for row in killed)
    assert "2 runs, 2 equal to the uninterrupted run, 0 lost anything" in r.stdout
    assert not list(tmp_path.glob("himem-kill-resume-*"))  # the work directory is removed
