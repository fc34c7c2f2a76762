//! The one error type of the crate; each variant is a failure kind that callers (and the Python
//! bindings, one exception class per variant) tell apart.

use thiserror::Error;

/// Every way an operation of this crate can fail. Decoding never panics: it returns one of these.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum CodecError {
    /// The input ended before the structure it announces was complete.
    #[error("truncated message: {0}")]
    Truncated(String),
    /// The first bytes are not the format's magic.
    #[error("bad magic: expected {expected:?}, found {found:?}")]
    BadMagic { expected: [u8; 4], found: Vec<u8> },
    /// A format version this decoder does not implement.
    #[error("unsupported wire format version {found} (this decoder reads version {supported})")]
    UnsupportedVersion { found: u16, supported: u16 },
    /// The CRC-32 trailer does not match the bytes before it.
    #[error("checksum mismatch: stored {stored:#010x}, computed {computed:#010x}")]
    ChecksumMismatch { stored: u32, computed: u32 },
    /// A length or count is larger than the configured [`crate::DecodeLimits`].
    #[error("limit exceeded: {0}")]
    LimitExceeded(String),
    /// Structurally malformed: inconsistent lengths, unknown codes, invalid values.
    #[error("invalid message: {0}")]
    InvalidMessage(String),
    /// The caller handed `encode` something it cannot represent (non-finite values, bad shapes, ...).
    #[error("cannot encode: {0}")]
    Encode(String),
    /// Bad arguments to an operation other than encode/decode (e.g. a warp whose grid does not
    /// match the feature map).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// MCAP I/O failed or a recording is malformed.
    #[error("recording: {0}")]
    Recording(String),
}

/// Result alias used throughout the crate.
pub type Result<T> = std::result::Result<T, CodecError>;
