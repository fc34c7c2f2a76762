//! The collaboration message, wire format version 1 (`wire-format.md` at the crate root is the normative
//! spec; `docs/wire-format.md` of the repository is the same file).
//!
//! ```text
//! fixed header (124 B) | tensor table (variable) | payload (raw or one zstd frame) | CRC-32 (4 B)
//! ```
//! All integers and floats are little-endian. The decoder validates every length against the bytes
//! that remain and against [`DecodeLimits`] before allocating, verifies the CRC before looking at the
//! payload, and never panics.

use crate::error::{CodecError, Result};
use crate::grid::{Grid, Pose};
use crate::quant::{self, Dtype};
use std::collections::HashSet;

/// The first four bytes of every message.
pub const MAGIC: [u8; 4] = *b"RSDF";
/// The wire format version this crate writes and reads.
pub const FORMAT_VERSION: u16 = 1;
/// The MCAP `message_encoding` of recorded messages: the format's name and version.
pub const MESSAGE_ENCODING: &str = "rsdfm-collab/1";
/// Length of the fixed header.
pub const HEADER_LEN: usize = 124;
/// Length of the CRC-32 trailer.
pub const CHECKSUM_LEN: usize = 4;
/// Header flag bit: the payload is one zstd frame.
pub const FLAG_ZSTD: u16 = 1;
/// Most dimensions a tensor may have.
pub const MAX_NDIM: usize = 4;
/// Longest tensor name in bytes.
pub const MAX_NAME_LEN: usize = 255;
/// Highest zstd level of a payload ([`EncodeOptions::zstd_level`] 0 leaves it raw).
pub const MAX_ZSTD_LEVEL: i32 = 22;

/// The sender's metadata carried by every message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Header {
    /// Sender (UAV) id.
    pub sender: u32,
    /// Frame sequence number of the sender.
    pub seq: u64,
    /// Capture time of the frame, nanoseconds.
    pub stamp_ns: u64,
    /// The sender's ground-frame SE(2) pose in the world.
    pub pose: Pose,
    /// Camera height above the ground, metres.
    pub altitude: f64,
    /// The BEV grid of the full-resolution tensors, in the sender's ground frame.
    pub grid: Grid,
    /// HLFDC window M (the `low` tensor is pooled by M).
    pub window: u32,
}

impl Header {
    /// Why this header cannot go on the wire, if it cannot: non-finite pose or altitude, an unusable grid
    /// ([`Grid::problem`]) or a zero window. [`encode`] reports it as [`CodecError::Encode`], a decoder as
    /// [`CodecError::InvalidMessage`].
    pub fn problem(&self) -> Option<String> {
        if !self.pose.is_finite() {
            return Some(format!("pose {:?} has non-finite values", self.pose.to_array()));
        }
        if !self.altitude.is_finite() {
            return Some(format!("altitude {} is not finite", self.altitude));
        }
        if let Some(problem) = self.grid.problem() {
            return Some(problem);
        }
        if self.window == 0 {
            return Some("window must be at least 1".to_string());
        }
        None
    }
}

/// A tensor handed to [`encode`]: channel-major f32 values of `shape` (channel axis first).
#[derive(Debug, Clone, Copy)]
pub struct TensorView<'a> {
    pub name: &'a str,
    pub shape: &'a [usize],
    pub values: &'a [f32],
}

/// How [`encode`] stores the tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EncodeOptions {
    /// Storage type of every tensor.
    pub dtype: Dtype,
    /// 0: raw payload; 1..=[`MAX_ZSTD_LEVEL`]: one zstd frame at that level.
    pub zstd_level: i32,
}

impl EncodeOptions {
    /// Options that store every tensor as `dtype` and the payload raw (`zstd_level` 0) or as one zstd
    /// frame at level 1..=[`MAX_ZSTD_LEVEL`]; any other level is [`CodecError::Encode`].
    pub fn new(dtype: Dtype, zstd_level: i64) -> Result<Self> {
        match i32::try_from(zstd_level) {
            Ok(level) if (0..=MAX_ZSTD_LEVEL).contains(&level) => {
                Ok(EncodeOptions { dtype, zstd_level: level })
            }
            _ => Err(CodecError::Encode(format!(
                "zstd level must be 0 (off) or 1..={MAX_ZSTD_LEVEL}, got {zstd_level}"
            ))),
        }
    }
}

