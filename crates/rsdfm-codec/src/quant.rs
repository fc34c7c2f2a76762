//! Tensor encodings of the wire format (docs/wire-format.md §4).
//!
//! A tensor of shape `[C, ...]` (channel axis first) with `N` values per channel is stored as:
//! - [`Dtype::F32`]: `C·N` IEEE binary32 values, little-endian (lossless);
//! - [`Dtype::F16`]: `C·N` IEEE binary16 values, little-endian, rounded to nearest-even;
//! - [`Dtype::Int8`]: per channel affine, `C` f32 scales, then `C` i8 zero points, then `C·N` i8 codes;
//!   `x̂ = scale · (q − zero_point)`.
//!
//! These are the *real* dtypes; the discrete ones (u8, u32, bits) are `discrete.rs`'s.
//!
//! Int8 scheme, for channel values with `lo = min(min x, 0)` and `hi = max(max x, 0)` (the range is
//! widened to contain 0 so that zero — common in BEV features — is exact):
//! `scale = (hi − lo) / 255` rounded up to the next f32 (1 when `hi = lo = 0`),
//! `zero_point = −128 − round(lo / scale)` (f64, half away from zero),
//! `q = clamp(round_half_even(x · (1 / scale) + zero_point), −128, 127)` evaluated in f32.
//! Every value then satisfies `|x − x̂| ≤ scale / 2` up to f32 rounding (below `10⁻⁴ · scale`).

use crate::error::{CodecError, Result};
use crate::par::*;
use crate::simd::{vec_written_by, Isa};
use half::f16;
use std::cell::RefCell;
use std::io::Cursor;
use std::mem::MaybeUninit;
use zstd::zstd_safe::{CCtx, CParameter, ErrorCode, ResetDirective};

/// The storage type of one tensor on the wire; the discriminant is the wire code.
///
/// The *real* dtypes (f32, f16, int8) store real values; the discrete ones (u8, u32, bits: bytes,
/// unsigned integers, booleans) store them losslessly and arrived with format version 2
/// (`wire-format.md` §4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Dtype {
    F32 = 0,
    F16 = 1,
    Int8 = 2,
    U8 = 3,
    U32 = 4,
    Bits = 5,
}

impl Dtype {
    /// Every dtype, in wire-code order.
    pub const ALL: [Dtype; 6] = [Dtype::F32, Dtype::F16, Dtype::Int8, Dtype::U8, Dtype::U32, Dtype::Bits];

    /// The dtype with wire code `code`.
    pub fn from_code(code: u8) -> Option<Self> {
        Dtype::ALL.get(usize::from(code)).copied()
    }

    /// The dtype named `name` (`"f32"`, `"f16"`, `"int8"`, `"u8"`, `"u32"` or `"bits"`).
    pub fn from_name(name: &str) -> Option<Self> {
        Dtype::ALL.into_iter().find(|dtype| dtype.name() == name)
    }

    /// `"f32"`, `"f16"`, `"int8"`, `"u8"`, `"u32"` or `"bits"`.
    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "f32",
            Dtype::F16 => "f16",
            Dtype::Int8 => "int8",
            Dtype::U8 => "u8",
            Dtype::U32 => "u32",
            Dtype::Bits => "bits",
        }
    }

    /// Whether the dtype stores real values (f32, f16, int8), which encode from and decode to f32.
    pub fn is_real(self) -> bool {
        matches!(self, Dtype::F32 | Dtype::F16 | Dtype::Int8)
    }

    /// Bytes the encoding of a tensor with `channels` channels and `elements` values takes, or `None`
    /// on overflow.
    pub fn encoded_len(self, channels: usize, elements: usize) -> Option<usize> {
        match self {
            Dtype::F32 | Dtype::U32 => elements.checked_mul(4),
            Dtype::F16 => elements.checked_mul(2),
            Dtype::Int8 => channels.checked_mul(5)?.checked_add(elements),
            Dtype::U8 => Some(elements),
            Dtype::Bits => Some(elements.div_ceil(8)),
        }
    }
}

