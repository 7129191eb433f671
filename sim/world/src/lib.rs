//! The simulated operating room.