impl Default for EncodeOptions {
    fn default() -> Self {
        EncodeOptions { dtype: Dtype::F32, zstd_level: 0 }
    }
}

/// Maxima the decoder enforces before allocating anything.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Most tensors in one message.
    pub max_tensors: usize,
    /// Most values in one tensor.
    pub max_tensor_elements: usize,
    /// Most payload bytes, stored (compressed) or raw.
    pub max_payload_bytes: usize,
}

impl Default for DecodeLimits {
    /// 64 tensors, 2²⁶ values per tensor, 256 MiB of payload: ~50× the paper-size f32 message.
    fn default() -> Self {
        DecodeLimits { max_tensors: 64, max_tensor_elements: 1 << 26, max_payload_bytes: 256 << 20 }
    }
}

/// One entry of the tensor table.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    /// Bytes of this tensor in the raw (uncompressed) payload.
    pub payload_bytes: usize,
}

impl TensorSpec {
    fn elements(&self) -> usize {
        self.shape.iter().product()
    }
}

/// A verified message without its tensors' values: everything [`decode_header`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct MessageInfo {
    pub header: Header,
    pub version: u16,
    /// Whether the payload is zstd-compressed.
    pub compressed: bool,
    /// Size of the whole message on the wire.
    pub nbytes: usize,
    pub tensors: Vec<TensorSpec>,
    payload_range: (usize, usize),
    raw_payload_len: usize,
}

/// One decoded tensor: f32 values of `shape`, channel-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// A fully decoded message.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedMessage {
    pub info: MessageInfo,
    /// Tensors in table order.
    pub tensors: Vec<DecodedTensor>,
}

