#!/usr/bin/env python3
"""Drives `unimem xarm-sim` with the unmodified official SDK (xarm-python-sdk 1.18.4).

Usage: sdk_drive_sim.py HOST [REPORT_TYPE]   (REPORT_TYPE: rich (SDK default) | normal | real)
Every SDK call must return 0 (or the documented tuple with code 0); the script prints one line
per step and exits 1 on the first failure. The sequence follows the golden wire log:
connect, version, clean, enable, mode switches, move line (+inf form), joint moves, servo-joint,
a 40 Hz servo-Cartesian stream, joint/Cartesian velocity, the gripper, tool IO, e-stop.
"""
import math
import socket
import sys
import time

from xarm.wrapper import XArmAPI

HOST = sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1"
REPORT_TYPE = sys.argv[2] if len(sys.argv) > 2 else "rich"
steps = 0


def fail(msg):
    print(f"FAIL {msg}", flush=True)
    sys.exit(1)


def check(name, ret):
    """ret is an int code or a (code, value) tuple."""
    global steps
    code = ret[0] if isinstance(ret, (tuple, list)) else ret
    print(f"step {name} -> {ret}", flush=True)
    if code != 0:
        fail(f"{name} returned code {code}")
    steps += 1
    return ret[1] if isinstance(ret, (tuple, list)) and len(ret) > 1 else None


def close(a, b, tol, what):
    if any(abs(x - y) > tol for x, y in zip(a, b)):
        fail(f"{what}: {a} not within {tol} of {b}")


