//! The kinds of wire format version 2: discrete dtypes, empty tensors and sparse maps — round trips,
//! the version each message is labelled with, every rule a decoder checks, limits, damaged bytes and
//! signed envelopes around them.

mod common;

use common::{
    checksum_errors_over_flips, feature_values, kind_samples, sample_header, sparse_sample, tensors_of, Rng,
    Sample,
};
use proptest::prelude::*;
#[cfg(feature = "auth")]
use rsdfm_codec::auth::{self, open, sign_message, EnvelopeLimits, Expect, Roster, SigningKey};
use rsdfm_codec::sparse::cells_dtype;
use rsdfm_codec::wire::HEADER_LEN;
use rsdfm_codec::{
    decode, decode_header, encode, CodecError, DecodeLimits, Dtype, Grid, Header, Tensor, TensorData,
    TensorValues,
};

/// Rewrites the CRC trailer after a deliberate edit, so the edit itself is what the decoder sees.
fn reseal(message: &mut [u8]) {
    let n = message.len();
    let crc = crc32fast::hash(&message[..n - 4]);
    message[n - 4..].copy_from_slice(&crc.to_le_bytes());
}

/// The message of `samples` on `header`, real tensors as `quant`, raw payload.
fn message_of(header: &Header, samples: &[Sample], quant: Dtype) -> Result<Vec<u8>, CodecError> {
    encode(header, &tensors_of(samples, quant), 0)
}

/// Offset of the raw payload of an uncompressed message: it ends 4 bytes before the end.
fn payload_start(message: &[u8]) -> usize {
    message.len()
        - 4
        - decode_header(message, &DecodeLimits::DEFAULT)
            .unwrap()
            .tensors
            .iter()
            .map(|t| t.payload_bytes)
            .sum::<usize>()
}

/// The sample header with a square grid of `side × side` cells (1.5 m each).
fn header_with_side(side: usize) -> Header {
    let half = 0.75 * side as f64;
    Header { grid: Grid::new(-half, half, -half, half, 1.5).unwrap(), ..sample_header() }
}

/// A sparse map `name` of `dense` `[C, Y, X]` at the cells of `mask` `[Y, X]`, the cells in the form
/// [`cells_dtype`] prescribes: the gather an encoder does, written out independently of the crate.
fn gathered(
    name: &str,
    dense: &[f32],
    channels: usize,
    (rows, cols): (usize, usize),
    mask: &[bool],
) -> Vec<Sample> {
    let cells = rows * cols;
    let indices: Vec<u32> = (0..cells as u32).filter(|&i| mask[i as usize]).collect();
    let values: Vec<f32> =
        (0..channels).flat_map(|c| indices.iter().map(move |&i| dense[c * cells + i as usize])).collect();
    let count = indices.len();
    let cells_sample = match cells_dtype(cells, count) {
        Dtype::U32 => (format!("{name}.cells"), vec![count], TensorValues::U32(indices)),
        _ => (format!("{name}.cells"), vec![rows, cols], TensorValues::Bits(mask.to_vec())),
    };
    vec![cells_sample, (format!("{name}.values"), vec![channels, count], TensorValues::Real(values))]
}

fn is_invalid(result: Result<impl std::fmt::Debug, CodecError>) -> bool {
    matches!(result, Err(CodecError::InvalidMessage(_)))
}

fn is_encode_error(result: Result<Vec<u8>, CodecError>) -> bool {
    matches!(result, Err(CodecError::Encode(_)))
}

