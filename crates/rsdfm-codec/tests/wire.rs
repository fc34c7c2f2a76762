//! Wire format: round trips, quantisation bounds, and bad input of every kind.

mod common;

use common::{checksum_errors_over_flips, sample_header, sample_message, sample_tensors, Rng};
use proptest::prelude::*;
use rsdfm_codec::wire::checked_zstd_level;
use rsdfm_codec::wire::{HEADER_LEN, MAX_NDIM};
use rsdfm_codec::{decode, decode_header, encode, CodecError, DecodeLimits, Dtype, Grid, Tensor};

const DTYPES: [Dtype; 3] = [Dtype::F32, Dtype::F16, Dtype::Int8];

/// Rewrites the CRC trailer after a deliberate edit, so the edit itself is what the decoder sees.
fn reseal(message: &mut [u8]) {
    let n = message.len();
    let crc = crc32fast::hash(&message[..n - 4]);
    message[n - 4..].copy_from_slice(&crc.to_le_bytes());
}

#[test]
fn round_trip_every_dtype_with_and_without_zstd() {
    let tensors = sample_tensors();
    for dtype in DTYPES {
        for zstd_level in [0, 3] {
            let bytes = sample_message(dtype, zstd_level);
            let message = decode(&bytes, &DecodeLimits::DEFAULT).unwrap();
            assert_eq!(message.info.header, sample_header());
            assert_eq!(message.info.compressed, zstd_level > 0);
            assert_eq!(message.info.nbytes, bytes.len());
            assert_eq!(message.info.version, 1, "high and low are a version-1 message");
            assert_eq!(message.tensors.len(), 2);
            for ((name, shape, values), decoded) in tensors.iter().zip(&message.tensors) {
                assert_eq!(&decoded.name, name);
                assert_eq!(&decoded.shape, shape);
                assert_eq!(decoded.dtype, dtype);
                let decoded = decoded.values.real().unwrap();
                let max_error = values.iter().zip(decoded).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                match dtype {
                    Dtype::F32 => assert_eq!(decoded, values.as_slice()),
                    Dtype::F16 => assert!(max_error < 4e-3, "{max_error}"),
                    _ => assert!(max_error < 0.05, "{max_error}"),
                }
            }
            let header_only = decode_header(&bytes, &DecodeLimits::DEFAULT).unwrap();
            assert_eq!(header_only, message.info);
        }
    }
}

#[test]
fn zstd_shrinks_sparse_payloads() {
    for dtype in DTYPES {
        assert!(sample_message(dtype, 3).len() < sample_message(dtype, 0).len());
    }
}

#[test]
fn int8_error_is_at_most_half_a_step_per_channel() {
    let mut rng = Rng::new(7);
    let (channels, per_channel) = (7, 500);
    let values: Vec<f32> = (0..channels * per_channel)
        .map(|i| {
            let c = i / per_channel;
            // Channels with very different ranges: all positive, all negative, mixed, tiny, huge, constant.
            match c {
                0 => rng.range(0.5, 2.0) as f32,
                1 => rng.range(-7.0, -3.0) as f32,
                2 => rng.range(-1.0, 1.0) as f32,
                3 => rng.range(-1e-6, 1e-6) as f32,
                4 => rng.range(-3e30, 1e30) as f32,
                5 => rng.range(-1e-39, 1e-39) as f32,
                _ => 2.5,
            }
        })
        .collect();
    let shape = [channels, 20, 25];
    let tensors = [Tensor::real("x", &shape, &values, Dtype::Int8)];
    let bytes = encode(&sample_header(), &tensors, 0).unwrap();
    let decoded = decode(&bytes, &DecodeLimits::DEFAULT).unwrap().tensors[0].values.real().unwrap().to_vec();
    let scales_at = HEADER_LEN + 1 + 1 + 1 + 1 + 4 * 3 + 8;
    for c in 0..channels {
        let s = &bytes[scales_at + 4 * c..scales_at + 4 * c + 4];
        let scale = f32::from_le_bytes([s[0], s[1], s[2], s[3]]);
        let channel = &values[c * per_channel..(c + 1) * per_channel];
        let lo = channel.iter().fold(0.0f32, |a, &b| a.min(b));
        let hi = channel.iter().fold(0.0f32, |a, &b| a.max(b));
        assert!(f64::from(scale) * 255.0 >= f64::from(hi) - f64::from(lo), "channel {c}: scale too small");
        for (x, y) in channel.iter().zip(&decoded[c * per_channel..(c + 1) * per_channel]) {
            // Half a step, plus f32 rounding in the quantiser and the dequantiser (documented: < 1e-4 step).
            let bound = f64::from(scale) * (0.5 + 1e-4);
            assert!((f64::from(*x) - f64::from(*y)).abs() <= bound, "channel {c}: {x} -> {y}, scale {scale}");
        }
    }
    // Zero is exact, whatever the channel's range.
    let zeros = [0.0f32, -1.0, 5.0, 0.0];
    let shape = [1, 4];
    let tensors = [Tensor::real("z", &shape, &zeros, Dtype::Int8)];
    let bytes = encode(&sample_header(), &tensors, 0).unwrap();
    let decoded = decode(&bytes, &DecodeLimits::DEFAULT).unwrap().tensors[0].values.real().unwrap().to_vec();
    assert_eq!((decoded[0], decoded[3]), (0.0, 0.0));
}

