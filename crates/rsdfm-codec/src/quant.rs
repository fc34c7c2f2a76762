//! Tensor encodings of the wire format (docs/wire-format.md §4).
//!
//! A tensor of shape `[C, ...]` (channel axis first) with `N` values per channel is stored as:
//! - [`Dtype::F32`]: `C·N` IEEE binary32 values, little-endian (lossless);
//! - [`Dtype::F16`]: `C·N` IEEE binary16 values, little-endian, rounded to nearest-even;
//! - [`Dtype::Int8`]: per channel affine, `C` f32 scales, then `C` i8 zero points, then `C·N` i8 codes;
//!   `x̂ = scale · (q − zero_point)`.
//!
//! Int8 scheme, for channel values with `lo = min(min x, 0)` and `hi = max(max x, 0)` (the range is
//! widened to contain 0 so that zero — common in BEV features — is exact):
//! `scale = (hi − lo) / 255` rounded up to the next f32 (1 when `hi = lo = 0`),
//! `zero_point = −128 − round(lo / scale)` (f64, half away from zero),
//! `q = clamp(round_half_even(x · (1 / scale) + zero_point), −128, 127)` evaluated in f32.
//! Every value then satisfies `|x − x̂| ≤ scale / 2` up to f32 rounding (below `10⁻⁴ · scale`).

use crate::error::{CodecError, Result};
use half::f16;
use rayon::prelude::*;

/// The storage type of one tensor on the wire; the discriminant is the wire code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Dtype {
    F32 = 0,
    F16 = 1,
    Int8 = 2,
}

impl Dtype {
    /// The dtype with wire code `code`.
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(Dtype::F32),
            1 => Some(Dtype::F16),
            2 => Some(Dtype::Int8),
            _ => None,
        }
    }

    /// The dtype named `name` (`"f32"`, `"f16"` or `"int8"`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "f32" => Some(Dtype::F32),
            "f16" => Some(Dtype::F16),
            "int8" => Some(Dtype::Int8),
            _ => None,
        }
    }

    /// `"f32"`, `"f16"` or `"int8"`.
    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "f32",
            Dtype::F16 => "f16",
            Dtype::Int8 => "int8",
        }
    }

    /// Bytes the encoding of a tensor with `channels` channels and `elements` values takes, or `None`
    /// on overflow.
    pub fn encoded_len(self, channels: usize, elements: usize) -> Option<usize> {
        match self {
            Dtype::F32 => elements.checked_mul(4),
            Dtype::F16 => elements.checked_mul(2),
            Dtype::Int8 => channels.checked_mul(5)?.checked_add(elements),
        }
    }
}

/// Appends the encoding of `values` (`channels` equal-length channels, channel-major) to `out`.
///
/// Fails with [`CodecError::Encode`] on a non-finite value, or an f16 value outside the f16 range.
pub fn encode_into(
    dtype: Dtype,
    channels: usize,
    values: &[f32],
    name: &str,
    out: &mut Vec<u8>,
) -> Result<()> {
    let non_finite = |index: usize| {
        CodecError::Encode(format!(
            "tensor '{name}' has a non-finite value {} at flat index {index}",
            values[index]
        ))
    };
    // Int8 checks finiteness in the same sweep that finds each channel's range.
    if dtype != Dtype::Int8 {
        if let Some(index) = first_non_finite(values) {
            return Err(non_finite(index));
        }
    }
    let start = out.len();
    let len = dtype
        .encoded_len(channels, values.len())
        .ok_or_else(|| CodecError::Encode(format!("tensor '{name}' is too large")))?;
    out.resize(start + len, 0);
    let dst = &mut out[start..];
    match dtype {
        Dtype::F32 => {
            dst.par_chunks_mut(4 * 4096).zip(values.par_chunks(4096)).for_each(|(d, v)| {
                for (b, x) in d.chunks_exact_mut(4).zip(v) {
                    b.copy_from_slice(&x.to_le_bytes());
                }
            });
        }
        Dtype::F16 => {
            let overflow = dst
                .par_chunks_mut(2 * 4096)
                .zip(values.par_chunks(4096))
                .map(|(d, v)| {
                    let mut overflow = None;
                    for (b, &x) in d.chunks_exact_mut(2).zip(v) {
                        let h = f16::from_f32(x);
                        if h.is_infinite() && overflow.is_none() {
                            overflow = Some(x);
                        }
                        b.copy_from_slice(&h.to_le_bytes());
                    }
                    overflow
                })
                .find_any(|o| o.is_some())
                .flatten();
            if let Some(x) = overflow {
                out.truncate(start);
                return Err(CodecError::Encode(format!(
                    "tensor '{name}' has a value {x} outside the f16 range (|x| < 65520)"
                )));
            }
        }
        Dtype::Int8 => {
            if !encode_int8(channels, values, dst) {
                out.truncate(start);
                let index = first_non_finite(values).expect("a channel reported a non-finite value");
                return Err(non_finite(index));
            }
        }
    }
    Ok(())
}