#[test]
fn every_kind_round_trips_and_lossless_values_come_back_exactly() {
    for (stem, quant, zstd_level, samples) in kind_samples() {
        let bytes = encode(&sample_header(), &tensors_of(&samples, quant), zstd_level).unwrap();
        let message = decode(&bytes, &DecodeLimits::DEFAULT).unwrap();
        assert_eq!(decode_header(&bytes, &DecodeLimits::DEFAULT).unwrap(), message.info, "{stem}");
        assert_eq!(message.tensors.len(), samples.len(), "{stem}");
        for ((name, shape, values), decoded) in samples.iter().zip(&message.tensors) {
            assert_eq!((&decoded.name, &decoded.shape), (name, shape), "{stem}");
            match (values, quant) {
                (TensorValues::Real(v), Dtype::F16 | Dtype::Int8) => {
                    let got = decoded.values.real().unwrap();
                    assert!(v.iter().zip(got).all(|(a, b)| (a - b).abs() < 0.05), "{stem}.{name}");
                }
                _ => assert_eq!(&decoded.values, values, "{stem}.{name}"),
            }
        }
        let sparse = &message.info.sparse_maps;
        if stem.starts_with("sparse") {
            assert_eq!(sparse.len(), 1, "{stem}");
            let count = samples[1].1[1];
            assert_eq!((sparse[0].name.as_str(), sparse[0].channels, sparse[0].count), ("feat", 4, count));
            assert_eq!(sparse[0].grid_shape, (8, 8));
        } else {
            assert!(sparse.is_empty(), "{stem}");
        }
    }
}

#[test]
fn the_bytes_are_those_of_the_spec() {
    // labels [3] u8 = 0, 1, 2 are the last 3 payload bytes of the box list; an empty list has no payload.
    let (_, _, _, boxes) = &kind_samples()[0];
    let bytes = message_of(&sample_header(), boxes, Dtype::F32).unwrap();
    assert_eq!(&bytes[bytes.len() - 7..bytes.len() - 4], &[0, 1, 2]);
    assert_eq!(bytes[4..6], 2u16.to_le_bytes());
    let (_, _, _, empty) = &kind_samples()[1];
    let empty = message_of(&sample_header(), empty, Dtype::F32).unwrap();
    assert_eq!(payload_start(&empty), empty.len() - 4);
    // The first table entry of the empty list: "boxes", f32, 2 dimensions [0, 9], 0 bytes.
    let entry = &empty[HEADER_LEN..HEADER_LEN + 1 + 5 + 2 + 8 + 8];
    let expected: Vec<u8> =
        [&[5u8][..], b"boxes", &[0, 2], &0u32.to_le_bytes(), &9u32.to_le_bytes(), &0u64.to_le_bytes()]
            .concat();
    assert_eq!(entry, expected.as_slice());
    // A bitmap of cells 0, 7 and 9 of a 4 × 4 grid: bits least significant first.
    let mut mask = vec![false; 16];
    for i in [0, 7, 9] {
        mask[i] = true;
    }
    let sparse = gathered("m", &[1.0; 16], 1, (4, 4), &mask);
    let bytes = message_of(&header_with_side(4), &sparse, Dtype::F32).unwrap();
    let at = payload_start(&bytes);
    assert_eq!(&bytes[at..at + 2], &[0b1000_0001, 0b0000_0010]);
    // One cell of 16 × 16: the index list, 4 bytes (a bitmap would take 32).
    let mut mask = vec![false; 256];
    mask[200] = true;
    let sparse = gathered("m", &[1.0; 256], 1, (16, 16), &mask);
    let bytes = message_of(&header_with_side(16), &sparse, Dtype::F32).unwrap();
    let at = payload_start(&bytes);
    assert_eq!(&bytes[at..at + 4], &200u32.to_le_bytes());
}