#[test]
fn f16_values_are_ieee_half_round_to_nearest_even() {
    // 1 + 2⁻¹¹ is halfway between 1 and the next half (1 + 2⁻¹⁰): ties go to the even mantissa (1).
    let values = [1.0f32, 1.0 + 2f32.powi(-11), 1.0 + 3.0 * 2f32.powi(-11), 65504.0, -2f32.powi(-24), 0.1];
    let shape = [1, values.len()];
    let tensors = [Tensor::real("h", &shape, &values, Dtype::F16)];
    let bytes = encode(&sample_header(), &tensors, 0).unwrap();
    let decoded = decode(&bytes, &DecodeLimits::DEFAULT).unwrap().tensors[0].values.real().unwrap().to_vec();
    let expected = [1.0f32, 1.0, 1.0 + 2.0 * 2f32.powi(-10), 65504.0, -2f32.powi(-24), 0.099975586];
    assert_eq!(decoded.as_slice(), expected.as_slice());
    for (x, y) in values.iter().zip(&decoded) {
        assert_eq!(half::f16::from_f32(*x).to_f32(), *y);
    }
}

#[test]
fn encode_rejects_bad_input() {
    let header = sample_header();
    let ok = vec![1.0f32; 4];
    let shape = [1usize, 2, 2];
    let f32 = |values: &'static [f32]| Tensor::real("t", &[1, 2, 2], values, Dtype::F32);
    let is_encode_error = |r: Result<Vec<u8>, CodecError>| matches!(r, Err(CodecError::Encode(_)));
    assert!(is_encode_error(encode(&header, &[f32(&[1.0, f32::NAN, 0.0, 0.0])], 0)));
    assert!(is_encode_error(encode(&header, &[f32(&[1.0, f32::INFINITY, 0.0, 0.0])], 0)));
    let f16 = Tensor::real("t", &shape, &[1e6, 0.0, 0.0, 0.0], Dtype::F16);
    assert!(is_encode_error(encode(&header, &[f16], 0)));
    let wrong_len = Tensor::real("t", &shape, &ok[..3], Dtype::F32);
    assert!(is_encode_error(encode(&header, &[wrong_len], 0)));
    let good = Tensor::real("t", &shape, &ok, Dtype::F32);
    assert!(is_encode_error(encode(&header, &[good, good], 0)));
    let unnamed = Tensor::real("", &shape, &ok, Dtype::F32);
    assert!(is_encode_error(encode(&header, &[unnamed], 0)));
    let too_many_dims = [1usize; MAX_NDIM + 1];
    let deep = Tensor::real("t", &too_many_dims, &ok[..1], Dtype::F32);
    assert!(is_encode_error(encode(&header, &[deep], 0)));
    for zstd_level in [-1, 23] {
        assert!(is_encode_error(encode(&header, &[good], zstd_level)));
    }
    for zstd_level in [-1, 23, i64::from(i32::MAX) + 1, i64::MIN] {
        let level = checked_zstd_level(zstd_level);
        assert!(matches!(level, Err(CodecError::Encode(ref e)) if e.ends_with(&format!("got {zstd_level}"))));
    }
    for zstd_level in [0, 1, 22] {
        assert_eq!(checked_zstd_level(zstd_level).unwrap(), zstd_level as i32);
    }
    let mut bad = header;
    bad.pose.yaw = f64::NAN;
    assert!(is_encode_error(encode(&bad, &[good], 0)));
    let mut bad = header;
    bad.window = 0;
    assert!(is_encode_error(encode(&bad, &[good], 0)));
}

