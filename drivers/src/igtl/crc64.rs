//! CRC-64/ECMA-182, the checksum in every OpenIGTLink header: polynomial `0x42F0E1EBA9EA3693`,
//! initial value 0, not reflected, no final xor (check value of `"123456789"`:
//! `0x6C40DF5F0B497347`): the `crc` crate's `CRC_64_ECMA_182`, the same parameters as the
//! OpenIGTLink C library's `igtl_crc64` and pyigtl's (crcmod `0x142F0E1EBA9EA3693`).

const CRC64: crc::Crc<u64> = crc::Crc::<u64>::new(&crc::CRC_64_ECMA_182);

/// The CRC-64/ECMA-182 of `bytes`.
#[must_use]
pub fn crc64(bytes: &[u8]) -> u64 {
    CRC64.checksum(bytes)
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
