from pathlib import Path

import torch

import himem
from himem.train.seed import NUMERICS_ENV, code_version, numerics_info, seed_everything


def test_seed_everything_repeats_torch_draws():
    seed_everything(3)
    a = torch.rand(4)
    seed_everything(3)
    assert torch.equal(a, torch.rand(4))


def test_numerics_info_names_the_kernels_and_only_the_variables_that_are_set(monkeypatch):
    for k in NUMERICS_ENV:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MKL_CBWR", "AVX2")
    info = numerics_info()
    assert info["env"] == {"MKL_CBWR": "AVX2"}
    assert info["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert info["torch"] == torch.__version__ and info["torch_threads"] == torch.get_num_threads()
    assert info["cores"] >= 1 and info["cpu"]


def test_code_version_names_this_checkout():
    v = code_version()
    assert v["himem"] == himem.__version__
    root = Path(himem.__file__).resolve().parents[2]
    if (root / ".git").exists():  # a source checkout (CI's clone): the commit is HEAD's
        assert v["commit"] is not None and len(v["commit"]) == 40 and isinstance(v["dirty"], bool)
    else:
        assert v["commit"] is None
