"""The Python ur-rtde 1.6.5 RTDEControlInterface against the Foramen UR emulator on 127.0.0.1
(it hard-codes RTDE 30004, Dashboard 29999 and the script upload to 30003): it connects, uploads
its rtde_control script, waits for it to run, streams speedJ for 100 cycles of 2 ms, stops, and
prints `key value...` lines for sim/emulators/tests/peer_ur.rs."""

import time

import rtde_control
import rtde_receive


def line(key, *values):
    print(key, *values, flush=True)


c = rtde_control.RTDEControlInterface("127.0.0.1")
line("control_connected", int(c.isConnected()))
line("program_running", int(c.isProgramRunning()))
r = rtde_receive.RTDEReceiveInterface("127.0.0.1")
q0 = r.getActualQ()
for _ in range(100):
    t = c.initPeriod()
    c.speedJ([0.1, 0.0, 0.0, 0.0, 0.0, -0.05], 0.5, 0.002)
    c.waitPeriod(t)
line("moving_qd", *map(repr, r.getActualQd()))
c.speedStop()
time.sleep(0.1)
line("q0", *map(repr, q0))
line("q1", *map(repr, r.getActualQ()))
line("stopped_qd", *map(repr, r.getActualQd()))
c.stopScript()
time.sleep(0.05)
line("runtime_state", r.getRuntimeState())
r.disconnect()
c.disconnect()