/// Appends `payload` to `out` as one zstd frame at `level` (1..=22), compressed with this thread's
/// context: the same frame as `zstd::bulk::compress`, without allocating and zeroing a context's match
/// tables (a megabyte at level 3) for every message.
pub(crate) fn append_zstd_frame(payload: &[u8], level: i32, out: &mut Vec<u8>) -> Result<()> {
    thread_local! {
        static CONTEXT: RefCell<Option<CCtx<'static>>> = const { RefCell::new(None) };
    }
    let failed = |e: ErrorCode| {
        CodecError::Encode(format!("zstd compression failed: {}", zstd::zstd_safe::get_error_name(e)))
    };
    CONTEXT.with_borrow_mut(|context| {
        let context = context.get_or_insert_with(CCtx::create);
        // Only the level is ever set, and a frame of its own starts each time.
        context.reset(ResetDirective::SessionAndParameters).map_err(failed)?;
        context.set_parameter(CParameter::CompressionLevel(level)).map_err(failed)?;
        out.reserve(zstd::zstd_safe::compress_bound(payload.len()));
        let mut tail = Cursor::new(&mut *out);
        tail.set_position(tail.get_ref().len() as u64);
        context.compress2(&mut tail, payload).map_err(failed)?;
        Ok(())
    })
}

/// Values per parallel task of the element-wise encodings (256 KiB of f32): rayon's cost per task is
/// then negligible, and each task's input is still in cache when a second sweep over it runs.
const ELEMENT_CHUNK: usize = 1 << 16;

/// Writes the encoding of `values` (`channels` equal-length channels, channel-major) into `dst`, which
/// must be exactly as long as the encoding ([`Dtype::encoded_len`]): every byte of it when this returns
/// `Ok`.
///
/// Fails with [`CodecError::Encode`] on a non-finite value, or an f16 value outside the f16 range, and
/// with [`CodecError::InvalidArgument`] when `values` does not split into `channels` channels or `dst`
/// has another length; `dst` may then be partly written.
pub(crate) fn encode_to(
    dtype: Dtype,
    channels: usize,
    values: &[f32],
    name: &str,
    dst: &mut [MaybeUninit<u8>],
) -> Result<()> {
    encode_to_with(Isa::detect(), dtype, channels, values, name, dst)
}

/// The length of the encoding of `values` of a real `dtype` in `channels` channels, checked.
fn encoded_len(dtype: Dtype, channels: usize, values: usize, name: &str) -> Result<usize> {
    check_real(dtype, name)?;
    check_channels(channels, values, name)?;
    dtype
        .encoded_len(channels, values)
        .ok_or_else(|| CodecError::Encode(format!("tensor '{name}' is too large")))
}

/// [`encode_to`] with the kernels of `isa`.
fn encode_to_with(
    isa: Isa,
    dtype: Dtype,
    channels: usize,
    values: &[f32],
    name: &str,
    dst: &mut [MaybeUninit<u8>],
) -> Result<()> {
    let len = encoded_len(dtype, channels, values.len(), name)?;
    if dst.len() != len {
        return Err(CodecError::InvalidArgument(format!(
            "tensor '{name}' encodes to {len} bytes, not the {} given",
            dst.len()
        )));
    }
    // Each encoder writes every byte of `dst` when it returns true (see their docs).
    let encoded = match dtype {
        Dtype::F32 => encode_elementwise(values, dst, 4, |v, d| f32_encode(isa, v, d)),
        Dtype::F16 => encode_elementwise(values, dst, 2, |v, d| f16_encode(isa, v, d)),
        Dtype::Int8 => encode_int8(isa, channels, values, dst),
        Dtype::U8 | Dtype::U32 | Dtype::Bits => unreachable!("check_real refused {dtype:?}"),
    };
    if encoded {
        return Ok(());
    }
    // The encoders only tell that something is off; find the first culprit for the message.
    if let Some(index) = first_non_finite(values) {
        return Err(CodecError::Encode(format!(
            "tensor '{name}' has a non-finite value {} at flat index {index}",
            values[index]
        )));
    }
    let x = values.iter().find(|x| !fits_f16(**x)).expect("only f16 rejects finite values");
    Err(CodecError::Encode(format!("tensor '{name}' has a value {x} outside the f16 range (|x| < 65520)")))
}

