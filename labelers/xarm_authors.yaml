# The UniMem authors' xArm layout (examples/xarm/demo_collection.py, 20 fps):
# state = [x, y, z mm, roll, pitch, yaw rad] with roll and yaw taken mod 360° before the
# conversion (so in [0, 2π)); gripper_position = (ticks - 850) / -860 (larger = more closed);
# actions = next absolute pose + gripper (no labeler reads it); human_event = 1.0 on a tap frame.
# Their labeler converts the angles to degrees, as this map does.
labeler: xarm_authors
description: UniMem authors' xArm (state, gripper_position, actions, human_event)
fps: 20
match:
  all: [state, gripper_position]
signals:
  x: {column: state, index: 0, unit: mm}
  y: {column: state, index: 1, unit: mm}
  z: {column: state, index: 2, unit: mm}
  roll: {column: state, index: 3, unit: deg, convert: rad_to_deg}
  pitch: {column: state, index: 4, unit: deg, convert: rad_to_deg}
  yaw: {column: state, index: 5, unit: deg, convert: rad_to_deg}
  grip: {column: gripper_position, unit: gripper}
  human_event: {column: human_event, unit: flag, optional: true}
