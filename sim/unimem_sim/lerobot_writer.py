"""LeRobotWriter: the stable name of unimem's dataset writer for Python callers (a robosuite demo helper
imports it; keep it).

    from unimem_sim.lerobot_writer import LeRobotWriter

    w = LeRobotWriter(root, version, fps, robot_type, features, video_codec="libsvtav1", use_videos=True,
                      overwrite=False)
    w.add_episode(task, columns, images)
    w.finalize()

It is `unimem_writer.UnimemWriter`: episodes go to a raw folder and the crate's one writer
(`unimem import`, src/dataset/create.rs) writes the LeRobot v3.0 / v2.1 dataset. The Python
implementation that used to live here was replaced by it (issue #10: one writer); its last version is
in git history (c8e2bea) for baseline benchmarks (benchmarks/sim_writer_bench.py --legacy-writer).
"""
from .unimem_writer import UnimemWriter as LeRobotWriter
from .unimem_writer import UnimemWriterError as LeRobotWriterError

__all__ = ["LeRobotWriter", "LeRobotWriterError"]
