//! What the real-peer tests share: the repository root (the peer scripts are in its
//! `tests/peers/`) and the peers' Python interpreter.

use std::path::PathBuf;

/// The repository root.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The peers' interpreter: `$FORAMEN_PEERS_PYTHON`, else the `.venv-peers/bin/python` that
/// `scripts/setup-peers.sh` installs. A missing one fails the test (it is never skipped).
pub fn python() -> PathBuf {
    let p = std::env::var_os("FORAMEN_PEERS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join(".venv-peers/bin/python"));
    assert!(
        p.exists(),
        "the real-peer Python venv is missing ({}): run scripts/setup-peers.sh",
        p.display()
    );
    p
}