/// Checks that `dtype` stores real values: the discrete dtypes are [`crate::discrete`]'s.
fn check_real(dtype: Dtype, name: &str) -> Result<()> {
    if !dtype.is_real() {
        return Err(CodecError::InvalidArgument(format!(
            "tensor '{name}': {} does not store real values (f32, f16 and int8 do)",
            dtype.name()
        )));
    }
    Ok(())
}

/// Checks that `len` values split into `channels` channels of equal length.
fn check_channels(channels: usize, len: usize, name: &str) -> Result<()> {
    if (channels == 0 && len > 0) || (channels > 0 && !len.is_multiple_of(channels)) {
        return Err(CodecError::InvalidArgument(format!(
            "tensor '{name}' has {len} values, which do not split into {channels} channels"
        )));
    }
    Ok(())
}

/// Whether f16 represents `x` as a finite value: `|x| < 65520`, above which it rounds to infinity.
fn fits_f16(x: f32) -> bool {
    x.abs() < 65520.0
}

/// Encodes `values` into `dst` (`width` bytes per value) in parallel chunks with `kernel`, which writes
/// every byte of its chunk and tells whether the chunk's values are representable. Whether all are;
/// every byte of `dst` is written when they are (on the first chunk that is not, the others may stop).
fn encode_elementwise(
    values: &[f32],
    dst: &mut [MaybeUninit<u8>],
    width: usize,
    kernel: impl Fn(&[f32], &mut [MaybeUninit<u8>]) -> bool + Sync,
) -> bool {
    debug_assert_eq!(dst.len(), width * values.len());
    dst.par_chunks_mut(width * ELEMENT_CHUNK).zip(values.par_chunks(ELEMENT_CHUNK)).all(|(d, v)| kernel(v, d))
}

/// Lanes of the vectorised scans: independent accumulators that the compiler maps to SIMD registers.
const LANES: usize = 16;

/// Whether every value is finite, in [`LANES`] independent lanes so that the scan vectorises.
#[inline(always)]
fn all_finite(values: &[f32]) -> bool {
    // x · 0 is ±0 for finite x and NaN otherwise.
    let mut acc = [0.0f32; LANES];
    let chunks = values.chunks_exact(LANES);
    let rest = chunks.remainder();
    for chunk in chunks {
        let chunk: &[f32; LANES] = chunk.try_into().expect("chunks_exact yields LANES values");
        for i in 0..LANES {
            acc[i] += chunk[i] * 0.0;
        }
    }
    acc.iter().chain(rest).all(|v| v * 0.0 == 0.0)
}

/// Index of the first NaN or infinity, if any.
fn first_non_finite(values: &[f32]) -> Option<usize> {
    if values.par_chunks(ELEMENT_CHUNK).all(all_finite) {
        None
    } else {
        values.iter().position(|v| !v.is_finite())
    }
}

/// [`f32_encode_portable`] with the best instruction set.
fn f32_encode(isa: Isa, src: &[f32], dst: &mut [MaybeUninit<u8>]) -> bool {
    match isa {
        Isa::Portable => f32_encode_portable(src, dst),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2(avx2) => avx2.f32_encode(src, dst),
    }
}

/// Writes `src` into `dst` (4 bytes each) as little-endian f32; whether every value is finite.
#[inline(always)]
pub(crate) fn f32_encode_portable(src: &[f32], dst: &mut [MaybeUninit<u8>]) -> bool {
    for (d, x) in dst.chunks_exact_mut(4).zip(src) {
        for (d, b) in d.iter_mut().zip(x.to_le_bytes()) {
            d.write(b);
        }
    }
    all_finite(src)
}