#[test]
fn version_1_messages_keep_to_version_1_rules() {
    // A box list labelled version 1: u8 is a version-2 dtype.
    let (_, _, _, boxes) = &kind_samples()[0];
    let mut bytes = message_of(&sample_header(), boxes, Dtype::F32).unwrap();
    bytes[4..6].copy_from_slice(&1u16.to_le_bytes());
    reseal(&mut bytes);
    assert!(is_invalid(decode(&bytes, &DecodeLimits::DEFAULT)));
    // An empty f32 list labelled version 1: a zero dimension is version 2's.
    let empty = [("boxes".to_string(), vec![0, 9], TensorValues::Real(vec![]))];
    let mut bytes = message_of(&sample_header(), &empty, Dtype::F32).unwrap();
    assert_eq!(decode(&bytes, &DecodeLimits::DEFAULT).unwrap().info.version, 2);
    bytes[4..6].copy_from_slice(&1u16.to_le_bytes());
    reseal(&mut bytes);
    assert!(is_invalid(decode(&bytes, &DecodeLimits::DEFAULT)));
    // Version 1 had no sparse maps: an unpaired "x.values" is only a name there.
    let lone = [("x.valuez".to_string(), vec![1, 2], TensorValues::Real(vec![1.0, 2.0]))];
    let mut bytes = message_of(&sample_header(), &lone, Dtype::F32).unwrap();
    let z = HEADER_LEN + 1 + "x.value".len();
    assert_eq!(bytes[z], b'z');
    bytes[z] = b's';
    reseal(&mut bytes);
    assert_eq!(decode(&bytes, &DecodeLimits::DEFAULT).unwrap().tensors[0].name, "x.values");
    bytes[4..6].copy_from_slice(&2u16.to_le_bytes());
    reseal(&mut bytes);
    assert!(is_invalid(decode(&bytes, &DecodeLimits::DEFAULT)), "in version 2 it needs its x.cells");
    // Versions 0 and 3 are unknown.
    for version in [0u16, 3] {
        bytes[4..6].copy_from_slice(&version.to_le_bytes());
        reseal(&mut bytes);
        assert!(
            matches!(decode(&bytes, &DecodeLimits::DEFAULT), Err(CodecError::UnsupportedVersion { found, supported: 2 }) if found == version)
        );
    }
}

#[test]
fn sparse_map_payload_rules_are_checked_by_the_decoder() {
    // A bitmap with a cell more or less than the values hold.
    let bitmap = message_of(&sample_header(), &sparse_sample(20), Dtype::Int8).unwrap();
    let at = payload_start(&bitmap);
    for bit in [0u8, 3] {
        let mut bytes = bitmap.clone();
        bytes[at] ^= 1 << bit;
        reseal(&mut bytes);
        assert!(is_invalid(decode(&bytes, &DecodeLimits::DEFAULT)), "bit {bit}");
        decode_header(&bytes, &DecodeLimits::DEFAULT).unwrap(); // the count is a payload check
    }
    // Padding bits of a 3 × 3 bitmap (9 cells in 2 bytes, 7 bits of padding).
    let mask = [true, false, false, false, true, false, false, false, true];
    let sparse = gathered("m", &feature_values(&[2, 3, 3], 3), 2, (3, 3), &mask);
    let good = message_of(&header_with_side(3), &sparse, Dtype::F32).unwrap();
    let at = payload_start(&good);
    assert_eq!(&good[at..at + 2], &[0b0001_0001, 0b0000_0001]);
    decode(&good, &DecodeLimits::DEFAULT).unwrap();
    let mut bytes = good.clone();
    bytes[at + 1] |= 0b0100_0000;
    reseal(&mut bytes);
    assert!(is_invalid(decode(&bytes, &DecodeLimits::DEFAULT)));
    // Index lists out of order, repeated, or beyond the grid (16 × 16 = 256 cells, up to 7 indices).
    let mut mask = vec![false; 256];
    for i in [3, 40, 41, 255] {
        mask[i] = true;
    }
    let sparse = gathered("m", &feature_values(&[1, 16, 16], 4), 1, (16, 16), &mask);
    let good = message_of(&header_with_side(16), &sparse, Dtype::F32).unwrap();
    decode(&good, &DecodeLimits::DEFAULT).unwrap();
    let at = payload_start(&good);
    for (index, value) in [(1, 3u32), (1, 2), (3, 256), (3, u32::MAX)] {
        let mut bytes = good.clone();
        bytes[at + 4 * index..at + 4 * index + 4].copy_from_slice(&value.to_le_bytes());
        reseal(&mut bytes);
        assert!(is_invalid(decode(&bytes, &DecodeLimits::DEFAULT)), "index {index} = {value}");
    }
}

