"""The paper's five simulation tasks as robosuite 1.5.2 environments.

One base class, `UniMemTaskEnv`, builds a table scene with a 4 cm box and the task's welded fixtures
(plates, bins, an occluder). Every subclass is registered with robosuite by its class name (EnvMeta), so
`robosuite.make("UpDown", ...)` works once this module is imported. Layouts are re-drawn on every
`reset_seeded(seed)` from that seed alone, so an episode is reproducible on its own.

Task progress (lifts, placements, drops, taps) is tracked from privileged simulator state in
`_post_action`; success never ends an episode (`ignore_done=True`). The tracked events drive scoring of
rollouts (`unimem_sim.scoring`); the scripted demonstrators record their own command frames as truth.
Each tracked event also carries a label-aligned `frame`, computed from the executed actions and the
recorded eef states by the labels' own definitions (`Progress`), beside its `detected_frame`.
"""

from __future__ import annotations

import logging
import os
import xml.etree.ElementTree as ET

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import robosuite  # noqa: E402
import robosuite.utils.transform_utils as T  # noqa: E402
from robosuite.controllers import load_composite_controller_config  # noqa: E402
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv  # noqa: E402
from robosuite.models.arenas import TableArena  # noqa: E402
from robosuite.models.objects import BoxObject, CylinderObject  # noqa: E402
from robosuite.models.tasks import ManipulationTask  # noqa: E402
from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER  # noqa: E402
from robosuite.utils.mjcf_utils import array_to_string  # noqa: E402

ROBOSUITE_DEFAULT_LOGGER.setLevel(logging.ERROR)

TABLE_TOP = 0.8
BOX_HALF = 0.02
PLATE_RADIUS = 0.05
PLATE_HALF_H = 0.004
BIN_HALF = 0.07  # outer half-width of a bin
BIN_WALL = 0.005  # half-thickness of a wall
BIN_WALL_HALF_H = 0.03  # walls 6 cm high
CAMERAS = ("agentview", "robot0_eye_in_hand")
CONTROL_FREQ = 10  # one env step = one recorded 10 fps frame

# The shared LIBERO event vocabulary of the reference labeler (label_dataset_libero.py), id -> phrase.
EVENT_VOCAB = {
    0: "grabbed box",
    1: "dropped left",
    2: "dropped right",
    3: "retracted",
    4: "tapped left basket",
    5: "tapped right basket",
    6: "placed box",
    7: "empty basket",
    8: "found butter",
    9: "got butter",
    10: "tapped plate",
}
EVENT_IDS = {v: k for k, v in EVENT_VOCAB.items()}

# The pick event's name per task: PlateRecall's box plays the reference's butter (kitchen6 labels
# the first gripper close "got butter", id 9; tasks/PlateRecall.yaml).
GRAB_EVENT = {"PlateRecall": "got butter"}

# The events each task's labeler detects (the phrases of tasks/<task>.yaml): what true_events.json
# holds, so `unimem label --truth` scores exactly these.
LABELED_EVENTS = {
    "UpDown": ("grabbed box", "retracted", "placed box"),
    "UpDown3Times": ("grabbed box", "retracted", "placed box"),
    "OccludedTap": ("grabbed box", "dropped left", "dropped right", "retracted", "tapped left basket", "tapped right basket"),
    "UpDownSpatial": ("grabbed box", "retracted", "placed box"),
    "PlateRecall": ("got butter", "tapped plate"),
}

PLATE_COLORS = [
    (0.85, 0.2, 0.2, 1),
    (0.2, 0.7, 0.25, 1),
    (0.2, 0.35, 0.9, 1),
    (0.95, 0.8, 0.15, 1),
]


def _welded_box(name, half, rgba, visual=False):
    return BoxObject(
        name=name,
        size=list(half),
        rgba=list(rgba),
        joints=None,
        obj_type="visual" if visual else "all",
    )


