"""Each task's scripted demo, one seeded episode, headless: success predicate and true event frames."""

import numpy as np
import pytest

from unimem_sim.envs import make_env
from unimem_sim.expert import ScriptedDemo, run_demo
from unimem_sim.harness import episode_seed

EXPECTED = {
    "UpDown": ["grabbed box", "retracted", "placed box"],
    "UpDown3Times": ["grabbed box", "retracted", "placed box"] * 3,
    "UpDownSpatial": ["grabbed box", "retracted", "placed box"],
    "PlateRecall": ["got butter", "placed box", "tapped plate"],
    "OccludedTap": ["grabbed box", "dropped {s}", "retracted", "tapped {s} basket"],
}


def flips(grip, up):
    prev, cur = grip[:-1], grip[1:]
    idx = np.nonzero((prev < 0) & (cur > 0) if up else (prev > 0) & (cur < 0))[0] + 1
    return list(idx)


@pytest.mark.parametrize("task", list(EXPECTED))
def test_demo_succeeds_with_true_event_frames(task):
    env = make_env(task, seed=0, use_camera_obs=False)
    ep = run_demo(env, episode_seed(3, 0), record_images=False)
    env.close()
    assert ep.score.success, ep.score.details
    side = ep.layout.get("target_side", "")
    want = [n.format(s=side) for n in EXPECTED[task]]
    names = [e["event"] for e in ep.true_events]
    frames = [e["frame"] for e in ep.true_events]
    assert names == want
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    grip, dz = ep.actions[:, 6], ep.actions[:, 2]
    closes, opens = flips(grip, True), flips(grip, False)
    grabs = [e["frame"] for e in ep.true_events if e["event"] in ("grabbed box", "got butter")]
    releases = [e["frame"] for e in ep.true_events if e["event"] in ("placed box",) or e["event"].startswith("dropped")]
    assert grabs == closes, "grab = the frame the gripper command flips to close"
    assert releases == opens, "place/drop = the frame the command flips to open"
    if task in ("UpDown", "UpDown3Times", "UpDownSpatial"):
        for g, r in zip(grabs, [e["frame"] for e in ep.true_events if e["event"] == "retracted"]):
            seg = dz[g:r]
            assert seg.min() >= 0 and seg.max() > 0 and dz[r] < 0, "retracted = first dz < 0 after the lift"
        # the reference place rule: first |dz| <= 1e-6 after the apex
        for r, p in zip([e["frame"] for e in ep.true_events if e["event"] == "retracted"], releases):
            zero = np.nonzero(np.abs(dz[r:]) <= 1e-6)[0]
            assert r + zero[0] == p
    z, x = ep.states[:, 2], ep.states[:, 0]
    if task in ("PlateRecall", "OccludedTap"):
        assert len(ep.actions) == frames[-1] + 20, "tap tasks end 20 frames after the tap"
    if task == "PlateRecall":
        tap = frames[-1]
        tail = len(z) - 30
        assert tail <= tap and abs(tail + int(np.argmin(z[tail:])) - tap) <= 2
    if task == "OccludedTap":
        drop, ret, tap = frames[1], frames[2], frames[3]
        assert ret == drop + 1 + int(np.argmin(x[drop + 1:])), "retracted = the most -x point after the drop"
        assert z[tap] - z[ret:].min() < 0.005
    # the env's own physical tracking agrees in order and lags the commands by a few frames at most
    env_names = [e["event"] for e in ep.env_events]
    assert env_names == want
    for t, e in zip(ep.true_events, ep.env_events):
        if t["event"] != "retracted":
            assert -6 <= e["detected_frame"] - t["frame"] <= 15, (t, e)


def test_demo_is_deterministic_and_seeds_differ():
    env = make_env("UpDown", seed=0, use_camera_obs=False)
    a = run_demo(env, 11, record_images=False)
    b = run_demo(env, 12, record_images=False)
    c = run_demo(env, 11, record_images=False)
    env.close()
    np.testing.assert_array_equal(a.actions, c.actions)
    np.testing.assert_array_equal(a.states, c.states)
    assert a.true_events == c.true_events
    assert a.layout != b.layout
    assert not np.array_equal(a.actions[:50], b.actions[:50])


def test_memoryless_plan_taps_uniformly():
    layout = {
        "plates_xy": [[0.05, y] for y in (-0.21, -0.07, 0.07, 0.21)],
        "start_plate": 1,
        "aside_xy": [-0.15, 0.0],
    }
    picks = [
        ScriptedDemo("PlateRecall", layout, [0.05, -0.07, 0.828], np.random.default_rng(s), forget=True).tap_target
        for s in range(400)
    ]
    counts = np.bincount(picks, minlength=4) / 400
    assert np.all(np.abs(counts - 0.25) < 0.06), counts
    keep = ScriptedDemo("PlateRecall", layout, [0.05, -0.07, 0.828], np.random.default_rng(0)).tap_target
    assert keep == 1