#[test]
fn sparse_map_table_rules_are_checked_by_encoder_and_decoder() {
    let header = sample_header();
    let [cells, values] = <[Sample; 2]>::try_from(sparse_sample(20)).unwrap();
    let real = |name: &str, shape: &[usize]| {
        let n = shape.iter().product();
        (name.to_string(), shape.to_vec(), TensorValues::Real(vec![0.5; n]))
    };
    let bad: Vec<(&str, Vec<Sample>)> = vec![
        ("values alone", vec![values.clone()]),
        (
            "no map name",
            vec![
                (".cells".into(), cells.1.clone(), cells.2.clone()),
                (".values".into(), values.1.clone(), values.2.clone()),
            ],
        ),
        ("cells alone", vec![cells.clone()]),
        ("values 1-D", vec![cells.clone(), real("feat.values", &[80])]),
        ("no channels", vec![cells.clone(), real("feat.values", &[0, 20])]),
        ("K differs", vec![cells.clone(), real("feat.values", &[4, 19])]),
        (
            "values u8",
            vec![cells.clone(), ("feat.values".into(), vec![4, 20], TensorValues::U8(vec![1; 80]))],
        ),
        ("bitmap not the grid", vec![("feat.cells".into(), vec![4, 16], cells.2.clone()), values.clone()]),
        (
            "cells as u8",
            vec![("feat.cells".into(), vec![8, 8], TensorValues::U8(vec![1; 64])), values.clone()],
        ),
        (
            "index list where the bitmap is smaller",
            vec![("feat.cells".into(), vec![20], TensorValues::U32((0..20).collect())), values.clone()],
        ),
    ];
    for (what, samples) in bad {
        assert!(is_encode_error(message_of(&header, &samples, Dtype::F32)), "{what}");
    }
    // A bitmap where the index list is smaller: one cell of 64.
    let [_, one_value] = <[Sample; 2]>::try_from(sparse_sample(1)).unwrap();
    let mut one = vec![false; 64];
    one[5] = true;
    let bitmap_of_one = vec![("feat.cells".into(), vec![8, 8], TensorValues::Bits(one)), one_value];
    assert!(is_encode_error(message_of(&header, &bitmap_of_one, Dtype::F32)));
    // The decoder counts the cells a bitmap sets: a valid message with the K of its values changed.
    let mut bytes = message_of(&header, &sparse_sample(20), Dtype::F32).unwrap();
    let values_k = HEADER_LEN + (1 + 10 + 2 + 8 + 8) + (1 + 11 + 2 + 4);
    assert_eq!(bytes[values_k..values_k + 4], 20u32.to_le_bytes());
    bytes[values_k..values_k + 4].copy_from_slice(&10u32.to_le_bytes());
    let values_len_at = values_k + 4;
    bytes[values_len_at..values_len_at + 8].copy_from_slice(&(4 * 4 * 10u64).to_le_bytes());
    // Drop the last 40 values (and the CRC, resealed below) and fix the raw and stored payload lengths.
    let raw = 8 + 4 * 4 * 10;
    bytes.truncate(bytes.len() - 4 - 4 * 4 * 10);
    bytes.extend_from_slice(&[0; 4]);
    bytes[108..116].copy_from_slice(&(raw as u64).to_le_bytes());
    bytes[116..124].copy_from_slice(&(raw as u64).to_le_bytes());
    reseal(&mut bytes);
    // K = 10 values with 20 cells set: the table is consistent, the payload is not.
    decode_header(&bytes, &DecodeLimits::DEFAULT).unwrap();
    assert!(is_invalid(decode(&bytes, &DecodeLimits::DEFAULT)));
}

#[test]
fn limits_bound_blobs_and_the_dense_maps_sparse_ones_stand_for() {
    // A u8 label list claiming 2³⁰ values: refused before anything is allocated.
    let (_, _, _, boxes) = &kind_samples()[0];
    let mut bytes = message_of(&sample_header(), boxes, Dtype::F32).unwrap();
    let labels_dim = bytes.len() - 4 - (4 * 27 + 4 * 3 + 3) - 8 - 4;
    assert_eq!(bytes[labels_dim..labels_dim + 4], 3u32.to_le_bytes());
    bytes[labels_dim..labels_dim + 4].copy_from_slice(&(1u32 << 30).to_le_bytes());
    assert!(matches!(decode(&bytes, &DecodeLimits::DEFAULT), Err(CodecError::LimitExceeded { .. })));
    // A sparse map stands for its dense [C, Y, X]: 4 × 8 × 8 = 256 values.
    let sparse = message_of(&sample_header(), &sparse_sample(20), Dtype::F32).unwrap();
    for (max, ok) in [(256, true), (255, false)] {
        let limits = DecodeLimits { max_tensor_elements: max, ..DecodeLimits::default() };
        let result = decode(&sparse, &limits);
        assert_eq!(result.is_ok(), ok, "{max}: {result:?}");
        assert!(ok || matches!(result, Err(CodecError::LimitExceeded { .. })));
    }
    // A u8 blob is one value a byte.
    let blob = [("image".to_string(), vec![300], TensorValues::U8(vec![7; 300]))];
    let bytes = message_of(&sample_header(), &blob, Dtype::F32).unwrap();
    let tight = DecodeLimits { max_tensor_elements: 299, ..DecodeLimits::default() };
    assert!(matches!(decode(&bytes, &tight), Err(CodecError::LimitExceeded { .. })));
}

