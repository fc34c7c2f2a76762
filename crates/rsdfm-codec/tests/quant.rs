//! Tensor encodings through the public API: decoding into caller buffers, appending encodings, bad
//! channel splits, and zstd payload frames.

mod common;

use common::{feature_values, sample_header, Rng};
use rsdfm_codec::quant::{decode, decode_into, encode_into};
use rsdfm_codec::{CodecError, Dtype, EncodeOptions, TensorView};

const DTYPES: [Dtype; 3] = [Dtype::F32, Dtype::F16, Dtype::Int8];

/// Smooth BEV-like int8 material: per channel a ReLU of a few slow waves plus a little noise, so that
/// about half of the cells are exactly zero, as in real feature maps.
fn smooth_features(channels: usize, rows: usize, cols: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    let mut values = Vec::with_capacity(channels * rows * cols);
    for c in 0..channels {
        let (a, b, phase) = (rng.range(0.05, 0.3), rng.range(0.05, 0.3), rng.range(0.0, 6.3));
        for r in 0..rows {
            for x in 0..cols {
                let wave = (a * x as f64 + phase).sin() * (b * r as f64).cos() * (c as f64 + 1.0);
                values.push((wave + 0.05 * rng.range(-1.0, 1.0)).max(0.0) as f32);
            }
        }
    }
    values
}

#[test]
fn decode_into_overwrites_the_buffer_with_what_decode_returns() {
    let values = feature_values(&[3, 7, 9], 4);
    for dtype in DTYPES {
        let mut bytes = Vec::new();
        encode_into(dtype, 3, &values, "t", &mut bytes).unwrap();
        let expected = decode(dtype, 3, values.len(), &bytes, "t").unwrap();
        let mut out = vec![f32::NAN; values.len()];
        decode_into(dtype, 3, &bytes, "t", &mut out).unwrap();
        assert!(out.iter().zip(&expected).all(|(a, b)| a.to_bits() == b.to_bits()), "{dtype:?}");
        let short = decode_into(dtype, 3, &bytes, "t", &mut out[1..]);
        assert!(matches!(short, Err(CodecError::InvalidArgument(_))), "{dtype:?}: {short:?}");
    }
}

#[test]
fn encodings_append_and_reject_a_channel_split_that_does_not_divide() {
    let values = feature_values(&[2, 5, 5], 6);
    for dtype in DTYPES {
        let mut alone = Vec::new();
        encode_into(dtype, 2, &values, "t", &mut alone).unwrap();
        let mut appended = b"prefix".to_vec();
        encode_into(dtype, 2, &values, "t", &mut appended).unwrap();
        assert_eq!(&appended[..6], b"prefix");
        assert_eq!(appended[6..], alone[..], "{dtype:?}");
        for channels in [0, 3] {
            let mut out = b"kept".to_vec();
            let result = encode_into(dtype, channels, &values, "t", &mut out);
            assert!(
                matches!(result, Err(CodecError::InvalidArgument(_))),
                "{dtype:?} {channels}: {result:?}"
            );
            assert_eq!(out, b"kept");
        }
    }
    let mut bytes = Vec::new();
    encode_into(Dtype::F16, 2, &values, "t", &mut bytes).unwrap();
    let result = decode(Dtype::F16, 2, values.len() + 1, &bytes, "t");
    assert!(matches!(result, Err(CodecError::InvalidArgument(_))), "{result:?}");
}

#[test]
fn zstd_payloads_are_the_frames_zstd_makes_at_each_level_in_turn() {
    // A [16, 100, 100] + [16, 25, 25] int8 message, as the cpu config sends: 170 kB of payload. The
    // levels alternate, so that a compression context reused across messages must not carry one
    // message's parameters into the next.
    let (high, low) = (smooth_features(16, 100, 100, 1), smooth_features(16, 25, 25, 2));
    let tensors = [
        TensorView { name: "high", shape: &[16, 100, 100], values: &high },
        TensorView { name: "low", shape: &[16, 25, 25], values: &low },
    ];
    let encode = |zstd_level| {
        rsdfm_codec::encode(&sample_header(), &tensors, EncodeOptions { dtype: Dtype::Int8, zstd_level })
            .unwrap()
    };
    let raw = encode(0);
    // The raw payload ends the message, before the 4-byte checksum; header and table keep their length.
    let payload_len: usize =
        rsdfm_codec::decode_header(&raw).unwrap().tensors.iter().map(|t| t.payload_bytes).sum();
    let (prefix, payload) = (raw.len() - 4 - payload_len, &raw[raw.len() - 4 - payload_len..raw.len() - 4]);
    for level in [3, 1, 3, 9, 3] {
        let message = encode(level);
        let frame = &message[prefix..message.len() - 4];
        assert!(frame == zstd::bulk::compress(payload, level).unwrap(), "level {level}");
        assert!(frame.len() < payload_len, "level {level}: {} of {payload_len} bytes", frame.len());
        assert_eq!(
            rsdfm_codec::decode(&message).unwrap().tensors,
            rsdfm_codec::decode(&raw).unwrap().tensors
        );
    }
}
