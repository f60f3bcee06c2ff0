"""Rollout harness: N seeded episodes of a task against an openpi-protocol policy server.

Per query the harness sends (as openpi's LIBERO client does):
  observation/image        uint8 (S,S,3) agentview, rotated 180 deg, resized with padding to S
  observation/wrist_image  uint8 (S,S,3) eye-in-hand, same
  observation/state        float32 (8,) eef pos, axis-angle, gripper qpos
  prompt                   str
  phase_history            str, "History: ..." (modes text, text_keyframe)
With --num-frames K > 1 (keyframe modes) both images are (K,S,S,3) stacks: K-1 keyframe slots, oldest
first, zero-filled, then the current frame. Keyframes are pushed when the server's `event_id`
(12 softmax probabilities, the null class last) names a new event with p > 0.8, as the reference
client does. With --oracle-info the harness also sends privileged keys (oracle/*) for the scripted
oracle server; real policies never get them.
Actions: `actions` (H,7) or (1,H,7); the first min(H, replan) are executed, one per 10 Hz env step.
Episodes run a fixed number of steps (success never ends one) and are scored in code.
"""

from __future__ import annotations

import json
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .envs import CAMERAS, EVENT_VOCAB, camera_frame, make_env, state8
from .scoring import score_env

MAX_STEPS = {"UpDown": 300, "UpDown3Times": 600, "OccludedTap": 400, "UpDownSpatial": 300, "PlateRecall": 400}
MODES = ("no_memory", "text", "keyframe", "text_keyframe")
EVENT_THRESHOLD = 0.8
NULL_CLASS = 11


