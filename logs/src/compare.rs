//! Byte-for-byte comparison of a value's postcard encoding with given bytes, without building
//! the encoding: the serializer writes into a flavor that checks each byte against the expected
//! payload and stops at the first difference. Replay compares every output this way, and the
//! canonical-encoding check of every decoded payload is one such comparison.

use postcard::ser_flavors::Flavor;
use serde::Serialize;

/// A postcard output that compares instead of storing.
struct Compare<'a> {
    rest: &'a [u8],
}

impl Flavor for Compare<'_> {
    type Output = bool;

    #[inline]
    fn try_push(&mut self, data: u8) -> postcard::Result<()> {
        match self.rest.split_first() {
            Some((&b, rest)) if b == data => {
                self.rest = rest;
                Ok(())
            }
            _ => Err(postcard::Error::SerializeBufferFull),
        }
    }

    #[inline]
    fn try_extend(&mut self, data: &[u8]) -> postcard::Result<()> {
        // The pieces are varints and floats (1 to 10 bytes): a byte loop beats a call to
        // `memcmp`.
        match self.rest.split_at_checked(data.len()) {
            Some((head, rest)) if head.iter().zip(data).all(|(a, b)| a == b) => {
                self.rest = rest;
                Ok(())
            }
            _ => Err(postcard::Error::SerializeBufferFull),
        }
    }

    #[inline]
    fn finalize(self) -> postcard::Result<bool> {
        Ok(self.rest.is_empty())
    }
}

/// True when the postcard encoding of `value` is exactly `bytes`.
pub fn encodes_to<T: Serialize + ?Sized>(value: &T, bytes: &[u8]) -> bool {
    postcard::serialize_with_flavor(value, Compare { rest: bytes }).unwrap_or(false)
}

/// True when `bytes` are the payload of the output record `{ input_index, value }`
/// ([`crate::schema::CommandRecord`] or [`crate::schema::TraceRecord`]), without moving `value`
/// into a record: postcard encodes a struct as the tuple of its fields.
pub fn output_encodes_to<T: Serialize>(input_index: u64, value: &T, bytes: &[u8]) -> bool {
    encodes_to(&(input_index, value), bytes)
}

#[cfg(test)]
mod tests {
    use super::encodes_to;

    #[test]
    fn output_records_encode_as_their_fields() {
        use foramen_controller::output::{Command, StopCause, Trace};

        use crate::schema::{CommandRecord, TraceRecord, encode};
        let command = Command::Stop {
            cause: StopCause::Arrived,
        };
        let trace = Trace::Dropped { count: 3 };
        let c = encode(&CommandRecord {
            input_index: 300,
            command: command.clone(),
        });
        let t = encode(&TraceRecord {
            input_index: 7,
            trace: trace.clone(),
        });
        assert!(super::output_encodes_to(300, &command, &c));
        assert!(super::output_encodes_to(7, &trace, &t));
        assert!(!super::output_encodes_to(301, &command, &c));
    }

    #[test]
    fn agrees_with_encoding_then_comparing() {
        let value = (3u8, 300u64, -2.5f64, Some("abc"), [1u32, 2, 70_000]);
        let bytes = postcard::to_stdvec(&value).expect("encodes");
        assert!(encodes_to(&value, &bytes));
        // Shorter, longer and different payloads are all refused.
        assert!(!encodes_to(&value, &bytes[..bytes.len() - 1]));
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(!encodes_to(&value, &longer));
        for i in 0..bytes.len() {
            let mut other = bytes.clone();
            other[i] ^= 1;
            assert!(!encodes_to(&value, &other), "byte {i}");
        }
        assert!(!encodes_to(&value, &[]));
        assert!(encodes_to(&(), &[]));
    }
}