#[test]
fn a_grid_is_valid_by_construction() {
    let grid = Grid::new(-6.0, 6.0, -3.0, 4.5, 1.5).unwrap();
    assert_eq!(grid.to_array(), [-6.0, 6.0, -3.0, 4.5, 1.5]);
    assert_eq!(
        (grid.x_min(), grid.x_max(), grid.y_min(), grid.y_max(), grid.resolution()),
        (-6.0, 6.0, -3.0, 4.5, 1.5)
    );
    assert_eq!(grid.shape().unwrap(), (5, 8));
    let unusable = [
        ([-6.0, 6.0, -3.0, 4.5, 0.0], "resolution must be positive, got 0"),
        ([-6.0, 6.0, -3.0, 4.5, -1.5], "resolution must be positive"),
        ([6.0, -6.0, -3.0, 4.5, 1.5], "empty extent"),
        ([-6.0, 6.0, 4.5, 4.5, 1.5], "empty extent"),
        ([-6.0, f64::INFINITY, -3.0, 4.5, 1.5], "non-finite"),
        ([-6.0, 6.0, f64::NAN, 4.5, 1.5], "non-finite"),
    ];
    for (values, why) in unusable {
        match Grid::from_array(values) {
            Err(CodecError::InvalidArgument(e)) => assert!(e.contains(why), "{values:?}: {e}"),
            other => panic!("{values:?}: {other:?}"),
        }
    }
    // Valid, yet no map fits it: shape() says so (a header may carry it, a map on it may not).
    let sliver = Grid::new(0.0, 0.4, 0.0, 1.0, 1.0).unwrap();
    assert!(matches!(sliver.shape(), Err(CodecError::InvalidArgument(e)) if e.contains("at least 1 × 1")));
}

#[test]
fn a_raw_message_written_in_place_is_the_encoded_one() {
    use rsdfm_codec::wire::MessageLayout;
    use rsdfm_codec::TensorData;
    use std::mem::MaybeUninit;
    let header = sample_header();
    let tensors = sample_tensors();
    let (labels, mask) = ([3u8, 0, 255], [true, false, true, true, false, false, false, false, true]);
    for dtype in DTYPES {
        let mut kinds: Vec<Tensor<'_>> =
            tensors.iter().map(|(name, shape, values)| Tensor::real(name, shape, values, dtype)).collect();
        kinds.push(Tensor { name: "labels", shape: &[3], data: TensorData::U8(&labels) });
        kinds.push(Tensor { name: "mask", shape: &[9], data: TensorData::Bits(&mask) });
        let layout = MessageLayout::new(&header, &kinds, 0).unwrap();
        let len = layout.raw_message_len().unwrap();
        // Every byte starts as 0xEE, so one left unwritten would show.
        let mut out = vec![MaybeUninit::new(0xEEu8); len];
        layout.write_raw(&mut out).unwrap();
        // SAFETY: every byte was initialised before `write_raw` wrote over it.
        let written: Vec<u8> = out.iter().map(|b| unsafe { b.assume_init() }).collect();
        assert_eq!(written, encode(&header, &kinds, 0).unwrap(), "{dtype:?}");
        assert_eq!(written, layout.to_vec().unwrap());
        let short = layout.write_raw(&mut out[1..]);
        assert!(matches!(short, Err(CodecError::InvalidArgument(_))), "{short:?}");
        let zstd = MessageLayout::new(&header, &kinds, 3).unwrap();
        assert_eq!(zstd.raw_message_len(), None);
        assert!(matches!(zstd.write_raw(&mut out), Err(CodecError::InvalidArgument(_))));
        assert_eq!(zstd.to_vec().unwrap(), encode(&header, &kinds, 3).unwrap());
    }
    let bad_values = [1.0, f32::NAN, 0.0, 0.0];
    let bad = [Tensor::real("t", &[1, 2, 2], &bad_values, Dtype::Int8)];
    let layout = MessageLayout::new(&header, &bad, 0).unwrap();
    let mut out = vec![MaybeUninit::new(0u8); layout.raw_message_len().unwrap()];
    assert!(matches!(layout.write_raw(&mut out), Err(CodecError::Encode(_))));
}