/// Index of the first NaN or infinity, if any.
fn first_non_finite(values: &[f32]) -> Option<usize> {
    const LANES: usize = 16;
    // x · 0 is ±0 for finite x and NaN otherwise; independent lanes let the scan vectorise.
    let has_non_finite = values.par_chunks(1 << 14).any(|block| {
        let mut acc = [0.0f32; LANES];
        let chunks = block.chunks_exact(LANES);
        let rest = chunks.remainder();
        for chunk in chunks {
            let chunk: &[f32; LANES] = chunk.try_into().expect("chunks_exact yields LANES values");
            for i in 0..LANES {
                acc[i] += chunk[i] * 0.0;
            }
        }
        acc.iter().chain(rest).any(|v| !(v * 0.0 == 0.0))
    });
    if has_non_finite {
        values.iter().position(|v| !v.is_finite())
    } else {
        None
    }
}

/// Per-channel affine parameters `(scale, zero_point)` of the int8 scheme for one channel's values,
/// or `None` if one of them is not finite.
pub fn int8_params(values: &[f32]) -> Option<(f32, i8)> {
    let (lo, hi) = range_with_zero(values)?;
    Some(int8_params_of_range(lo, hi))
}

/// [`int8_params`] of a channel whose values span `[lo, hi]` (`lo ≤ 0 ≤ hi`, both finite).
fn int8_params_of_range(lo: f32, hi: f32) -> (f32, i8) {
    let range = f64::from(hi) - f64::from(lo);
    if range == 0.0 {
        return (1.0, -128);
    }
    // At least the smallest normal f32, so that 1 / scale stays finite for subnormal ranges.
    let mut scale = ((range / 255.0) as f32).max(f32::MIN_POSITIVE);
    if f64::from(scale) * 255.0 < range {
        // Round up to the next f32 so that 255 steps cover [lo, hi]; scale is positive and finite.
        scale = f32::from_bits(scale.to_bits() + 1);
    }
    // lo / scale ∈ [−255, 0], so the zero point lies in [−128, 127].
    let zero_point = -128.0 - (f64::from(lo) / f64::from(scale)).round();
    (scale, zero_point as i8)
}

/// `(min(min x, 0), max(max x, 0))`, or `None` if a value is not finite; one sweep in 16 independent
/// lanes so that it vectorises.
fn range_with_zero(values: &[f32]) -> Option<(f32, f32)> {
    const LANES: usize = 16;
    let (mut lo, mut hi, mut nan_if_non_finite) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
    let chunks = values.chunks_exact(LANES);
    let rest = chunks.remainder();
    for chunk in chunks {
        let chunk: &[f32; LANES] = chunk.try_into().expect("chunks_exact yields LANES values");
        for i in 0..LANES {
            lo[i] = lo[i].min(chunk[i]);
            hi[i] = hi[i].max(chunk[i]);
            // x · 0 is ±0 for finite x and NaN for ±∞ and NaN (which min/max would skip).
            nan_if_non_finite[i] += chunk[i] * 0.0;
        }
    }
    if nan_if_non_finite.iter().chain(rest).any(|v| !(v * 0.0 == 0.0)) {
        return None;
    }
    let fold =
        |lanes: &[f32], pick: fn(f32, f32) -> f32| lanes.iter().chain(rest).fold(0.0f32, |a, &b| pick(a, b));
    Some((fold(&lo, f32::min), fold(&hi, f32::max)))
}

/// 2²³: adding it to a float in [0, 2²²) rounds it to an integer (half to even) held in the low
/// mantissa bits.
const ROUNDING_BIAS: f32 = 8_388_608.0;

/// The int8 code of `x`: `clamp(round_half_even(x · inv_scale + zero_point), −128, 127)` in f32.
#[inline]
fn quantise_int8(x: f32, inv_scale: f32, offset: f32) -> i8 {
    // offset = zero_point + 512 puts the code range at [384, 639]; clamping there and adding 2²³ leaves
    // the rounded code + 512 in the low 10 mantissa bits (a form that vectorises).
    let biased = (x * inv_scale + offset).clamp(384.0, 639.0) + ROUNDING_BIAS;
    ((biased.to_bits() & 0x3FF) as i32 - 512) as i8
}

