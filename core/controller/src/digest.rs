//! The hash behind [`crate::Controller::state_digest`]: a postcard flavor that digests the
//! serialised bytes instead of storing them.
//!
//! The bytes are taken eight at a time as little-endian 64-bit words `w` (the last one padded
//! with zero bytes), and each word updates the state by one FNV-1a step on words followed by an
//! xor-shift: `h ← (h ⊕ w)·P; h ← h ⊕ (h ≫ 32)`, with the 64-bit FNV offset basis as the initial
//! `h` and the FNV prime `P`; the byte count is mixed in last, the same way. Both steps are
//! bijections of `h`, so two byte strings of the same length that differ in a single word never
//! collide; the shift carries high bits into low ones, so that differences in several words do
//! not cancel in the top bits as they would with multiplication alone. One multiply per eight
//! bytes instead of one per byte (FNV-1a proper) is what makes the digest cheap enough to take
//! after every sixteenth input of a replay.

use postcard::ser_flavors::Flavor;

/// 64-bit FNV offset basis.
const BASIS: u64 = 0xcbf2_9ce4_8422_2325;
/// 64-bit FNV prime.
const PRIME: u64 = 0x0000_0100_0000_01b3;

/// The state-digest hash (see the module docs).
pub(crate) struct WordHash {
    h: u64,
    /// Pending bytes, little-endian, `pending` of them.
    word: u64,
    pending: u32,
    len: u64,
}

impl WordHash {
    pub(crate) const fn new() -> Self {
        Self {
            h: BASIS,
            word: 0,
            pending: 0,
            len: 0,
        }
    }

    #[inline(always)]
    fn mix(&mut self, w: u64) {
        let h = (self.h ^ w).wrapping_mul(PRIME);
        self.h = h ^ (h >> 32);
    }
}

impl Flavor for WordHash {
    type Output = u64;

    #[inline]
    fn try_push(&mut self, data: u8) -> postcard::Result<()> {
        self.word |= u64::from(data) << (8 * self.pending);
        self.pending += 1;
        self.len += 1;
        if self.pending == 8 {
            let w = self.word;
            self.mix(w);
            self.word = 0;
            self.pending = 0;
        }
        Ok(())
    }

    #[inline]
    fn try_extend(&mut self, data: &[u8]) -> postcard::Result<()> {
        // Floats arrive as eight bytes: one word, spliced into the pending bytes.
        if let Ok(bytes) = <[u8; 8]>::try_from(data) {
            let w = u64::from_le_bytes(bytes);
            self.len += 8;
            if self.pending == 0 {
                self.mix(w);
            } else {
                let shift = 8 * self.pending;
                let full = self.word | (w << shift);
                self.mix(full);
                self.word = w >> (64 - shift);
            }
            return Ok(());
        }
        for &b in data {
            self.try_push(b)?;
        }
        Ok(())
    }

    fn finalize(mut self) -> postcard::Result<u64> {
        if self.pending > 0 {
            let w = self.word;
            self.mix(w);
        }
        let len = self.len;
        self.mix(len);
        Ok(self.h)
    }
}

#[cfg(test)]
mod tests {
    use super::{BASIS, Flavor, PRIME, WordHash};

    /// The definition, written out over a byte slice.
    fn reference(bytes: &[u8]) -> u64 {
        let step = |h: u64, w: u64| {
            let h = (h ^ w).wrapping_mul(PRIME);
            h ^ (h >> 32)
        };
        let mut h = BASIS;
        for chunk in bytes.chunks(8) {
            let mut w = [0u8; 8];
            w[..chunk.len()].copy_from_slice(chunk);
            h = step(h, u64::from_le_bytes(w));
        }
        step(h, bytes.len() as u64)
    }

    fn bytes(n: usize) -> impl Iterator<Item = u8> {
        (0..n).map(|i| (i as u8).wrapping_mul(37).wrapping_add(11))
    }

    #[test]
    fn any_split_into_pushes_and_extends_gives_the_definition() {
        for n in 0..40 {
            let data: [u8; 40] = core::array::from_fn(|i| bytes(40).nth(i).unwrap_or(0));
            let data = &data[..n];
            let want = reference(data);
            // Byte by byte.
            let mut h = WordHash::new();
            for &b in data {
                h.try_push(b).unwrap();
            }
            assert_eq!(h.finalize().unwrap(), want, "{n} bytes pushed");
            // `k` single bytes, then eight-byte pieces, then the rest.
            for k in 0..8.min(n + 1) {
                let mut h = WordHash::new();
                for &b in &data[..k] {
                    h.try_push(b).unwrap();
                }
                let mut rest = &data[k..];
                while rest.len() >= 8 {
                    h.try_extend(&rest[..8]).unwrap();
                    rest = &rest[8..];
                }
                h.try_extend(rest).unwrap();
                assert_eq!(h.finalize().unwrap(), want, "{n} bytes, {k} first");
            }
        }
    }

    #[test]
    fn lengths_and_single_words_are_told_apart() {
        // Trailing zero bytes change the digest (the length is mixed in).
        assert_ne!(reference(&[1, 2, 3]), reference(&[1, 2, 3, 0]));
        assert_ne!(reference(&[]), reference(&[0]));
        // Flipping any one bit of a 24-byte string changes it.
        let base: [u8; 24] = core::array::from_fn(|i| i as u8);
        let d = reference(&base);
        for i in 0..24 {
            for bit in 0..8 {
                let mut x = base;
                x[i] ^= 1 << bit;
                assert_ne!(reference(&x), d, "byte {i} bit {bit}");
            }
        }
        // Sign flips of two floats in different words do not cancel.
        let mut x = base;
        x[7] ^= 0x80;
        x[15] ^= 0x80;
        assert_ne!(reference(&x), d);
    }
}
