"""The env-tracked events' label-aligned `frame` against the scripted demos' true event frames.

`envs.Progress` gives every tracked event a `frame` computed from what the robot did (the executed
actions, the recorded eef states) by the labels' own definitions, beside the physical
`detected_frame`. Here scripted demos run as `record`/`check` run them and the label-aligned frames
must equal the demos' true frames (what true_events.json holds). Exactly, except taps: the demo
records a tap at the first frame of its plan's hold (the commands stop), while the label signal is
the lowest recorded eef z, which the OSC controller reaches 1-2 frames later (the arm coasts after
the commands stop; the same lag that makes OccludedTap's true "retracted" the measured -x extreme
rather than its hold's start). There the frame must equal the labeler's argmin itself.
"""

from types import SimpleNamespace

import numpy as np
import pytest

from unimem_sim.envs import LABELED_EVENTS, Progress, make_env
from unimem_sim.expert import run_demo
from unimem_sim.harness import episode_seed
from unimem_sim.scoring import score_episode

TASKS = ["UpDown", "UpDown3Times", "OccludedTap", "UpDownSpatial", "PlateRecall"]
SEEDS = [episode_seed(11, i) for i in range(3)]
TAP_LAG = (1, 2)  # label-aligned tap frame - the plan's tap frame, inclusive


def _is_tap(name):
    return name.startswith("tapped ")


@pytest.mark.parametrize("task", TASKS)
def test_label_aligned_frames_equal_the_demos_true_frames(task):
    env = make_env(task, seed=0, use_camera_obs=False)
    exact = taps = 0
    try:
        for seed in SEEDS:
            ep = run_demo(env, seed, record_images=False)
            assert ep.score.success, (seed, ep.score.details)
            p = env.progress
            # the frame convention: Progress's step t is the dataset's frame t (the observation the
            # action was taken on, and that action), bit for bit
            assert len(p.states) == len(p.actions) == len(ep.states)
            np.testing.assert_array_equal(np.stack(p.states), ep.states)
            np.testing.assert_array_equal(np.stack(p.actions).astype(np.float32), ep.actions)

            # every plan event (PlateRecall's set-aside "placed box" too) has its env event, in order
            assert [e["event"] for e in ep.env_events] == [t["event"] for t in ep.true_events], seed
            keep = LABELED_EVENTS[task]
            truth = [t for t in ep.true_events if t["event"] in keep]  # true_events.json's episode
            tracked = [e for e in ep.env_events if e["event"] in keep]
            assert [e["event"] for e in tracked] == [t["event"] for t in truth]
            z = ep.states[:, 2]
            for t, e in zip(ep.true_events, ep.env_events):
                assert isinstance(e["detected_frame"], int) and isinstance(e["frame"], int)
                if _is_tap(t["event"]):
                    lag = e["frame"] - t["frame"]
                    assert TAP_LAG[0] <= lag <= TAP_LAG[1], (seed, t, e)
                    taps += 1
                else:
                    assert e["frame"] == t["frame"], (seed, t, e)
                    exact += t["event"] in keep
            n = len(ep.actions)
            if task == "PlateRecall":
                # the labeler's own rule (tasks/PlateRecall.yaml): argmin z over the last 30 frames
                tap = next(e for e in ep.env_events if e["event"] == "tapped plate")
                assert tap["frame"] == n - 30 + int(np.argmin(z[n - 30 :]))
            if task == "OccludedTap":
                # the lowest recorded point after the retract (the tap's argmin z)
                ret = next(e["frame"] for e in ep.env_events if e["event"] == "retracted")
                tap = next(e for e in ep.env_events if _is_tap(e["event"]))
                assert tap["frame"] == ret + int(np.argmin(z[ret:]))
            # scoring reads names, order and extra keys only: the frames do not change it
            moved = [dict(e, frame=e["detected_frame"]) for e in ep.env_events]
            final = p.final_info()
            assert score_episode(task, moved, ep.layout, final) == score_episode(task, ep.env_events, ep.layout, final)
    finally:
        env.close()
    per_episode = {"UpDown3Times": 9, "OccludedTap": 3, "PlateRecall": 1}.get(task, 3)
    assert exact == per_episode * len(SEEDS)
    assert taps == (len(SEEDS) if task in ("OccludedTap", "PlateRecall") else 0)


def _progress(task, layout=None):
    env = SimpleNamespace(TASK=task, box_pos=np.array([0.0, 0.0, 0.82]), layout=layout or {})
    return Progress(env)


def _step(p, dz=0.0, grip=-1.0, x=0.0, z=1.0):
    p.observe([x, 0, z, 0, 0, 0, 0, 0])
    p.begin_step([0, 0, dz, 0, 0, 0, grip])