class UniMemTaskEnv(ManipulationEnv):
    """Base class; subclasses set TASK, PROMPT and the layout/progress hooks."""

    TASK = "base"
    PROMPT = ""

    def __init__(
        self,
        robots="Panda",
        seed=0,
        camera_names=CAMERAS,
        camera_size=128,
        use_camera_obs=True,
        fast_render=True,
        horizon=2000,
        **kwargs,
    ):
        self.table_full_size = (0.8, 0.8, 0.05)
        self.table_offset = np.array((0.0, 0.0, TABLE_TOP))
        self.fast_render = fast_render
        self.layout = {}
        self.fixtures = []  # (object, body offset) pairs moved at reset
        self._fixture_body_ids = {}
        self.progress = None
        controller = load_composite_controller_config(controller="BASIC", robot="Panda")
        super().__init__(
            robots=robots,
            controller_configs=controller,
            gripper_types="default",
            initialization_noise=None,
            use_camera_obs=use_camera_obs,
            has_renderer=False,
            has_offscreen_renderer=use_camera_obs,
            camera_names=list(camera_names),
            camera_heights=camera_size,
            camera_widths=camera_size,
            control_freq=CONTROL_FREQ,
            horizon=horizon,
            ignore_done=True,
            hard_reset=False,
            seed=seed,
            **kwargs,
        )

    # ----- scene -------------------------------------------------------------------------------
    def _load_model(self):
        super()._load_model()
        xpos = self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0])
        self.robots[0].robot_model.set_base_xpos(xpos)
        arena = TableArena(table_full_size=self.table_full_size, table_offset=self.table_offset)
        arena.set_origin([0, 0, 0])
        self.box = BoxObject(
            name="box", size=[BOX_HALF] * 3, rgba=[0.9, 0.45, 0.1, 1], density=300, friction=[1.5, 0.01, 0.001]
        )
        objects = [self.box] + self._build_fixtures()
        self.model = ManipulationTask(
            mujoco_arena=arena,
            mujoco_robots=[r.robot_model for r in self.robots],
            mujoco_objects=objects,
        )
        if self.fast_render:
            # MSAA dominates CPU render cost; must be set before the render context exists.
            visual = self.model.root.find("visual")
            if visual is None:
                visual = ET.SubElement(self.model.root, "visual")
            quality = visual.find("quality")
            if quality is None:
                quality = ET.SubElement(visual, "quality")
            quality.set("offsamples", "0")

    def _build_fixtures(self):
        return []

    def _add_fixture(self, obj):
        obj.get_obj().set("pos", array_to_string([0, 0, -1]))
        self.fixtures.append(obj)
        return obj

    def _setup_references(self):
        super()._setup_references()
        self.box_body_id = self.sim.model.body_name2id(self.box.root_body)
        self._fixture_body_ids = {o.name: self.sim.model.body_name2id(o.root_body) for o in self.fixtures}

    def _place_fixture(self, obj, pos):
        self.sim.model.body_pos[self._fixture_body_ids[obj.name]] = np.asarray(pos, dtype=float)

    def _reset_internal(self):
        super()._reset_internal()
        if self.fast_render and self.sim._render_context_offscreen is not None:
            scn = self.sim._render_context_offscreen.scn
            scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        rng = self.rng
        self.layout = self._sample_layout(rng)
        self._apply_layout()
        box_xy = self.layout["box_xy"]
        z = self.layout.get("box_rest_z", TABLE_TOP + BOX_HALF)
        yaw = float(self.layout.get("box_yaw", 0.0))
        quat_wxyz = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        self.sim.data.set_joint_qpos(self.box.joints[0], np.concatenate([[box_xy[0], box_xy[1], z], quat_wxyz]))
        self.sim.forward()
        self.progress = Progress(self)

    def reset_seeded(self, seed: int):
        """Reset with a fresh generator, so the episode depends on `seed` only."""
        self.rng = np.random.default_rng(seed)
        return self.reset()

    def _sample_layout(self, rng):
        raise NotImplementedError

    def _apply_layout(self):
        pass

    # ----- state --------------------------------------------------------------------------------
    @property
    def box_pos(self):
        return np.array(self.sim.data.body_xpos[self.box_body_id])

    @property
    def box_vel(self):
        return np.array(self.sim.data.get_joint_qvel(self.box.joints[0])[:3])

    @property
    def eef_pos(self):
        return np.array(self.sim.data.site_xpos[self.robots[0].eef_site_id["right"]])

    def language(self):
        return self.PROMPT

    def reset(self):
        obs = super().reset()
        self.progress.observe(state8(obs))
        return obs

    def step(self, action):
        # Progress keeps, per step, the action as executed and the state8 of the observation it was
        # taken on: the (state, action) pair of a recorded frame.
        if self.progress is not None:
            self.progress.begin_step(action)
        obs, reward, done, info = super().step(action)
        if self.progress is not None:
            self.progress.observe(state8(obs))
            self.progress.refresh()
        return obs, reward, done, info

    def _post_action(self, action):
        reward, done, info = super()._post_action(action)
        if self.progress is not None:
            self.progress.update(self.timestep - 1)
            self._on_progress()
            self.progress.track_visits(self.tap_zone(self.eef_pos), self.timestep - 1)
        return reward, done, info

    def _on_progress(self):
        pass

    def tap_zone(self, eef):
        """The tap zone (a plate index, a bin side) the eef is in, or None."""
        return None

    def on_box_placed(self, progress, frame):
        progress.add("placed box", frame)

    def reward(self, action=None):
        return 1.0 if self._check_success() else 0.0

    def _check_success(self):
        from .scoring import score_episode

        if self.progress is None:
            return False
        return score_episode(self.TASK, self.progress.events, self.layout, self.progress.final_info()).success


