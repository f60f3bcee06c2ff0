"""CLI: python -m unimem_sim {record,check,eval,score,serve-oracle,serve-env,bench}. Exit 0 ok, 2 error."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

TASK_NAMES = ["UpDown", "UpDown3Times", "OccludedTap", "UpDownSpatial", "PlateRecall"]


def _parser():
    p = argparse.ArgumentParser(prog="python -m unimem_sim", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("record", help="scripted demos -> LeRobot dataset + true_events.json")
    r.add_argument("--task", required=True, choices=TASK_NAMES)
    r.add_argument("--episodes", type=int, required=True)
    r.add_argument("--out", required=True, help="dataset root (created)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--camera-size", type=int, default=128, help="square camera resolution")
    r.add_argument("--columns", default="lerobot", choices=["lerobot", "openpi"], help="column names")
    r.add_argument("--version", default="v3.0", choices=["v3.0", "v2.1"])
    r.add_argument("--video-codec", default=None, help="passed to the writer (its default if unset)")
    r.add_argument("--images", action="store_true",
                   help="store the cameras as PNG images in the parquet files (lerobot's use_videos=False), "
                        "for readers without a video decoder")

    c = sub.add_parser("check", help="demo success rate by the task's scoring (no cameras)")
    c.add_argument("--task", choices=TASK_NAMES, action="append", help="repeatable; default all")
    c.add_argument("--episodes", type=int, default=20)
    c.add_argument("--seed", type=int, default=0)

    e = sub.add_parser("eval", help="roll out a policy server (openpi protocol) and score")
    e.add_argument("--task", required=True, choices=TASK_NAMES)
    e.add_argument("--server", required=True, help="ws://host:port")
    e.add_argument("--episodes", type=int, default=25)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--mode", default="text_keyframe", choices=["no_memory", "text", "keyframe", "text_keyframe"])
    e.add_argument("--out", default=None, help="folder for videos and rollouts_<task>_<mode>.jsonl")
    e.add_argument("--replan", type=int, default=10, help="actions executed per query")
    e.add_argument("--max-steps", type=int, default=None, help="fixed episode length (task default)")
    e.add_argument("--num-frames", type=int, default=1, help="images per camera sent in keyframe modes")
    e.add_argument("--image-size", type=int, default=224)
    e.add_argument("--camera-size", type=int, default=128)
    e.add_argument("--oracle-info", action="store_true", help="send privileged oracle/* keys")
    e.add_argument("--no-videos", action="store_true")
    e.add_argument("--blind", action="store_true", help="no rendering, black images (oracle checks only)")

    s = sub.add_parser("score", help="paper-style table from rollouts_*.jsonl files or recorded datasets")
    s.add_argument("paths", nargs="+")
    s.add_argument("--json", action="store_true")

    o = sub.add_parser("serve-oracle", help="scripted oracle policy over the openpi protocol")
    o.add_argument("--host", default="127.0.0.1")
    o.add_argument("--port", type=int, default=8000)
    o.add_argument("--forget", action="store_true", help="memoryless: tap a random plate/bin")
    o.add_argument("--seed", type=int, default=0)

    v = sub.add_parser("serve-env", help="the sim as a robot for the Rust runtime (unimem-sim-env/1)")
    v.add_argument("--host", default="127.0.0.1")
    v.add_argument("--port", type=int, default=8100)

    b = sub.add_parser("bench", help="demo recording throughput (render + write), episodes per minute")
    b.add_argument("--task", choices=TASK_NAMES, action="append")
    b.add_argument("--episodes", type=int, default=3)
    b.add_argument("--camera-size", type=int, action="append", help="repeatable; default 128 and 224")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--video-codec", default=None)
    return p


def _load_results(paths):
    from .harness import RolloutResult

    results = []
    for p in map(Path, paths):
        files = [p] if p.is_file() else sorted(p.glob("rollouts_*.jsonl"))
        if p.is_dir() and (p / "sim_episodes.jsonl").exists():
            task = json.loads((p / "true_events.json").read_text())["task"]
            for line in (p / "sim_episodes.jsonl").read_text().splitlines():
                rec = json.loads(line)
                sc = rec["score"]
                results.append(
                    RolloutResult(task, "demo", rec["episode_index"], rec["seed"], rec["length"], sc["success"],
                                  sc["metric"], sc["details"], rec["env_events"], [], 0.0, None)
                )
            continue
        if not files:
            raise FileNotFoundError(f"no rollouts_*.jsonl or sim_episodes.jsonl under {p}")
        for f in files:
            for n, line in enumerate(f.read_text().splitlines(), 1):
                try:
                    results.append(RolloutResult(**json.loads(line)))
                except (TypeError, json.JSONDecodeError) as err:
                    raise ValueError(f"{f}:{n}: not a rollout record: {err}") from None
    return results


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.cmd == "record":
            from .record import record

            info = record(args.task, args.episodes, args.out, seed=args.seed, camera_size=args.camera_size,
                          layout=args.columns, version=args.version, video_codec=args.video_codec,
                          use_videos=not args.images)
            print(json.dumps(info, sort_keys=True))
        elif args.cmd == "check":
            from .record import check

            bad = 0
            for t in args.task or TASK_NAMES:
                r = check(t, args.episodes, seed=args.seed)
                bad += r["successes"] < 0.95 * r["episodes"]
                print(json.dumps(r, sort_keys=True))
            return 1 if bad else 0
        elif args.cmd == "eval":
            from .harness import run_rollouts, table

            rs = run_rollouts(args.task, args.server, args.episodes, seed=args.seed, mode=args.mode, out=args.out,
                              replan=args.replan, max_steps=args.max_steps, num_frames=args.num_frames,
                              image_size=args.image_size, camera_size=args.camera_size,
                              oracle_info=args.oracle_info, save_videos=not args.no_videos,
                              render=not args.blind)
            print(table(rs))
        elif args.cmd == "score":
            from .harness import table

            rs = _load_results(args.paths)
            if args.json:
                print(json.dumps([r.__dict__ for r in rs], sort_keys=True))
            else:
                print(table(rs))
        elif args.cmd in ("serve-oracle", "serve-env"):
            if args.cmd == "serve-oracle":
                from .oracle import serve_oracle

                srv = serve_oracle(args.host, args.port, forget=args.forget, seed=args.seed)
            else:
                from .envserver import serve_env

                srv = serve_env(args.host, args.port)
            print(f"listening on ws://{args.host}:{args.port}", flush=True)
            try:
                srv.serve_forever()
            except KeyboardInterrupt:
                pass
        elif args.cmd == "bench":
            import tempfile

            from .record import record

            for size in args.camera_size or [128, 224]:
                for t in args.task or TASK_NAMES:
                    with tempfile.TemporaryDirectory() as tmp:
                        info = record(t, args.episodes, str(Path(tmp) / "ds"), seed=args.seed, camera_size=size,
                                      video_codec=args.video_codec, log=lambda *_: None)
                    dt = info["seconds"]
                    print(json.dumps({"task": t, "camera_size": size, "episodes": args.episodes,
                                      "frames": info["frames"], "seconds": round(dt, 2),
                                      "episodes_per_min": round(60 * args.episodes / dt, 2),
                                      "frames_per_s": round(info["frames"] / dt, 2)}), flush=True)
    except KeyboardInterrupt:
        return 130
    except Exception as err:  # bad input, a failed server, the writer's errors: report, exit 2
        print(f"error: {type(err).__name__}: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
