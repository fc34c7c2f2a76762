//! Payload encodings through the public API: the zstd frames of a BEV-size int8 message.

mod common;

use common::{sample_header, Rng};
use rsdfm_codec::{DecodeLimits, Dtype, Tensor};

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
fn zstd_payloads_are_the_frames_zstd_makes_at_each_level_in_turn() {
    // A [16, 100, 100] + [16, 25, 25] int8 message, as the cpu config sends: 170 kB of payload. The
    // levels alternate, so that a compression context reused across messages must not carry one
    // message's parameters into the next.
    let (high, low) = (smooth_features(16, 100, 100, 1), smooth_features(16, 25, 25, 2));
    let tensors = [
        Tensor::real("high", &[16, 100, 100], &high, Dtype::Int8),
        Tensor::real("low", &[16, 25, 25], &low, Dtype::Int8),
    ];
    let encode = |zstd_level| rsdfm_codec::encode(&sample_header(), &tensors, zstd_level).unwrap();
    let raw = encode(0);
    // The raw payload ends the message, before the 4-byte checksum; header and table keep their length.
    let payload_len: usize = rsdfm_codec::decode_header(&raw, &DecodeLimits::DEFAULT)
        .unwrap()
        .tensors
        .iter()
        .map(|t| t.payload_bytes)
        .sum();
    let (prefix, payload) = (raw.len() - 4 - payload_len, &raw[raw.len() - 4 - payload_len..raw.len() - 4]);
    for level in [3, 1, 3, 9, 3] {
        let message = encode(level);
        let frame = &message[prefix..message.len() - 4];
        assert!(frame == zstd::bulk::compress(payload, level).unwrap(), "level {level}");
        assert!(frame.len() < payload_len, "level {level}: {} of {payload_len} bytes", frame.len());
        assert_eq!(
            rsdfm_codec::decode(&message, &DecodeLimits::DEFAULT).unwrap().tensors,
            rsdfm_codec::decode(&raw, &DecodeLimits::DEFAULT).unwrap().tensors
        );
    }
}