class Progress:
    """Physical task progress from simulator state; event frames are env step indices (0-based).

    Every event has two frames. `detected_frame` is where the physical tracking fires (the box's
    lift-off, its apex, the box at rest, the occlusion trigger, the eef entering a tap zone). `frame`
    is the label-aligned one: the frame the dataset labels (true_events.json, tasks/<task>.yaml)
    would give this rollout, computed from what the robot did, in the recorded datasets' convention
    (frame t pairs the observation before action t with action t):
    - grab ("grabbed box", "got butter"): the last step <= detection whose gripper command went
      from <= 0 to > 0 (the command before step 0 counts as open);
    - "placed box", "dropped <side>": the last step <= detection where it went from > 0 to <= 0;
    - "retracted" (UpDown family): the lift apex on the action's dz after the grab's frame, as the
      labeler's `lift_apex`: the first step with dz < 0 after a step with dz > 0;
    - "retracted" (OccludedTap): the first frame at the minimum eef x (state[0]) after the drop's
      frame, up to the first tap's detection (or the latest frame);
    - taps: the first frame at the minimum eef z (state[2]) of the visit, from entering the zone
      until leaving it or the next event.
    The last two depend on later frames: they are recomputed after every step (`refresh`), so they
    are final once the next event has fired or the episode has ended. Where a rule finds no frame
    (no flip, no apex, an empty range) `frame` is the detection frame.
    """

    LIFT_ON = 0.03  # box raised this far above its rest height counts as a lift
    LIFT_OFF = 0.008
    APEX_DROP = 0.015
    GRAB_EVENTS = ("grabbed box", "got butter")
    UPDOWN_TASKS = ("UpDown", "UpDown3Times", "UpDownSpatial")

    def __init__(self, env: UniMemTaskEnv):
        self.env = env
        self.rest_z = env.box_pos[2]
        self.start_xy = env.box_pos[:2].copy()
        self.events: list[dict] = []
        self.lifted = False
        self.liftoff_frame = None
        self.apex_z = -1.0
        self.apex_frame = None
        self.apex_done = False
        self.lift_count = 0
        # per step t: the executed action and the state8 of the observation it was taken on
        self.actions: list[np.ndarray] = []
        self.states: list[np.ndarray] = []
        self._obs_state = np.full(8, np.nan, np.float32)
        self._visits: list[dict] = []  # tap visits: {event, zone, start, end}

    # ----- what the robot did -------------------------------------------------------------------
    def observe(self, state):
        """The state8 of the latest observation (the one the next action is taken on)."""
        self._obs_state = np.asarray(state, dtype=np.float32).copy()

    def begin_step(self, action):
        a = np.zeros(7)
        flat = np.asarray(action, dtype=np.float64).reshape(-1)[:7]
        a[: len(flat)] = flat
        self.actions.append(a)
        self.states.append(self._obs_state)

    def _last_flip(self, upto: int, closing: bool):
        g = np.array([a[6] for a in self.actions[: upto + 1]])
        if len(g) == 0:
            return None
        prev = np.concatenate([[-1.0], g[:-1]])
        hit = (prev <= 0) & (g > 0) if closing else (prev > 0) & (g <= 0)
        idx = np.nonzero(hit)[0]
        return int(idx[-1]) if len(idx) else None

    def _lift_apex(self, after: int, upto: int):
        rising = False
        for t in range(after + 1, min(upto, len(self.actions) - 1) + 1):
            dz = self.actions[t][2]
            if rising and dz < 0:
                return t
            if dz > 0:
                rising = True
        return None

    def _label_frame(self, name):
        now = len(self.actions) - 1
        if name in self.GRAB_EVENTS:
            return self._last_flip(now, closing=True)
        if name == "placed box" or name.startswith("dropped "):
            return self._last_flip(now, closing=False)
        if name == "retracted" and self.env.TASK in self.UPDOWN_TASKS:
            grab = next((e["frame"] for e in reversed(self.events) if e["event"] in self.GRAB_EVENTS), None)
            return None if grab is None else self._lift_apex(grab, now)
        return None

    def _late_frame(self, i):
        """Label frames that need the frames after the detection (argmin rules)."""
        ev = self.events[i]
        name = ev["event"]
        if name == "retracted" and self.env.TASK == "OccludedTap":
            drop = next((e["frame"] for e in self.events[:i] if e["event"].startswith("dropped ")), None)
            if drop is None:
                return None
            tap = next((e["detected_frame"] for e in self.events[i:] if e["event"].startswith("tapped ")), None)
            end = len(self.states) if tap is None else min(len(self.states), tap + 1)
            x = np.array([s[0] for s in self.states[drop + 1 : end]])
            return drop + 1 + int(np.argmin(x)) if len(x) else None
        for v in self._visits:
            if v["event"] == i:
                end = len(self.states) if v["end"] is None else min(len(self.states), v["end"])
                z = np.array([s[2] for s in self.states[v["start"] : end]])
                return v["start"] + int(np.argmin(z)) if len(z) else None
        return None

    def refresh(self):
        for i, ev in enumerate(self.events):
            if ev["event"].startswith("tapped ") or (ev["event"] == "retracted" and self.env.TASK == "OccludedTap"):
                f = self._late_frame(i)
                ev["frame"] = int(ev["detected_frame"] if f is None else f)

    def track_visits(self, zone, frame):
        """Ends each open tap visit at the first step whose resulting state is outside its zone."""
        for v in self._visits:
            if v["end"] is None and frame >= v["start"] and zone != v["zone"]:
                v["end"] = frame + 1

    def add(self, name, frame, zone=None, **extra):
        """A detected event at `frame`; `zone` opens a tap visit (the eef's zone after that step)."""
        now = len(self.actions) - 1
        for v in self._visits:
            if v["end"] is None and now >= v["start"]:
                v["end"] = now + 1  # the next event ends a visit
        label = self._label_frame(name)
        ev = {"event": name, "frame": int(frame if label is None else label), "detected_frame": int(frame)}
        ev.update(extra)
        self.events.append(ev)
        if zone is not None:
            self._visits.append({"event": len(self.events) - 1, "zone": zone, "start": frame + 1, "end": None})
        self.refresh()

    # ----- physical tracking ----------------------------------------------------------------------
    def update(self, frame):
        env = self.env
        box = env.box_pos
        eef = env.eef_pos
        height = box[2] - self.rest_z
        if not self.lifted:
            if height > self.LIFT_OFF and self.liftoff_frame is None:
                self.liftoff_frame = frame
            elif height <= self.LIFT_OFF:
                self.liftoff_frame = None
            if height > self.LIFT_ON and np.linalg.norm(box - eef) < 0.05:
                self.lifted = True
                self.lift_count += 1
                self.add(GRAB_EVENT.get(env.TASK, "grabbed box"), self.liftoff_frame if self.liftoff_frame is not None else frame)
                self.apex_z, self.apex_frame, self.apex_done = box[2], frame, False
        else:
            if box[2] > self.apex_z:
                self.apex_z, self.apex_frame = box[2], frame
            elif not self.apex_done and box[2] < self.apex_z - self.APEX_DROP:
                self.apex_done = True
                if env.TASK in ("UpDown", "UpDown3Times", "UpDownSpatial"):
                    self.add("retracted", self.apex_frame)
            resting = np.linalg.norm(env.box_vel) < 0.02
            released = np.linalg.norm(box - eef) > 0.035
            if resting and released and self._box_supported():
                self.lifted = False
                self.liftoff_frame = None
                self.on_placed(frame)

    def _box_supported(self):
        return self.env.box_pos[2] < self.env.layout.get("support_z_max", self.rest_z + 0.01)

    def on_placed(self, frame):
        self.env.on_box_placed(self, frame)

    def final_info(self):
        env = self.env
        return {
            "box_xy": env.box_pos[:2].tolist(),
            "box_z": float(env.box_pos[2]),
            "start_xy": self.start_xy.tolist(),
            "rest_z": float(self.rest_z),
            "lifted": self.lifted,
        }


