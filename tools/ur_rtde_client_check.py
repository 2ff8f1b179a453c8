"""Drives `dlo-servo sim-robot` with SDU's ur_rtde (PyPI `ur-rtde`), unmodified.

Used by `tests/ur_rtde_python.rs`: connects the receive interface with its default recipe at
500 Hz, the dashboard client, and the control interface (script upload, servoJ at 500 Hz,
servoStop, moveJ, stopScript); prints one JSON line of what it saw. Exits non-zero on a failure.
"""

import json
import sys
import time

import dashboard_client
import rtde_control
import rtde_receive

host = sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1"
out = {}

dash = dashboard_client.DashboardClient(host)
dash.connect()
out["robotmode"] = dash.robotmode()
out["polyscope"] = dash.polyscopeVersion()

recv = rtde_receive.RTDEReceiveInterface(host, 500.0)
t0 = recv.getTimestamp()
stamps = set()
start = time.time()
while time.time() - start < 1.0:
    stamps.add(recv.getTimestamp())
    time.sleep(0.0005)
wall = time.time() - start
out["distinct_timestamps_per_s"] = len(stamps)
# What the stream itself did, whatever share of its packets this polling loop saw on a loaded
# machine: how far the controller's clock advanced in the wall time sampled, the smallest step
# between two stamps seen (one period when packets come every period), and stamps off the
# 2 ms grid.
ordered = sorted(stamps)
out["timestamp_span_per_wall_s"] = (ordered[-1] - ordered[0]) / wall if len(ordered) > 1 else 0.0
steps = [b - a for a, b in zip(ordered, ordered[1:])]
out["smallest_timestamp_step_s"] = min(steps) if steps else 0.0
out["timestamps_off_grid"] = sum(1 for t in ordered if abs(t / 0.002 - round(t / 0.002)) > 1e-3)
out["q_start"] = recv.getActualQ()
out["safety_mode"] = recv.getSafetyMode()
out["robot_mode"] = recv.getRobotMode()

ctrl = rtde_control.RTDEControlInterface(host)
out["program_running"] = ctrl.isProgramRunning()
q = recv.getActualQ()
target = list(q)
applied = 0
for i in range(1000):
    t_start = ctrl.initPeriod()
    target[0] = q[0] + 0.2 * (i + 1) / 1000.0
    if ctrl.servoJ(target, 0.5, 0.5, 0.002, 0.1, 300):
        applied += 1
    ctrl.waitPeriod(t_start)
ctrl.servoStop()
time.sleep(0.3)
out["servoj_applied"] = applied
out["q0_after_servoj"] = recv.getActualQ()[0]
out["q0_target"] = target[0]
home = list(q)
out["movej"] = ctrl.moveJ(home, 1.0, 1.0)
out["q0_after_movej"] = recv.getActualQ()[0]
ctrl.stopScript()
time.sleep(0.1)
out["program_running_after_stop"] = ctrl.isProgramRunning()
ctrl.disconnect()
recv.disconnect()
dash.disconnect()
print(json.dumps(out))
