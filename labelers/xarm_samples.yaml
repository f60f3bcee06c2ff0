# data-samples xArm layout (LeRobot v2.1, 20 fps), as written by lerobot's recording API:
# observation.state = EE pose [x, y, z mm, roll, pitch, yaw deg], observation.gripper_position [1],
# action [7], observation.human_event [1] (1.0 on the tap frame). The shared fixture
# fixtures/lerobot/v21_xarm names the flag column `human_event`; both spellings are accepted.
# Roll is mapped into [0°, 360°) as the authors' recorder does ("roll and yaw taken mod 360°"), so a
# spoon-down roll near ±180° stays continuous and the tasks' roll thresholds (145°, 160–200°) apply.
# Yaw is left as recorded: wrapping a yaw near 0° would make it jump 0/360.
labeler: xarm_samples
description: data-samples xArm (v2.1), xyz mm + rpy degrees in observation.state
fps: 20
match:
  all: [observation.state, observation.gripper_position]
signals:
  x: {column: observation.state, index: 0, unit: mm}
  y: {column: observation.state, index: 1, unit: mm}
  z: {column: observation.state, index: 2, unit: mm}
  roll: {column: observation.state, index: 3, unit: deg, wrap: [0, 360]}
  pitch: {column: observation.state, index: 4, unit: deg}
  yaw: {column: observation.state, index: 5, unit: deg}
  grip: {column: observation.gripper_position, unit: gripper}
  human_event: {column: [observation.human_event, human_event], unit: flag, optional: true}
