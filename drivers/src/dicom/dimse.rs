//! The DIMSE command set (PS3.7 §9.3, Annex E) for C-STORE and C-ECHO, sans-I/O.
//!
//! A command set is always encoded in Implicit VR Little Endian: each element is `group u16,
//! element u16, length u32` (little endian) then the value; every element is in group 0000,
//! starting with `CommandGroupLength` (0000,0000, UL) = the byte count of the elements after
//! it. UIDs are padded to an even length with a NUL, as PS3.5 §9.1 says.
//!
//! [`decode_command`] reads what an SCU sends (bounded: at most [`MAX_COMMAND_LEN`] bytes,
//! each element's length checked against what is left); the `encode_*` functions write the
//! requests (for the emulated C-arm) and the responses (for our SCP).

/// Largest command set accepted (bytes). Real ones are about 150 bytes.
pub const MAX_COMMAND_LEN: usize = 16 * 1024;

/// `CommandField` values (0000,0100).
pub mod field {
    /// C-STORE-RQ.
    pub const C_STORE_RQ: u16 = 0x0001;
    /// C-STORE-RSP.
    pub const C_STORE_RSP: u16 = 0x8001;
    /// C-ECHO-RQ.
    pub const C_ECHO_RQ: u16 = 0x0030;
    /// C-ECHO-RSP.
    pub const C_ECHO_RSP: u16 = 0x8030;
}

/// `CommandDataSetType` (0000,0800) when no dataset follows.
pub const NO_DATASET: u16 = 0x0101;
/// `CommandDataSetType` for "a dataset follows" (any value other than 0x0101; this one is
/// what most toolkits send).
pub const DATASET_PRESENT: u16 = 0x0000;

const TAG_GROUP_LENGTH: u16 = 0x0000;
const TAG_AFFECTED_SOP_CLASS: u16 = 0x0002;
const TAG_COMMAND_FIELD: u16 = 0x0100;
const TAG_MESSAGE_ID: u16 = 0x0110;
const TAG_MESSAGE_ID_RESPONDED: u16 = 0x0120;
const TAG_PRIORITY: u16 = 0x0700;
const TAG_DATASET_TYPE: u16 = 0x0800;
const TAG_STATUS: u16 = 0x0900;
const TAG_ERROR_COMMENT: u16 = 0x0902;
const TAG_AFFECTED_SOP_INSTANCE: u16 = 0x1000;
const TAG_MOVE_ORIGINATOR_AE: u16 = 0x1030;

/// A decoded command set (the fields C-STORE and C-ECHO use).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Command {
    /// `CommandField` (0000,0100).
    pub field: u16,
    /// `MessageID` (0000,0110), in requests.
    pub message_id: Option<u16>,
    /// `MessageIDBeingRespondedTo` (0000,0120), in responses.
    pub responded_to: Option<u16>,
    /// `AffectedSOPClassUID` (0000,0002), NUL/space padding removed.
    pub sop_class_uid: Option<String>,
    /// `AffectedSOPInstanceUID` (0000,1000), padding removed.
    pub sop_instance_uid: Option<String>,
    /// `CommandDataSetType` (0000,0800).
    pub dataset_type: Option<u16>,
    /// `Status` (0000,0900), in responses.
    pub status: Option<u16>,
    /// `ErrorComment` (0000,0902), in responses.
    pub error_comment: Option<String>,
}

impl Command {
    /// Whether a dataset follows this command.
    #[must_use]
    pub fn has_dataset(&self) -> bool {
        self.dataset_type.is_some_and(|t| t != NO_DATASET)
    }
}