#[test]
fn every_truncation_is_a_truncated_error() {
    for dtype in DTYPES {
        for zstd_level in [0, 3] {
            let bytes = sample_message(dtype, zstd_level);
            for n in 0..bytes.len() {
                match decode(&bytes[..n], &DecodeLimits::DEFAULT) {
                    Err(CodecError::Truncated { .. }) => {}
                    other => panic!("{dtype:?} zstd {zstd_level}, {n} of {} bytes: {other:?}", bytes.len()),
                }
            }
        }
    }
    // Where and by how much, as fields: the version field of a 5-byte cut, the header of a 10-byte one,
    // and the whole message cut in its checksum.
    let bytes = sample_message(Dtype::F32, 0);
    let cut = |n: usize| match decode(&bytes[..n], &DecodeLimits::DEFAULT) {
        Err(CodecError::Truncated { what, offset, needed, available }) => (what, offset, needed, available),
        other => panic!("{n} bytes: {other:?}"),
    };
    assert_eq!(cut(5), ("version".to_string(), 4, 2, 1));
    assert_eq!(cut(10), ("the header".to_string(), 0, HEADER_LEN as u64, 10));
    let n = bytes.len() - 1;
    assert_eq!(cut(n), ("the message".to_string(), 0, bytes.len() as u64, n));
}

#[test]
fn trailing_bytes_are_invalid() {
    let mut bytes = sample_message(Dtype::F32, 0);
    bytes.push(0);
    assert!(matches!(decode(&bytes, &DecodeLimits::DEFAULT), Err(CodecError::InvalidMessage(_))));
}

