"""unimem_sim: the UniMem paper's five simulation tasks on robosuite 1.5.2, scripted demonstrators,
LeRobot recording through `unimem import` (unimem_writer.py; lerobot_writer.LeRobotWriter is the same
class under its stable name), scoring and a rollout
harness for openpi-protocol policy servers."""

__version__ = "0.1.0"