def episode_seed(seed: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def resize_with_pad(img: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    h, w = img.shape[:2]
    if h == size and w == size:
        return img
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    resized = np.asarray(Image.fromarray(img).resize((nw, nh), Image.BILINEAR))
    out = np.zeros((size, size, 3), dtype=np.uint8)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[top : top + nh, left : left + nw] = resized
    return out


class EventMemory:
    """Client-side text and keyframe memory, as in the reference LIBERO client."""

    def __init__(self, num_frames: int, size: int):
        self.history: list[int] = []
        self.keyframes = {
            c: deque([np.zeros((size, size, 3), np.uint8)] * max(0, num_frames - 1), maxlen=max(0, num_frames - 1))
            for c in CAMERAS
        }
        self.num_frames = num_frames

    def text(self) -> str:
        if not self.history:
            return "History: none"
        return "History: " + ", ".join(EVENT_VOCAB[i] for i in self.history)

    def observe(self, probs, frames: dict) -> int | None:
        probs = np.asarray(probs, dtype=np.float64).reshape(-1)
        if probs.size < NULL_CLASS:
            return None
        k = int(np.argmax(probs[:NULL_CLASS]))
        if probs[k] <= EVENT_THRESHOLD or k not in EVENT_VOCAB:
            return None
        if self.history and self.history[-1] == k:
            return None
        self.history.append(k)
        if self.num_frames > 1:
            for c in CAMERAS:
                self.keyframes[c].append(frames[c])
        return k

    def stack(self, cam: str, current: np.ndarray) -> np.ndarray:
        if self.num_frames <= 1:
            return current
        return np.stack(list(self.keyframes[cam]) + [current])


@dataclass
class RolloutResult:
    task: str
    mode: str
    episode: int
    seed: int
    steps: int
    success: bool
    metric: float
    details: dict
    events: list
    detected: list
    infer_ms_mean: float
    video: str | None


def write_video(path: Path, frames: list, fps: int = 10):
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=fps, options={"crf": "23", "preset": "veryfast"})
        stream.width, stream.height, stream.pix_fmt = w + (w % 2), h + (h % 2), "yuv420p"
        for f in frames:
            if f.shape[0] % 2 or f.shape[1] % 2:
                f = np.pad(f, ((0, f.shape[0] % 2), (0, f.shape[1] % 2), (0, 0)))
            for pkt in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(pkt)
        for pkt in stream.encode():
            out.mux(pkt)


def run_rollouts(
    task: str,
    server: str,
    episodes: int,
    seed: int = 0,
    mode: str = "no_memory",
    out: str | None = None,
    replan: int = 10,
    max_steps: int | None = None,
    num_frames: int = 1,
    image_size: int = 224,
    camera_size: int = 128,
    oracle_info: bool = False,
    save_videos: bool = True,
    render: bool = True,
    log=print,
) -> list[RolloutResult]:
    from .protocol import PolicyClient

    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")
    max_steps = max_steps or MAX_STEPS[task]
    # render=False sends black images and skips rendering: only for oracle checks of the scoring path
    env = make_env(task, seed=seed, camera_size=camera_size, use_camera_obs=render)
    blank = np.zeros((image_size, image_size, 3), np.uint8)
    save_videos = save_videos and render
    client = PolicyClient(server)
    results = []
    try:
        for i in range(episodes):
            s = episode_seed(seed, i)
            obs = env.reset_seeded(s)
            mem = EventMemory(num_frames if "keyframe" in mode else 1, image_size)
            queue: deque = deque()
            video, detected, infer_ms = [], [], []
            for t in range(max_steps):
                if render:
                    frames = {c: resize_with_pad(camera_frame(obs, c), image_size) for c in CAMERAS}
                else:
                    frames = {c: blank for c in CAMERAS}
                if save_videos and out:
                    video.append(np.concatenate([camera_frame(obs, c) for c in CAMERAS], axis=1))
                if not queue:
                    req = {
                        "observation/image": mem.stack(CAMERAS[0], frames[CAMERAS[0]]),
                        "observation/wrist_image": mem.stack(CAMERAS[1], frames[CAMERAS[1]]),
                        "observation/state": state8(obs),
                        "prompt": env.language(),
                    }
                    if mode in ("text", "text_keyframe"):
                        req["phase_history"] = mem.text()
                    if oracle_info:
                        req.update(_oracle_keys(env, i, t))
                    t0 = time.perf_counter()
                    reply = client.infer(req)
                    infer_ms.append((time.perf_counter() - t0) * 1e3)
                    acts = np.asarray(reply["actions"], dtype=np.float64)
                    acts = acts.reshape(-1, acts.shape[-1])
                    if acts.shape[-1] < 7 or len(acts) == 0:
                        raise RuntimeError(f"server sent actions of shape {acts.shape}; need (H, >=7)")
                    queue.extend(acts[: max(1, min(replan, len(acts))), :7])
                    if "event_id" in reply and mode != "no_memory":
                        k = mem.observe(reply["event_id"], frames)
                        if k is not None:
                            detected.append({"event": EVENT_VOCAB[k], "frame": t})
                a = np.clip(queue.popleft(), -1.0, 1.0)
                obs, _, _, _ = env.step(a)
            sc = score_env(env)
            vpath = None
            if save_videos and out and video:
                vpath = str(Path(out) / "videos" / task / mode / f"episode_{i:03d}.mp4")
                write_video(Path(vpath), video)
            r = RolloutResult(
                task, mode, i, s, max_steps, sc.success, sc.metric, sc.details,
                [dict(e) for e in env.progress.events], detected,
                float(np.mean(infer_ms)) if infer_ms else 0.0, vpath,
            )
            results.append(r)
            log(f"{task} {mode} episode {i} seed {s}: success={sc.success} metric={sc.metric:.3f}")
    finally:
        client.close()
        env.close()
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        with open(Path(out) / f"rollouts_{task}_{mode}.jsonl", "w") as f:
            for r in results:
                f.write(json.dumps(r.__dict__, sort_keys=True) + "\n")
    return results


def _oracle_keys(env, episode, step):
    return {
        "oracle/task": env.TASK,
        "oracle/layout": json.dumps(env.layout, sort_keys=True),
        "oracle/box_start": np.asarray(env.progress.start_xy.tolist() + [env.progress.rest_z], np.float64),
        "oracle/episode": episode,
        "oracle/step": step,
    }


def table(results: list[RolloutResult]) -> str:
    """Paper-style table: task x mode -> metric % (success % for most tasks)."""
    tasks = sorted({r.task for r in results})
    found = {r.mode for r in results}
    modes = [m for m in MODES if m in found] + sorted(found - set(MODES))
    lines = ["| task | " + " | ".join(modes) + " |", "|---|" + "---|" * len(modes)]
    for t in tasks:
        cells = []
        for m in modes:
            rs = [r for r in results if r.task == t and r.mode == m]
            cells.append(f"{100 * np.mean([r.metric for r in rs]):.0f} (n={len(rs)})" if rs else "-")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
