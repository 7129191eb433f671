"""Peer for sim/emulators/tests/peer_igtl.rs: pyigtl 0.3.4 as 3D Slicer's stand-in.

Connects an OpenIGTLinkClient to our OpenIGTLink endpoint (foramen_drivers::igtl, port in
argv[1]), checks the TRANSFORM, POINT and IMAGE messages it receives against values written
here independently of the Rust code (and a header-version-2 STRING with metadata), then sends
a TRANSFORM (header version 2, with metadata) and a STRING back, which the Rust test checks. Before connecting it prints the golden TRANSFORM (notes/drivers.md 4.1) as pyigtl
packs it, "GOLDEN <hex>", for the Rust test to compare byte for byte with its encoder.
Exit 0 when every check passed; otherwise "FAIL: ..." on stderr and exit 1.
"""
import sys
import time

import numpy as np
import pyigtl


def fail(what):
    print(f"FAIL: {what}", file=sys.stderr, flush=True)
    sys.exit(1)


def check(cond, what):
    if not cond:
        fail(what)


port = int(sys.argv[1])

golden = pyigtl.TransformMessage(
    matrix=[[1, 0, 0, 10], [0, 1, 0, -20.5], [0, 0, 1, 300.25], [0, 0, 0, 1]],
    timestamp=1.5,
    device_name="robot_ee_target",
)
print("GOLDEN", golden.pack().hex(), flush=True)

client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)


def wait(name):
    msg = client.wait_for_message(name, timeout=10)
    if msg is None:
        fail(f"no message from device {name!r} within 10 s")
    return msg


# The golden pose, sent by the endpoint from the CT (LPS) pose (-10, 20.5, 300.25).
g = wait("robot_ee_target")
check(g.message_type == "TRANSFORM", f"robot_ee_target is {g.message_type}")
check(abs(g.timestamp - 1.5) < 1e-9, f"robot_ee_target timestamp {g.timestamp}")
check(np.allclose(g.matrix, golden.matrix, atol=0), f"robot_ee_target matrix\n{g.matrix}")

# The needle: 90 degrees about x and (12.5, -30, 250) in LPS; in RAS x and y are negated on
# both sides of the matrix.
n = wait("needle")
check(n.message_type == "TRANSFORM", f"needle is {n.message_type}")
check(abs(n.timestamp - 5.0) < 1e-6, f"needle timestamp {n.timestamp}")
expected = np.array([[1, 0, 0, -12.5], [0, 0, 1, 30], [0, -1, 0, 250], [0, 0, 0, 1]], dtype=float)
check(np.allclose(n.matrix, expected, atol=1e-5), f"needle matrix\n{n.matrix}")

# The plan: two lines, entry then target each, in RAS.
p = wait("plan")
check(p.message_type == "POINT", f"plan is {p.message_type}")
check(p.names == ["Entry_1", "Target_1", "Entry_2", "Target_2"], f"plan names {p.names}")
check(p.groups == ["plan"] * 4, f"plan groups {p.groups}")
lps = np.array([[10, 20, 30], [15, 25, 90], [-10, 20, 30], [-15, 25, 90]], dtype=float)
ras = lps * np.array([-1, -1, 1])
check(np.allclose(np.array(p.positions), ras), f"plan positions {p.positions}")
check(p.rgba_colors == [(0, 200, 0, 255), (220, 0, 0, 255)] * 2, f"plan colours {p.rgba_colors}")
check(np.allclose(p.diameters, 2.0), f"plan diameters {p.diameters}")
check(p.owners == [""] * 4, f"plan owners {p.owners}")

# The X-ray: 64 x 48 float32, pixel (u, v) = u + 100 v, 0.194 mm pixels, detector centre on
# the principal ray at SDD 1020 mm, C-arm frame = CT frame.
x = wait("xray")
check(x.message_type == "IMAGE", f"xray is {x.message_type}")
check(x.image.shape == (1, 48, 64), f"xray shape {x.image.shape}")
check(x.image.dtype == np.dtype(">f4"), f"xray dtype {x.image.dtype}")
u, v = np.meshgrid(np.arange(64), np.arange(48))
check(np.array_equal(x.image[0], (u + 100 * v).astype(np.float32)), "xray pixels")
check(x.world_coordinate_system == "ras", f"xray coordinates {x.world_coordinate_system}")
m = x.ijk_to_world_matrix
check(np.allclose(m[0:3, 0], [-0.194, 0, 0]) and np.allclose(m[0:3, 1], [0, -0.194, 0]), f"xray axes\n{m}")
check(np.allclose(m[0:3, 2], [0, 0, 1]), f"xray normal\n{m}")
# pyigtl turns the centre back into the origin (pixel 0, 0).
check(np.allclose(m[0:3, 3], [31.5 * 0.194, 23.5 * 0.194, 1020], atol=1e-3), f"xray origin\n{m}")

# A header-version-2 STRING with a message id and metadata.
s = wait("procedure")
check(s.message_type == "STRING" and s.string == "registration done", f"procedure {s}")
check(s.header_version == 2 and s.message_id == 7, f"procedure header {s.header_version} id {s.message_id}")
check(s.metadata == {"phase": "registration", "view": "AP"}, f"procedure metadata {s.metadata}")

print("RECEIVED needle plan xray robot_ee_target procedure", flush=True)

# Back to the endpoint: a moved target (RAS: 90 degrees about z, (5, 6, 7)) and a command.
moved = pyigtl.TransformMessage(
    matrix=[[0, -1, 0, 5], [1, 0, 0, 6], [0, 0, 1, 7], [0, 0, 0, 1]],
    timestamp=2.25,
    device_name="slicer_target",
)
moved.header_version = 2
moved.message_id = 42
moved.metadata = {"frame": "RAS", "source": "pyigtl"}
client.send_message(moved, wait=True)
client.send_message(pyigtl.StringMessage("PAUSE at L4", device_name="cmd"), wait=True)
print("SENT slicer_target cmd", flush=True)
time.sleep(0.3)
client.stop()
