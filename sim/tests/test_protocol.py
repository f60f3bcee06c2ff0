import msgpack
import numpy as np

from unimem_sim.protocol import packb, unpackb


def test_roundtrip_arrays_and_scalars():
    obs = {
        "observation/image": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
        "observation/state": np.linspace(-1, 1, 8, dtype=np.float32),
        "n": np.int64(7),
        "prompt": "pick",
    }
    back = unpackb(packb(obs))
    assert back["observation/image"].dtype == np.uint8 and back["observation/image"].shape == (2, 3, 3)
    np.testing.assert_array_equal(back["observation/image"], obs["observation/image"])
    np.testing.assert_array_equal(back["observation/state"], obs["observation/state"])
    assert back["n"] == 7 and back["prompt"] == "pick"


def test_wire_layout_is_openpis():
    raw = msgpack.unpackb(packb({"a": np.zeros((2, 2), np.float32)}), raw=False)
    tagged = raw["a"]
    assert tagged[b"__ndarray__"] is True
    assert tagged[b"dtype"] == "<f4" and tagged[b"shape"] == [2, 2] and len(tagged[b"data"]) == 16