/// A command set that does not decode.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CommandError {
    /// The command set is longer than [`MAX_COMMAND_LEN`].
    #[error("DIMSE command set of {len} bytes exceeds the {MAX_COMMAND_LEN}-byte cap")]
    TooLong {
        /// Its length.
        len: usize,
    },
    /// An element header or value runs past the end of the command set.
    #[error("DIMSE command element ({group:04X},{element:04X}) at byte {offset} is truncated")]
    Truncated {
        /// The element's group.
        group: u16,
        /// The element's number.
        element: u16,
        /// Where it starts.
        offset: usize,
    },
    /// An element outside group 0000 (a command set holds only command elements).
    #[error("DIMSE command element ({group:04X},{element:04X}) is not in group 0000")]
    WrongGroup {
        /// The element's group.
        group: u16,
        /// The element's number.
        element: u16,
    },
    /// An element comes after a higher-numbered one (a command set is sorted by tag).
    #[error("DIMSE command element (0000,{element:04X}) is out of order after (0000,{previous:04X})")]
    OutOfOrder {
        /// The element's number.
        element: u16,
        /// The one before it.
        previous: u16,
    },
    /// A US/UL element of the wrong length.
    #[error("DIMSE command element (0000,{element:04X}) has length {len}, expected {expected}")]
    BadLength {
        /// The element's number.
        element: u16,
        /// Its length.
        len: usize,
        /// The length its VR needs.
        expected: usize,
    },
    /// A UID or text element that is not ASCII.
    #[error("DIMSE command element (0000,{element:04X}) is not ASCII text")]
    NotText {
        /// The element's number.
        element: u16,
    },
    /// `CommandGroupLength` disagrees with the bytes that follow it.
    #[error("DIMSE CommandGroupLength says {said} bytes, {actual} follow")]
    GroupLength {
        /// What (0000,0000) says.
        said: u32,
        /// What follows it.
        actual: usize,
    },
    /// No `CommandField` (0000,0100).
    #[error("DIMSE command set has no CommandField (0000,0100)")]
    NoCommandField,
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Decodes a command set (Implicit VR Little Endian, group 0000 only).
///
/// # Errors
/// [`CommandError`] naming the element and the problem.
pub fn decode_command(bytes: &[u8]) -> Result<Command, CommandError> {
    if bytes.len() > MAX_COMMAND_LEN {
        return Err(CommandError::TooLong { len: bytes.len() });
    }
    let mut cmd = Command::default();
    let mut field = None;
    let mut at = 0;
    let mut previous: Option<u16> = None;
    while at < bytes.len() {
        if bytes.len() - at < 8 {
            let group = if bytes.len() - at >= 2 { u16_at(bytes, at) } else { 0 };
            return Err(CommandError::Truncated {
                group,
                element: 0,
                offset: at,
            });
        }
        let group = u16_at(bytes, at);
        let element = u16_at(bytes, at + 2);
        let len = u32_at(bytes, at + 4) as usize;
        let start = at + 8;
        if len > bytes.len() - start {
            return Err(CommandError::Truncated {
                group,
                element,
                offset: at,
            });
        }
        if group != 0 {
            return Err(CommandError::WrongGroup { group, element });
        }
        if let Some(p) = previous
            && element <= p
        {
            return Err(CommandError::OutOfOrder { element, previous: p });
        }
        previous = Some(element);
        let value = &bytes[start..start + len];
        let us = |v: &[u8]| -> Result<u16, CommandError> {
            if v.len() == 2 {
                Ok(u16::from_le_bytes([v[0], v[1]]))
            } else {
                Err(CommandError::BadLength {
                    element,
                    len: v.len(),
                    expected: 2,
                })
            }
        };
        let text = |v: &[u8]| -> Result<String, CommandError> {
            if !v.is_ascii() {
                return Err(CommandError::NotText { element });
            }
            Ok(String::from_utf8_lossy(v)
                .trim_end_matches(['\0', ' '])
                .trim_start_matches(' ')
                .to_owned())
        };
        match element {
            TAG_GROUP_LENGTH => {
                if len != 4 {
                    return Err(CommandError::BadLength {
                        element,
                        len,
                        expected: 4,
                    });
                }
                let said = u32_at(value, 0);
                let actual = bytes.len() - (start + len);
                if said as usize != actual {
                    return Err(CommandError::GroupLength { said, actual });
                }
            }
            TAG_AFFECTED_SOP_CLASS => cmd.sop_class_uid = Some(text(value)?),
            TAG_COMMAND_FIELD => field = Some(us(value)?),
            TAG_MESSAGE_ID => cmd.message_id = Some(us(value)?),
            TAG_MESSAGE_ID_RESPONDED => cmd.responded_to = Some(us(value)?),
            TAG_DATASET_TYPE => cmd.dataset_type = Some(us(value)?),
            TAG_STATUS => cmd.status = Some(us(value)?),
            TAG_ERROR_COMMENT => cmd.error_comment = Some(text(value)?),
            TAG_AFFECTED_SOP_INSTANCE => cmd.sop_instance_uid = Some(text(value)?),
            _ => {} // priority, move originator, etc.: not needed
        }
        at = start + len;
    }
    cmd.field = field.ok_or(CommandError::NoCommandField)?;
    Ok(cmd)
}

