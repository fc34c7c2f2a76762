//! Helpers shared by the integration tests: a deterministic generator, sample messages, `.npy` I/O.
#![allow(dead_code)] // each test binary uses a different subset

use rsdfm_codec::{Dtype, EncodeOptions, Grid, Header, Pose, TensorView};

/// xorshift64*: a tiny deterministic generator, so fixtures and tests need no RNG crate.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform index below `n`.
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// The header of the sample messages (and the golden vectors).
pub fn sample_header() -> Header {
    Header {
        sender: 3,
        seq: 42,
        stamp_ns: 1_700_000_000_123_456_789,
        pose: Pose { x: 12.5, y: -3.25, yaw: 0.7 },
        altitude: 60.0,
        grid: Grid { x_min: -6.0, x_max: 6.0, y_min: -6.0, y_max: 6.0, resolution: 1.5 },
        window: 4,
    }
}

/// BEV-like values of `shape`: ReLU-sparse positives, some negatives, and channel 1 all zero.
pub fn feature_values(shape: &[usize], seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    let per_channel: usize = shape[1..].iter().product();
    (0..shape.iter().product::<usize>())
        .map(|i| {
            let channel = i / per_channel;
            let v = rng.range(-1.0, 3.0) * (channel as f64 + 0.5);
            if channel == 1 || (channel.is_multiple_of(2) && v < 0.0) {
                0.0
            } else {
                v as f32
            }
        })
        .collect()
}

/// The `high` [4, 8, 8] and `low` [4, 2, 2] tensors of the sample messages.
pub fn sample_tensors() -> Vec<(String, Vec<usize>, Vec<f32>)> {
    vec![
        ("high".to_string(), vec![4, 8, 8], feature_values(&[4, 8, 8], 1)),
        ("low".to_string(), vec![4, 2, 2], feature_values(&[4, 2, 2], 2)),
    ]
}

pub fn views(tensors: &[(String, Vec<usize>, Vec<f32>)]) -> Vec<TensorView<'_>> {
    tensors.iter().map(|(name, shape, values)| TensorView { name, shape, values }).collect()
}

/// The sample message encoded with `dtype` and `zstd_level`.
pub fn sample_message(dtype: Dtype, zstd_level: i32) -> Vec<u8> {
    let tensors = sample_tensors();
    rsdfm_codec::encode(&sample_header(), &views(&tensors), EncodeOptions { dtype, zstd_level }).unwrap()
}

/// A little-endian float32 `.npy` (format 1.0) of `values` with `shape`.
pub fn npy_bytes(shape: &[usize], values: &[f32]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text =
        if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    // The magic (6) + version (2) + length (2) + header + '\n' is padded to a multiple of 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// `(shape, values)` of a float32 `.npy` written by [`npy_bytes`].
pub fn parse_npy(bytes: &[u8]) -> (Vec<usize>, Vec<f32>) {
    assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00", "not a version 1.0 .npy");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
    assert!(header.contains("'descr': '<f4'") && header.contains("'fortran_order': False"), "{header}");
    let shape_text = header.split("'shape': (").nth(1).unwrap().split(')').next().unwrap();
    let shape: Vec<usize> =
        shape_text.split(',').map(str::trim).filter(|s| !s.is_empty()).map(|s| s.parse().unwrap()).collect();
    let values: Vec<f32> = bytes[10 + header_len..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert_eq!(values.len(), shape.iter().product::<usize>());
    (shape, values)
}
