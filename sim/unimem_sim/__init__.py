"""unimem_sim: the UniMem paper's five simulation tasks on robosuite 1.5.2, scripted demonstrators,
LeRobot recording (lerobot_writer.py, also used by tools/gen_samples.py), scoring and a rollout
harness for openpi-protocol policy servers."""

__version__ = "0.1.0"