/// [`f16_encode_portable`] with the best instruction set.
fn f16_encode(isa: Isa, src: &[f32], dst: &mut [MaybeUninit<u8>]) -> bool {
    match isa {
        Isa::Portable => f16_encode_portable(src, dst),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2(avx2) => avx2.f16_encode(src, dst),
    }
}

/// Writes `src` into `dst` (2 bytes each) as little-endian IEEE binary16, rounded to nearest-even (in
/// software); whether every value [fits f16](fits_f16) (NaN does not).
#[inline(always)]
pub(crate) fn f16_encode_portable(src: &[f32], dst: &mut [MaybeUninit<u8>]) -> bool {
    let mut fits = true;
    for (d, &x) in dst.chunks_exact_mut(2).zip(src) {
        fits &= fits_f16(x);
        for (d, b) in d.iter_mut().zip(f16::from_f32_const(x).to_le_bytes()) {
            d.write(b);
        }
    }
    fits
}

/// Per-channel affine parameters `(scale, zero_point)` of the int8 scheme for a channel whose values
/// span `[lo, hi]` (`lo ≤ 0 ≤ hi`, both finite).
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

/// [`range_with_zero_portable`] with the best instruction set.
fn range_with_zero(isa: Isa, values: &[f32]) -> Option<(f32, f32)> {
    match isa {
        Isa::Portable => range_with_zero_portable(values),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2(avx2) => avx2.range_with_zero(values),
    }
}

/// `(min(min x, 0), max(max x, 0))`, or `None` if a value is not finite; one sweep in [`LANES`]
/// independent lanes so that it vectorises.
#[inline(always)]
pub(crate) fn range_with_zero_portable(values: &[f32]) -> Option<(f32, f32)> {
    let (mut lo, mut hi, mut nan_if_non_finite) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
    let chunks = values.chunks_exact(LANES);
    let rest = chunks.remainder();
    for chunk in chunks {
        let chunk: &[f32; LANES] = chunk.try_into().expect("chunks_exact yields LANES values");
        for i in 0..LANES {
            // NaN, which min and max skip, is caught by the finiteness lanes.
            lo[i] = lo[i].min(chunk[i]);
            hi[i] = hi[i].max(chunk[i]);
            // x · 0 is ±0 for finite x and NaN for ±∞ and NaN.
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
#[inline(always)]
fn quantise_int8(x: f32, inv_scale: f32, offset: f32) -> i8 {
    // offset = zero_point + 512 puts the code range at [384, 639]; clamping there and adding 2²³ leaves
    // the rounded code + 512 in the low 10 mantissa bits (a form that vectorises).
    let biased = (x * inv_scale + offset).clamp(384.0, 639.0) + ROUNDING_BIAS;
    ((biased.to_bits() & 0x3FF) as i32 - 512) as i8
}

/// [`quantise_portable`] with the best instruction set.
fn quantise(isa: Isa, x: &[f32], q: &mut [MaybeUninit<u8>], scale: f32, zero_point: i8) {
    match isa {
        Isa::Portable => quantise_portable(x, q, scale, zero_point),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2(avx2) => avx2.quantise(x, q, scale, zero_point),
    }
}

/// Writes the int8 codes of one channel `x` with parameters `(scale, zero_point)` into `q` (one byte
/// per value).
#[inline(always)]
pub(crate) fn quantise_portable(x: &[f32], q: &mut [MaybeUninit<u8>], scale: f32, zero_point: i8) {
    let (inv_scale, offset) = (1.0 / scale, f32::from(zero_point) + 512.0);
    for (q, &x) in q.iter_mut().zip(x) {
        q.write(quantise_int8(x, inv_scale, offset) as u8);
    }
}

/// Writes the int8 encoding of `values` into `dst` (exactly [`Dtype::encoded_len`] long, `values`
/// already split into `channels` channels): every byte, and true, unless a value is not finite.
///
/// Each channel is swept twice back to back, for its range and then for its codes, so the second sweep
/// reads a channel that is still in cache: one pass over the input from memory.
fn encode_int8(isa: Isa, channels: usize, values: &[f32], dst: &mut [MaybeUninit<u8>]) -> bool {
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
                let (lo, hi) = range_with_zero(isa, x)?;
                let (scale, zero_point) = int8_params_of_range(lo, hi);
                quantise(isa, x, q, scale, zero_point);
                Some((scale, zero_point))
            })
            .collect()
    };
    let Some(params) = params else { return false };
    let (scale_bytes, zero_bytes) = params_bytes.split_at_mut(4 * channels);
    for ((s, z), &(scale, zero_point)) in scale_bytes.chunks_exact_mut(4).zip(zero_bytes).zip(&params) {
        for (s, b) in s.iter_mut().zip(scale.to_le_bytes()) {
            s.write(b);
        }
        z.write(zero_point as u8);
    }
    true
}

