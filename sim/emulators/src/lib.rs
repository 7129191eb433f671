//! Loopback emulators of the operating room's real devices, one per device, each speaking the
//! device's real protocol on `127.0.0.1` so that the `foramen-drivers` protocol drivers, and
//! independent real clients (the Python `ur-rtde`, `ndicapi`, `pynetdicom` and `pyigtl`
//! packages, installed by `scripts/setup-peers.sh`), can be tested against them.
//!
//! Every emulator is driven by the simulated OR's physics (`foramen-sim`): a device state is
//! integrated once, in one shared model, however many connections read it (the UR emulator's
//! joints move once per cycle even though `ur-rtde` opens two RTDE sockets). Each has fault
//! switches (drop the connection, delay, corrupt a checksum, protective stop).
//!
//! Ports are configurable everywhere (tests bind `127.0.0.1:0`), except for the peers that
//! hard-code theirs (`ur-rtde`: 30004, 29999, 30003); tests that use those run serially.
#![forbid(unsafe_code)]

pub mod carm;
pub mod ndi;
pub mod slicer;
pub mod ur;
pub mod wire;
