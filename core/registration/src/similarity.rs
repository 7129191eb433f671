//! similarity (in progress)
