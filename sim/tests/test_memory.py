"""The harness's client-side event memory and image preprocessing (reference LIBERO client rules)."""

import numpy as np

from unimem_sim.harness import EventMemory, resize_with_pad


def probs(k, p):
    v = np.full(12, (1 - p) / 11, np.float32)
    v[k] = p
    return v


def test_threshold_dedup_and_history_text():
    m = EventMemory(num_frames=3, size=4)
    f = {c: np.full((4, 4, 3), i + 1, np.uint8) for i, c in enumerate(("agentview", "robot0_eye_in_hand"))}
    assert m.text() == "History: none"
    assert m.observe(probs(0, 0.79), f) is None  # below the 0.8 threshold
    assert m.observe(probs(11, 0.99), f) is None  # null class excluded from the argmax... and low elsewhere
    assert m.observe(probs(0, 0.9), f) == 0
    assert m.observe(probs(0, 0.95), f) is None  # same as the last appended
    assert m.observe(probs(3, 0.9), f) == 3
    assert m.observe(probs(0, 0.9), f) == 0  # A, B, A adds all three
    assert m.text() == "History: grabbed box, retracted, grabbed box"
    cur = np.zeros((4, 4, 3), np.uint8)
    st = m.stack("agentview", cur)
    assert st.shape == (3, 4, 4, 3) and st[0].max() == 1 and st[-1].max() == 0


def test_keyframe_slots_start_black():
    m = EventMemory(num_frames=4, size=2)
    st = m.stack("robot0_eye_in_hand", np.ones((2, 2, 3), np.uint8))
    assert st.shape == (4, 2, 2, 3) and st[:3].max() == 0 and st[3].min() == 1
    assert EventMemory(1, 2).stack("agentview", np.ones((2, 2, 3), np.uint8)).shape == (2, 2, 3)


def test_resize_with_pad_keeps_aspect():
    img = np.full((10, 20, 3), 200, np.uint8)
    out = resize_with_pad(img, 8)
    assert out.shape == (8, 8, 3)
    assert out[0].max() == 0 and out[-1].max() == 0 and out[4, 4, 0] == 200