#[test]
fn encode_rejects_discrete_dtypes_for_real_values_and_mismatched_lengths() {
    let header = sample_header();
    let values = [1.0f32, 2.0];
    for dtype in [Dtype::U8, Dtype::U32, Dtype::Bits] {
        let tensor = Tensor { name: "t", shape: &[2], data: TensorData::Real { values: &values, dtype } };
        assert!(is_encode_error(encode(&header, &[tensor], 0)), "{dtype:?}");
    }
    let short = Tensor { name: "t", shape: &[3], data: TensorData::U8(&[1, 2]) };
    assert!(is_encode_error(encode(&header, &[short], 0)));
    let bits = Tensor { name: "t", shape: &[2, 2], data: TensorData::Bits(&[true; 3]) };
    assert!(is_encode_error(encode(&header, &[bits], 0)));
    let empty = Tensor { name: "t", shape: &[0, 0, 0, 0], data: TensorData::U32(&[]) };
    let message = decode(&encode(&header, &[empty], 0).unwrap(), &DecodeLimits::DEFAULT).unwrap();
    assert_eq!((message.tensors[0].shape.as_slice(), message.info.version), (&[0, 0, 0, 0][..], 2));
}

#[test]
fn every_truncation_of_every_kind_is_truncated_and_byte_flips_are_typed_errors() {
    let messages: Vec<Vec<u8>> = kind_samples()
        .iter()
        .map(|(_, quant, zstd_level, samples)| {
            encode(&sample_header(), &tensors_of(samples, *quant), *zstd_level).unwrap()
        })
        .collect();
    for bytes in &messages {
        for n in 0..bytes.len() {
            assert!(
                matches!(decode(&bytes[..n], &DecodeLimits::DEFAULT), Err(CodecError::Truncated { .. })),
                "cut at {n}"
            );
        }
    }
    let checksum_errors = checksum_errors_over_flips(&messages, 21, 10_000);
    // These messages are small, so lengths, counts and codes take a larger share of their bytes.
    assert!(checksum_errors > 6_000, "{checksum_errors}");
}

#[cfg(feature = "auth")]
#[test]
fn a_signed_envelope_carries_a_version_2_message() {
    let key = SigningKey::from_seed(&[5; 32]);
    let mut roster = Roster::new();
    roster.insert(3, &key.public_key()).unwrap();
    let message = message_of(&sample_header(), &sparse_sample(20), Dtype::F16).unwrap();
    let envelope = sign_message(&message, "uav/3/collab", &auth::NO_SESSION, &key).unwrap();
    let signed = open(&envelope, &roster, &Expect::default(), &EnvelopeLimits::default()).unwrap();
    assert_eq!(signed.body, message.as_slice());
    assert_eq!(decode(signed.body, &DecodeLimits::DEFAULT).unwrap().info.version, 2);
}

/// 4096 cases per property unless `PROPTEST_CASES` asks for more (or fewer).
fn proptest_cases() -> u32 {
    std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(4096)
}

