"""The websocket policy server: handshake, per-connection sessions, reset, errors, health, timing."""

import urllib.request

import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("msgpack")

from himem.serve.client import PolicyClient, RemotePolicyError
from himem.serve.msgpack_numpy import packb, unpackb
from himem.serve.server import PolicyServer


class CountingPolicy:
    """Stateful: returns how many steps it has seen since reset (like a memory policy's bank size)."""

    def __init__(self):
        self.n = 0

    def reset(self, seed=None):
        self.n = 0

    def select_action(self, obs):
        if np.isnan(obs["proprio"]).any():
            raise ValueError("observation 'proprio' contains NaN")
        self.n += 1
        return np.array([self.n, obs["proprio"].sum()], np.float32)


@pytest.fixture()
def server():
    with PolicyServer(CountingPolicy, metadata={"action_dim": 2}, port=0) as srv:
        yield srv


def test_msgpack_numpy_round_trip():
    x = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": "text", "c": [1, 2], "img": np.zeros((4, 4, 3), np.uint8)}
    y = unpackb(packb(x))
    assert y["b"] == "text" and y["c"] == [1, 2]
    np.testing.assert_array_equal(y["a"], x["a"])
    assert y["img"].dtype == np.uint8 and y["img"].shape == (4, 4, 3)
    assert y["img"].flags.writeable and y["a"].flags.writeable  # torch.from_numpy takes them without a warning


def test_sessions_reset_errors_and_timing(server):
    obs = {"proprio": np.ones(3, np.float32), "images": {"front": np.zeros((8, 8, 3), np.uint8)}, "instruction": "go"}
    with PolicyClient(port=server.port) as a, PolicyClient(port=server.port) as b:
        assert a.metadata == {"action_dim": 2}
        assert a.select_action(obs)[0] == 1 and a.select_action(obs)[0] == 2
        assert b.select_action(obs)[0] == 1  # a separate session per connection
        assert {"infer_ms", "queue_ms", "roundtrip_ms"} <= set(a.last_timing)
        a.reset()
        assert a.select_action(obs)[0] == 1  # reset reached the server
        with pytest.raises(RemotePolicyError, match="contains NaN"):
            a.select_action({**obs, "proprio": np.full(3, np.nan, np.float32)})
        assert a.select_action(obs)[0] == 2  # the connection survives an error
    body = urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5).read()
    assert body.strip() == b"OK"
