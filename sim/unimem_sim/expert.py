"""Scripted demonstrators: waypoint plans over privileged state, with random speeds, pauses and noise.

Each plan is a list of segments. A `Move` drives the eef toward a target with a clipped P-law (OSC_POSE
delta units: 1.0 = 5 cm per step); a `Hold` sends exact zeros for the arm (a pause, or a gripper
close/open). An event is recorded at the first frame of the segment that carries it, which is where
the reference labeler's signals put it:
- "grabbed box": the frame the gripper command flips to close (+1);
- "placed box" / "dropped <side>": the frame the command flips to open (-1);
- "retracted" (UpDown family): the first frame with dz < 0 after the lift (the lift apex);
- "retracted" (OccludedTap): the first frame at the most -x point of the recorded eef x after the
  drop (set after the episode, from the states);
- "tapped ...": the first frame at the lowest point of the tap.
Moves are sign-constrained in z ("lift": dz > 0, "descend": dz < 0, "flat": dz >= 0) so that the
dz-based rules see exactly one apex per lift and no zero-dz frame during a descent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import robosuite.utils.transform_utils as T

from .envs import BIN_WALL, BIN_WALL_HALF_H, BOX_HALF, PLATE_HALF_H, TABLE_TOP

POS_SCALE = 0.05  # OSC_POSE output_max for position
ROT_SCALE = 0.5
MIN_DZ = 0.04  # minimum |dz| (action units) in lift/descend moves


@dataclass
class Move:
    target: np.ndarray
    mode: str = "free"  # free | lift | descend | flat
    vmax: float = 0.4  # action units (x 5 cm per step)
    tol: float = 0.006
    min_steps: int = 1
    max_steps: int = 60
    event: str | None = None


@dataclass
class Hold:
    steps: int
    grip: float | None = None  # set the gripper command at the start of the hold
    event: str | None = None


def _rot_action(quat_xyzw, target_quat_xyzw):
    r_cur = T.quat2mat(quat_xyzw)
    r_tgt = T.quat2mat(target_quat_xyzw)
    rv = T.quat2axisangle(T.mat2quat(r_tgt @ r_cur.T))
    return np.clip(rv / ROT_SCALE, -0.4, 0.4)


class ScriptedDemo:
    """Runs a plan; `act(obs)` returns (action[7], event name or None)."""

    def __init__(self, task, layout, box_pos, rng: np.random.Generator, noise: float = 0.04, forget=False):
        self.task = task
        self.layout = layout
        self.box_start = np.asarray(box_pos, dtype=float)
        self.forget = forget  # memoryless variant: the tap target is drawn at random
        self.rng = rng
        self.noise = noise
        self.grip = -1.0
        self.segments: list = []
        self.idx = 0
        self.seg_steps = 0
        self.target_quat = None
        self.tap_target = None
        build_plan(self)

    @property
    def done(self):
        return self.idx >= len(self.segments)

    # plan helpers ------------------------------------------------------------------------------
    def speed(self):
        return float(self.rng.uniform(0.25, 0.6))

    def pause(self, lo=0, hi=3):
        n = int(self.rng.integers(lo, hi + 1))
        if n > 0:
            self.segments.append(Hold(n))

    def move(self, xyz, mode="free", **kw):
        kw.setdefault("vmax", self.speed())
        self.segments.append(Move(np.asarray(xyz, dtype=float), mode, **kw))

    def hold(self, steps, grip=None, event=None):
        self.segments.append(Hold(int(steps), grip, event))

    # execution ---------------------------------------------------------------------------------
    def act(self, obs):
        if self.target_quat is None:
            self.target_quat = np.array(obs["robot0_eef_quat"])
        eef = np.array(obs["robot0_eef_pos"])
        event = None
        while not self.done:
            seg = self.segments[self.idx]
            if isinstance(seg, Hold):
                if self.seg_steps >= seg.steps:
                    self._next()
                    continue
                if self.seg_steps == 0:
                    if seg.grip is not None:
                        self.grip = seg.grip
                    event = seg.event
                self.seg_steps += 1
                a = np.zeros(7)
                a[6] = self.grip
                return a, event
            err = seg.target - eef
            if self.seg_steps >= seg.max_steps or (
                self.seg_steps >= seg.min_steps and np.linalg.norm(err) < seg.tol
            ):
                self._next()
                continue
            if self.seg_steps == 0:
                event = seg.event
            self.seg_steps += 1
            p = err / POS_SCALE
            p = p + self.rng.normal(0.0, self.noise, 3)
            norm = np.linalg.norm(p)
            if norm > seg.vmax:
                p = p * (seg.vmax / norm)
            if seg.mode == "lift":
                p[2] = max(p[2], MIN_DZ)
            elif seg.mode == "descend":
                p[2] = min(p[2], -MIN_DZ)
            elif seg.mode == "flat":
                p[2] = max(p[2], 0.0)
            a = np.zeros(7)
            a[:3] = np.clip(p, -1, 1)
            a[3:6] = _rot_action(obs["robot0_eef_quat"], self.target_quat)
            a[6] = self.grip
            return a, event
        a = np.zeros(7)
        a[6] = self.grip
        return a, None

    def _next(self):
        self.idx += 1
        self.seg_steps = 0


# grasp geometry (Panda grip site relative to the box centre)
GRASP_DZ = -0.004
PLACE_DZ = -0.003


def _pick(d: ScriptedDemo, box_xyz, lift_to_z, grab_event="grabbed box"):
    hover = float(d.rng.uniform(0.08, 0.12))
    d.move([box_xyz[0], box_xyz[1], box_xyz[2] + hover], "free", tol=0.01)
    d.move([box_xyz[0], box_xyz[1], box_xyz[2] + GRASP_DZ], "descend", tol=0.005, vmax=d.speed() * 0.7)
    d.pause(0, 2)
    d.hold(d.rng.integers(6, 9), grip=1.0, event=grab_event)
    d.pause(0, 2)
    d.move([box_xyz[0], box_xyz[1], lift_to_z], "lift", tol=0.008)


def _place(d: ScriptedDemo, xy, rest_z, event, descend_event=None):
    d.move([xy[0], xy[1], rest_z + PLACE_DZ], "descend", tol=0.005, vmax=d.speed() * 0.7, event=descend_event)
    d.hold(d.rng.integers(5, 8), grip=-1.0, event=event)


def build_plan(d: ScriptedDemo):
    task = d.task
    lay = d.layout
    rng = d.rng
    box = d.box_start
    rest_z = float(box[2])
    d.pause(0, 4)
    if task in ("UpDown", "UpDown3Times"):
        xy = np.array(box[:2])
        for k in range(lay["n_lifts"]):
            lift_z = rest_z + float(rng.uniform(0.08, 0.15))
            _pick(d, [xy[0], xy[1], rest_z], lift_z)
            d.pause(0, 4)
            # put back down near where it was lifted (any spot on the table counts)
            xy = xy + rng.uniform(-0.01, 0.01, 2)
            _place(d, xy, rest_z, "placed box", descend_event="retracted")
            d.move([xy[0], xy[1], rest_z + float(rng.uniform(0.06, 0.1))], "lift", tol=0.01)
            d.pause(0, 3)
        d.pause(2, 8)
    elif task == "UpDownSpatial":
        xy = np.array(box[:2])
        lift_z = rest_z + float(rng.uniform(0.1, 0.15))
        _pick(d, [xy[0], xy[1], rest_z], lift_z)
        # carry it away and back, so returning needs the start position
        ang = rng.uniform(0, 2 * np.pi)
        away = xy + rng.uniform(0.08, 0.14) * np.array([np.cos(ang), np.sin(ang)])
        away = np.clip(away, [-0.18, -0.25], [0.16, 0.25])
        d.move([away[0], away[1], lift_z], "flat", tol=0.01)
        d.pause(1, 5)
        d.move([xy[0], xy[1], lift_z], "flat", tol=0.005)
        d.pause(0, 3)
        _place(d, xy, rest_z, "placed box", descend_event="retracted")
        d.move([xy[0], xy[1], rest_z + float(rng.uniform(0.06, 0.1))], "lift", tol=0.01)
        d.pause(2, 8)
    elif task == "PlateRecall":
        xy = np.array(box[:2])
        carry_z = rest_z + float(rng.uniform(0.1, 0.14))
        _pick(d, [xy[0], xy[1], rest_z], carry_z, grab_event="got butter")
        aside = np.array(lay["aside_xy"])
        d.move([aside[0], aside[1], carry_z], "flat", tol=0.01)
        table_rest = TABLE_TOP + BOX_HALF
        _place(d, aside, table_rest, "placed box")
        d.move([aside[0], aside[1], table_rest + float(rng.uniform(0.08, 0.12))], "lift", tol=0.01)
        d.pause(0, 4)
        which = int(rng.integers(4)) if d.forget else lay["start_plate"]
        d.tap_target = which
        plate = np.array(lay["plates_xy"][which]) + rng.uniform(-0.01, 0.01, 2)
        plate_top = TABLE_TOP + 2 * PLATE_HALF_H
        d.move([plate[0], plate[1], plate_top + float(rng.uniform(0.08, 0.12))], "free", tol=0.01)
        d.move([plate[0], plate[1], plate_top + 0.012], "descend", tol=0.006, vmax=d.speed() * 0.6, max_steps=25)
        d.hold(rng.integers(1, 3), event="tapped plate")
        d.move([plate[0], plate[1], plate_top + float(rng.uniform(0.05, 0.08))], "lift", tol=0.01)
    elif task == "OccludedTap":
        side = lay["target_side"]
        bxy = np.array(lay["bins_xy"][side])
        xy = np.array(box[:2])
        rim = TABLE_TOP + 2 * BIN_WALL_HALF_H
        carry_z = rim + BOX_HALF + float(rng.uniform(0.06, 0.09))
        _pick(d, [xy[0], xy[1], rest_z], carry_z)
        drop_xy = bxy + rng.uniform(-0.015, 0.015, 2)
        d.move([drop_xy[0], drop_xy[1], carry_z], "flat", tol=0.01)
        floor_rest = TABLE_TOP + 2 * BIN_WALL + BOX_HALF
        d.move(
            [drop_xy[0], drop_xy[1], floor_rest + float(rng.uniform(0.012, 0.022))],
            "descend",
            tol=0.006,
            vmax=d.speed() * 0.7,
        )
        d.hold(rng.integers(5, 8), grip=-1.0, event=f"dropped {side}")
        up_z = TABLE_TOP + float(rng.uniform(0.2, 0.24))
        d.move([drop_xy[0], drop_xy[1], up_z], "lift", tol=0.01)
        front = min(v[0] for v in lay["bins_xy"].values()) - 0.07
        back_x = front - float(rng.uniform(0.2, 0.24))
        d.move([back_x, float(rng.uniform(-0.04, 0.04)), up_z], "free", tol=0.006)
        d.hold(rng.integers(3, 8), event="retracted")
        tap_side = (("left", "right")[int(rng.integers(2))]) if d.forget else side
        d.tap_target = tap_side
        tap_xy = np.array(lay["bins_xy"][tap_side]) + rng.uniform(-0.015, 0.015, 2)
        d.move([tap_xy[0], tap_xy[1], rim + float(rng.uniform(0.07, 0.1))], "free", tol=0.01)
        d.move([tap_xy[0], tap_xy[1], rim + 0.012], "descend", tol=0.006, vmax=d.speed() * 0.6, max_steps=25)
        d.hold(rng.integers(1, 3), event=f"tapped {tap_side} basket")
        d.move([tap_xy[0], tap_xy[1], rim + float(rng.uniform(0.06, 0.09))], "lift", tol=0.01)
    else:
        raise ValueError(f"no demonstrator for task {task!r}")


@dataclass
class Episode:
    seed: int
    task: str
    prompt: str
    actions: np.ndarray  # (T, 7) float32
    states: np.ndarray  # (T, 8) float32
    images: dict  # camera -> (T, H, W, 3) uint8
    true_events: list  # [{"event", "frame"}]
    env_events: list  # tracked by the env (physical)
    score: object  # EpisodeScore
    layout: dict


# Tap tasks end exactly this many frames after the tap, the reference OccludedTap labeler's fixed
# `n - 20` tap rule; PlateRecall's "argmin z over the last 30 frames" also holds then.
TAIL_AFTER_TAP = 20


def _retract_at_measured_min(events: list, states: list) -> None:
    """OccludedTap's "retracted" is the first frame at the most -x point after the drop, where the
    arm is (recorded state), not where the plan's hold starts: the OSC controller keeps the eef
    moving for a few frames after the commands stop."""
    drop = next((e["frame"] for e in events if e["event"].startswith("dropped")), None)
    if drop is None or drop + 1 >= len(states):
        return
    x = np.array([s[0] for s in states[drop + 1:]])
    for e in events:
        if e["event"] == "retracted":
            e["frame"] = drop + 1 + int(np.argmin(x))


def run_demo(env, seed: int, max_steps: int = 700, record_images: bool = True) -> Episode:
    """One seeded scripted episode. Frame t pairs the observation before action t with action t."""
    from .envs import CAMERAS, camera_frame, state8
    from .scoring import score_env

    obs = env.reset_seeded(seed)
    demo = ScriptedDemo(env.TASK, env.layout, env.box_pos, np.random.default_rng([seed, 7]))
    actions, states, events = [], [], []
    images = {c: [] for c in CAMERAS} if record_images else {}
    t = 0
    tap_frame = None
    while t < max_steps:
        if tap_frame is not None and t >= tap_frame + TAIL_AFTER_TAP:
            break
        if demo.done and tap_frame is None:
            break
        a, ev = demo.act(obs)  # past the plan's end: zero arm motion, gripper held
        if ev is not None and ev.startswith("tapped"):
            tap_frame = t
        if ev is not None:
            events.append({"event": ev, "frame": t})
        actions.append(a.astype(np.float32))
        states.append(state8(obs))
        for c in images:
            images[c].append(camera_frame(obs, c))
        obs, _, _, _ = env.step(a)
        t += 1
    if env.TASK == "OccludedTap":
        _retract_at_measured_min(events, states)
    return Episode(
        seed=seed,
        task=env.TASK,
        prompt=env.language(),
        actions=np.stack(actions),
        states=np.stack(states),
        images={c: np.stack(v) for c, v in images.items()},
        true_events=events,
        env_events=[dict(e) for e in env.progress.events],
        score=score_env(env),
        layout=dict(env.layout),
    )
