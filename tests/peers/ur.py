"""The Python ur-rtde 1.6.5 package (a real, independent RTDE and Dashboard client) against the
Foramen UR emulator on 127.0.0.1. RTDEReceiveInterface hard-codes the RTDE port 30004; the
Dashboard client uses 29999. Prints one `key value...` line per reading for the Rust test
(sim/emulators/tests/peer_ur.rs) to compare with the emulator's state."""

import sys
import time

import dashboard_client
import rtde_receive


def line(key, *values):
    print(key, *values, flush=True)


r = rtde_receive.RTDEReceiveInterface("127.0.0.1")
t0 = time.time()
while r.getTimestamp() <= 0.0 and time.time() - t0 < 5.0:
    time.sleep(0.01)
time.sleep(0.05)
line("connected", int(r.isConnected()))
line("timestamp", repr(r.getTimestamp()))
line("q", *map(repr, r.getActualQ()))
line("qd", *map(repr, r.getActualQd()))
line("tcp", *map(repr, r.getActualTCPPose()))
line("robot_mode", r.getRobotMode())
line("safety_mode", r.getSafetyMode())
line("runtime_state", r.getRuntimeState())
line("robot_status", r.getRobotStatus())
line("safety_status_bits", r.getSafetyStatusBits())
line("protective_stopped", int(r.isProtectiveStopped()))
line("speed_scaling", repr(r.getSpeedScaling()))
time.sleep(0.05)
line("timestamp_later", repr(r.getTimestamp()))
# `ur.py samples N`: N more (timestamp, qd, q) readings 10 ms apart, while the Rust test drives
# the joints through our driver.
if len(sys.argv) == 3 and sys.argv[1] == "samples":
    for _ in range(int(sys.argv[2])):
        time.sleep(0.01)
        # The receive thread may take a new package between two getters: read until the
        # timestamp is the same before and after, so that all three come from one package.
        while True:
            t = r.getTimestamp()
            qd = r.getActualQd()
            q = r.getActualQ()
            if r.getTimestamp() == t:
                break
        line("sample", repr(t), *map(repr, qd), *map(repr, q))
r.disconnect()

d = dashboard_client.DashboardClient("127.0.0.1")
d.connect()
line("dash_connected", int(d.isConnected()))
line("dash_robotmode", d.robotmode())
line("dash_safetymode", d.safetymode())
line("dash_polyscope", d.polyscopeVersion())
line("dash_running", int(d.running()))
d.disconnect()
sys.exit(0)