/// Writes one command element.
fn put(out: &mut Vec<u8>, element: u16, value: &[u8]) {
    out.extend_from_slice(&0u16.to_le_bytes());
    out.extend_from_slice(&element.to_le_bytes());
    out.extend_from_slice(&(value.len() as u32).to_le_bytes());
    out.extend_from_slice(value);
}

fn put_uid(out: &mut Vec<u8>, element: u16, uid: &str) {
    let mut v = uid.as_bytes().to_vec();
    if v.len() % 2 == 1 {
        v.push(0);
    }
    put(out, element, &v);
}

fn put_text(out: &mut Vec<u8>, element: u16, text: &str) {
    // LO: at most 64 characters, ASCII, space-padded to even.
    let mut v: Vec<u8> = text
        .bytes()
        .filter(u8::is_ascii)
        .filter(|b| *b != b'\\')
        .take(64)
        .collect();
    if v.len() % 2 == 1 {
        v.push(b' ');
    }
    put(out, element, &v);
}

/// Prepends `CommandGroupLength` to the elements.
fn with_group_length(body: Vec<u8>) -> Vec<u8> {
    let mut out = Vec::with_capacity(body.len() + 12);
    put(&mut out, TAG_GROUP_LENGTH, &(body.len() as u32).to_le_bytes());
    out.extend_from_slice(&body);
    out
}

/// A C-STORE-RQ command (medium priority, a dataset follows).
#[must_use]
pub fn encode_store_rq(message_id: u16, sop_class_uid: &str, sop_instance_uid: &str) -> Vec<u8> {
    let mut b = Vec::new();
    put_uid(&mut b, TAG_AFFECTED_SOP_CLASS, sop_class_uid);
    put(&mut b, TAG_COMMAND_FIELD, &field::C_STORE_RQ.to_le_bytes());
    put(&mut b, TAG_MESSAGE_ID, &message_id.to_le_bytes());
    put(&mut b, TAG_PRIORITY, &0u16.to_le_bytes());
    put(&mut b, TAG_DATASET_TYPE, &DATASET_PRESENT.to_le_bytes());
    put_uid(&mut b, TAG_AFFECTED_SOP_INSTANCE, sop_instance_uid);
    let _ = TAG_MOVE_ORIGINATOR_AE;
    with_group_length(b)
}

/// A C-STORE-RSP command with `status` (and an `ErrorComment` when given, for a failure).
#[must_use]
pub fn encode_store_rsp(
    responded_to: u16,
    sop_class_uid: &str,
    sop_instance_uid: &str,
    status: u16,
    comment: Option<&str>,
) -> Vec<u8> {
    let mut b = Vec::new();
    put_uid(&mut b, TAG_AFFECTED_SOP_CLASS, sop_class_uid);
    put(&mut b, TAG_COMMAND_FIELD, &field::C_STORE_RSP.to_le_bytes());
    put(&mut b, TAG_MESSAGE_ID_RESPONDED, &responded_to.to_le_bytes());
    put(&mut b, TAG_DATASET_TYPE, &NO_DATASET.to_le_bytes());
    put(&mut b, TAG_STATUS, &status.to_le_bytes());
    if let Some(c) = comment {
        put_text(&mut b, TAG_ERROR_COMMENT, c);
    }
    put_uid(&mut b, TAG_AFFECTED_SOP_INSTANCE, sop_instance_uid);
    with_group_length(b)
}

/// A C-ECHO-RQ command.
#[must_use]
pub fn encode_echo_rq(message_id: u16) -> Vec<u8> {
    let mut b = Vec::new();
    put_uid(&mut b, TAG_AFFECTED_SOP_CLASS, super::VERIFICATION_SOP_CLASS);
    put(&mut b, TAG_COMMAND_FIELD, &field::C_ECHO_RQ.to_le_bytes());
    put(&mut b, TAG_MESSAGE_ID, &message_id.to_le_bytes());
    put(&mut b, TAG_DATASET_TYPE, &NO_DATASET.to_le_bytes());
    with_group_length(b)
}

