# The UniMem authors' LIBERO layout (examples/libero/convert_libero_hdf5_to_lerobot.py, 10 fps):
# state = eef xyz (m), axis-angle (3), gripper qpos (2); actions = [dx, dy, dz, drx, dry, drz,
# grip_cmd] deltas with grip_cmd -1 open / +1 close; image / wrist_image.
labeler: libero_authors
description: UniMem authors' LIBERO (state [8], actions [7], image, wrist_image)
fps: 10
match:
  all: [state, actions]
  none: [gripper_position]
signals:
  x: {column: state, index: 0, unit: mm, convert: m_to_mm}
  y: {column: state, index: 1, unit: mm, convert: m_to_mm}
  z: {column: state, index: 2, unit: mm, convert: m_to_mm}
  roll: {column: state, rotation: {kind: axis_angle, start: 3, component: roll}, unit: deg}
  pitch: {column: state, rotation: {kind: axis_angle, start: 3, component: pitch}, unit: deg}
  yaw: {column: state, rotation: {kind: axis_angle, start: 3, component: yaw}, unit: deg}
  dx: {column: actions, index: 0, unit: cmd}
  dy: {column: actions, index: 1, unit: cmd}
  dz: {column: actions, index: 2, unit: cmd}
  drx: {column: actions, index: 3, unit: cmd}
  dry: {column: actions, index: 4, unit: cmd}
  drz: {column: actions, index: 5, unit: cmd}
  grip_cmd: {column: actions, index: 6, unit: cmd}