/// Encodes one message. Fails with [`CodecError::Encode`] on bad input: non-finite values or header
/// fields, an unusable grid, empty/duplicate/overlong names, shapes that do not match the values, more
/// than [`MAX_NDIM`] dimensions, tensors the default [`DecodeLimits`] would reject, or a zstd level
/// outside 0..=[`MAX_ZSTD_LEVEL`].
pub fn encode(header: &Header, tensors: &[TensorView<'_>], options: EncodeOptions) -> Result<Vec<u8>> {
    let limits = DecodeLimits::default();
    if let Some(problem) = header.problem() {
        return Err(CodecError::Encode(problem));
    }
    let options = EncodeOptions::new(options.dtype, options.zstd_level.into())?;
    if tensors.len() > limits.max_tensors {
        return Err(CodecError::Encode(format!(
            "{} tensors, more than the decoder's limit of {}",
            tensors.len(),
            limits.max_tensors
        )));
    }
    let mut names = HashSet::new();
    let mut table = Vec::new();
    let mut raw_len = 0usize;
    for tensor in tensors {
        let name = tensor.name;
        if name.is_empty() || name.len() > MAX_NAME_LEN {
            return Err(CodecError::Encode(format!(
                "tensor name '{name}' must be 1..={MAX_NAME_LEN} bytes of UTF-8"
            )));
        }
        if !names.insert(name) {
            return Err(CodecError::Encode(format!("duplicate tensor name '{name}'")));
        }
        if tensor.shape.is_empty() || tensor.shape.len() > MAX_NDIM {
            return Err(CodecError::Encode(format!(
                "tensor '{name}' has {} dimensions (1..={MAX_NDIM} supported)",
                tensor.shape.len()
            )));
        }
        if tensor.shape.iter().any(|&d| d == 0 || d > u32::MAX as usize) {
            return Err(CodecError::Encode(format!(
                "tensor '{name}' has shape {:?} (every dimension must be in 1..=2^32-1)",
                tensor.shape
            )));
        }
        let elements = tensor.shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
        if elements != Some(tensor.values.len()) {
            return Err(CodecError::Encode(format!(
                "tensor '{name}' has {} values but shape {:?}",
                tensor.values.len(),
                tensor.shape
            )));
        }
        if tensor.values.len() > limits.max_tensor_elements {
            return Err(CodecError::Encode(format!(
                "tensor '{name}' has {} values, more than the decoder's limit of {}",
                tensor.values.len(),
                limits.max_tensor_elements
            )));
        }
        let payload_bytes = options
            .dtype
            .encoded_len(tensor.shape[0], tensor.values.len())
            .ok_or_else(|| CodecError::Encode(format!("tensor '{name}' is too large")))?;
        raw_len += payload_bytes;
        table.push(name.len() as u8);
        table.extend_from_slice(name.as_bytes());
        table.push(options.dtype as u8);
        table.push(tensor.shape.len() as u8);
        for &d in tensor.shape {
            table.extend_from_slice(&(d as u32).to_le_bytes());
        }
        table.extend_from_slice(&(payload_bytes as u64).to_le_bytes());
    }
    if raw_len > limits.max_payload_bytes {
        return Err(CodecError::Encode(format!(
            "payload of {raw_len} bytes is more than the decoder's limit of {}",
            limits.max_payload_bytes
        )));
    }
    let compress = options.zstd_level > 0;
    let flags = if compress { FLAG_ZSTD } else { 0 };
    let mut out = Vec::with_capacity(HEADER_LEN + table.len() + raw_len + CHECKSUM_LEN);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&flags.to_le_bytes());
    out.extend_from_slice(&header.sender.to_le_bytes());
    out.extend_from_slice(&header.seq.to_le_bytes());
    out.extend_from_slice(&header.stamp_ns.to_le_bytes());
    for v in header.pose.to_array() {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&header.altitude.to_le_bytes());
    for v in header.grid.to_array() {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&header.window.to_le_bytes());
    out.extend_from_slice(&(tensors.len() as u16).to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out.extend_from_slice(&(raw_len as u64).to_le_bytes());
    // The stored payload length, patched below once known.
    out.extend_from_slice(&0u64.to_le_bytes());
    debug_assert_eq!(out.len(), HEADER_LEN);
    out.extend_from_slice(&table);
    let payload_start = out.len();
    if compress {
        let mut payload = Vec::with_capacity(raw_len);
        for tensor in tensors {
            quant::encode_into(options.dtype, tensor.shape[0], tensor.values, tensor.name, &mut payload)?;
        }
        quant::append_zstd_frame(&payload, options.zstd_level, &mut out)?;
    } else {
        // Raw payloads are written straight into the message.
        for tensor in tensors {
            quant::encode_into(options.dtype, tensor.shape[0], tensor.values, tensor.name, &mut out)?;
        }
    }
    let stored_len = (out.len() - payload_start) as u64;
    out[HEADER_LEN - 8..HEADER_LEN].copy_from_slice(&stored_len.to_le_bytes());
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    Ok(out)
}

/// Bounds-checked little-endian reads; running out of bytes is [`CodecError::Truncated`].
struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let remaining = self.data.len() - self.pos;
        if n > remaining {
            return Err(CodecError::Truncated(format!(
                "{what} needs {n} bytes at offset {}, only {remaining} remain",
                self.pos
            )));
        }
        let bytes = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(bytes)
    }

    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, what)?);
        Ok(out)
    }

    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.array::<1>(what)?[0])
    }

    fn u16(&mut self, what: &str) -> Result<u16> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }

    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }

    fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }
}

fn limit(value: u64, max: usize, what: &str) -> Result<usize> {
    match usize::try_from(value) {
        Ok(v) if v <= max => Ok(v),
        _ => Err(CodecError::LimitExceeded(format!("{what} is {value}, the limit is {max}"))),
    }
}

/// Parses and verifies a message (structure, limits, checksum, header values) without touching the
/// payload, using the default [`DecodeLimits`].
pub fn decode_header(data: &[u8]) -> Result<MessageInfo> {
    decode_header_with_limits(data, &DecodeLimits::default())
}