/// Decodes `bytes` (exactly [`Dtype::encoded_len`] long) of a tensor with `channels` channels and
/// `elements` values into f32.
///
/// Fails with [`CodecError::InvalidMessage`] when an int8 scale is not finite and positive, and with
/// [`CodecError::InvalidArgument`] when the lengths do not match.
pub(crate) fn decode(
    dtype: Dtype,
    channels: usize,
    elements: usize,
    bytes: &[u8],
    name: &str,
) -> Result<Vec<f32>> {
    decode_with(Isa::detect(), dtype, channels, elements, bytes, name)
}

/// [`decode`] with the kernels of `isa`.
fn decode_with(
    isa: Isa,
    dtype: Dtype,
    channels: usize,
    elements: usize,
    bytes: &[u8],
    name: &str,
) -> Result<Vec<f32>> {
    let scales = checked_scales(dtype, channels, elements, bytes, name)?;
    // SAFETY: `decode_checked` writes every value of its output.
    Ok(unsafe { vec_written_by(elements, |out| decode_checked(isa, dtype, bytes, &scales, out)) })
}

/// Checks that `bytes` holds `elements` values of `dtype` in `channels` channels and returns the int8
/// scales (one per channel, empty for the other dtypes), which must be finite and positive.
fn checked_scales(
    dtype: Dtype,
    channels: usize,
    elements: usize,
    bytes: &[u8],
    name: &str,
) -> Result<Vec<f32>> {
    check_real(dtype, name)?;
    check_channels(channels, elements, name)?;
    if dtype.encoded_len(channels, elements) != Some(bytes.len()) {
        return Err(CodecError::InvalidArgument(format!(
            "tensor '{name}': {} bytes of {} cannot hold {elements} values in {channels} channels",
            bytes.len(),
            dtype.name()
        )));
    }
    if dtype != Dtype::Int8 {
        return Ok(Vec::new());
    }
    let scales: Vec<f32> =
        bytes[..4 * channels].chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    if let Some((c, s)) = scales.iter().enumerate().find(|(_, s)| !(s.is_finite() && **s > 0.0)) {
        return Err(CodecError::InvalidMessage(format!(
            "tensor '{name}' channel {c} has int8 scale {s} (must be finite and positive)"
        )));
    }
    Ok(scales)
}

/// Decodes `bytes`, already checked by [`checked_scales`] (which gave `scales`), into `out` with the
/// kernels of `isa`; writes every value of `out`.
fn decode_checked(isa: Isa, dtype: Dtype, bytes: &[u8], scales: &[f32], out: &mut [MaybeUninit<f32>]) {
    match dtype {
        Dtype::F32 => decode_elementwise(bytes, out, 4, |b, o| f32_decode(isa, b, o)),
        Dtype::F16 => decode_elementwise(bytes, out, 2, |b, o| f16_decode(isa, b, o)),
        Dtype::Int8 if out.is_empty() => {}
        Dtype::Int8 => {
            let channels = scales.len();
            let (zero_points, codes) = bytes[4 * channels..].split_at(channels);
            out.par_chunks_mut(out.len() / channels)
                .zip(codes.par_chunks(codes.len() / channels))
                .zip(scales.par_iter().zip(zero_points))
                .for_each(|((o, q), (&scale, &zero_point))| dequantise(isa, q, o, scale, zero_point as i8));
        }
        Dtype::U8 | Dtype::U32 | Dtype::Bits => unreachable!("checked_scales refused {dtype:?}"),
    }
}

