#!/usr/bin/env python3
"""Deterministic generator of unimem's bundled LeRobot data-samples (and of big benchmark datasets).

    python tools/gen_samples.py                       # data-samples/xarm_tapscooppour_v21 + panda_sim_v30
    python tools/gen_samples.py --only xarm --out /tmp/bench --name bench_1000 \
        --episodes 1000 --frames 1200 --no-video      # the 1,000-episode benchmark dataset

Each dataset gets `true_events.json` beside its meta/:
    {"task": ..., "labeler": ..., "episodes": {"0": [{"event": "<name>", "frame": N}, ...]}}

The frames are the designed event frames. Tap, pour and the Panda events are set by construction; for
grab / scoop / place (xArm) they are what the reference labeler's rules give on the noise-free signals
(the data carry small noise on top, so a detector can be off by a few frames).

Cameras (96x72 xArm, 128x128 Panda) carry the "unimem" frame pattern of
sim/unimem_sim/frame_pattern.py in rows 0-31 (frame_index, episode_index, camera id) and a simple
rendered scene below it. Same seed => same bytes (parquet, json and mp4; see REPORT.md). Written through
`unimem import` (sim/unimem_sim/unimem_writer.py), so the unimem binary must be built.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "sim"))

from unimem_sim.frame_pattern import draw_unimem_bits  # noqa: E402
from unimem_sim.unimem_writer import UnimemWriter  # noqa: E402  (unimem import: the crate's one writer)

XARM_TASK = "tap a cup, scoop beans into it, pour them into the cup, place the spoon back"
PANDA_TASK = "pick up the box and put it back down"
CAM_NAMES = ["height", "width", "channels"]


# ------------------------------------------------------------------ trajectory helpers
def ease(n: int) -> np.ndarray:
    """n samples of a smooth 0->1 ramp (excluding 0, including 1)."""
    t = np.arange(1, n + 1) / n
    return 0.5 - 0.5 * np.cos(np.pi * t)


class Track:
    """Piecewise pose/gripper track built from eased segments."""

    def __init__(self, pose, grip):
        self.pose = [np.asarray(pose, dtype=np.float64)]
        self.grip = [float(grip)]

    @property
    def n(self):
        return len(self.pose)

    def go(self, n: int, pose=None, grip=None, **set_dims):
        p0 = self.pose[-1].copy()
        p1 = p0.copy() if pose is None else np.asarray(pose, dtype=np.float64)
        for k, v in set_dims.items():
            p1["xyzrpw".index(k[0]) if k != "yaw" else 5] = v
        g0 = self.grip[-1]
        g1 = g0 if grip is None else grip
        for s in ease(max(1, int(n))):
            self.pose.append(p0 + (p1 - p0) * s)
            self.grip.append(g0 + (g1 - g0) * s)
        return self.n - 1

    def hold(self, n: int):
        for _ in range(max(1, int(n))):
            self.pose.append(self.pose[-1].copy())
            self.grip.append(self.grip[-1])
        return self.n - 1


def smooth_noise(rng, n, d, std, alpha=0.85):
    """AR(1) low-pass noise plus a little white noise (sensor jitter)."""
    w = rng.normal(0.0, 1.0, size=(n, d))
    out = np.empty((n, d))
    acc = np.zeros(d)
    for i in range(n):
        acc = alpha * acc + np.sqrt(1 - alpha**2) * w[i]
        out[i] = acc
    return out * std + rng.normal(0.0, 0.3, size=(n, d)) * std


# ------------------------------------------------------------------ reference-rule helpers (xarm10)
def _smooth(x, w=5):
    pad = w // 2
    xp = np.pad(x, (pad, pad), mode="edge")
    return np.convolve(xp, np.ones(w) / w, mode="valid")[: len(x)]


def _plateau(grip, c, L=60, tol=0.01):
    top = grip[c:min(len(grip), c + L)].max()
    for i in range(c, len(grip)):
        if grip[i] >= top - tol:
            return i
    return c


def _first_scoop_window(pose, grab, W=40):
    n = len(pose)
    roll, pitch, yaw, z = pose[:, 3], pose[:, 4], pose[:, 5], pose[:, 2]
    dp = np.diff(_smooth(pitch), prepend=_smooth(pitch)[0])
    for i in range(grab + 10, max(grab + 11, n - 45)):
        r, y, zz, d = roll[i:i + W], yaw[i:i + W], z[i:i + W], dp[i:i + W]
        mr = r.mean()
        if (r.std() <= 5 and (160 <= mr <= 200 or -200 <= mr <= -160) and y.std() <= 5 and zz.mean() <= 255
                and (d > 0).sum() >= int(0.6 * W)):
            return i
    return None


# ------------------------------------------------------------------ xArm TapScoopPour
def xarm_episode(rng, ep: int, target_frames: int | None):
    home = np.array([300.0, 0.0, 350.0, 180.0, 0.0, 0.0])
    spoon = np.array([430 + rng.uniform(-20, 20), 170 + rng.uniform(-20, 20)])
    bowl = np.array([480 + rng.uniform(-25, 25), -60 + rng.uniform(-20, 20)])
    cup = np.array([380 + rng.uniform(-25, 25), -260 + rng.uniform(-20, 20)])
    stretch = 1.0
    if target_frames:
        stretch = target_frames / 600.0

    def d(a, b):  # a segment duration, stretched for long benchmark episodes
        return max(1, int(round(rng.integers(a, b + 1) * stretch)))

    g_open, g_closed = 0.01, float(rng.uniform(0.76, 0.82))
    tr = Track(home, g_open)
    idle = d(40, 60)
    tap = int(rng.integers(15, max(16, idle - 10)))
    tr.hold(idle)
    yaw_s = float(rng.uniform(-10, 10))
    tr.go(d(40, 55), [spoon[0], spoon[1], 300, 180, 0, yaw_s])
    tr.go(d(18, 24), z=215)
    close_start = tr.n
    tr.go(d(12, 16), grip=g_closed)
    tr.hold(d(5, 8))
    tr.go(d(18, 24), z=320)
    # carry the spoon with yaw turned away; it turns back on the way down into the beans
    tr.go(d(45, 60), [bowl[0], bowl[1], 320, 180, -5, 35])
    tr.go(d(14, 18), [bowl[0], bowl[1], 232, 180, -12, 0])
    tr.go(d(28, 32), pitch=14)  # the scoop: pitch rises with the spoon in the beans
    tr.hold(d(4, 6))
    tr.go(d(18, 24), z=320)
    tr.go(d(100, 120), [cup[0], cup[1], 300, 180, 10, 0])
    tr.hold(d(8, 12))
    tr.go(d(18, 22), roll=float(rng.uniform(92, 100)))  # pour: roll the spoon over the cup
    tr.go(d(18, 22), roll=180)
    tr.go(d(55, 70), [spoon[0], spoon[1], 300, 180, 0, yaw_s])
    tr.go(d(18, 24), z=215)
    open_start = tr.n
    tr.go(d(12, 16), grip=g_open)
    tr.go(d(18, 24), z=300)
    tr.go(d(35, 45), home)
    tr.hold(d(8, 14))

    pose = np.array(tr.pose)
    grip = np.array(tr.grip)
    n = len(pose)
    # events on the clean signals
    closed = grip >= 0.25
    c = next(i for i in range(max(1, tap + 1), n) if closed[i] and not closed[i - 1])
    grab = _plateau(grip, c)
    i0 = _first_scoop_window(pose, grab)
    if i0 is None:
        raise RuntimeError(f"episode {ep}: generated trajectory has no scoop window (generator bug)")
    scoop = min(i0 + 30, n - 1)
    lo, hi = scoop + 150, min(scoop + 450, n)
    pour = lo + int(np.argmin(pose[lo:hi, 3]))
    place = next(i for i in range(max(1, scoop + 1), n) if not closed[i] and closed[i - 1])
    assert close_start <= c and open_start <= place

    noisy = pose + smooth_noise(rng, n, 6, np.array([0.4, 0.4, 0.4, 0.35, 0.2, 0.35]))
    gnoisy = np.clip(grip + rng.normal(0, 0.002, n), 0.0, None)
    nxt = np.minimum(np.arange(n) + 1, n - 1)
    action = np.concatenate([pose[nxt] + rng.normal(0, 0.05, (n, 6)), grip[nxt, None]], axis=1)
    human = np.zeros(n)
    human[tap] = 1.0
    if ep == 3:  # one episode carries a stray second marker, as the fixture does ("more than one marker")
        human[min(n - 1, tap + 40)] = 1.0
    events = [("human tap", tap), ("grabbed spoon", grab), ("scooped beans", scoop), ("poured beans", pour),
              ("placed spoon", place)]
    cols = {
        "observation.state": noisy.astype(np.float32),
        "observation.gripper_position": gnoisy.astype(np.float32),
        "action": action.astype(np.float32),
        "observation.human_event": human.astype(np.float32),
    }
    world = {"pose": pose, "grip": grip, "spoon": spoon, "bowl": bowl, "cup": cup, "tap": tap, "scoop": scoop,
             "grab": grab, "place": place}
    return cols, events, world


def _disc(img, cy, cx, r, color, y0=32):
    h, w, _ = img.shape
    yy, xx = np.mgrid[y0:h, 0:w]
    m = (yy - cy) ** 2 + (xx - cx) ** 2 <= r * r
    img[y0:h][m] = color


def _rect(img, y0, y1, x0, x1, color, top=32):
    h, w, _ = img.shape
    y0, y1 = max(top, int(y0)), min(h, int(y1))
    x0, x1 = max(0, int(x0)), min(w, int(x1))
    if y0 < y1 and x0 < x1:
        img[y0:y1, x0:x1] = color


def xarm_frames(world, ep, H=72, W=96):
    pose, grip = world["pose"], world["grip"]
    n = len(pose)
    ext = np.zeros((n, H, W, 3), np.uint8)
    wri = np.zeros((n, H, W, 3), np.uint8)
    # top-down map: y (mm) -> column, x (mm) -> row of the scene band
    col = lambda y: (y + 350) / 600 * (W - 1)
    row = lambda x: 32 + (x - 250) / 300 * (H - 33)
    table = np.array([110, 85, 60], np.uint8)
    for f in range(n):
        e = ext[f]
        e[32:] = table
        bx, by = world["bowl"]
        _disc(e, row(bx), col(by), 6, (60, 40, 25))
        cx, cy = world["cup"]
        _rect(e, row(cx) - 4, row(cx) + 4, col(cy) - 4, col(cy) + 4, (200, 40, 40))
        if f >= world["scoop"] + 140:  # beans in the cup after the pour
            _rect(e, row(cx) - 2, row(cx) + 2, col(cy) - 2, col(cy) + 2, (70, 45, 20))
        sx, sy = world["spoon"]
        held = world["grab"] <= f < world["place"]
        if not held:
            _rect(e, row(sx) - 1, row(sx) + 2, col(sy) - 5, col(sy) + 5, (190, 190, 200))
        if abs(f - world["tap"]) <= 6:  # the human hand taps the cup
            _disc(e, row(cx) + 7, col(cy) + 6, 3, (230, 180, 150))
        x, y, z = pose[f, :3]
        r = 2 + (400 - z) / 40
        _disc(e, row(x), col(y), r, (150, 150, 160))
        if held:
            _rect(e, row(x) - 1, row(x) + 2, col(y) - 5, col(y) + 5, (190, 190, 200))
        draw_unimem_bits(e, f, ep, 0)

        w = wri[f]
        w[32:] = table
        # wrist view: the object under the gripper grows as the gripper gets lower
        near = [(world["bowl"], (60, 40, 25)), (world["cup"], (200, 40, 40))] + ([] if held else [(world["spoon"], (190, 190, 200))])
        for (ox, oy), color in near:
            dist = np.hypot(x - ox, y - oy)
            if dist < 120:
                rr = max(2.0, (420 - z) / 8) * (1 - dist / 120)
                _disc(w, 52 + (x - ox) / 10, W / 2 + (y - oy) / 10, rr, color)
        gap = 4 + grip[f] * -0 + (1 - grip[f]) * 22
        _rect(w, 32, H, W / 2 - gap - 6, W / 2 - gap, (90, 90, 95))
        _rect(w, 32, H, W / 2 + gap, W / 2 + gap + 6, (90, 90, 95))
        if world["scoop"] <= f < world["scoop"] + 140:
            _rect(w, 60, 66, W / 2 - 4, W / 2 + 4, (70, 45, 20))  # beans on the spoon
        draw_unimem_bits(w, f, ep, 1)
    return {"observation.images.exterior": ext, "observation.images.wrist": wri}


# ------------------------------------------------------------------ Panda UpDown (robosuite-like)
def panda_episode(rng, ep: int, target_frames: int | None):
    box = np.array([rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), 0.82])
    eef = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.95, 1.08)])
    aa = np.array([np.pi, 0.0, 0.0])
    q = 0.04
    stretch = 1.0 if not target_frames else target_frames / 80.0
    r = lambda a, b: int(rng.integers(a, b + 1))
    plan = [  # (target xyz, grip cmd, min steps, max steps)
        (box + [0, 0, rng.uniform(0.10, 0.14)], -1, r(6, 14), 30),
        (box + [0, 0, -0.005], -1, r(4, 8), 20),
        (None, +1, r(10, 12), 12),  # close
        (box + [0, 0, rng.uniform(0.12, 0.20)], +1, r(6, 12), 25),  # lift
        (box + [0, 0, 0.0], +1, r(6, 10), 25),  # put back down
        (None, -1, r(10, 12), 12),  # open
        (box + [0, 0, rng.uniform(0.10, 0.14)], -1, r(6, 10), 20),  # retreat
    ]
    states, actions = [], []
    held = False
    grab = retract = place = None
    saw_up = False
    target = eef.copy()
    boxes = []
    for wi, (tgt, g, mn, mx) in enumerate(plan):
        mn, mx = int(mn * stretch), int(mx * stretch)
        if tgt is not None:
            target = np.array(tgt) + np.r_[rng.normal(0, 0.002, 2), 0.0]
        steps = 0
        while True:
            err = target - eef
            a = np.clip(err / 0.05, -0.6, 0.6)
            a[np.abs(err) < 0.002] = 0.0  # dead-band: the expert stops commanding on an axis once there
            a = np.where(a != 0, a + rng.normal(0, 0.01, 3) * np.abs(a), 0.0)
            rot = np.clip(rng.normal(0, 0.01, 3), -0.05, 0.05)
            act = np.r_[a, rot, g]
            states.append(np.r_[eef + rng.normal(0, 0.0004, 3), aa + rng.normal(0, 0.003, 3), q, -q])
            actions.append(act)
            t = len(actions) - 1
            if g > 0 and grab is None and len(actions) > 1 and actions[-2][6] < 0:
                grab = t
            if grab is not None and retract is None:
                if act[2] > 0:
                    saw_up = True
                elif act[2] < 0 and saw_up:
                    retract = t
            if retract is not None and place is None and t > retract and abs(act[2]) <= 1e-6:
                place = t
            boxes.append(box.copy())
            # plant: the controller reaches ~60% of the commanded step each tick
            eef = eef + 0.6 * 0.05 * a
            if held:
                box = np.r_[eef[:2], eef[2] - 0.005 + 0.0]
            if g > 0:
                q = max(0.02, q - 0.006)
                held = q <= 0.021
            else:
                q = min(0.04, q + 0.006)
                if held:
                    held = False
            steps += 1
            if steps >= mx or (steps >= mn and np.all(np.abs(target - eef) < 0.006)):
                break
    if None in (grab, retract, place):
        raise RuntimeError(f"episode {ep}: plan produced no grab/retract/place (generator bug)")
    cols = {"observation.state": np.array(states, np.float32), "action": np.array(actions, np.float32)}
    events = [("grabbed box", grab), ("retracted", retract), ("placed box", place)]
    return cols, events, {"states": np.array(states), "boxes": np.array(boxes), "grab": grab, "place": place}


def panda_frames(world, ep, H=128, W=128):
    st, boxes = world["states"], world["boxes"]
    n = len(st)
    ag = np.zeros((n, H, W, 3), np.uint8)
    eh = np.zeros((n, H, W, 3), np.uint8)
    col = lambda y: W / 2 + y / 0.3 * (W / 2)
    row = lambda x: 32 + (H - 32) / 2 + x / 0.3 * ((H - 32) / 2)
    for f in range(n):
        a = ag[f]
        a[32:] = (150, 150, 140)
        b = boxes[f]
        _disc(a, row(0.0), col(0.0), 14, (235, 235, 235))  # plate
        s = 5 + (b[2] - 0.82) * 40
        _rect(a, row(b[0]) - s, row(b[0]) + s, col(b[1]) - s, col(b[1]) + s, (200, 30, 30))
        x, y, z = st[f, :3]
        _disc(a, row(x), col(y), 3 + (1.1 - z) * 20, (60, 60, 70))
        draw_unimem_bits(a, f, ep, 0)
        e = eh[f]
        e[32:] = (150, 150, 140)
        dz = max(0.01, z - b[2])
        s = min(40, 0.02 / dz * 30)
        _rect(e, 80 - s + (x - b[0]) * 300, 80 + s + (x - b[0]) * 300, W / 2 - s + (y - b[1]) * 300,
              W / 2 + s + (y - b[1]) * 300, (200, 30, 30))
        gap = st[f, 6] / 0.04 * 40
        _rect(e, 32, H, W / 2 - gap - 10, W / 2 - gap, (60, 60, 70))
        _rect(e, 32, H, W / 2 + gap, W / 2 + gap + 10, (60, 60, 70))
        draw_unimem_bits(e, f, ep, 1)
    return {"observation.images.agentview": ag, "observation.images.eye_in_hand": eh}


# ------------------------------------------------------------------ datasets
def build(kind: str, out: Path, episodes: int, frames: int | None, seed: int, video: bool, version: str | None,
          codec: str, overwrite: bool) -> Path:
    rng = np.random.default_rng([seed, 0 if kind == "xarm" else 1])
    if kind == "xarm":
        H, W = 72, 96
        feats = {
            "observation.state": {"dtype": "float32", "shape": [6], "names": ["x", "y", "z", "roll", "pitch", "yaw"]},
            "observation.gripper_position": {"dtype": "float32", "shape": [1], "names": ["gripper_position"]},
            "action": {"dtype": "float32", "shape": [7], "names": ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]},
            "observation.human_event": {"dtype": "float32", "shape": [1], "names": None},
        }
        cams = ["observation.images.exterior", "observation.images.wrist"]
        fps, robot, task, vers = 20, "xarm6", XARM_TASK, version or "v2.1"
        meta = {"task": "TapScoopPour", "labeler": "xarm10"}
    else:
        H, W = 128, 128
        feats = {
            "observation.state": {"dtype": "float32", "shape": [8],
                                  "names": ["eef_pos_x", "eef_pos_y", "eef_pos_z", "eef_axis_angle_x", "eef_axis_angle_y",
                                            "eef_axis_angle_z", "gripper_qpos_0", "gripper_qpos_1"]},
            "action": {"dtype": "float32", "shape": [7], "names": ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]},
        }
        cams = ["observation.images.agentview", "observation.images.eye_in_hand"]
        fps, robot, task, vers = 10, "panda", PANDA_TASK, version or "v3.0"
        meta = {"task": "UpDown", "labeler": "kitchen1"}
    if video:
        for c in cams:
            feats[c] = {"dtype": "video", "shape": [H, W, 3], "names": CAM_NAMES}
    truth = {"task": meta["task"], "labeler": meta["labeler"], "episodes": {}}
    w = UnimemWriter(out, vers, fps, robot, feats, video_codec=codec, overwrite=overwrite)
    with w:
        for ep in range(episodes):
            if kind == "xarm":
                cols, events, world = xarm_episode(rng, ep, frames)
                imgs = xarm_frames(world, ep, H, W) if video else {}
            else:
                cols, events, world = panda_episode(rng, ep, frames)
                imgs = panda_frames(world, ep, H, W) if video else {}
            w.add_episode(task, cols, imgs)
            truth["episodes"][str(ep)] = [{"event": name, "frame": int(fr)} for name, fr in events]
        w.add_extra_file("true_events.json", (json.dumps(truth, indent=2) + "\n").encode())
        root = w.finalize()
    return root


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(HERE.parent / "data-samples"), help="parent folder (default: data-samples/)")
    ap.add_argument("--only", choices=["xarm", "panda"], help="generate one dataset only")
    ap.add_argument("--name", help="dataset folder name (with --only)")
    ap.add_argument("--episodes", type=int, help="episodes (default 7 xArm, 8 Panda)")
    ap.add_argument("--frames", type=int, help="approximate frames per episode (segments are stretched)")
    ap.add_argument("--no-video", action="store_true", help="no camera features at all (parquet only; for benchmarks)")
    ap.add_argument("--version", choices=["v2.1", "v3.0"], help="override codebase version")
    ap.add_argument("--codec", default="libsvtav1", choices=["libsvtav1", "libx264"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    out = Path(a.out)
    kinds = [a.only] if a.only else ["xarm", "panda"]
    if a.name and not a.only:
        ap.error("--name needs --only")
    for k in kinds:
        name = a.name or ("xarm_tapscooppour_v21" if k == "xarm" else "panda_sim_v30")
        eps = a.episodes or (7 if k == "xarm" else 8)
        root = build(k, out / name, eps, a.frames, a.seed, not a.no_video, a.version, a.codec, a.overwrite)
        size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
        print(f"{root}: {eps} episodes, {size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