/// [`decode_header`] with explicit limits.
pub fn decode_header_with_limits(data: &[u8], limits: &DecodeLimits) -> Result<MessageInfo> {
    let mut r = Reader { data, pos: 0 };
    let magic = r.array::<4>("magic").map_err(|e| match data.len() {
        n if n > 0 && !MAGIC.starts_with(data) => bad_magic(data),
        _ => e,
    })?;
    if magic != MAGIC {
        return Err(bad_magic(data));
    }
    let version = r.u16("version")?;
    if version != FORMAT_VERSION {
        return Err(CodecError::UnsupportedVersion { found: version, supported: FORMAT_VERSION });
    }
    let flags = r.u16("flags")?;
    if data.len() < HEADER_LEN {
        return Err(CodecError::Truncated(format!(
            "header needs {HEADER_LEN} bytes, message has {}",
            data.len()
        )));
    }
    if flags & !FLAG_ZSTD != 0 {
        return Err(CodecError::InvalidMessage(format!("unknown flag bits {flags:#06x}")));
    }
    let sender = r.u32("sender")?;
    let seq = r.u64("seq")?;
    let stamp_ns = r.u64("stamp_ns")?;
    let pose = Pose { x: r.f64("pose x")?, y: r.f64("pose y")?, yaw: r.f64("pose yaw")? };
    let altitude = r.f64("altitude")?;
    let grid = Grid {
        x_min: r.f64("grid x_min")?,
        x_max: r.f64("grid x_max")?,
        y_min: r.f64("grid y_min")?,
        y_max: r.f64("grid y_max")?,
        resolution: r.f64("grid resolution")?,
    };
    let window = r.u32("window")?;
    let tensor_count = usize::from(r.u16("tensor count")?);
    let reserved = r.u16("reserved")?;
    let raw_payload_len =
        limit(r.u64("raw payload length")?, limits.max_payload_bytes, "raw payload length")?;
    let stored_len = limit(r.u64("payload length")?, limits.max_payload_bytes, "payload length")?;
    if reserved != 0 {
        return Err(CodecError::InvalidMessage(format!("reserved header field is {reserved}, must be 0")));
    }
    if tensor_count > limits.max_tensors {
        return Err(CodecError::LimitExceeded(format!(
            "{tensor_count} tensors, the limit is {}",
            limits.max_tensors
        )));
    }
    let compressed = flags & FLAG_ZSTD != 0;
    if !compressed && stored_len != raw_payload_len {
        return Err(CodecError::InvalidMessage(format!(
            "uncompressed payload of {stored_len} bytes but raw length {raw_payload_len}"
        )));
    }

    let mut tensors: Vec<TensorSpec> = Vec::with_capacity(tensor_count);
    let mut tensor_bytes = 0usize;
    for index in 0..tensor_count {
        let name_len = usize::from(r.u8("tensor name length")?);
        let name = std::str::from_utf8(r.take(name_len, "tensor name")?)
            .map_err(|_| CodecError::InvalidMessage(format!("tensor {index} has a name that is not UTF-8")))?
            .to_string();
        if name.is_empty() {
            return Err(CodecError::InvalidMessage(format!("tensor {index} has an empty name")));
        }
        if tensors.iter().any(|t| t.name == name) {
            return Err(CodecError::InvalidMessage(format!("duplicate tensor name '{name}'")));
        }
        let code = r.u8("tensor dtype")?;
        let dtype = Dtype::from_code(code).ok_or_else(|| {
            CodecError::InvalidMessage(format!("tensor '{name}' has unknown dtype code {code}"))
        })?;
        let ndim = usize::from(r.u8("tensor ndim")?);
        if ndim == 0 || ndim > MAX_NDIM {
            return Err(CodecError::InvalidMessage(format!(
                "tensor '{name}' has {ndim} dimensions (1..={MAX_NDIM} allowed)"
            )));
        }
        let mut shape = Vec::with_capacity(ndim);
        for _ in 0..ndim {
            shape.push(r.u32("tensor dimension")? as usize);
        }
        if shape.contains(&0) {
            return Err(CodecError::InvalidMessage(format!(
                "tensor '{name}' has shape {shape:?} with a zero"
            )));
        }
        let elements = shape
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .filter(|&n| n <= limits.max_tensor_elements)
            .ok_or_else(|| {
                CodecError::LimitExceeded(format!(
                    "tensor '{name}' of shape {shape:?} has more than {} values",
                    limits.max_tensor_elements
                ))
            })?;
        let expected = dtype.encoded_len(shape[0], elements).filter(|&n| n <= limits.max_payload_bytes);
        let payload_bytes = r.u64("tensor payload length")?;
        let Some(expected) = expected else {
            return Err(CodecError::LimitExceeded(format!(
                "tensor '{name}' needs more than {} payload bytes",
                limits.max_payload_bytes
            )));
        };
        if payload_bytes != expected as u64 {
            return Err(CodecError::InvalidMessage(format!(
                "tensor '{name}' ({} {shape:?}) claims {payload_bytes} payload bytes, its encoding takes {expected}",
                dtype.name()
            )));
        }
        tensor_bytes += expected;
        tensors.push(TensorSpec { name, dtype, shape, payload_bytes: expected });
    }
    if tensor_bytes != raw_payload_len {
        return Err(CodecError::InvalidMessage(format!(
            "tensors take {tensor_bytes} payload bytes, the header says {raw_payload_len}"
        )));
    }
    let payload_start = r.pos;
    let total = payload_start + stored_len + CHECKSUM_LEN;
    if data.len() < total {
        return Err(CodecError::Truncated(format!("message needs {total} bytes, has {}", data.len())));
    }
    if data.len() > total {
        return Err(CodecError::InvalidMessage(format!(
            "{} bytes after the end of the message ({total} bytes)",
            data.len() - total
        )));
    }
    let body = &data[..total - CHECKSUM_LEN];
    let stored_crc = u32::from_le_bytes([data[total - 4], data[total - 3], data[total - 2], data[total - 1]]);
    let computed = crc32fast::hash(body);
    if stored_crc != computed {
        return Err(CodecError::ChecksumMismatch { stored: stored_crc, computed });
    }
    let header = Header { sender, seq, stamp_ns, pose, altitude, grid, window };
    if let Some(problem) = header.problem() {
        return Err(CodecError::InvalidMessage(problem));
    }
    Ok(MessageInfo {
        header,
        version,
        compressed,
        nbytes: total,
        tensors,
        payload_range: (payload_start, payload_start + stored_len),
        raw_payload_len,
    })
}

