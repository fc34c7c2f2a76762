//! Encodings of discrete tensors (docs/wire-format.md §4), lossless and without channels:
//! - [`Dtype::U8`]: one byte per value (opaque blobs such as a JPEG image, small integers such as
//!   class labels);
//! - [`Dtype::U32`]: little-endian u32 per value (indices, ids, counts);
//! - [`Dtype::Bits`]: booleans packed eight to a byte: value `i` is bit `i mod 8` (least significant
//!   first) of byte `⌊i / 8⌋`; the padding bits of the last byte are 0.

use crate::error::{CodecError, Result};
use crate::quant::Dtype;
use std::mem::MaybeUninit;

/// The values of a discrete tensor, or of a real one as f32 (what a decoder returns per tensor).
#[derive(Debug, Clone, PartialEq)]
pub enum TensorValues {
    /// Values of an f32, f16 or int8 tensor, dequantised to f32.
    Real(Vec<f32>),
    U8(Vec<u8>),
    U32(Vec<u32>),
    Bits(Vec<bool>),
}

impl TensorValues {
    /// How many values there are.
    pub fn len(&self) -> usize {
        match self {
            TensorValues::Real(v) => v.len(),
            TensorValues::U8(v) => v.len(),
            TensorValues::U32(v) => v.len(),
            TensorValues::Bits(v) => v.len(),
        }
    }

    /// Whether there are none (a tensor with a zero dimension).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The f32 values of a real tensor, `None` for a discrete one.
    pub fn real(&self) -> Option<&[f32]> {
        match self {
            TensorValues::Real(v) => Some(v),
            _ => None,
        }
    }
}

/// Writes the u8 encoding of `values`, the bytes themselves, into every byte of `dst` (as long as
/// `values`; panics otherwise).
pub(crate) fn encode_u8(values: &[u8], dst: &mut [MaybeUninit<u8>]) {
    assert_eq!(dst.len(), values.len(), "u8 encoding length");
    for (d, &v) in dst.iter_mut().zip(values) {
        d.write(v);
    }
}

/// Writes the u32 encoding of `values`, four little-endian bytes each, into every byte of `dst` (four
/// times as long as `values`; panics otherwise).
pub(crate) fn encode_u32(values: &[u32], dst: &mut [MaybeUninit<u8>]) {
    assert_eq!(dst.len(), 4 * values.len(), "u32 encoding length");
    for (d, v) in dst.chunks_exact_mut(4).zip(values) {
        for (d, b) in d.iter_mut().zip(v.to_le_bytes()) {
            d.write(b);
        }
    }
}

/// Writes the bits encoding of `values`, eight to a byte, least significant bit first, zero padding,
/// into every byte of `dst` (`⌈len / 8⌉` bytes; panics otherwise).
pub(crate) fn encode_bits(values: &[bool], dst: &mut [MaybeUninit<u8>]) {
    assert_eq!(dst.len(), values.len().div_ceil(8), "bits encoding length");
    for (d, byte) in dst.iter_mut().zip(values.chunks(8)) {
        d.write(byte.iter().enumerate().fold(0u8, |acc, (bit, &set)| acc | (u8::from(set) << bit)));
    }
}

/// Decodes the payload `bytes` of a discrete tensor of `dtype` with `elements` values (`bytes` is
/// [`Dtype::encoded_len`] long, as the table guarantees).
///
/// Fails with [`CodecError::InvalidMessage`] when a bits tensor's padding bits are not 0, and with
/// [`CodecError::InvalidArgument`] for a real dtype or a length that does not match.
pub(crate) fn decode(dtype: Dtype, elements: usize, bytes: &[u8], name: &str) -> Result<TensorValues> {
    if dtype.encoded_len(1, elements) != Some(bytes.len()) || dtype.is_real() {
        return Err(CodecError::InvalidArgument(format!(
            "tensor '{name}': {} bytes of {} do not hold {elements} discrete values",
            bytes.len(),
            dtype.name()
        )));
    }
    Ok(match dtype {
        Dtype::U8 => TensorValues::U8(bytes.to_vec()),
        Dtype::U32 => TensorValues::U32(
            bytes.chunks_exact(4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect(),
        ),
        _ => TensorValues::Bits(decode_bits(elements, bytes, name)?),
    })
}

/// The `elements` booleans packed in `bytes`, whose padding bits must be 0.
fn decode_bits(elements: usize, bytes: &[u8], name: &str) -> Result<Vec<bool>> {
    let used = elements % 8;
    if let (Some(&last), true) = (bytes.last(), used != 0) {
        if last >> used != 0 {
            return Err(CodecError::InvalidMessage(format!(
                "tensor '{name}' has padding bits set in its last byte {last:#04x} ({used} bits used)"
            )));
        }
    }
    Ok((0..elements).map(|i| bytes[i / 8] >> (i % 8) & 1 == 1).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What `encode` writes into `len` bytes that start out as 0xEE.
    fn encoded(len: usize, encode: impl FnOnce(&mut [MaybeUninit<u8>])) -> Vec<u8> {
        let mut out = vec![MaybeUninit::new(0xEE); len];
        encode(&mut out);
        // SAFETY: every byte was initialised (to 0xEE) before `encode` wrote over it.
        out.into_iter().map(|b| unsafe { b.assume_init() }).collect()
    }

    #[test]
    fn bits_are_least_significant_first_with_zero_padding() {
        let values = [true, false, false, false, false, false, false, true, false, true];
        let out = encoded(2, |dst| encode_bits(&values, dst));
        assert_eq!(out, [0b1000_0001, 0b0000_0010]);
        assert_eq!(decode(Dtype::Bits, 10, &out, "m").unwrap(), TensorValues::Bits(values.to_vec()));
        // Bits 2..8 of the last byte are padding: any of them set is an error.
        for padding in [0b0000_0110u8, 0b1000_0010, 0b0000_0100] {
            let bad = decode(Dtype::Bits, 10, &[0b1000_0001, padding], "m");
            assert!(matches!(bad, Err(CodecError::InvalidMessage(_))), "{padding:#010b}");
        }
        assert!(matches!(decode(Dtype::Bits, 10, &[1], "m"), Err(CodecError::InvalidArgument(_))));
        assert_eq!(decode(Dtype::Bits, 0, &[], "m").unwrap(), TensorValues::Bits(vec![]));
    }

    #[test]
    fn u32_and_u8_are_little_endian_and_verbatim() {
        let out = encoded(8, |dst| encode_u32(&[1, 0x0A0B_0C0D], dst));
        assert_eq!(out, [1, 0, 0, 0, 0x0D, 0x0C, 0x0B, 0x0A]);
        assert_eq!(encoded(3, |dst| encode_u8(&[7, 0xEE, 0], dst)), [7, 0xEE, 0]);
        assert_eq!(decode(Dtype::U32, 2, &out, "i").unwrap(), TensorValues::U32(vec![1, 0x0A0B_0C0D]));
        assert_eq!(decode(Dtype::U8, 8, &out, "b").unwrap(), TensorValues::U8(out.clone()));
        assert!(matches!(decode(Dtype::F32, 2, &out, "f"), Err(CodecError::InvalidArgument(_))));
    }
}
