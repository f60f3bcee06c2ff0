# data-samples robosuite-Panda layout (LeRobot v3.0, 10 fps), lerobot's robosuite naming as in
# fixtures/lerobot/v30_panda: observation.state [8] = eef_pos xyz (m), eef axis-angle (3),
# gripper qpos (2); action [7] = [dx, dy, dz, drx, dry, drz, gripper ±1];
# cameras observation.images.agentview / eye_in_hand (which tell it apart from libero_lerobot).
labeler: panda_samples
description: data-samples robosuite Panda (v3.0), observation.state [8] + action [7], agentview camera
fps: 10
match:
  all: [observation.state, action, observation.images.agentview]
  none: [observation.gripper_position]
signals:
  x: {column: observation.state, index: 0, unit: mm, convert: m_to_mm}
  y: {column: observation.state, index: 1, unit: mm, convert: m_to_mm}
  z: {column: observation.state, index: 2, unit: mm, convert: m_to_mm}
  roll: {column: observation.state, rotation: {kind: axis_angle, start: 3, component: roll}, unit: deg}
  pitch: {column: observation.state, rotation: {kind: axis_angle, start: 3, component: pitch}, unit: deg}
  yaw: {column: observation.state, rotation: {kind: axis_angle, start: 3, component: yaw}, unit: deg}
  dx: {column: action, index: 0, unit: cmd}
  dy: {column: action, index: 1, unit: cmd}
  dz: {column: action, index: 2, unit: cmd}
  drx: {column: action, index: 3, unit: cmd}
  dry: {column: action, index: 4, unit: cmd}
  drz: {column: action, index: 5, unit: cmd}
  grip_cmd: {column: action, index: 6, unit: cmd}
