#!/usr/bin/env python3
"""The Python SDK side of `unimem xarm bench`: same measurements as robots::xarm::bench.

Usage: sdk_bench.py HOST N SECONDS [rt]. With "rt" the script runs on SCHED_FIFO 80 (root). Prints one JSON line with rtt / servo_jitter /
servo_period_error percentiles in microseconds. Scheduling matches the Rust side: sleep to
~200 us before each deadline, then spin.
"""
import json
import sys
import time

from xarm.wrapper import XArmAPI


def pct(v):
    if not v:
        return {"n": 0, "p50_us": None, "p99_us": None, "max_us": None}
    v = sorted(v)
    at = lambda q: v[round((len(v) - 1) * q)]
    return {"n": len(v), "p50_us": at(0.5), "p99_us": at(0.99), "max_us": v[-1]}


host, n, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
if len(sys.argv) > 4 and sys.argv[4] == "rt":
    import os

    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
arm = XArmAPI(host, is_radian=True, report_type="real")
time.sleep(0.5)
rtt = []
for _ in range(n):
    t = time.perf_counter()
    code, _ = arm.get_position()
    rtt.append((time.perf_counter() - t) * 1e6)
    if code != 0:
        sys.exit(f"get_position returned {code}")
arm.clean_error()
arm.motion_enable(True)
arm.set_mode(1)
arm.set_state(0)
time.sleep(0.1)
code, start = arm.get_position()
hz = 40.0
period = 1.0 / hz
count = round(seconds * hz)
jitter, intervals = [], []
t0 = time.perf_counter() + period
last = None
for k in range(count):
    due = t0 + k * period
    while True:
        left = due - time.perf_counter()
        if left <= 0:
            break
        if left > 300e-6:
            time.sleep(left - 200e-6)
    sent = time.perf_counter()
    p = list(start)
    p[0] += 20.0 * k / max(count, 1)
    code = arm.set_servo_cartesian(p, speed=100, mvacc=1000)
    if code != 0:
        sys.exit(f"set_servo_cartesian returned {code}")
    jitter.append(max(0.0, sent - due) * 1e6)
    if last is not None:
        intervals.append(abs((sent - last) - period) * 1e6)
    last = sent
arm.disconnect()
print(json.dumps({"rtt": pct(rtt), "servo_jitter": pct(jitter), "servo_period_error": pct(intervals)}))
