# Safety limits of the unimem xArm6 driver (src/robots/xarm/safety.rs). Units: mm, rad, s.
# Every command the driver sends passes through these; a clamp is reported, never silent.
robot: xarm6

# TCP box in the robot base frame (mm). Tighter than the controller's +-750 / -400..1000.
workspace:
  x: [150.0, 700.0]
  y: [-450.0, 450.0]
  z: [50.0, 650.0]

# xArm6 standard joint table (x_config.py JOINT_LIMITS[6]; xarm_ros2 xacro), rad.
joint_limits:
  - [-6.283185, 6.283185]
  - [-2.059488, 2.094395]
  - [-3.926990, 0.191986]
  - [-6.283185, 6.283185]
  - [-1.692969, 3.141593]
  - [-6.283185, 6.283185]

# Speed caps (controller maxima: 1000 mm/s, pi rad/s).
max_tcp_speed: 250.0       # mm/s
max_tcp_rot_speed: 1.5     # rad/s
max_joint_speed: 1.5       # rad/s
max_tcp_acc: 2000.0        # mm/s^2
max_joint_acc: 10.0        # rad/s^2

# Per-command clamps for streamed set points. The effective cap per command is also
# bounded by speed / servo_rate_hz (250 mm/s at 40 Hz = 6.25 mm).
step:
  max_tcp_step_mm: 10.0
  max_tcp_step_rad: 0.05
  max_joint_step_rad: 0.05
servo_rate_hz: 40.0

# Stalled policy: hold after hold_after_ms without a fresh command, stop (set_state 4) after
# stop_after_ms. UniMem streams at 40 Hz (25 ms), so one missed command holds and a second stops,
# within one 50 ms control period.
watchdog:
  hold_after_ms: 30
  stop_after_ms: 45
  poll_ms: 2

# xArm Gripper, pulses (850 open).
gripper:
  min_pulses: -10
  max_pulses: 850
  max_speed_rpm: 5000

# Home pose of UniMem's xArm client (x 465.4, z 388.7, roll -178.1 deg, yaw -179.9 deg).
home_pose: [465.4, 0.0, 388.7, -3.108456, 0.0, -3.139847]
home_speed: 100.0
