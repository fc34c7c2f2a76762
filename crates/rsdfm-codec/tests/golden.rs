//! Golden vectors in `fixtures/wire/` pin the wire format: each committed message must decode to the
//! committed arrays, and encoding the committed inputs must reproduce it byte for byte.
//!
//! `RSDFM_REGEN_GOLDEN=1 cargo test -p rsdfm-codec --test golden` rewrites the fixtures (only do this
//! together with a format version bump and a docs/wire-format.md update).
//!
//! These are version-1 messages, and stay so under version 2: an encoder labels a message with the
//! lowest version whose rules it meets (wire-format.md §10), and `high`/`low` maps meet version 1's.
//! `golden_kinds.rs` pins the kinds of version 2.

mod common;

use common::{npy_bytes, parse_npy, reals, sample_header, sample_tensors};
use rsdfm_codec::{decode, encode, CodecError, DecodeLimits, Dtype};
use std::path::PathBuf;

/// The version the vectors carry.
const VERSION: u16 = 1;

/// `(file stem, dtype, zstd level)` of every golden vector.
const CASES: [(&str, Dtype, i32); 6] = [
    ("f32", Dtype::F32, 0),
    ("f32_zstd", Dtype::F32, 3),
    ("f16", Dtype::F16, 0),
    ("f16_zstd", Dtype::F16, 3),
    ("int8", Dtype::Int8, 0),
    ("int8_zstd", Dtype::Int8, 3),
];

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/wire")
}

fn manifest() -> String {
    let h = sample_header();
    let cases: Vec<String> = CASES
        .iter()
        .map(|(stem, dtype, level)| {
            format!(
                "    {{\"file\": \"{stem}.bin\", \"quant\": \"{}\", \"zstd_level\": {level}}}",
                dtype.name()
            )
        })
        .collect();
    let tensors: Vec<String> = sample_tensors().iter().map(|(name, _, _)| format!("\"{name}\"")).collect();
    format!(
        "{{\n  \"format_version\": {},\n  \"header\": {{\"sender\": {}, \"seq\": {}, \"stamp_ns\": {}, \
         \"pose\": {:?}, \"altitude\": {:?}, \"grid\": {:?}, \"window\": {}}},\n  \"tensors\": [{}],\n  \
         \"inputs\": \"input.<tensor>.npy\",\n  \"decoded\": \"<stem>.<tensor>.npy\",\n  \"vectors\": [\n{}\n  ]\n}}\n",
        VERSION,
        h.sender,
        h.seq,
        h.stamp_ns,
        h.pose.to_array(),
        h.altitude,
        h.grid.to_array(),
        h.window,
        tensors.join(", "),
        cases.join(",\n")
    )
}

fn regenerate() {
    let dir = fixtures();
    std::fs::create_dir_all(&dir).unwrap();
    let tensors = sample_tensors();
    for (name, shape, values) in &tensors {
        std::fs::write(dir.join(format!("input.{name}.npy")), npy_bytes(shape, values)).unwrap();
    }
    for (stem, dtype, zstd_level) in CASES {
        let bytes = encode(&sample_header(), &reals(&tensors, dtype), zstd_level).unwrap();
        for tensor in decode(&bytes, &DecodeLimits::DEFAULT).unwrap().tensors {
            std::fs::write(
                dir.join(format!("{stem}.{}.npy", tensor.name)),
                npy_bytes(&tensor.shape, tensor.values.real().unwrap()),
            )
            .unwrap();
        }
        std::fs::write(dir.join(format!("{stem}.bin")), bytes).unwrap();
    }
    std::fs::write(dir.join("manifest.json"), manifest()).unwrap();
}

fn read(name: &str) -> Vec<u8> {
    let path = fixtures().join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn golden_vectors_decode_to_the_committed_arrays_and_re_encode_byte_for_byte() {
    if std::env::var_os("RSDFM_REGEN_GOLDEN").is_some() {
        regenerate();
    }
    assert_eq!(String::from_utf8(read("manifest.json")).unwrap(), manifest());
    let inputs: Vec<(String, Vec<usize>, Vec<f32>)> = sample_tensors()
        .into_iter()
        .map(|(name, _, _)| {
            let (shape, values) = parse_npy(&read(&format!("input.{name}.npy")));
            (name, shape, values)
        })
        .collect();
    assert_eq!(inputs, sample_tensors(), "committed inputs differ from the generator");
    for (stem, dtype, zstd_level) in CASES {
        let golden = read(&format!("{stem}.bin"));
        assert!(golden.len() < 4096, "{stem}: keep golden vectors small");
        let message = decode(&golden, &DecodeLimits::DEFAULT).unwrap();
        assert_eq!(message.info.header, sample_header(), "{stem}");
        assert_eq!(message.info.version, VERSION, "{stem}");
        assert_eq!(message.info.compressed, zstd_level > 0, "{stem}");
        for tensor in &message.tensors {
            let (shape, values) = parse_npy(&read(&format!("{stem}.{}.npy", tensor.name)));
            assert_eq!(tensor.shape, shape, "{stem}.{}", tensor.name);
            let decoded = tensor.values.real().unwrap();
            let same_bits = decoded.iter().zip(&values).all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same_bits, "{stem}.{}: decoded values differ from the fixture", tensor.name);
        }
        for n in 0..golden.len() {
            let result = decode(&golden[..n], &DecodeLimits::DEFAULT);
            assert!(matches!(result, Err(CodecError::Truncated { .. })), "{stem} cut at {n}: {result:?}");
        }
        let encoded = encode(&sample_header(), &reals(&inputs, dtype), zstd_level).unwrap();
        assert!(encoded == golden, "{stem}: re-encoding the inputs changed the bytes");
    }
}