class UpDown(UniMemTaskEnv):
    TASK = "UpDown"
    PROMPT = "pick up the box and put it back down"
    N_LIFTS = 1

    def _sample_layout(self, rng):
        return {
            "box_xy": [float(rng.uniform(-0.06, 0.06)), float(rng.uniform(-0.08, 0.08))],
            "box_yaw": float(rng.uniform(-0.3, 0.3)),
            "n_lifts": self.N_LIFTS,
        }


class UpDown3Times(UpDown):
    TASK = "UpDown3Times"
    PROMPT = "pick up the box and put it back down three times"
    N_LIFTS = 3


class UpDownSpatial(UniMemTaskEnv):
    TASK = "UpDownSpatial"
    PROMPT = "pick up the box and put it back where it was"

    def _sample_layout(self, rng):
        return {
            "box_xy": [float(rng.uniform(-0.12, 0.12)), float(rng.uniform(-0.18, 0.18))],
            "box_yaw": float(rng.uniform(-0.3, 0.3)),
            "n_lifts": 1,
        }


class PlateRecall(UniMemTaskEnv):
    """Four welded plates in a row; the box starts on one. Move it aside, then tap that plate."""

    TASK = "PlateRecall"
    PROMPT = "move the box off the plate to the side, then tap the plate that held it"
    TAP_HEIGHT = 0.035  # eef below plate top + this, inside a plate, is a tap

    def _build_fixtures(self):
        self.plates = [
            self._add_fixture(
                CylinderObject(
                    name=f"plate{i}", size=[PLATE_RADIUS, PLATE_HALF_H], rgba=list(PLATE_COLORS[i]), joints=None
                )
            )
            for i in range(4)
        ]
        return list(self.plates)

    def _sample_layout(self, rng):
        x = float(rng.uniform(0.02, 0.09))
        spacing = float(rng.uniform(0.13, 0.15))
        y0 = float(rng.uniform(-0.02, 0.02))
        plates = [[x + float(rng.uniform(-0.01, 0.01)), y0 + (i - 1.5) * spacing] for i in range(4)]
        start = int(rng.integers(4))
        aside = [float(rng.uniform(-0.17, -0.13)), float(rng.uniform(-0.12, 0.12))]
        return {
            "plates_xy": plates,
            "start_plate": start,
            "box_xy": list(plates[start]),
            "box_yaw": float(rng.uniform(-0.3, 0.3)),
            "box_rest_z": TABLE_TOP + 2 * PLATE_HALF_H + BOX_HALF,
            "aside_xy": aside,
            "support_z_max": TABLE_TOP + 2 * PLATE_HALF_H + BOX_HALF + 0.01,
        }

    def _apply_layout(self):
        for plate, xy in zip(self.plates, self.layout["plates_xy"]):
            self._place_fixture(plate, [xy[0], xy[1], TABLE_TOP + PLATE_HALF_H])

    def on_box_placed(self, progress, frame):
        progress.add("placed box", frame, box_xy=self.box_pos[:2].tolist())

    def _on_progress(self):
        p = self.progress
        if any(e["event"] == "tapped plate" for e in p.events):
            return
        if not any(e["event"] == "placed box" for e in p.events):
            return
        eef = self.eef_pos
        i = self.tap_zone(eef)
        if i is not None:
            p.add("tapped plate", self.timestep - 1, zone=i, plate=i, eef_xy=eef[:2].tolist())

    def tap_zone(self, eef):
        """The plate (index) the eef is inside (radius + 1 cm), below plate top + TAP_HEIGHT."""
        if eef[2] > TABLE_TOP + 2 * PLATE_HALF_H + self.TAP_HEIGHT:
            return None
        for i, xy in enumerate(self.layout["plates_xy"]):
            if np.hypot(eef[0] - xy[0], eef[1] - xy[1]) < PLATE_RADIUS + 0.01:
                return i
        return None


