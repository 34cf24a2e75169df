import numpy as np
import pytest

from himem.config.flow import FlowConfig
from himem.errors import ConfigError, DataError, MissingExtraError
from himem.flow.backends import DISBackend, make_backend
from himem.flow.ops import flow_to_color, normalize_flow, resize_flow


def test_normalize_flow_divides_x_by_width_and_y_by_height():
    flow = np.zeros((3, 4, 2), np.float32)
    flow[..., 0] = 8.0  # 8 px right
    flow[..., 1] = -3.0  # 3 px up
    out = normalize_flow(flow, width=16, height=12)
    assert np.allclose(out[..., 0], 0.5) and np.allclose(out[..., 1], -0.25)
    with pytest.raises(DataError, match="last axis"):
        normalize_flow(np.zeros((3, 4, 3)), 4, 3)


def test_resize_flow_averages_values_without_rescaling():
    flow = np.zeros((8, 8, 2), np.float32)
    flow[:4, :4, 0] = 0.4  # top-left quadrant moves right by 0.4 of the frame
    small = resize_flow(flow, 2)
    assert small.shape == (2, 2, 2)
    assert np.isclose(small[0, 0, 0], 0.4) and np.isclose(small[1, 1, 0], 0.0)
    assert np.isclose(small.mean(), flow.mean())


def test_flow_to_color():
    f = np.zeros((4, 4, 2), np.float32)
    f[0, 0] = (1, 0)
    img = flow_to_color(f)
    assert img.shape == (4, 4, 3) and img.dtype == np.uint8
    assert img[0, 0].max() == 255 and img[3, 3].max() == 0  # magnitude -> brightness


def _texture(size: int, seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    t = rng.integers(0, 255, (size, size)).astype(np.uint8)
    t = cv2.GaussianBlur(t, (0, 0), 1.5)
    t = cv2.normalize(t, None, 0, 255, cv2.NORM_MINMAX)
    return np.repeat(t[..., None], 3, axis=2)


@pytest.mark.parametrize("preset", ["fast", "medium"])
def test_dis_recovers_a_known_shift(preset):
    img = _texture(96)
    f0 = img[None, 8:72, 8:72]
    f1 = img[None, 8:72, 5:69]  # content moves 3 px right
    flow = DISBackend(preset)(np.ascontiguousarray(f0), np.ascontiguousarray(f1))
    assert flow.shape == (1, 64, 64, 2) and flow.dtype == np.float32
    centre = flow[0, 16:48, 16:48]
    assert abs(np.median(centre[..., 0]) - 3.0) < 0.5
    assert abs(np.median(centre[..., 1])) < 0.5


def test_dis_rejects_bad_frames():
    b = DISBackend("fast")
    with pytest.raises(DataError, match="uint8"):
        b(np.zeros((1, 8, 8, 3), np.float32), np.zeros((1, 8, 8, 3), np.float32))
    with pytest.raises(DataError, match="equal shape"):
        b(np.zeros((1, 8, 8, 3), np.uint8), np.zeros((2, 8, 8, 3), np.uint8))


@pytest.mark.parametrize("name", ["dpflow", "sea_raft_s", "raft"])
def test_ptlflow_backends_without_the_extra_give_one_line(name):
    try:
        import ptlflow  # noqa: F401

        pytest.skip("ptlflow is installed")
    except ImportError:
        pass
    with pytest.raises(MissingExtraError) as e:
        make_backend(FlowConfig(backend=name, checkpoint="/nonexistent.ckpt"))
    msg = str(e.value)
    assert "\n" not in msg and "pip install -e '.[dpflow]'" in msg and "ptlflow" in msg


def test_flow_config_validation():
    with pytest.raises(ConfigError, match="flow.backend"):
        FlowConfig(backend="farneback")
    with pytest.raises(ConfigError, match="flow.size"):
        FlowConfig(size=2)
    # the cache key only holds settings that change the numbers
    a, b = FlowConfig(workers=1), FlowConfig(workers=4)
    assert a.key_settings() == b.key_settings()
    assert FlowConfig(size=16).key_settings() != FlowConfig(size=32).key_settings()