/// Decodes `bytes` into `out` (`width` bytes per value) in parallel chunks with `kernel`, which writes
/// every value of its chunk.
fn decode_elementwise(
    bytes: &[u8],
    out: &mut [MaybeUninit<f32>],
    width: usize,
    kernel: impl Fn(&[u8], &mut [MaybeUninit<f32>]) + Sync,
) {
    out.par_chunks_mut(ELEMENT_CHUNK)
        .zip(bytes.par_chunks(width * ELEMENT_CHUNK))
        .for_each(|(o, b)| kernel(b, o));
}

/// [`f32_decode_portable`] with the best instruction set.
fn f32_decode(isa: Isa, src: &[u8], dst: &mut [MaybeUninit<f32>]) {
    match isa {
        Isa::Portable => f32_decode_portable(src, dst),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2(avx2) => avx2.f32_decode(src, dst),
    }
}

/// Reads little-endian f32 `src` (4 bytes each) into `dst`.
#[inline(always)]
pub(crate) fn f32_decode_portable(src: &[u8], dst: &mut [MaybeUninit<f32>]) {
    for (d, b) in dst.iter_mut().zip(src.chunks_exact(4)) {
        d.write(f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
    }
}

/// [`f16_decode_portable`] with the best instruction set.
fn f16_decode(isa: Isa, src: &[u8], dst: &mut [MaybeUninit<f32>]) {
    match isa {
        Isa::Portable => f16_decode_portable(src, dst),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2(avx2) => avx2.f16_decode(src, dst),
    }
}

/// Reads little-endian IEEE binary16 `src` (2 bytes each) into `dst`, converting in software.
#[inline(always)]
pub(crate) fn f16_decode_portable(src: &[u8], dst: &mut [MaybeUninit<f32>]) {
    for (d, b) in dst.iter_mut().zip(src.chunks_exact(2)) {
        d.write(f16::from_le_bytes([b[0], b[1]]).to_f32_const());
    }
}

/// [`dequantise_portable`] with the best instruction set.
fn dequantise(isa: Isa, q: &[u8], out: &mut [MaybeUninit<f32>], scale: f32, zero_point: i8) {
    match isa {
        Isa::Portable => dequantise_portable(q, out, scale, zero_point),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2(avx2) => avx2.dequantise(q, out, scale, zero_point),
    }
}

/// Writes `scale · (q − zero_point)` of one channel's codes `q` into `out`.
#[inline(always)]
pub(crate) fn dequantise_portable(q: &[u8], out: &mut [MaybeUninit<f32>], scale: f32, zero_point: i8) {
    let zero_point = i32::from(zero_point);
    for (o, &q) in out.iter_mut().zip(q) {
        o.write(scale * (i32::from(q as i8) - zero_point) as f32);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simd::append_written_by;

    /// The int8 parameters of one channel's values, or `None` if one of them is not finite.
    fn int8_params(values: &[f32]) -> Option<(f32, i8)> {
        let (lo, hi) = range_with_zero(Isa::detect(), values)?;
        Some(int8_params_of_range(lo, hi))
    }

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

    /// f32 values where f16 rounding decides: every finite f16 value, the midpoints between neighbours
    /// (ties to even) and the f32 values either side of them, from subnormals to the overflow limit.
    fn f16_rounding_cases() -> Vec<f32> {
        let mut cases = Vec::new();
        for bits in 0..0x7BFFu16 {
            let (here, next) = (f16::from_bits(bits).to_f64(), f16::from_bits(bits + 1).to_f64());
            let tie = ((here + next) / 2.0) as f32; // exact: a tie needs only one bit more than f16 has
            for x in [here as f32, tie, f32::from_bits(tie.to_bits() - 1), f32::from_bits(tie.to_bits() + 1)]
            {
                cases.extend([x, -x]);
            }
        }
        cases.extend([1e-30, -1e-30, f32::MIN_POSITIVE, 65519.996, 1.0e-8]);
        cases
    }

    /// Deterministic pseudo-random f32 across all exponents (finite) from a 64-bit LCG.
    fn scattered_values(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed;
        (0..n)
            .map(|_| {
                state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                let x = f32::from_bits((state >> 32) as u32);
                if x.is_finite() {
                    x
                } else {
                    0.5
                }
            })
            .collect()
    }

    fn encode_with(isa: Isa, dtype: Dtype, channels: usize, values: &[f32]) -> Result<Vec<u8>> {
        let len = encoded_len(dtype, channels, values.len(), "t")?;
        let mut out = Vec::new();
        // SAFETY: `encode_to_with` writes every byte of its `len`-byte output when it returns `Ok`.
        unsafe {
            append_written_by(&mut out, len, |dst| encode_to_with(isa, dtype, channels, values, "t", dst))?
        };
        Ok(out)
    }

    #[test]
    fn f16_encoding_is_round_to_nearest_even_on_every_path() {
        let cases = f16_rounding_cases();
        // Known conversions, by hand: 1, the largest finite half (also for 65519, which rounds down),
        // the smallest subnormal, a tie to 0 (even) and a tie up to the second subnormal (even).
        let by_hand = [1.0, 65504.0, 65519.0, 2f32.powi(-24), 2f32.powi(-25), 3.0 * 2f32.powi(-25)];
        let expected_bits = [0x3C00u16, 0x7BFF, 0x7BFF, 0x0001, 0x0000, 0x0002];
        for isa in Isa::available() {
            let bytes = encode_with(isa, Dtype::F16, 1, &by_hand).unwrap();
            let bits: Vec<u16> = bytes.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect();
            assert_eq!(bits, expected_bits, "{isa:?}");
            // Lengths that leave every tail length of the 8-wide kernels.
            for len in [cases.len(), cases.len() - 1, cases.len() - 5, 7, 3] {
                let got = encode_with(isa, Dtype::F16, 1, &cases[..len]).unwrap();
                let want = encode_with(Isa::Portable, Dtype::F16, 1, &cases[..len]).unwrap();
                assert!(got == want, "{isa:?}, {len} values");
            }
            let scattered: Vec<f32> =
                scattered_values(100_003, 1).into_iter().filter(|x| fits_f16(*x)).collect();
            let got = encode_with(isa, Dtype::F16, 1, &scattered).unwrap();
            assert!(got == encode_with(Isa::Portable, Dtype::F16, 1, &scattered).unwrap(), "{isa:?}");
        }
    }

    #[test]
    fn f16_encoding_rejects_what_f16_cannot_hold_on_every_path() {
        for isa in Isa::available() {
            for (bad, what) in
                [(65520.0, "outside the f16 range"), (-1e6, "outside"), (f32::NAN, "non-finite")]
            {
                // In the vector body and in the tail.
                for at in [3, 20] {
                    let mut values = vec![1.0f32; 21];
                    values[at] = bad;
                    let err = encode_with(isa, Dtype::F16, 1, &values).unwrap_err().to_string();
                    assert!(err.contains(what), "{isa:?}: {err}");
                }
            }
            // A non-finite value is reported before an earlier value that is merely too large.
            let err = encode_with(isa, Dtype::F16, 1, &[1e6, f32::INFINITY]).unwrap_err().to_string();
            assert!(err.contains("non-finite value inf at flat index 1"), "{err}");
        }
    }

    #[test]
    fn f16_decoding_matches_on_every_bit_pattern() {
        let bytes: Vec<u8> = (0..=u16::MAX).flat_map(u16::to_le_bytes).collect();
        let want = decode_with(Isa::Portable, Dtype::F16, 1, 65536, &bytes, "t").unwrap();
        assert_eq!(want[0x3C00], 1.0);
        assert_eq!(want[0x0001], 2f32.powi(-24));
        assert_eq!(want[0xFC00], f32::NEG_INFINITY);
        for isa in Isa::available() {
            let got = decode_with(isa, Dtype::F16, 1, 65536, &bytes, "t").unwrap();
            for (bits, (g, w)) in got.iter().zip(&want).enumerate() {
                // NaN payloads may differ between conversions; NaN-ness may not.
                assert!(g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()), "{isa:?}: {bits:#06x}");
            }
        }
    }

    #[test]
    fn f32_and_int8_are_identical_on_every_path() {
        let mut values = scattered_values(3 * 20_011, 2);
        values.iter_mut().for_each(|x| *x = x.clamp(-1e30, 1e30));
        // Exact ties of the int8 rounding (quarter steps of a channel spanning [-64, 63.75]).
        let ties: Vec<f32> = (0..3 * 1_021).map(|i| (i % 512) as f32 / 4.0 - 64.0).collect();
        for isa in Isa::available() {
            for (values, channels) in [(&values, 3), (&ties, 3), (&values, 1)] {
                for dtype in [Dtype::F32, Dtype::Int8] {
                    let got = encode_with(isa, dtype, channels, values).unwrap();
                    assert!(
                        got == encode_with(Isa::Portable, dtype, channels, values).unwrap(),
                        "{isa:?} {dtype:?}"
                    );
                    let decoded = decode_with(isa, dtype, channels, values.len(), &got, "t").unwrap();
                    let portable =
                        decode_with(Isa::Portable, dtype, channels, values.len(), &got, "t").unwrap();
                    assert!(
                        decoded.iter().zip(&portable).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{isa:?} {dtype:?}"
                    );
                }
            }
            let f32_bytes = encode_with(isa, Dtype::F32, 3, &values).unwrap();
            let by_hand: Vec<u8> = values.iter().flat_map(|x| x.to_le_bytes()).collect();
            assert!(f32_bytes == by_hand, "{isa:?}");
            // In a vector body and in the last channel's tail (20 011 = 16 · 1250 + 11).
            for at in [40_000, values.len() - 1] {
                let mut bad = values.clone();
                bad[at] = f32::NAN;
                for dtype in [Dtype::F32, Dtype::Int8] {
                    let err = encode_with(isa, dtype, 3, &bad).unwrap_err().to_string();
                    let expected = format!("non-finite value NaN at flat index {at}");
                    assert!(err.contains(&expected), "{isa:?} {dtype:?}: {err}");
                }
            }
        }
    }

    #[test]
    fn a_channel_split_that_does_not_divide_is_refused() {
        let values: Vec<f32> = (0..50).map(|i| i as f32 / 7.0).collect();
        for dtype in [Dtype::F32, Dtype::F16, Dtype::Int8] {
            for channels in [0, 3] {
                let result = encode_with(Isa::Portable, dtype, channels, &values);
                assert!(
                    matches!(result, Err(CodecError::InvalidArgument(_))),
                    "{dtype:?} {channels}: {result:?}"
                );
            }
            let bytes = encode_with(Isa::detect(), dtype, 2, &values).unwrap();
            let mut short = vec![MaybeUninit::new(0u8); bytes.len() - 1];
            let result = encode_to(dtype, 2, &values, "t", &mut short);
            assert!(matches!(result, Err(CodecError::InvalidArgument(_))), "{dtype:?}: {result:?}");
            let result = decode(dtype, 2, values.len() + 2, &bytes, "t");
            assert!(matches!(result, Err(CodecError::InvalidArgument(_))), "{dtype:?}: {result:?}");
            assert_eq!(decode(dtype, 2, values.len(), &bytes, "t").unwrap().len(), values.len());
        }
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