class OccludedTap(UniMemTaskEnv):
    """Two welded bins; put the box in the bin on its side, retract until a cover hides both bins,
    then tap the bin that holds the box. "left" is +y (the robot's left)."""

    TASK = "OccludedTap"
    PROMPT = "put the box in the nearer bin, retract, then tap the bin that holds the box"
    RETRACT_X = 0.16  # eef this far behind the bins' front edge (towards the robot) triggers occlusion
    RETRACT_Z = 0.15
    TAP_Z = TABLE_TOP + 2 * BIN_WALL_HALF_H + 0.03

    def _build_fixtures(self):
        self.bins = {}
        dark = (0.35, 0.22, 0.1, 1)
        for side in ("left", "right"):
            parts = [
                self._add_fixture(_welded_box(f"bin_{side}_floor", (BIN_HALF, BIN_HALF, BIN_WALL), dark)),
                self._add_fixture(_welded_box(f"bin_{side}_wx0", (BIN_WALL, BIN_HALF, BIN_WALL_HALF_H), dark)),
                self._add_fixture(_welded_box(f"bin_{side}_wx1", (BIN_WALL, BIN_HALF, BIN_WALL_HALF_H), dark)),
                self._add_fixture(_welded_box(f"bin_{side}_wy0", (BIN_HALF, BIN_WALL, BIN_WALL_HALF_H), dark)),
                self._add_fixture(_welded_box(f"bin_{side}_wy1", (BIN_HALF, BIN_WALL, BIN_WALL_HALF_H), dark)),
            ]
            self.bins[side] = parts
        self.cover = self._add_fixture(
            _welded_box("cover", (BIN_HALF + 0.02, 0.3, 0.004), (0.55, 0.55, 0.58, 1), visual=True)
        )
        return [p for parts in self.bins.values() for p in parts] + [self.cover]

    def _sample_layout(self, rng):
        bx = float(rng.uniform(0.06, 0.1))
        gap = float(rng.uniform(0.15, 0.18))
        target = "left" if rng.random() < 0.5 else "right"
        sign = 1.0 if target == "left" else -1.0
        box_xy = [float(rng.uniform(-0.14, -0.08)), sign * float(rng.uniform(0.06, 0.12))]
        return {
            "bins_xy": {"left": [bx, gap], "right": [bx, -gap]},
            "target_side": target,
            "box_xy": box_xy,
            "box_yaw": float(rng.uniform(-0.3, 0.3)),
            "support_z_max": TABLE_TOP + BOX_HALF + 0.02,
        }

    def _apply_layout(self):
        for side, parts in self.bins.items():
            x, y = self.layout["bins_xy"][side]
            floor, wx0, wx1, wy0, wy1 = parts
            self._place_fixture(floor, [x, y, TABLE_TOP + BIN_WALL])
            zc = TABLE_TOP + BIN_WALL_HALF_H
            self._place_fixture(wx0, [x - BIN_HALF + BIN_WALL, y, zc])
            self._place_fixture(wx1, [x + BIN_HALF - BIN_WALL, y, zc])
            self._place_fixture(wy0, [x, y - BIN_HALF + BIN_WALL, zc])
            self._place_fixture(wy1, [x, y + BIN_HALF - BIN_WALL, zc])
        self._place_fixture(self.cover, [0, 0, -1])
        self.occluded = False

    def bin_of(self, xy):
        for side, (bx, by) in self.layout["bins_xy"].items():
            if abs(xy[0] - bx) < BIN_HALF and abs(xy[1] - by) < BIN_HALF:
                return side
        return None

    def on_box_placed(self, progress, frame):
        side = self.bin_of(self.box_pos[:2])
        if side is not None and not any(e["event"].startswith("dropped") for e in progress.events):
            progress.add(f"dropped {side}", frame)
        elif side is None:
            progress.add("placed box", frame)

    def _on_progress(self):
        p = self.progress
        frame = self.timestep - 1
        dropped = any(e["event"].startswith("dropped") for e in p.events)
        eef = self.eef_pos
        bins_front = min(xy[0] for xy in self.layout["bins_xy"].values()) - BIN_HALF
        if dropped and not self.occluded:
            if eef[0] < bins_front - self.RETRACT_X and eef[2] > TABLE_TOP + self.RETRACT_Z:
                self.occluded = True
                bx = float(np.mean([xy[0] for xy in self.layout["bins_xy"].values()]))
                self._place_fixture(self.cover, [bx, 0, TABLE_TOP + 2 * BIN_WALL_HALF_H + 0.006])
                self.sim.forward()
                p.add("retracted", frame)
        if self.occluded and not any(e["event"].startswith("tapped") for e in p.events):
            side = self.tap_zone(eef)
            if side is not None:
                p.add(f"tapped {side} basket", frame, zone=side)

    def tap_zone(self, eef):
        """The bin (side) whose footprint holds the eef, below rim + 3 cm."""
        side = self.bin_of(eef[:2])
        return side if side is not None and eef[2] < self.TAP_Z else None


TASKS = {cls.TASK: cls for cls in (UpDown, UpDown3Times, OccludedTap, UpDownSpatial, PlateRecall)}


def make_env(task: str, seed: int = 0, camera_size: int = 128, use_camera_obs: bool = True, **kwargs):
    """Build one task env (robosuite's factory, so its registry is the single source)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {sorted(TASKS)}")
    return robosuite.make(task, seed=seed, camera_size=camera_size, use_camera_obs=use_camera_obs, **kwargs)


def state8(obs) -> np.ndarray:
    """openpi/LIBERO state: eef_pos(3) + axis-angle(eef_quat)(3) + gripper_qpos(2)."""
    return np.concatenate(
        [obs["robot0_eef_pos"], T.quat2axisangle(obs["robot0_eef_quat"]), obs["robot0_gripper_qpos"]]
    ).astype(np.float32)


def camera_frame(obs, cam: str) -> np.ndarray:
    """Rotated 180 degrees from robosuite's OpenGL frame, as openpi's LIBERO client and data do."""
    return np.ascontiguousarray(obs[f"{cam}_image"][::-1, ::-1])