#[test]
fn wrong_magic_and_unknown_version() {
    let mut bytes = sample_message(Dtype::Int8, 0);
    bytes[0] = b'X';
    assert!(matches!(decode(&bytes, &DecodeLimits::DEFAULT), Err(CodecError::BadMagic { .. })));
    assert!(matches!(decode(b"PK\x03", &DecodeLimits::DEFAULT), Err(CodecError::BadMagic { .. })));
    // Shown as text (what `rsdfm decode` of a text file prints), not as lists of numbers.
    let text = decode(b"vm\n", &DecodeLimits::DEFAULT).unwrap_err().to_string();
    assert_eq!(text, r#"bad magic: expected "RSDF", found "vm\n""#);
    let binary = decode(b"PK\x03\x04rest", &DecodeLimits::DEFAULT).unwrap_err().to_string();
    assert_eq!(binary, r#"bad magic: expected "RSDF", found "PK\x03\x04""#);
    let mut bytes = sample_message(Dtype::Int8, 0);
    bytes[4..6].copy_from_slice(&3u16.to_le_bytes());
    reseal(&mut bytes);
    assert!(matches!(
        decode(&bytes, &DecodeLimits::DEFAULT),
        Err(CodecError::UnsupportedVersion { found: 3, supported: 2 })
    ));
}

#[test]
fn huge_tensor_claims_exceed_limits_without_allocating() {
    // First tensor's first dimension sits after the header, the name length byte, "high", dtype and ndim.
    let dim_at = HEADER_LEN + 1 + 4 + 1 + 1;
    let mut bytes = sample_message(Dtype::F32, 0);
    for d in 0..3 {
        bytes[dim_at + 4 * d..dim_at + 4 * d + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    }
    // ~8·10²⁸ values: any attempt to allocate them would abort the test process.
    assert!(matches!(decode(&bytes, &DecodeLimits::DEFAULT), Err(CodecError::LimitExceeded { .. })));
    assert!(matches!(
        decode(&bytes[..dim_at + 12], &DecodeLimits::DEFAULT),
        Err(CodecError::LimitExceeded { .. })
    ));

    let mut bytes = sample_message(Dtype::F32, 0);
    bytes[108..116].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
    assert!(matches!(decode(&bytes, &DecodeLimits::DEFAULT), Err(CodecError::LimitExceeded { .. })));

    let tight = DecodeLimits { max_tensor_elements: 100, ..DecodeLimits::default() };
    let bytes = sample_message(Dtype::F32, 0);
    assert!(matches!(decode(&bytes, &tight), Err(CodecError::LimitExceeded { .. })));
    let few = DecodeLimits { max_tensors: 1, ..DecodeLimits::default() };
    match decode(&bytes, &few) {
        Err(CodecError::LimitExceeded { what, limit: 1 }) => assert_eq!(what, "2 tensors"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn structural_errors_are_invalid_message() {
    let cases: [(usize, u8); 4] = [
        (6, 0x02),                       // unknown flag bit
        (HEADER_LEN + 1 + 4, 9),         // unknown dtype code
        (HEADER_LEN + 1 + 4 + 1, 0),     // zero dimensions
        (HEADER_LEN + 1 + 4 + 1 + 1, 0), // a zero-sized dimension
    ];
    for (offset, value) in cases {
        let mut bytes = sample_message(Dtype::F32, 0);
        bytes[offset] = value;
        reseal(&mut bytes);
        assert!(
            matches!(decode(&bytes, &DecodeLimits::DEFAULT), Err(CodecError::InvalidMessage(_))),
            "offset {offset}"
        );
    }
    // A non-finite grid behind a valid checksum.
    let mut bytes = sample_message(Dtype::F32, 0);
    bytes[92..100].copy_from_slice(&f64::NAN.to_le_bytes());
    reseal(&mut bytes);
    assert!(matches!(decode(&bytes, &DecodeLimits::DEFAULT), Err(CodecError::InvalidMessage(_))));
    // An int8 scale of zero behind a valid checksum.
    let mut bytes = sample_message(Dtype::Int8, 0);
    let scales_at = HEADER_LEN + (1 + 4 + 1 + 1 + 12 + 8) + (1 + 3 + 1 + 1 + 12 + 8);
    bytes[scales_at..scales_at + 4].copy_from_slice(&0f32.to_le_bytes());
    reseal(&mut bytes);
    assert!(matches!(decode(&bytes, &DecodeLimits::DEFAULT), Err(CodecError::InvalidMessage(_))));
}

#[test]
fn ten_thousand_single_byte_flips_give_typed_errors() {
    let messages: Vec<Vec<u8>> =
        DTYPES.iter().flat_map(|&d| [sample_message(d, 0), sample_message(d, 3)]).collect();
    let checksum_errors = checksum_errors_over_flips(&messages, 11, 10_000);
    assert!(checksum_errors > 8_000, "{checksum_errors}");
}

#[test]
fn header_only_decode_skips_the_payload() {
    let bytes = sample_message(Dtype::Int8, 3);
    let info = decode_header(&bytes, &DecodeLimits::DEFAULT).unwrap();
    let names: Vec<_> = info.tensors.iter().map(|t| (t.name.as_str(), t.dtype, t.shape.clone())).collect();
    assert_eq!(names, [("high", Dtype::Int8, vec![4, 8, 8]), ("low", Dtype::Int8, vec![4, 2, 2])]);
    assert_eq!(info.tensors[0].payload_bytes, 4 * 5 + 256);
}

/// 4096 cases per property unless `PROPTEST_CASES` asks for more (or fewer).
fn proptest_cases() -> u32 {
    std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(4096)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(proptest_cases()))]

    #[test]
    fn decode_of_arbitrary_bytes_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        prop_assert!(decode(&bytes, &DecodeLimits::DEFAULT).is_err());
    }

    #[test]
    fn decode_of_arbitrary_bytes_after_a_valid_preamble_never_panics(
        version in 1u8..=2,
        tail in proptest::collection::vec(any::<u8>(), 0..600),
    ) {
        // Magic and version valid, so the header, table and limit checks see the arbitrary bytes.
        let mut bytes = b"RSDF".to_vec();
        bytes.extend_from_slice(&[version, 0]);
        bytes.extend_from_slice(&tail);
        prop_assert!(decode(&bytes, &DecodeLimits::DEFAULT).is_err());
    }

    #[test]
    fn decode_of_damaged_messages_never_panics(
        dtype in 0u8..3,
        zstd in any::<bool>(),
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
        cut in any::<prop::sample::Index>(),
        reseal_crc in any::<bool>(),
    ) {
        let mut bytes = sample_message(Dtype::from_code(dtype).unwrap(), if zstd { 3 } else { 0 });
        for (at, value) in &edits {
            let i = at.index(bytes.len());
            bytes[i] = *value;
        }
        if reseal_crc {
            reseal(&mut bytes);
        }
        let n = cut.index(bytes.len() + 1);
        // Either a typed error or, if the edits were no-ops or only touched free values, a message.
        let _ = decode(&bytes[..n], &DecodeLimits::DEFAULT);
        let _ = decode(&bytes, &DecodeLimits::DEFAULT);
    }
}