/// Writes the int8 encoding of `values` into `dst` (exactly [`Dtype::encoded_len`] long); `false` if a
/// value is not finite (`dst` is then partly written).
///
/// Each channel is swept twice back to back, for its range and then for its codes, so the second sweep
/// reads a channel that is still in cache: one pass over the input from memory.
fn encode_int8(channels: usize, values: &[f32], dst: &mut [u8]) -> bool {
    if channels == 0 {
        return true;
    }
    let per_channel = values.len() / channels;
    let (params_bytes, codes) = dst.split_at_mut(5 * channels);
    let params: Option<Vec<(f32, i8)>> = if per_channel == 0 {
        Some(vec![int8_params_of_range(0.0, 0.0); channels])
    } else {
        codes
            .par_chunks_mut(per_channel)
            .zip(values.par_chunks(per_channel))
            .map(|(q, x)| {
                let (scale, zero_point) = int8_params(x)?;
                let inv_scale = 1.0 / scale;
                let offset = f32::from(zero_point) + 512.0;
                for (q, &x) in q.iter_mut().zip(x) {
                    *q = quantise_int8(x, inv_scale, offset) as u8;
                }
                Some((scale, zero_point))
            })
            .collect()
    };
    let Some(params) = params else { return false };
    let (scale_bytes, zero_bytes) = params_bytes.split_at_mut(4 * channels);
    for (i, &(scale, zero_point)) in params.iter().enumerate() {
        scale_bytes[4 * i..4 * i + 4].copy_from_slice(&scale.to_le_bytes());
        zero_bytes[i] = zero_point as u8;
    }
    true
}

/// Decodes `bytes` (exactly [`Dtype::encoded_len`] long) of a tensor with `channels` channels and
/// `elements` values into f32.
///
/// Fails with [`CodecError::InvalidMessage`] when an int8 scale is not finite and positive.
pub fn decode(dtype: Dtype, channels: usize, elements: usize, bytes: &[u8], name: &str) -> Result<Vec<f32>> {
    debug_assert_eq!(Some(bytes.len()), dtype.encoded_len(channels, elements));
    let mut out = vec![0.0f32; elements];
    match dtype {
        Dtype::F32 => {
            out.par_chunks_mut(4096).zip(bytes.par_chunks(4 * 4096)).for_each(|(o, b)| {
                for (o, b) in o.iter_mut().zip(b.chunks_exact(4)) {
                    *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
            });
        }
        Dtype::F16 => {
            out.par_chunks_mut(4096).zip(bytes.par_chunks(2 * 4096)).for_each(|(o, b)| {
                for (o, b) in o.iter_mut().zip(b.chunks_exact(2)) {
                    *o = f16::from_le_bytes([b[0], b[1]]).to_f32();
                }
            });
        }
        Dtype::Int8 => {
            if channels == 0 || elements == 0 {
                return Ok(out);
            }
            let per_channel = elements / channels;
            let (params, codes) = bytes.split_at(5 * channels);
            let (scales, zero_points) = params.split_at(4 * channels);
            let scales: Vec<f32> =
                scales.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            if let Some((c, s)) = scales.iter().enumerate().find(|(_, s)| !(s.is_finite() && **s > 0.0)) {
                return Err(CodecError::InvalidMessage(format!(
                    "tensor '{name}' channel {c} has int8 scale {s} (must be finite and positive)"
                )));
            }
            out.par_chunks_mut(per_channel).zip(codes.par_chunks(per_channel)).enumerate().for_each(
                |(c, (o, q))| {
                    let scale = scales[c];
                    let zero_point = i32::from(zero_points[c] as i8);
                    for (o, &q) in o.iter_mut().zip(q) {
                        *o = scale * (i32::from(q as i8) - zero_point) as f32;
                    }
                },
            );
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int8_params_cover_the_range_and_zero() {
        assert_eq!(int8_params(&[0.0, 0.0]), Some((1.0, -128)));
        assert_eq!(int8_params(&[0.0, f32::INFINITY]), None);
        assert_eq!(int8_params(&[f32::NAN; 17]), None);
        let (scale, zero_point) = int8_params(&[-1.0, 0.5, 1.0]).unwrap();
        assert!(f64::from(scale) * 255.0 >= 2.0 && scale < 2.0 / 255.0 * 1.000_001);
        // −1 / scale is just above −127.5 (the scale was rounded up), so it rounds to −127.
        assert_eq!(zero_point, -1);
        assert_eq!(int8_params(&[2.0, 3.0]).unwrap().1, -128); // all positive: lo = 0
        assert_eq!(int8_params(&[-2.0, -3.0]).unwrap().1, 127); // all negative: hi = 0
        let (tiny, _) = int8_params(&[1e-42]).unwrap();
        assert!(tiny >= f32::MIN_POSITIVE && (1.0 / tiny).is_finite());
    }

    #[test]
    fn int8_codes_round_half_to_even_and_clamp() {
        assert_eq!(quantise_int8(0.5, 1.0, 512.0), 0);
        assert_eq!(quantise_int8(1.5, 1.0, 512.0), 2);
        assert_eq!(quantise_int8(-0.5, 1.0, 512.0), 0);
        assert_eq!(quantise_int8(1e9, 1.0, 512.0), 127);
        assert_eq!(quantise_int8(-1e9, 1.0, 512.0), -128);
    }

    #[test]
    fn finite_scan_finds_the_first_bad_value() {
        let mut values = vec![1.0f32; 40_000];
        assert_eq!(first_non_finite(&values), None);
        values[33_333] = f32::NEG_INFINITY;
        values[39_999] = f32::NAN;
        assert_eq!(first_non_finite(&values), Some(33_333));
    }
}
