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
        // The fixed-size prefix in one piece: two updates instead of six.
        let mut prefix = [0u8; 54];
        prefix[..32].copy_from_slice(&self.head);
        prefix[32..34].copy_from_slice(&channel_id.to_le_bytes());
        prefix[34..38].copy_from_slice(&sequence.to_le_bytes());
        prefix[38..46].copy_from_slice(&log_time.to_le_bytes());
        prefix[46..54].copy_from_slice(&(payload.len() as u64).to_le_bytes());
        let mut h = Sha256::new();
        h.update(prefix);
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

#[cfg(test)]
mod tests {
    use super::HashChain;
    use sha2::{Digest, Sha256};

    /// The documented formula, written out.
    fn reference(prev: [u8; 32], channel_id: u16, sequence: u32, log_time: u64, payload: &[u8]) -> [u8; 32] {
        let mut m = prev.to_vec();
        m.extend_from_slice(&channel_id.to_le_bytes());
        m.extend_from_slice(&sequence.to_le_bytes());
        m.extend_from_slice(&log_time.to_le_bytes());
        m.extend_from_slice(&(payload.len() as u64).to_le_bytes());
        m.extend_from_slice(payload);
        Sha256::digest(&m).into()
    }

    #[test]
    fn push_follows_the_documented_formula() {
        let mut chain = HashChain::new();
        assert_eq!(chain.head(), <[u8; 32]>::from(Sha256::digest(b"foramen-chain/1")));
        // Payload lengths around the 64-byte block boundaries of the 54-byte prefix.
        for (k, len) in [0usize, 1, 9, 10, 11, 73, 74, 75, 200].into_iter().enumerate() {
            let payload: Vec<u8> = (0..len).map(|i| (i * 7 + k) as u8).collect();
            let want = reference(chain.head(), 2, k as u32, 1_000_000 * k as u64, &payload);
            chain.push(2, k as u32, 1_000_000 * k as u64, &payload);
            assert_eq!(chain.head(), want, "payload of {len} bytes");
            assert_eq!(chain.count(), k as u64 + 1);
        }
    }
}