def wait_state_ready(arm, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        code, state = arm.get_state()
        if code == 0 and state in (1, 2):
            return
        time.sleep(0.02)
    fail(f"state never became ready: {arm.get_state()}")


arm = XArmAPI(HOST, is_radian=True, report_type=REPORT_TYPE)
if not arm.connected:
    fail("connect")
print(f"step connect -> version {arm.version} axis {arm.axis}", flush=True)
if arm.axis != 6 or "2.5.0" not in arm.version:
    fail(f"unexpected version/axis {arm.version} {arm.axis}")
# Let the report thread switch to protocol 3 and deliver a first rich frame.
time.sleep(0.5)

check("clean_warn", arm.clean_warn())
check("clean_error", arm.clean_error())
check("motion_enable", arm.motion_enable(True))
check("set_collision_sensitivity", arm.set_collision_sensitivity(1))
check("set_mode(0)", arm.set_mode(0))
check("set_state(0)", arm.set_state(0))
wait_state_ready(arm)

pos = check("get_position", arm.get_position())
close(pos, [207.0, 0.0, 112.0], 0.5, "home position")
ang = check("get_servo_angle", arm.get_servo_angle())
close(ang[:6], [0.0] * 6, 1e-4, "zero joints")

t = time.monotonic()
check("set_position wait", arm.set_position(x=300, y=0, z=300, roll=math.pi, pitch=0, yaw=0, speed=200, wait=True))
took = time.monotonic() - t
pos = check("get_position", arm.get_position())
close(pos[:3], [300.0, 0.0, 300.0], 0.5, "after move_line")
if took < 0.5:
    fail(f"a 210 mm line at 200 mm/s took only {took:.3f} s")

check("set_position z only (+inf)", arm.set_position(z=250, speed=100, wait=True))
pos = check("get_position", arm.get_position())
close(pos[:3], [300.0, 0.0, 250.0], 0.5, "after z-only move")

check("set_servo_angle wait", arm.set_servo_angle(angle=[0, -0.3, -0.5, 0, 0.8, 0], speed=0.8, wait=True))
ang = check("get_servo_angle", arm.get_servo_angle())
close(ang[:6], [0, -0.3, -0.5, 0, 0.8, 0], 1e-3, "after joint move")
states = check("get_joint_states", arm.get_joint_states())
fk = check("get_forward_kinematics", arm.get_forward_kinematics([0, -0.3, -0.5, 0, 0.8, 0]))
close(fk[:3], [342.72, 0.0, 274.58], 0.1, "fk")

check("set_mode(1)", arm.set_mode(1))
check("set_state(0)", arm.set_state(0))
wait_state_ready(arm)
check("set_servo_angle_j", arm.set_servo_angle_j([0.05, -0.3, -0.5, 0, 0.8, 0]))
time.sleep(0.1)
pose = check("get_position", arm.get_position())
start_x = pose[0]
for i in range(40):
    target = list(pose)
    target[0] = start_x + 0.5 * (i + 1)
    check(f"set_servo_cartesian[{i}]", arm.set_servo_cartesian(target, speed=100, mvacc=1000))
    time.sleep(0.025)
time.sleep(0.2)
pos = check("get_position", arm.get_position())
close([pos[0]], [start_x + 20.0], 0.5, "after 40 Hz servo stream")

check("set_mode(4)", arm.set_mode(4))
check("set_state(0)", arm.set_state(0))
wait_state_ready(arm)
j0 = check("get_servo_angle", arm.get_servo_angle())[0]
check("vc_set_joint_velocity", arm.vc_set_joint_velocity([0.2, 0, 0, 0, 0, 0], duration=0.5))
time.sleep(0.8)
j1 = check("get_servo_angle", arm.get_servo_angle())[0]
close([j1 - j0], [0.1], 0.02, "joint velocity for 0.5 s")

check("set_mode(5)", arm.set_mode(5))
check("set_state(0)", arm.set_state(0))
wait_state_ready(arm)
x0 = check("get_position", arm.get_position())[0]
check("vc_set_cartesian_velocity", arm.vc_set_cartesian_velocity([20, 0, 0, 0, 0, 0], duration=0.5))
time.sleep(0.8)
x1 = check("get_position", arm.get_position())[0]
close([x1 - x0], [10.0], 1.0, "cartesian velocity for 0.5 s")

check("set_mode(7)", arm.set_mode(7))
check("set_state(0)", arm.set_state(0))
wait_state_ready(arm)
check("set_position mode 7", arm.set_position(x=320, z=280, speed=100))

check("set_mode(0)", arm.set_mode(0))
check("set_state(0)", arm.set_state(0))
wait_state_ready(arm)
check("set_gripper_enable", arm.set_gripper_enable(True))
check("set_gripper_mode", arm.set_gripper_mode(0))
check("set_gripper_speed", arm.set_gripper_speed(3000))
check("set_gripper_position", arm.set_gripper_position(400, wait=True, timeout=5))
g = check("get_gripper_position", arm.get_gripper_position())
if abs(g - 400) > 2:
    fail(f"gripper at {g}, wanted 400")
check("get_gripper_err_code", arm.get_gripper_err_code())
check("get_tgpio_digital", arm.get_tgpio_digital())
check("get_tgpio_analog(0)", arm.get_tgpio_analog(0))
check("set_tgpio_digital(0,1)", arm.set_tgpio_digital(0, 1))

# The SDK's own 30000 structure parses our 804-byte real-time frames.
from xarm.x3.report import ReportDataStructure

with socket.create_connection((HOST, 30000), timeout=2) as s:
    buf = b""
    while len(buf) < 2 * 804:
        chunk = s.recv(4096)
        if not chunk:
            fail("30000 closed")
        buf += chunk
size = int.from_bytes(buf[:4], "big")
rt = ReportDataStructure.create(30000, is_radian=True)
rt.update(buf[size : 2 * size])
ang = check("get_servo_angle", arm.get_servo_angle())
print(f"step report 30000 -> size {rt.data_size} state {rt.state} q {rt.actual_joint_angle}", flush=True)
if size != 804 or rt.data_size != 804:
    fail(f"30000 frame size {size}")
close(rt.actual_joint_angle[:6], ang[:6], 1e-3, "30000 actual joints")
close(rt.actual_tcp_pose[:3], check("get_position", arm.get_position())[:3], 0.5, "30000 actual pose")
steps += 1

arm.emergency_stop()
code, state = arm.get_state()
print(f"step state after e-stop -> {code}, {state}", flush=True)
if code != 0 or state != 4:
    fail(f"after e-stop: code {code} state {state}")
steps += 1
arm.disconnect()
print(f"OK {steps} steps", flush=True)