/// Discrete values of `dtype` (u8, u32 or bits) for `n` elements from `seed`.
fn discrete_values(dtype: Dtype, n: usize, seed: u64) -> TensorValues {
    let mut rng = Rng::new(seed);
    match dtype {
        Dtype::U8 => TensorValues::U8((0..n).map(|_| rng.next_u64() as u8).collect()),
        Dtype::U32 => TensorValues::U32((0..n).map(|_| rng.next_u64() as u32).collect()),
        _ => TensorValues::Bits((0..n).map(|_| rng.next_u64() & 1 == 1).collect()),
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(proptest_cases()))]

    #[test]
    fn discrete_tensors_of_any_shape_round_trip_exactly(
        shape in proptest::collection::vec(0usize..7, 1..=4),
        code in 3u8..6,
        seed in any::<u64>(),
        zstd in any::<bool>(),
    ) {
        let dtype = Dtype::from_code(code).unwrap();
        let values = discrete_values(dtype, shape.iter().product(), seed);
        let samples = [("t".to_string(), shape.clone(), values.clone())];
        let bytes = encode(&sample_header(), &tensors_of(&samples, Dtype::F32), if zstd { 3 } else { 0 }).unwrap();
        let message = decode(&bytes, &DecodeLimits::DEFAULT).unwrap();
        prop_assert_eq!(message.info.version, 2);
        prop_assert_eq!(&message.tensors[0].shape, &shape);
        prop_assert_eq!(&message.tensors[0].values, &values);
        prop_assert_eq!(message.info.tensors[0].payload_bytes, dtype.encoded_len(1, values.len()).unwrap());
    }

    #[test]
    fn sparse_maps_of_any_density_round_trip_in_the_smaller_form(
        rows in 1usize..24,
        cols in 1usize..24,
        channels in 1usize..4,
        density in 0.0f64..=1.0,
        seed in any::<u64>(),
    ) {
        let mut rng = Rng::new(seed);
        let cells = rows * cols;
        let mask: Vec<bool> = (0..cells).map(|_| rng.uniform() < density).collect();
        let dense = feature_values(&[channels, rows, cols], seed);
        let half = |n: usize| 0.75 * n as f64;
        let header = Header {
            grid: Grid::new(-half(cols), half(cols), -half(rows), half(rows), 1.5).unwrap(),
            ..sample_header()
        };
        let sparse = gathered("m", &dense, channels, (rows, cols), &mask);
        let bytes = message_of(&header, &sparse, Dtype::F32).unwrap();
        let message = decode(&bytes, &DecodeLimits::DEFAULT).unwrap();
        let count = mask.iter().filter(|&&m| m).count();
        let cells_spec = &message.info.tensors[0];
        prop_assert_eq!(cells_spec.payload_bytes, (4 * count).min(cells.div_ceil(8)));
        prop_assert_eq!(&message.tensors[0].values, &sparse[0].2);
        prop_assert_eq!(&message.tensors[1].values, &sparse[1].2);
        // Scattered back, the sent cells hold the dense values.
        let indices: Vec<usize> = match &message.tensors[0].values {
            TensorValues::Bits(m) => (0..cells).filter(|&i| m[i]).collect(),
            TensorValues::U32(i) => i.iter().map(|&i| i as usize).collect(),
            other => panic!("cells as {other:?}"),
        };
        let values = message.tensors[1].values.real().unwrap();
        for (j, &i) in indices.iter().enumerate() {
            for c in 0..channels {
                prop_assert_eq!(values[c * count + j], dense[c * cells + i]);
            }
        }
    }

    #[test]
    fn decode_of_damaged_kind_messages_never_panics(
        which in any::<prop::sample::Index>(),
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
        cut in any::<prop::sample::Index>(),
        reseal_crc in any::<bool>(),
    ) {
        let samples = kind_samples();
        let (_, quant, zstd_level, tensors) = &samples[which.index(samples.len())];
        let mut bytes = encode(&sample_header(), &tensors_of(tensors, *quant), *zstd_level).unwrap();
        for (at, value) in &edits {
            let i = at.index(bytes.len());
            bytes[i] = *value;
        }
        if reseal_crc {
            reseal(&mut bytes);
        }
        let n = cut.index(bytes.len() + 1);
        let _ = decode(&bytes[..n], &DecodeLimits::DEFAULT);
        let _ = decode(&bytes, &DecodeLimits::DEFAULT);
    }
}