def test_flip_and_apex_rules_on_hand_made_actions():
    p = _progress("UpDown")
    # continuous commands: 0.0 is still open, the close is the step that goes above 0
    for g in [-1, -0.4, 0.0, 0.3, 0.9, -0.2, 0.5, 1, 1]:
        _step(p, grip=g)
    p.add("grabbed box", 8)
    assert p.events[-1]["frame"] == 6 and p.events[-1]["detected_frame"] == 8  # the last close <= 8
    # lift apex after the grab's frame: dz < 0 before any dz > 0 is not the apex
    for dz in [-0.1, 0.0, 0.4, 0.5, 0.0, -0.3, -0.5]:
        _step(p, dz=dz, grip=1)
    p.add("retracted", 14)
    assert p.events[-1]["frame"] == 14  # steps 9..15: rising from 11, first dz < 0 at 14
    for g in [1, 0.0, -1]:
        _step(p, grip=g)
    p.add("placed box", 18)
    assert p.events[-1]["frame"] == 17  # 1 -> 0.0 is the open flip


def test_rules_without_a_signal_fall_back_to_the_detection_frame():
    p = _progress("UpDown")
    for _ in range(5):
        _step(p, grip=-1)
    p.add("grabbed box", 3)
    p.add("placed box", 4)
    p.add("retracted", 4)
    assert [e["frame"] for e in p.events] == [3, 4, 4]
    # a command that starts closed counts as a close at step 0
    q = _progress("UpDown")
    _step(q, grip=1)
    _step(q, grip=1)
    q.add("grabbed box", 1)
    assert q.events[0]["frame"] == 0


def test_argmin_rules_follow_the_frames_after_the_detection():
    p = _progress("OccludedTap")
    xs = [0.1, 0.1, 0.0, -0.1, -0.2, -0.25, -0.3, -0.3, -0.28, 0.0, 0.1, 0.1, 0.1, 0.1, 0.1]
    zs = [1.0] * 9 + [0.95, 0.9, 0.87, 0.86, 0.86, 0.9]
    grips = [1, 1, -1] + [-1] * 12

    def step(t):
        _step(p, grip=grips[t], x=xs[t], z=zs[t])

    for t in range(3):
        step(t)
    p.add("dropped left", 2)
    assert p.events[0]["frame"] == 2
    for t in range(3, 6):
        step(t)
    p.add("retracted", 5)  # the occlusion trigger; the -x extreme is still to come
    assert p.events[-1]["frame"] == 5
    step(6)
    p.track_visits(None, 6)
    p.refresh()
    assert p.events[-1]["frame"] == 6
    for t in range(7, 11):
        step(t)
        p.track_visits(None, t)
        p.refresh()
    assert p.events[-1]["frame"] == 6  # the first frame at the minimum
    p.add("tapped left basket", 10, zone="left")  # entered at step 10: state 11 on
    assert p.events[-1]["frame"] == 10  # nothing of the visit recorded yet
    for t in range(11, 15):
        step(t)
        p.track_visits("left" if t < 13 else None, t)  # step 13's result is outside the zone
        p.refresh()
    # visit = states 11..13 (step 13's result is outside): z 0.87, 0.86, 0.86 -> first min at 12
    assert p.events[-1]["frame"] == 12
    assert p.events[-1]["detected_frame"] == 10
    # the retract's range ends at the tap's detection
    assert p.events[1]["frame"] == 6


@pytest.mark.parametrize("task,steps", [("UpDown", 170), ("PlateRecall", 260)])
def test_a_perfect_detector_in_closed_loop_hits_the_label_aligned_frames(oracle, task, steps):
    """The scripted oracle over the wire, called every step, announces each event at its plan's
    frame, which is the labels' definition for these tasks (not for OccludedTap's "retracted": the
    oracle says it at its hold's start, the label is the measured -x extreme 3-5 frames later): the
    env's label-aligned frames are those (taps 1-2 later); at deploy's default tolerance of 2 the
    physical detection frames would miss most of them."""
    from unimem_sim.harness import run_rollouts

    r = run_rollouts(task, oracle, 1, seed=2, mode="text", replan=1, max_steps=steps, image_size=32,
                     camera_size=32, oracle_info=True, save_videos=False, render=False, log=lambda *_: None)[0]
    assert r.success, r.details
    env = {e["event"]: e for e in r.events}
    said = [(e["event"], e["frame"]) for e in r.detected]
    assert [n for n, _ in said] == [e["event"] for e in r.events]
    for name, step in said:
        off = env[name]["frame"] - step
        assert (TAP_LAG[0] <= off <= TAP_LAG[1]) if _is_tap(name) else off == 0, (name, step, env[name])
    by_detection = sum(abs(env[name]["detected_frame"] - step) <= 2 for name, step in said)
    assert by_detection <= 1 < len(said), r.events
