"""The flow cache against damaged files (issue 27): a truncated episode file is recomputed with a warning, an
unreadable one is a named error for readers, and no flow is computed from a damaged store episode."""

import numpy as np
import pytest

from himem.config.flow import FlowConfig
from himem.data.synthetic import make_synthetic_store
from himem.errors import DataError, StaleCacheError
from himem.flow.cache import FlowSource, compute_cache, episode_path

CFG = FlowConfig(size=8, dis_preset="fast")


@pytest.fixture()
def store(tmp_path):
    return make_synthetic_store(tmp_path / "store", episodes=3, T=10, size=32)


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def test_truncated_episode_file_is_recomputed_with_a_warning(store, tmp_path, capsys):
    out = tmp_path / "flow"
    compute_cache(store, out, CFG, progress=False)
    good = FlowSource(out).episode(1)
    _truncate(episode_path(out, 1))
    compute_cache(store, out, CFG, progress=False)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "warning: cache file" in err[0] and "000001.npz is unreadable (BadZipFile" in err[0]
    np.testing.assert_array_equal(FlowSource(out).episode(1), good)


def test_reader_names_an_unreadable_episode_file(store, tmp_path):
    out = tmp_path / "flow"
    compute_cache(store, out, CFG, progress=False)
    _truncate(episode_path(out, 2))
    with pytest.raises(StaleCacheError, match=r"episode file 000002.npz is unreadable \(BadZipFile.*himem flow"):
        FlowSource(out).episode(2)


def test_no_flow_is_computed_from_a_damaged_episode(store, tmp_path):
    chunk = store.root / "episodes" / "000001" / "images" / "wrist" / "c" / "0" / "0" / "0" / "0"
    chunk.unlink()  # zarr would read it back as black frames
    with pytest.raises(DataError, match=r"episode 1 field 'images/wrist' steps 0-9 do not match their checksum"):
        compute_cache(store.root, tmp_path / "flow", CFG, progress=False)
    assert not episode_path(tmp_path / "flow", 1).exists()
