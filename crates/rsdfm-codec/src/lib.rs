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
//!
//! # Encode and decode
//!
//! A sender's header and its tensors go into one message; a receiver verifies and decodes it within
//! limits ([`DecodeLimits::DEFAULT`] are the ones every encoder checks its messages against).
//!
//! ```
//! use rsdfm_codec::{decode, encode, DecodeLimits, Dtype, Grid, Header, Pose, Tensor, TensorData};
//! use rsdfm_codec::TensorValues;
//!
//! let header = Header {
//!     sender: 3,
//!     seq: 42,
//!     stamp_ns: 1_700_000_000_000_000_000,
//!     pose: Pose { x: 12.5, y: -3.25, yaw: 0.7 }, // the sender's ground frame in the world
//!     altitude: 60.0,
//!     grid: Grid::new(-6.0, 6.0, -3.0, 4.5, 1.5)?, // its BEV grid: 5 rows (y) × 8 columns (x)
//!     window: 4,
//! };
//! let (rows, cols) = header.grid.shape()?;
//! assert_eq!((rows, cols), (5, 8));
//! // A [C, Y, X] map in [-2, 4] stored as int8, and three class labels stored as bytes.
//! let shape = [4, rows, cols];
//! let high: Vec<f32> = (0..4 * rows * cols).map(|i| (i % 7) as f32 - 2.0).collect();
//! let labels = [1u8, 0, 2];
//! let tensors = [
//!     Tensor::real("high", &shape, &high, Dtype::Int8),
//!     Tensor { name: "labels", shape: &[3], data: TensorData::U8(&labels) },
//! ];
//! let message = encode(&header, &tensors, 3)?; // the payload as one zstd frame at level 3
//!
//! let decoded = decode(&message, &DecodeLimits::DEFAULT)?;
//! assert_eq!(decoded.info.header, header);
//! assert_eq!(decoded.tensors[0].shape, [4, 5, 8]);
//! // int8 is within half a step of each channel's range (6 / 255 here) of the values sent.
//! let values = decoded.tensors[0].values.real().unwrap();
//! assert!(high.iter().zip(values).all(|(x, y)| (x - y).abs() <= 0.5 * 6.0 / 255.0 * 1.001));
//! assert_eq!(decoded.tensors[1].values, TensorValues::U8(labels.to_vec()));
//! # Ok::<(), rsdfm_codec::CodecError>(())
//! ```
//!
//! # Warp
//!
//! A receiver moves a sender's map into its own ground frame with a plan of the pose pair, which serves
//! every map sent between the two (and the exact adjoint, for a backward pass).
//!
//! ```
//! use rsdfm_codec::warp::WarpPlan;
//! use rsdfm_codec::{Grid, Pose};
//!
//! let grid = Grid::new(-4.0, 4.0, -4.0, 4.0, 1.0)?; // 8 × 8 cells of 1 m, the same for both
//! // The sender flies one metre east (+x) of the receiver, both heading along +x.
//! let sender = Pose { x: 1.0, y: 0.0, yaw: 0.0 };
//! let receiver = Pose { x: 0.0, y: 0.0, yaw: 0.0 };
//! let mut map = vec![0.0f32; 8 * 8];
//! map[3 * 8 + 2] = 1.0; // row 3 (y), column 2 (x) of the sender's map
//! let plan = WarpPlan::<f32>::new(sender, receiver, &grid)?;
//! let warped = plan.apply(&map, 1)?;
//! assert_eq!(warped[3 * 8 + 3], 1.0); // one column further east in the receiver's frame
//! assert_eq!(warped.iter().sum::<f32>(), 1.0);
//! assert_eq!(plan.apply_adjoint(&warped, 1)?, map);
//! # Ok::<(), rsdfm_codec::CodecError>(())
//! ```
//!
//! # Record and read
//!
//! A session's messages go into an MCAP file, each on its sender's topic; the reader reads back every
//! complete chunk, even of a file cut short.
//!
//! ```
//! # use rsdfm_codec::{encode, Dtype, Grid, Header, Pose, Tensor};
//! # #[cfg(feature = "recording")]
//! # {
//! use rsdfm_codec::recording::{Recorder, RecorderOptions, Recording};
//! use std::collections::BTreeMap;
//!
//! # let grid = Grid::new(-6.0, 6.0, -6.0, 6.0, 1.5)?;
//! # let header = Header { sender: 3, seq: 0, stamp_ns: 0, pose: Pose { x: 0.0, y: 0.0, yaw: 0.0 },
//! #     altitude: 60.0, grid, window: 4 };
//! # let high = vec![1.0f32; 4 * 8 * 8];
//! # let message = encode(&header, &[Tensor::real("high", &[4, 8, 8], &high, Dtype::F16)], 0)?;
//! let path = std::env::temp_dir().join(format!("rsdfm-codec-doc-{}.mcap", std::process::id()));
//! let config = BTreeMap::from([("uavs".to_string(), "2".to_string())]);
//! let mut recorder = Recorder::create(&path, &config, "session", RecorderOptions::default())?;
//! recorder.write_message(&message, 1_000)?; // verified, then on sender 3's topic
//! recorder.close()?;
//!
//! let recording = Recording::read(&path)?;
//! # std::fs::remove_file(&path).unwrap();
//! assert!(!recording.truncated);
//! assert_eq!(recording.channels[0].topic, "/uav/3/collab");
//! assert_eq!((recording.messages[0].log_time_ns, &recording.messages[0].data), (1_000, &message));
//! assert_eq!(recording.metadata["session"], config);
//! # }
//! # Ok::<(), rsdfm_codec::CodecError>(())
//! ```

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

/// The README's example, run as a doctest.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
struct ReadmeExample;
