# data-samples robosuite-Panda layout (LeRobot v3.0, 10 fps), lerobot's robosuite naming as in
# fixtures/lerobot/v30_panda: observation.state [8] = eef_pos xyz (m), eef axis-angle (3),
# gripper qpos (2); action [7] = [dx, dy, dz, drx, dry, drz, gripper ±1];
# cameras observation.images.agentview / eye_in_hand (which tell it apart from libero_lerobot).
# The state and action layout is libero_lerobot's: fps and signals come from there.
labeler: panda_samples
extends: libero_lerobot
description: data-samples robosuite Panda (v3.0), observation.state [8] + action [7], agentview camera
match:
  all: [observation.state, action, observation.images.agentview]
  none: [observation.gripper_position]
