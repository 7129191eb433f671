//! CRC-64/ECMA-182, the checksum in every OpenIGTLink header: polynomial `0x42F0E1EBA9EA3693`,
//! initial value 0, not reflected, no final xor (check value of `"123456789"`:
//! `0x6C40DF5F0B497347`). The same parameters as the `crc` crate's `CRC_64_ECMA_182`, the
//! OpenIGTLink C library's `igtl_crc64` and `pyigtl` (crcmod `0x142F0E1EBA9EA3693`); a table of
//! 256 entries built at compile time, so the codec needs no dependency for it.

const POLY: u64 = 0x42F0_E1EB_A9EA_3693;

const TABLE: [u64; 256] = build_table();

const fn build_table() -> [u64; 256] {
    let mut table = [0u64; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u64) << 56;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & (1 << 63) != 0 {
                (crc << 1) ^ POLY
            } else {
                crc << 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

/// The CRC-64/ECMA-182 of `bytes`.
#[must_use]
pub fn crc64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0u64, |crc, &b| {
        // The index is the top byte of the register xor the input byte: always < 256.
        let index = ((crc >> 56) as u8 ^ b) as usize;
        TABLE[index] ^ (crc << 8)
    })
}

#[cfg(test)]
mod tests {
    use super::crc64;

    #[test]
    fn matches_the_catalogue_check_value() {
        assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
        assert_eq!(crc64(b""), 0);
    }
}
