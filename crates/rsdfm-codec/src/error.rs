//! The one error type of the crate; each variant is a failure kind that callers (and the Python
//! bindings, one exception class per variant) tell apart.

use thiserror::Error;

/// The error beneath a [`CodecError::Recording`]: the file system's or the MCAP library's.
pub type RecordingSource = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Every way an operation of this crate can fail. Decoding never panics: it returns one of these.
///
/// New kinds may be added in a minor release, so a `match` needs a wildcard arm. The messages are one
/// line, without the [`source`](std::error::Error::source) (only [`CodecError::Recording`] has one).
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum CodecError {
    /// The input ended before the structure it announces was complete: `what`, starting at byte
    /// `offset`, needs `needed` bytes and only `available` are there from `offset` on.
    #[error("truncated message: {what} needs {needed} bytes at offset {offset}, only {available} remain")]
    Truncated { what: String, offset: usize, needed: u64, available: usize },
    /// The first bytes are not the format's magic: `found` holds up to four of them. Shown as text, bytes
    /// outside printable ASCII escaped (`"vm\n"`, `"PK\x03\x04"`).
    #[error("bad magic: expected \"{}\", found \"{}\"", .expected.escape_ascii(), .found.escape_ascii())]
    BadMagic { expected: [u8; 4], found: Vec<u8> },
    /// A format version this decoder does not implement.
    #[error("unsupported wire format version {found} (this decoder reads versions up to {supported})")]
    UnsupportedVersion { found: u16, supported: u16 },
    /// The CRC-32 trailer does not match the bytes before it.
    #[error("checksum mismatch: stored {stored:#010x}, computed {computed:#010x}")]
    ChecksumMismatch { stored: u32, computed: u32 },
    /// A length or count (`what`, with its value where it fits in a number) is larger than the
    /// configured maximum `limit` of [`crate::DecodeLimits`] (or of an envelope).
    #[error("limit exceeded: {what}, the limit is {limit}")]
    LimitExceeded { what: String, limit: u64 },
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
    /// MCAP I/O failed or a recording is malformed: `context` says what was being done, `source` is the
    /// I/O or MCAP error that stopped it, if one did.
    #[error("recording: {context}")]
    Recording {
        context: String,
        #[source]
        source: Option<RecordingSource>,
    },
    /// A signed envelope was refused by the `auth` module: `reason` says which check failed.
    #[error("authentication failed ({}): {detail}", reason.name())]
    Authentication { reason: AuthFailure, detail: String },
}

impl CodecError {
    /// A [`CodecError::Recording`] with no error beneath it.
    #[cfg(feature = "recording")]
    pub(crate) fn recording(context: impl Into<String>) -> Self {
        CodecError::Recording { context: context.into(), source: None }
    }

    /// A [`CodecError::LimitExceeded`] of `what` over `limit`.
    pub(crate) fn limit(what: impl Into<String>, limit: usize) -> Self {
        CodecError::LimitExceeded { what: what.into(), limit: limit as u64 }
    }
}

/// Why the `auth` module refused an envelope (structural problems are the other [`CodecError`] kinds).
/// New reasons may be added in a minor release.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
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
