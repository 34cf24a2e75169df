"""``himem train``: ``--section.field value`` overrides, and --resume / --resume-allow-changes on a changed config."""

import pytest
import torch

from himem.cli.main import main
from himem.data.synthetic import make_synthetic_store
from himem.flow.cache import compute_cache


def test_space_form_overrides_and_resume_flags(tmp_path, capsys):
    from himem.config import get_preset

    torch.set_num_threads(1)
    store = make_synthetic_store(tmp_path / "store", episodes=4, T=8, size=32)
    run = tmp_path / "run"
    compute_cache(store, run / "flow", get_preset("tiny").flow, progress=False)
    base = ["train", "--stage", "1", "--run", str(run), "--preset", "tiny", "--store", str(store.root)]
    # --train1.steps 2 (space form) and train1.save_every=1 (positional) both apply
    assert main([*base, "--train1.steps", "2", "train1.save_every=1"]) == 0
    assert (run / "stage1" / "checkpoints" / "step_000002").is_dir()
    capsys.readouterr()
    # a positional override after an option is an override too, not an unknown argument
    assert main([*base, "--train1.steps", "3", "--resume", "train1.batch_size=8"]) == 1
    err = capsys.readouterr().err
    assert "train1.batch_size: 4 -> 8" in err and "--resume-allow-changes" in err and "Traceback" not in err
    assert main([*base, "--train1.steps", "3", "--resume-allow-changes", "train1.batch_size=8"]) == 0
    assert "train1.batch_size: 4 -> 8" in capsys.readouterr().err
    assert main([*base, "--resume", "--train1.steps", "4", "--train1.batch_size", "8"]) == 0  # extending: no flag
    assert (run / "stage1" / "checkpoints" / "step_000004").is_dir()


@pytest.mark.parametrize("argv", [["--train1.steps"], ["--train1.steps", "--resume"]])
def test_override_flag_without_a_value_is_a_named_error(argv, capsys):
    assert main(["train", "--stage", "1", "--run", "x", *argv]) == 2
    assert "--train1.steps VALUE" in capsys.readouterr().err
