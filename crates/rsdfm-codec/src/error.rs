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
    #[error("unsupported wire format version {found} (this decoder reads versions up to {supported})")]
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
    /// A signed envelope was refused by [`crate::auth`]: `reason` says which check failed.
    #[error("authentication failed ({}): {detail}", reason.name())]
    Authentication { reason: AuthFailure, detail: String },
}

/// Why [`crate::auth`] refused an envelope (structural problems are the other [`CodecError`] kinds).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AuthFailure {
    /// Not a signed envelope (a plain wire message, or any other bytes).
    Unsigned,
    /// The signer is not in the receiver's roster.
    UnknownSigner,
    /// The signer is not the sender the envelope was received from, or not the sender its message names.
    SenderMismatch,
    /// The envelope was signed for another channel than the one it was received on.
    WrongChannel,
    /// The envelope belongs to another session (run) than the receiver's.
    WrongSession,
    /// The signature does not verify with the signer's key: forged, or a byte changed.
    BadSignature,
    /// Not newer (seq and stamp) than the last envelope accepted from the signer.
    Replay,
    /// The stamp is outside the receiver's window around its clock.
    Stale,
}

impl AuthFailure {
    /// Every reason, in the order of the checks.
    pub const ALL: [AuthFailure; 8] = [
        AuthFailure::Unsigned,
        AuthFailure::UnknownSigner,
        AuthFailure::SenderMismatch,
        AuthFailure::WrongChannel,
        AuthFailure::WrongSession,
        AuthFailure::BadSignature,
        AuthFailure::Replay,
        AuthFailure::Stale,
    ];

    /// The reason's snake_case name (what Python's `AuthenticationError.reason` holds).
    pub fn name(self) -> &'static str {
        match self {
            AuthFailure::Unsigned => "unsigned",
            AuthFailure::UnknownSigner => "unknown_signer",
            AuthFailure::SenderMismatch => "sender_mismatch",
            AuthFailure::WrongChannel => "wrong_channel",
            AuthFailure::WrongSession => "wrong_session",
            AuthFailure::BadSignature => "bad_signature",
            AuthFailure::Replay => "replay",
            AuthFailure::Stale => "stale",
        }
    }
}

/// Result alias used throughout the crate.
pub type Result<T> = std::result::Result<T, CodecError>;
