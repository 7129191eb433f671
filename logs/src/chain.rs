//! The SHA-256 hash chain over the recorded input records (tamper evidence).
//!
//! `h₀ = SHA-256("foramen-chain/1")`, and for every input record in file order
//! `hᵢ = SHA-256(hᵢ₋₁ ‖ channel_id u16 ‖ sequence u32 ‖ log_time u64 ‖ len u64 ‖ payload)`
//! (integers little-endian). A checkpoint `(count, head)` is written to `/chain/checkpoint`
//! every [`CHECKPOINT_EVERY`] input records and the final head into the `foramen.chain`
//! metadata record at the end of the file. MCAP's CRC-32s catch accidental corruption; the
//! chain makes a deliberate edit of any input detectable unless every later checkpoint and the
//! head are rewritten too, and the head can be countersigned outside the file.

use sha2::{Digest, Sha256};

/// Input records between checkpoints.
pub const CHECKPOINT_EVERY: u64 = 4096;

/// A running hash chain.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HashChain {
    head: [u8; 32],
    count: u64,
}

impl Default for HashChain {
    fn default() -> Self {
        Self::new()
    }
}

impl HashChain {
    /// The chain's initial state.
    #[must_use]
    pub fn new() -> Self {
        Self {
            head: Sha256::digest(b"foramen-chain/1").into(),
            count: 0,
        }
    }

    /// Adds one input record.
    pub fn push(&mut self, channel_id: u16, sequence: u32, log_time: u64, payload: &[u8]) {
        let mut h = Sha256::new();
        h.update(self.head);
        h.update(channel_id.to_le_bytes());
        h.update(sequence.to_le_bytes());
        h.update(log_time.to_le_bytes());
        h.update((payload.len() as u64).to_le_bytes());
        h.update(payload);
        self.head = h.finalize().into();
        self.count += 1;
    }

    /// The current head.
    #[must_use]
    pub fn head(&self) -> [u8; 32] {
        self.head
    }

    /// Records covered.
    #[must_use]
    pub fn count(&self) -> u64 {
        self.count
    }

    /// True when a checkpoint is due after the latest record.
    #[must_use]
    pub fn checkpoint_due(&self) -> bool {
        self.count > 0 && self.count.is_multiple_of(CHECKPOINT_EVERY)
    }
}
