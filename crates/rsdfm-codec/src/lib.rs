//! rsdfm-codec: the only path between UAVs in RS-DFM.
//!
//! - [`wire`]: the versioned collaboration message (header, tensor table, payload, CRC-32), specified
//!   in the crate's `wire-format.md`;
//! - [`Dtype`]: how a tensor is stored, f32 / f16 / per-channel affine int8 for real values and u8 /
//!   u32 / bits for bytes, indices and booleans;
//! - [`sparse`]: sparse maps, the cells of a BEV map that are sent and their values;
//! - [`warp`]: the SE(2) bilinear warp of a sender's BEV map into a receiver's ground frame and its
//!   exact adjoint;
//! - `recording` (feature `recording`): MCAP session recordings (writer and a truncation-tolerant
//!   linear reader);
//! - `auth` (feature `auth`): Ed25519-signed envelopes, rosters of public keys and replay protection.
//!
//! Features, all on by default: `parallel` (the kernels on rayon's global pool; without it they run on
//! the calling thread and compute the same bits), `recording` and `auth`. A user of the wire format
//! alone depends on the crate with `default-features = false`.
//!
//! The crate knows nothing of Python; `rsdfm-codec-py` wraps it as `rsdfm._codec`.

#[cfg(feature = "auth")]
pub mod auth;
mod discrete;
mod error;
mod grid;
mod par;
mod quant;
#[cfg(feature = "recording")]
pub mod recording;
mod simd;
pub mod sparse;
pub mod warp;
pub mod wire;

pub use discrete::TensorValues;
pub use error::{AuthFailure, CodecError, RecordingSource, Result};
pub use grid::{Grid, Pose, MAX_GRID_CELLS};
pub use quant::Dtype;
pub use wire::{
    decode, decode_header, encode, DecodeLimits, DecodedMessage, DecodedTensor, Header, MessageInfo, Tensor,
    TensorData, TensorSpec, FORMAT_VERSION, MAGIC, MAX_ZSTD_LEVEL, MESSAGE_ENCODING, MIN_FORMAT_VERSION,
};