fn bad_magic(data: &[u8]) -> CodecError {
    CodecError::BadMagic { expected: MAGIC, found: data[..data.len().min(4)].to_vec() }
}

/// Decodes and dequantises a message with the default [`DecodeLimits`].
pub fn decode(data: &[u8]) -> Result<DecodedMessage> {
    decode_with_limits(data, &DecodeLimits::default())
}

/// [`decode`] with explicit limits.
pub fn decode_with_limits(data: &[u8], limits: &DecodeLimits) -> Result<DecodedMessage> {
    let info = decode_header_with_limits(data, limits)?;
    let stored = &data[info.payload_range.0..info.payload_range.1];
    let decompressed;
    let payload: &[u8] = if info.compressed {
        decompressed = decompress_exact(stored, info.raw_payload_len)?;
        &decompressed
    } else {
        stored
    };
    let mut tensors = Vec::with_capacity(info.tensors.len());
    let mut offset = 0;
    for spec in &info.tensors {
        let bytes = &payload[offset..offset + spec.payload_bytes];
        offset += spec.payload_bytes;
        let values = quant::decode(spec.dtype, spec.shape[0], spec.elements(), bytes, &spec.name)?;
        tensors.push(DecodedTensor { name: spec.name.clone(), shape: spec.shape.clone(), values });
    }
    Ok(DecodedMessage { info, tensors })
}

/// Decompresses one zstd frame that must expand to exactly `raw_len` bytes (already within limits).
fn decompress_exact(stored: &[u8], raw_len: usize) -> Result<Vec<u8>> {
    let mut decompressor = zstd::bulk::Decompressor::new()
        .map_err(|e| CodecError::InvalidMessage(format!("cannot start zstd: {e}")))?;
    let out = decompressor.decompress(stored, raw_len).map_err(|e| {
        CodecError::InvalidMessage(format!("zstd payload does not decompress to {raw_len} bytes: {e}"))
    })?;
    if out.len() != raw_len {
        return Err(CodecError::InvalidMessage(format!(
            "zstd payload decompresses to {} bytes, the header says {raw_len}",
            out.len()
        )));
    }
    Ok(out)
}
