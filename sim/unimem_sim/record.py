"""Record scripted demos into a LeRobot dataset through unimem's one writer (`unimem import`, unimem_writer.py).

Into the dataset root, with the dataset (atomically), it writes:
- true_events.json: {"task": ..., "episodes": {"<episode_index>": [{"event": name, "frame": N}, ...]}},
  the format `unimem label --truth` reads;
- sim_episodes.jsonl: per episode its seed, layout, env-tracked events and score (for re-scoring).
Failed demos are dropped and the next attempt seed is tried, as lerobot recorders drop bad episodes.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .envs import CAMERAS, LABELED_EVENTS, make_env
from .expert import run_demo
from .harness import episode_seed

STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_q0", "gripper_q1"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]

# lerobot's LIBERO names (lerobot/libero, HuggingFaceVLA/libero) and openpi's LIBERO converter names
# (what the reference labeler reads).
LAYOUTS = {
    "lerobot": {
        "image": "observation.images.image",
        "wrist": "observation.images.wrist_image",
        "state": "observation.state",
        "action": "action",
    },
    "openpi": {"image": "image", "wrist": "wrist_image", "state": "state", "action": "actions"},
}


def _writer_class():
    from .unimem_writer import UnimemWriter

    return UnimemWriter


def true_events_text(task: str, truth: dict) -> str:
    """{"task": ..., "episodes": {"0": [{"event": ..., "frame": N}, ...]}}, one episode per line."""
    lines = [f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in truth.items()]
    return '{"task": ' + json.dumps(task) + ', "episodes": {\n' + ",\n".join(lines) + "\n}}\n"


def write_true_events(path: Path, task: str, truth: dict):
    with open(path, "w") as f:
        f.write(true_events_text(task, truth))


def features(layout: str, camera_size: int, video: bool = True) -> dict:
    names = LAYOUTS[layout]
    img = {
        "dtype": "video" if video else "image",
        "shape": [camera_size, camera_size, 3],
        "names": ["height", "width", "channels"],
    }
    return {
        names["image"]: dict(img),
        names["wrist"]: dict(img),
        names["state"]: {"dtype": "float32", "shape": [8], "names": list(STATE_NAMES)},
        names["action"]: {"dtype": "float32", "shape": [7], "names": list(ACTION_NAMES)},
    }


def record(
    task: str,
    episodes: int,
    out: str,
    seed: int = 0,
    camera_size: int = 128,
    layout: str = "lerobot",
    version: str = "v3.0",
    video_codec: str | None = None,
    max_attempts_factor: int = 3,
    log=print,
    use_videos: bool = True,
) -> dict:
    if layout not in LAYOUTS:
        raise ValueError(f"unknown column layout {layout!r}; expected one of {sorted(LAYOUTS)}")
    if episodes < 1:
        raise ValueError("--episodes must be at least 1")
    Writer = _writer_class()
    names = LAYOUTS[layout]
    root = Path(out)
    kwargs = {} if video_codec is None else {"video_codec": video_codec}
    if not use_videos:
        kwargs["use_videos"] = False
    env = make_env(task, seed=seed, camera_size=camera_size)
    try:
        writer = Writer(str(root), version, 10, "panda", features(layout, camera_size), **kwargs)
    except BaseException:
        env.close()
        raise
    truth, sims = {}, []
    attempt, failures = 0, 0
    t0 = time.perf_counter()
    try:
        while len(truth) < episodes:
            if attempt >= episodes * max_attempts_factor:
                raise RuntimeError(
                    f"{task}: only {len(truth)} of {episodes} demos succeeded in {attempt} attempts"
                )
            s = episode_seed(seed, attempt)
            attempt += 1
            ep = run_demo(env, s)
            if not ep.score.success:
                failures += 1
                log(f"{task}: demo seed {s} failed ({ep.score.details}); dropped")
                continue
            idx = len(truth)
            writer.add_episode(
                ep.prompt,
                {names["state"]: ep.states, names["action"]: ep.actions},
                {names["image"]: ep.images[CAMERAS[0]], names["wrist"]: ep.images[CAMERAS[1]]},
            )
            keep = LABELED_EVENTS.get(task)
            truth[str(idx)] = [e for e in ep.true_events if keep is None or e["event"] in keep]
            sims.append(
                {
                    "episode_index": idx,
                    "seed": s,
                    "length": int(len(ep.actions)),
                    "layout": ep.layout,
                    "env_events": ep.env_events,
                    "score": ep.score.to_dict(),
                }
            )
            log(f"{task}: episode {idx} seed {s} frames {len(ep.actions)} ok")
        writer.add_extra_file("true_events.json", true_events_text(task, truth).encode())
        writer.add_extra_file("sim_episodes.jsonl", "".join(json.dumps(r, sort_keys=True) + "\n" for r in sims).encode())
        writer.finalize()
    except BaseException:
        writer.abort()  # the raw episodes go; `out` is never half-written
        raise
    finally:
        env.close()
    elapsed = time.perf_counter() - t0
    return {
        "task": task,
        "episodes": episodes,
        "attempts": attempt,
        "failures": failures,
        "frames": int(sum(r["length"] for r in sims)),
        "seconds": elapsed,
    }


def check(task: str, episodes: int, seed: int = 0, log=print) -> dict:
    """Demo success rate by the task's own scoring, without cameras (fast)."""
    env = make_env(task, seed=seed, use_camera_obs=False)
    ok, offsets = 0, []
    try:
        for i in range(episodes):
            ep = run_demo(env, episode_seed(seed, i), record_images=False)
            ok += int(ep.score.success)
            if not ep.score.success:
                log(f"{task}: seed {ep.seed} failed: {ep.score.details}")
            offsets.append(len(ep.actions))
    finally:
        env.close()
    return {"task": task, "episodes": episodes, "successes": ok, "mean_frames": float(np.mean(offsets))}