/// A C-ECHO-RSP command (status success).
#[must_use]
pub fn encode_echo_rsp(responded_to: u16) -> Vec<u8> {
    let mut b = Vec::new();
    put_uid(&mut b, TAG_AFFECTED_SOP_CLASS, super::VERIFICATION_SOP_CLASS);
    put(&mut b, TAG_COMMAND_FIELD, &field::C_ECHO_RSP.to_le_bytes());
    put(&mut b, TAG_MESSAGE_ID_RESPONDED, &responded_to.to_le_bytes());
    put(&mut b, TAG_DATASET_TYPE, &NO_DATASET.to_le_bytes());
    put(&mut b, TAG_STATUS, &0u16.to_le_bytes());
    with_group_length(b)
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::{CommandError, decode_command, encode_echo_rq, encode_store_rq, encode_store_rsp, field};

    /// A C-ECHO-RQ, byte for byte (message id 1; the Verification UID "1.2.840.10008.1.1" is 17
    /// characters, padded with one NUL).
    #[test]
    fn echo_request_bytes() {
        let b = encode_echo_rq(1);
        let mut want = vec![0, 0, 0, 0, 4, 0, 0, 0, 56, 0, 0, 0];
        want.extend_from_slice(&[0, 0, 2, 0, 18, 0, 0, 0]);
        want.extend_from_slice(b"1.2.840.10008.1.1\0");
        want.extend_from_slice(&[0, 0, 0, 1, 2, 0, 0, 0, 0x30, 0]);
        want.extend_from_slice(&[0, 0, 0x10, 1, 2, 0, 0, 0, 1, 0]);
        want.extend_from_slice(&[0, 0, 0, 8, 2, 0, 0, 0, 1, 1]);
        assert_eq!(b, want);
        let c = decode_command(&b).expect("decodes");
        assert_eq!(c.field, field::C_ECHO_RQ);
        assert_eq!(c.message_id, Some(1));
        assert!(!c.has_dataset());
    }

    #[test]
    fn store_request_and_response_round_trip() {
        let rq = decode_command(&encode_store_rq(7, "1.2.840.10008.5.1.4.1.1.12.1", "2.25.1")).expect("rq");
        assert_eq!(rq.field, field::C_STORE_RQ);
        assert_eq!(rq.message_id, Some(7));
        assert_eq!(rq.sop_class_uid.as_deref(), Some("1.2.840.10008.5.1.4.1.1.12.1"));
        assert_eq!(rq.sop_instance_uid.as_deref(), Some("2.25.1"));
        assert!(rq.has_dataset());
        let rsp = decode_command(&encode_store_rsp(7, "1.2.3", "2.25.1", 0x0122, Some("no"))).expect("rsp");
        assert_eq!(rsp.field, field::C_STORE_RSP);
        assert_eq!(rsp.responded_to, Some(7));
        assert_eq!(rsp.status, Some(0x0122));
        assert_eq!(rsp.error_comment.as_deref(), Some("no"));
    }

    #[test]
    fn malformed_commands_are_typed_errors() {
        let b = encode_echo_rq(1);
        assert!(matches!(
            decode_command(&b[..b.len() - 1]),
            Err(CommandError::GroupLength { said: 56, actual: 55 })
        ));
        assert!(matches!(
            decode_command(&b[12..b.len() - 1]),
            Err(CommandError::Truncated { .. })
        ));
        let mut wrong_len = b.clone();
        wrong_len[8] = 57;
        assert!(matches!(
            decode_command(&wrong_len),
            Err(CommandError::GroupLength { said: 57, .. })
        ));
        assert!(matches!(
            decode_command(&[8, 0, 0x18, 0, 0, 0, 0, 0]),
            Err(CommandError::WrongGroup { .. })
        ));
        assert!(matches!(decode_command(&[]), Err(CommandError::NoCommandField)));
        assert!(matches!(
            decode_command(&vec![0; 20_000]),
            Err(CommandError::TooLong { .. })
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]
        #[test]
        fn fuzz_dimse_command_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
            let _ = decode_command(&bytes);
        }

        #[test]
        fn fuzz_dimse_command_mutated_never_panics(at in 0usize..200, v in any::<u8>(), cut in 0usize..200) {
            let mut b = encode_store_rq(3, "1.2.840.10008.5.1.4.1.1.12.1", "2.25.99");
            let n = b.len();
            b[at % n] = v;
            b.truncate(n - cut % n);
            let _ = decode_command(&b);
        }
    }
}
