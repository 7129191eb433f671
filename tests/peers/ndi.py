"""Real-peer check of the NDI emulator: PLUS's ndicapi (PyPI `ndicapi` 3.7.6, import name
`ndicapy`) drives the Combined API over TCP the way scikit-surgerynditracker does.

Usage: ndi.py tcp PORT ROM_DEVICE ROM_PATIENT N_FRAMES
       ndi.py serial TTY_PATH ROM_DEVICE ROM_PATIENT N_FRAMES

Run by sim/emulators/tests/peer_ndi.rs against `foramen_emulators::ndi::NdiEmulator`: over TCP
on 127.0.0.1:PORT (`ndiOpenNetwork`, a Vega), or over a serial line (`ndiOpen` of a pty, a
Spectra/Vicra), where it then sends `COMM` for 115200 8N1 as scikit-surgerynditracker does and
ndicapi switches its end of the line after the OKAY. `ndiOpenNetwork` only opens a socket
(ndicapi.cxx, ndiSocketOpen): no `ping` is run, so no ping shim is needed; the Rust test runs
this script with an empty PATH to prove it (scikit-surgerynditracker's own
`subprocess.call(['ping', ...])` is not used here).

Prints one line per fact, for the Rust side to compare with the emulator's model:
  HANDLE <role index> <handle>
  REFUSED <code> <ndicapy's OSError message>    (PINIT of an unknown handle)
  FRAME <handle> <frame> <port status> <t_s> VALID q0 qx qy qz x y z err
  FRAME <handle> <frame> <port status> <t_s> MISSING|DISABLED
  SYSTEM <system status>
  DONE
Exits non-zero with a message on stderr on any failure.
"""

import sys
import time

import ndicapy


def fail(msg):
    print(f"ndi.py: {msg}", file=sys.stderr)
    sys.exit(1)


def command(dev, text, expect=None):
    reply = ndicapy.ndiCommand(dev, text)
    err = ndicapy.ndiGetError(dev)
    if err != ndicapy.NDI_OKAY:
        fail(f"{text!r}: ndicapi error {err:#04x}: {ndicapy.ndiErrorString(err)}")
    if expect is not None and not str(reply).startswith(expect):
        fail(f"{text!r}: reply {reply!r}, expected {expect!r}")
    return reply


def main():
    if len(sys.argv) != 6 or sys.argv[1] not in ("tcp", "serial"):
        fail("usage: ndi.py tcp PORT|serial TTY_PATH ROM_DEVICE ROM_PATIENT N_FRAMES")
    mode, where = sys.argv[1], sys.argv[2]
    roms = sys.argv[3:5]
    n_frames = int(sys.argv[5])

    if mode == "tcp":
        dev = ndicapy.ndiOpenNetwork("127.0.0.1", int(where))
    else:
        dev = ndicapy.ndiOpen(where)
    if not dev:
        fail(f"opening {mode} {where} failed")
    command(dev, "INIT:", "OKAY")
    if mode == "serial":
        comm = f"COMM:{ndicapy.NDI_115200:d}{ndicapy.NDI_8N1:03d}{ndicapy.NDI_NOHANDSHAKE:d}"
        command(dev, comm, "OKAY")
        print(f"COMM {comm}")

    # The device refuses PINIT of a handle never requested (ERROR08): ndicapy raises OSError
    # for an ERRORxx reply, its message must carry our code. (An ERRORxx answering BX is
    # reported by ndicapi 3.7.6 as "Bad CRC on reply", so the check uses an ASCII command.)
    try:
        ndicapy.ndiCommand(dev, "PINIT:42")
        fail("PINIT:42 of an unknown handle was accepted")
    except OSError as e:
        print(f"REFUSED {ndicapy.ndiGetError(dev)} {e}")

    # scikit-surgerynditracker's tool load: PHSR:01 (free), per ROM PHRQ + PVWR from file,
    # then PINIT and PENA of every handle.
    command(dev, "PHSR:01")
    handles = []
    for i, rom in enumerate(roms):
        command(dev, "PHRQ:*********1****")
        h = ndicapy.ndiGetPHRQHandle(dev)
        r = ndicapy.ndiPVWRFromFile(dev, h, rom)
        if r != ndicapy.NDI_OKAY:
            fail(f"ndiPVWRFromFile({h:#04x}, {rom}): {r:#04x} {ndicapy.ndiErrorString(r)}")
        handles.append(h)
        print(f"HANDLE {i} {h}")
    for h in handles:
        command(dev, f"PINIT:{h:02x}", "OKAY")
        command(dev, f"PENA:{h:02x}D", "OKAY")
    command(dev, "TSTART:", "OKAY")

    seen = set()
    deadline = time.monotonic() + 5.0
    while len(seen) < n_frames:
        if time.monotonic() > deadline:
            fail(f"only {len(seen)} distinct BX frames in 5 s")
        command(dev, "BX:0801")
        t = time.monotonic()
        frames = {h: ndicapy.ndiGetBXFrame(dev, bytes([h])) for h in handles}
        frame = max(frames.values())
        if frame in seen:
            time.sleep(0.004)
            continue
        seen.add(frame)
        for h in handles:
            tr = ndicapy.ndiGetBXTransform(dev, bytes([h]))
            ps = ndicapy.ndiGetBXPortStatus(dev, bytes([h]))
            if isinstance(tr, str):
                print(f"FRAME {h} {frames[h]} {ps} {t!r} {tr}")
            else:
                values = " ".join(repr(float(x)) for x in tr)
                print(f"FRAME {h} {frames[h]} {ps} {t!r} VALID {values}")
        print(f"SYSTEM {ndicapy.ndiGetBXSystemStatus(dev)}")
        time.sleep(0.004)

    command(dev, "TSTOP:", "OKAY")
    if mode == "tcp":
        ndicapy.ndiCloseNetwork(dev)
    else:
        ndicapy.ndiClose(dev)
    print("DONE")


if __name__ == "__main__":
    main()
