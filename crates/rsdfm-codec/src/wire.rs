//! The collaboration message, wire format versions 1 and 2 (`wire-format.md` at the crate root is the
//! normative spec; `docs/wire-format.md` of the repository is the same file).
//!
//! ```text
//! fixed header (124 B) | tensor table (variable) | payload (raw or one zstd frame) | CRC-32 (4 B)
//! ```
//! All integers and floats are little-endian. The decoder validates every length against the bytes
//! that remain and against [`DecodeLimits`] before allocating, verifies the CRC before looking at the
//! payload, and never panics.
//!
//! Version 2 adds the discrete dtypes (u8, u32, bits), tensors with a zero dimension and sparse maps
//! ([`crate::sparse`]); an encoder labels each message with the lowest version whose rules it meets, so
//! that a message a version-1 decoder can read is the version-1 message, byte for byte.

use crate::discrete::{self, TensorValues};
use crate::error::{CodecError, Result};
use crate::grid::{Grid, Pose};
use crate::quant::{self, Dtype};
use crate::simd::append_written_by;
use crate::sparse::{self, Cells, Fault, SparseMap};
use std::collections::HashSet;
use std::mem::MaybeUninit;

/// The first four bytes of every message.
pub const MAGIC: [u8; 4] = *b"RSDF";
/// The newest wire format version, which this crate reads with every older one.
pub const FORMAT_VERSION: u16 = 2;
/// The oldest wire format version this crate reads.
pub const MIN_FORMAT_VERSION: u16 = 1;
/// The MCAP `message_encoding` of recorded messages: the format's name and the version a reader needs.
pub const MESSAGE_ENCODING: &str = "rsdfm-collab/2";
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
/// Highest zstd level of a payload (level 0 leaves it raw).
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
    /// Why this header cannot go on the wire, if it cannot: a non-finite pose or altitude, or a zero
    /// window (its grid is valid by construction). [`encode`] reports it as [`CodecError::Encode`], a
    /// decoder as [`CodecError::InvalidMessage`].
    pub fn problem(&self) -> Option<String> {
        if !self.pose.is_finite() {
            return Some(format!("pose {:?} has non-finite values", self.pose.to_array()));
        }
        if !self.altitude.is_finite() {
            return Some(format!("altitude {} is not finite", self.altitude));
        }
        if self.window == 0 {
            return Some("window must be at least 1".to_string());
        }
        None
    }
}

/// A tensor handed to [`encode`]: values of `shape` in C order (for a real one, channel axis first),
/// and how they are stored.
#[derive(Debug, Clone, Copy)]
pub struct Tensor<'a> {
    pub name: &'a str,
    pub shape: &'a [usize],
    pub data: TensorData<'a>,
}

impl<'a> Tensor<'a> {
    /// A real tensor: channel-major `values` of `shape`, stored as `dtype` (f32, f16 or int8).
    pub fn real(name: &'a str, shape: &'a [usize], values: &'a [f32], dtype: Dtype) -> Self {
        Tensor { name, shape, data: TensorData::Real { values, dtype } }
    }
}

/// The values of a [`Tensor`], by dtype.
#[derive(Debug, Clone, Copy)]
pub enum TensorData<'a> {
    /// Real values stored as `dtype`: f32, f16 or int8 (per channel of axis 0).
    Real {
        values: &'a [f32],
        dtype: Dtype,
    },
    U8(&'a [u8]),
    U32(&'a [u32]),
    /// Booleans stored as a bitmap.
    Bits(&'a [bool]),
}

impl TensorData<'_> {
    fn dtype(&self) -> Dtype {
        match self {
            TensorData::Real { dtype, .. } => *dtype,
            TensorData::U8(_) => Dtype::U8,
            TensorData::U32(_) => Dtype::U32,
            TensorData::Bits(_) => Dtype::Bits,
        }
    }

    fn len(&self) -> usize {
        match self {
            TensorData::Real { values, .. } => values.len(),
            TensorData::U8(v) => v.len(),
            TensorData::U32(v) => v.len(),
            TensorData::Bits(v) => v.len(),
        }
    }

    /// Writes the encoding of these values (`channels` channels, for int8) into every byte of `dst`, its
    /// length in the tensor table.
    fn encode_to(&self, channels: usize, name: &str, dst: &mut [MaybeUninit<u8>]) -> Result<()> {
        match *self {
            TensorData::Real { values, dtype } => quant::encode_to(dtype, channels, values, name, dst)?,
            TensorData::U8(values) => discrete::encode_u8(values, dst),
            TensorData::U32(values) => discrete::encode_u32(values, dst),
            TensorData::Bits(values) => discrete::encode_bits(values, dst),
        }
        Ok(())
    }

    /// These values as the cells of a sparse map.
    fn cells(&self) -> Cells<'_> {
        match *self {
            TensorData::Bits(mask) => Cells::Mask(mask),
            TensorData::U32(indices) => Cells::Indices(indices),
            TensorData::Real { .. } | TensorData::U8(_) => Cells::Neither,
        }
    }
}

/// `zstd_level` as [`encode`] takes it, if it is 0 (off) or 1..=[`MAX_ZSTD_LEVEL`], else
/// [`CodecError::Encode`] (for a caller holding a wider integer, such as a Python int).
pub fn checked_zstd_level(zstd_level: i64) -> Result<i32> {
    match i32::try_from(zstd_level) {
        Ok(level) if (0..=MAX_ZSTD_LEVEL).contains(&level) => Ok(level),
        _ => Err(CodecError::Encode(format!(
            "zstd level must be 0 (off) or 1..={MAX_ZSTD_LEVEL}, got {zstd_level}"
        ))),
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

impl DecodeLimits {
    /// 64 tensors, 2²⁶ values per tensor, 256 MiB of payload: ~50× the paper-size f32 message. What
    /// every encoder checks its messages against.
    pub const DEFAULT: DecodeLimits =
        DecodeLimits { max_tensors: 64, max_tensor_elements: 1 << 26, max_payload_bytes: 256 << 20 };
}

impl Default for DecodeLimits {
    /// [`DecodeLimits::DEFAULT`].
    fn default() -> Self {
        DecodeLimits::DEFAULT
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

    /// Whether a version-1 decoder reads this entry: a real dtype and no zero dimension.
    fn is_version_1(&self) -> bool {
        self.dtype.is_real() && !self.shape.contains(&0)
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
    /// The sparse maps among the tensors (version 2), in table order of their values.
    pub sparse_maps: Vec<SparseMap>,
    payload_range: (usize, usize),
    raw_payload_len: usize,
}

/// One decoded tensor: values of `shape` in C order (real dtypes dequantised to f32).
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedTensor {
    pub name: String,
    /// The dtype it was stored as.
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub values: TensorValues,
}

/// A fully decoded message.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedMessage {
    pub info: MessageInfo,
    /// Tensors in table order.
    pub tensors: Vec<DecodedTensor>,
}

/// Encodes one message, labelled with the lowest version whose rules it meets (§10), its payload raw
/// (`zstd_level` 0) or one zstd frame at level 1..=[`MAX_ZSTD_LEVEL`].
///
/// Fails with [`CodecError::Encode`] on bad input: non-finite values or header fields,
/// empty/duplicate/overlong names, shapes that do not match the values, more than [`MAX_NDIM`]
/// dimensions, a real tensor of a discrete dtype, malformed sparse maps ([`crate::sparse`]), tensors
/// [`DecodeLimits::DEFAULT`] would reject, or a zstd level outside 0..=[`MAX_ZSTD_LEVEL`].
pub fn encode(header: &Header, tensors: &[Tensor<'_>], zstd_level: i32) -> Result<Vec<u8>> {
    MessageLayout::new(header, tensors, zstd_level)?.to_vec()
}

/// A message checked and laid out before its payload is encoded: [`encode`] in two steps, so that a raw
/// message, whose length is then known, can be written straight into memory the caller provides (the
/// Python bindings write into a new `bytes` object instead of copying a `Vec` into one).
#[derive(Debug)]
pub struct MessageLayout<'a> {
    tensors: &'a [Tensor<'a>],
    /// The fixed header and the tensor table; the stored payload length is still 0 for a zstd frame.
    prefix: Vec<u8>,
    /// Payload bytes of each tensor, in table order.
    payload_bytes: Vec<usize>,
    zstd_level: i32,
}

impl<'a> MessageLayout<'a> {
    /// Checks `header`, `tensors` and `zstd_level` as [`encode`] does (all but the values, which are
    /// checked while they are encoded) and lays out the message.
    pub fn new(header: &Header, tensors: &'a [Tensor<'a>], zstd_level: i32) -> Result<Self> {
        let limits = DecodeLimits::DEFAULT;
        if let Some(problem) = header.problem() {
            return Err(CodecError::Encode(problem));
        }
        let zstd_level = checked_zstd_level(zstd_level.into())?;
        if tensors.len() > limits.max_tensors {
            return Err(CodecError::Encode(format!(
                "{} tensors, more than the decoder's limit of {}",
                tensors.len(),
                limits.max_tensors
            )));
        }
        let mut names = HashSet::new();
        let mut specs = Vec::with_capacity(tensors.len());
        for tensor in tensors {
            if !names.insert(tensor.name) {
                return Err(CodecError::Encode(format!("duplicate tensor name '{}'", tensor.name)));
            }
            specs.push(spec_of(tensor, &limits)?);
        }
        let raw_len: usize = specs.iter().map(|s| s.payload_bytes).sum();
        if raw_len > limits.max_payload_bytes {
            return Err(CodecError::Encode(format!(
                "payload of {raw_len} bytes is more than the decoder's limit of {}",
                limits.max_payload_bytes
            )));
        }
        let sparse_maps = sparse::sparse_maps(&specs, &header.grid, limits.max_tensor_elements).map_err(
            |fault| match fault {
                Fault::Invalid(e) => CodecError::Encode(e),
                Fault::Limit { what, limit } => CodecError::Encode(format!("{what}, the limit is {limit}")),
            },
        )?;
        for map in &sparse_maps {
            sparse::check_cells(map, tensors[map.cells].data.cells()).map_err(CodecError::Encode)?;
        }
        let version = if specs.iter().all(TensorSpec::is_version_1) { 1 } else { FORMAT_VERSION };
        let compress = zstd_level > 0;
        let flags = if compress { FLAG_ZSTD } else { 0 };
        let mut prefix = Vec::with_capacity(HEADER_LEN + 64 * specs.len());
        write_header(header, version, flags, specs.len(), raw_len, &mut prefix);
        for spec in &specs {
            write_table_entry(spec, &mut prefix);
        }
        if !compress {
            prefix[HEADER_LEN - 8..HEADER_LEN].copy_from_slice(&(raw_len as u64).to_le_bytes());
        }
        let payload_bytes = specs.iter().map(|s| s.payload_bytes).collect();
        Ok(MessageLayout { tensors, prefix, payload_bytes, zstd_level })
    }

    /// The length of the whole message if its payload is raw (zstd level 0); a zstd frame's length is
    /// known only once it is written.
    pub fn raw_message_len(&self) -> Option<usize> {
        (self.zstd_level == 0)
            .then(|| self.prefix.len() + self.payload_bytes.iter().sum::<usize>() + CHECKSUM_LEN)
    }

    /// Writes the raw message into `out`, every byte of it when this returns `Ok`: `out` must be
    /// [`Self::raw_message_len`] bytes long. Fails as [`encode`] does on the tensors' values, and
    /// with [`CodecError::InvalidArgument`] for a zstd layout or an `out` of another length.
    pub fn write_raw(&self, out: &mut [MaybeUninit<u8>]) -> Result<()> {
        let Some(len) = self.raw_message_len() else {
            return Err(CodecError::InvalidArgument("a zstd payload is only written by to_vec".into()));
        };
        if out.len() != len {
            return Err(CodecError::InvalidArgument(format!(
                "the message is {len} bytes, not the {} given",
                out.len()
            )));
        }
        let (body, checksum) = out.split_at_mut(len - CHECKSUM_LEN);
        let (prefix, mut payload) = body.split_at_mut(self.prefix.len());
        for (d, &b) in prefix.iter_mut().zip(&self.prefix) {
            d.write(b);
        }
        self.write_payload(&mut payload)?;
        // SAFETY: every byte of `body` was written above: the prefix, and the payload by
        // `write_payload`, which wrote each tensor's bytes (it returned `Ok`); `MaybeUninit<u8>` has the
        // layout of `u8`.
        let body = unsafe { &*(body as *const [MaybeUninit<u8>] as *const [u8]) };
        for (d, b) in checksum.iter_mut().zip(crc32fast::hash(body).to_le_bytes()) {
            d.write(b);
        }
        Ok(())
    }

    /// The whole message, raw or with its payload as one zstd frame.
    pub fn to_vec(&self) -> Result<Vec<u8>> {
        if let Some(len) = self.raw_message_len() {
            let mut out = Vec::new();
            // SAFETY: `write_raw` writes every byte of its `len`-byte output when it returns `Ok`.
            unsafe { append_written_by(&mut out, len, |dst| self.write_raw(dst))? };
            return Ok(out);
        }
        let raw_len = self.payload_bytes.iter().sum();
        let mut payload = Vec::new();
        // SAFETY: `write_payload` writes every byte of its `raw_len`-byte output when it returns `Ok`.
        unsafe { append_written_by(&mut payload, raw_len, |mut dst| self.write_payload(&mut dst))? };
        let mut out = self.prefix.clone();
        quant::append_zstd_frame(&payload, self.zstd_level, &mut out)?;
        let stored_len = (out.len() - self.prefix.len()) as u64;
        out[HEADER_LEN - 8..HEADER_LEN].copy_from_slice(&stored_len.to_le_bytes());
        let crc = crc32fast::hash(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        Ok(out)
    }

    /// Writes the raw payload, tensor by tensor, into every byte of `dst` (as long as the payload).
    fn write_payload(&self, dst: &mut &mut [MaybeUninit<u8>]) -> Result<()> {
        for (tensor, &bytes) in self.tensors.iter().zip(&self.payload_bytes) {
            let (this, rest) = std::mem::take(dst).split_at_mut(bytes);
            tensor.data.encode_to(channels_of(tensor.shape), tensor.name, this)?;
            *dst = rest;
        }
        Ok(())
    }
}

/// The channels of a tensor of `shape` (axis 0; the encoder has checked that there is one).
fn channels_of(shape: &[usize]) -> usize {
    shape[0]
}

/// The table entry of `tensor`, checked: its name, its shape against its values, its dtype and the
/// decoder's limits.
fn spec_of(tensor: &Tensor<'_>, limits: &DecodeLimits) -> Result<TensorSpec> {
    let name = tensor.name;
    if name.is_empty() || name.len() > MAX_NAME_LEN {
        return Err(CodecError::Encode(format!(
            "tensor name '{name}' must be 1..={MAX_NAME_LEN} bytes of UTF-8"
        )));
    }
    if tensor.shape.is_empty() || tensor.shape.len() > MAX_NDIM {
        return Err(CodecError::Encode(format!(
            "tensor '{name}' has {} dimensions (1..={MAX_NDIM} supported)",
            tensor.shape.len()
        )));
    }
    if tensor.shape.iter().any(|&d| d > u32::MAX as usize) {
        return Err(CodecError::Encode(format!(
            "tensor '{name}' has shape {:?} (every dimension must be below 2^32)",
            tensor.shape
        )));
    }
    let elements = tensor.shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
    let len = tensor.data.len();
    if elements != Some(len) {
        return Err(CodecError::Encode(format!(
            "tensor '{name}' has {len} values but shape {:?}",
            tensor.shape
        )));
    }
    if len > limits.max_tensor_elements {
        return Err(CodecError::Encode(format!(
            "tensor '{name}' has {len} values, more than the decoder's limit of {}",
            limits.max_tensor_elements
        )));
    }
    let dtype = tensor.data.dtype();
    if let TensorData::Real { .. } = tensor.data {
        if !dtype.is_real() {
            return Err(CodecError::Encode(format!(
                "tensor '{name}': {} does not store real values",
                dtype.name()
            )));
        }
    }
    let payload_bytes = dtype
        .encoded_len(channels_of(tensor.shape), len)
        .ok_or_else(|| CodecError::Encode(format!("tensor '{name}' is too large")))?;
    Ok(TensorSpec { name: name.to_string(), dtype, shape: tensor.shape.to_vec(), payload_bytes })
}

/// Appends the fixed header (§2), its stored payload length 0 until the encoder patches it.
fn write_header(
    header: &Header,
    version: u16,
    flags: u16,
    tensors: usize,
    raw_len: usize,
    out: &mut Vec<u8>,
) {
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&version.to_le_bytes());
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
    out.extend_from_slice(&(tensors as u16).to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out.extend_from_slice(&(raw_len as u64).to_le_bytes());
    out.extend_from_slice(&0u64.to_le_bytes());
    debug_assert_eq!(out.len(), HEADER_LEN);
}

/// Appends one tensor table entry (§3).
fn write_table_entry(spec: &TensorSpec, out: &mut Vec<u8>) {
    out.push(spec.name.len() as u8);
    out.extend_from_slice(spec.name.as_bytes());
    out.push(spec.dtype as u8);
    out.push(spec.shape.len() as u8);
    for &d in &spec.shape {
        out.extend_from_slice(&(d as u32).to_le_bytes());
    }
    out.extend_from_slice(&(spec.payload_bytes as u64).to_le_bytes());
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
            return Err(CodecError::Truncated {
                what: what.to_string(),
                offset: self.pos,
                needed: n as u64,
                available: remaining,
            });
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
        _ => Err(CodecError::limit(format!("{what} is {value}"), max)),
    }
}

/// Parses and verifies a message (structure, `limits`, checksum, header values) without touching the
/// payload: [`decode`] without the tensors' values.
///
/// In the order of the spec's checks (§8): the magic, version and flags; the fixed header's lengths;
/// the tensor table; the message's length and its checksum; then, its bytes verified, the header's
/// values and the sparse maps.
pub fn decode_header(data: &[u8], limits: &DecodeLimits) -> Result<MessageInfo> {
    let mut r = Reader { data, pos: 0 };
    let fixed = FixedHeader::read(&mut r, limits)?;
    let tensors = read_table(&mut r, &fixed, limits)?;
    let payload_range = (r.pos, r.pos + fixed.stored_len);
    let nbytes = check_frame(data, payload_range.1)?;
    let header = fixed.header()?;
    let sparse_maps = sparse_maps_of(&tensors, &header.grid, fixed.version, limits)?;
    Ok(MessageInfo {
        header,
        version: fixed.version,
        compressed: fixed.compressed,
        nbytes,
        tensors,
        sparse_maps,
        payload_range,
        raw_payload_len: fixed.raw_payload_len,
    })
}

/// The fixed header (§2) as read: its lengths within the limits, its values not yet checked (they are
/// once the checksum has verified their bytes).
struct FixedHeader {
    version: u16,
    compressed: bool,
    sender: u32,
    seq: u64,
    stamp_ns: u64,
    pose: Pose,
    altitude: f64,
    /// `[x_min, x_max, y_min, y_max, resolution]`.
    grid: [f64; 5],
    window: u32,
    tensor_count: usize,
    /// Bytes of the payload once decompressed.
    raw_payload_len: usize,
    /// Bytes of the payload on the wire.
    stored_len: usize,
}

impl FixedHeader {
    /// Reads the fixed header: its preamble ([`read_preamble`]), then its fields; checks the reserved
    /// field, the tensor count and payload lengths against `limits`, and that a raw payload's two lengths
    /// agree.
    fn read(r: &mut Reader<'_>, limits: &DecodeLimits) -> Result<Self> {
        let (version, flags) = read_preamble(r)?;
        let sender = r.u32("sender")?;
        let seq = r.u64("seq")?;
        let stamp_ns = r.u64("stamp_ns")?;
        let pose = Pose { x: r.f64("pose x")?, y: r.f64("pose y")?, yaw: r.f64("pose yaw")? };
        let altitude = r.f64("altitude")?;
        let grid = [
            r.f64("grid x_min")?,
            r.f64("grid x_max")?,
            r.f64("grid y_min")?,
            r.f64("grid y_max")?,
            r.f64("grid resolution")?,
        ];
        let window = r.u32("window")?;
        let tensor_count = usize::from(r.u16("tensor count")?);
        let reserved = r.u16("reserved")?;
        let raw_payload_len =
            limit(r.u64("raw payload length")?, limits.max_payload_bytes, "raw payload length")?;
        let stored_len = limit(r.u64("payload length")?, limits.max_payload_bytes, "payload length")?;
        if reserved != 0 {
            return Err(CodecError::InvalidMessage(format!(
                "reserved header field is {reserved}, must be 0"
            )));
        }
        if tensor_count > limits.max_tensors {
            return Err(CodecError::limit(format!("{tensor_count} tensors"), limits.max_tensors));
        }
        let compressed = flags & FLAG_ZSTD != 0;
        if !compressed && stored_len != raw_payload_len {
            return Err(CodecError::InvalidMessage(format!(
                "uncompressed payload of {stored_len} bytes but raw length {raw_payload_len}"
            )));
        }
        Ok(FixedHeader {
            version,
            compressed,
            sender,
            seq,
            stamp_ns,
            pose,
            altitude,
            grid,
            window,
            tensor_count,
            raw_payload_len,
            stored_len,
        })
    }

    /// The header these fields make, valid: its grid ([`Grid::new`]'s rules) and [`Header::problem`].
    fn header(&self) -> Result<Header> {
        let grid = Grid::checked(self.grid).map_err(CodecError::InvalidMessage)?;
        let header = Header {
            sender: self.sender,
            seq: self.seq,
            stamp_ns: self.stamp_ns,
            pose: self.pose,
            altitude: self.altitude,
            grid,
            window: self.window,
        };
        match header.problem() {
            Some(problem) => Err(CodecError::InvalidMessage(problem)),
            None => Ok(header),
        }
    }
}

/// Reads the magic, the version and the flags, `(version, flags)`, and requires the whole fixed header to
/// be there: other bytes, a version this decoder does not read and a cut header are told apart first. A
/// prefix of the magic is a cut message, anything else bad magic.
fn read_preamble(r: &mut Reader<'_>) -> Result<(u16, u16)> {
    let data = r.data;
    let magic = r.array::<4>("magic").map_err(|e| match data.len() {
        n if n > 0 && !MAGIC.starts_with(data) => bad_magic(data),
        _ => e,
    })?;
    if magic != MAGIC {
        return Err(bad_magic(data));
    }
    let version = r.u16("version")?;
    if !(MIN_FORMAT_VERSION..=FORMAT_VERSION).contains(&version) {
        return Err(CodecError::UnsupportedVersion { found: version, supported: FORMAT_VERSION });
    }
    let flags = r.u16("flags")?;
    if data.len() < HEADER_LEN {
        return Err(CodecError::Truncated {
            what: "the header".to_string(),
            offset: 0,
            needed: HEADER_LEN as u64,
            available: data.len(),
        });
    }
    if flags & !FLAG_ZSTD != 0 {
        return Err(CodecError::InvalidMessage(format!("unknown flag bits {flags:#06x}")));
    }
    Ok((version, flags))
}

/// Reads the tensor table (§3) of the count `fixed` states, entry by entry ([`read_entry`]); together
/// the entries must take the raw payload length it states.
fn read_table(r: &mut Reader<'_>, fixed: &FixedHeader, limits: &DecodeLimits) -> Result<Vec<TensorSpec>> {
    let mut tensors: Vec<TensorSpec> = Vec::with_capacity(fixed.tensor_count);
    for index in 0..fixed.tensor_count {
        let spec = read_entry(r, index, &tensors, fixed.version, limits)?;
        tensors.push(spec);
    }
    let tensor_bytes: usize = tensors.iter().map(|t| t.payload_bytes).sum();
    if tensor_bytes != fixed.raw_payload_len {
        return Err(CodecError::InvalidMessage(format!(
            "tensors take {tensor_bytes} payload bytes, the header says {}",
            fixed.raw_payload_len
        )));
    }
    Ok(tensors)
}

/// Reads table entry `index`, after the entries `earlier`: a non-empty UTF-8 name of its own, a known
/// dtype, 1..=[`MAX_NDIM`] dimensions, what `version` allows (discrete dtypes and zero dimensions
/// arrived with version 2), values and payload bytes within `limits`, and the payload length its
/// encoding takes.
fn read_entry(
    r: &mut Reader<'_>,
    index: usize,
    earlier: &[TensorSpec],
    version: u16,
    limits: &DecodeLimits,
) -> Result<TensorSpec> {
    let name_len = usize::from(r.u8("tensor name length")?);
    let name = std::str::from_utf8(r.take(name_len, "tensor name")?)
        .map_err(|_| CodecError::InvalidMessage(format!("tensor {index} has a name that is not UTF-8")))?
        .to_string();
    if name.is_empty() {
        return Err(CodecError::InvalidMessage(format!("tensor {index} has an empty name")));
    }
    if earlier.iter().any(|t| t.name == name) {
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
    if version == 1 && !dtype.is_real() {
        return Err(CodecError::InvalidMessage(format!(
            "tensor '{name}' has dtype {}, which needs format version 2",
            dtype.name()
        )));
    }
    if version == 1 && shape.contains(&0) {
        return Err(CodecError::InvalidMessage(format!(
            "tensor '{name}' has shape {shape:?} with a zero, which needs format version 2"
        )));
    }
    let elements = shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .filter(|&n| n <= limits.max_tensor_elements)
        .ok_or_else(|| {
            CodecError::limit(
                format!("tensor '{name}' of shape {shape:?} has too many values"),
                limits.max_tensor_elements,
            )
        })?;
    let expected = dtype.encoded_len(shape[0], elements).filter(|&n| n <= limits.max_payload_bytes);
    let payload_bytes = r.u64("tensor payload length")?;
    let Some(expected) = expected else {
        return Err(CodecError::limit(
            format!("tensor '{name}' ({} {shape:?}) needs too many payload bytes", dtype.name()),
            limits.max_payload_bytes,
        ));
    };
    if payload_bytes != expected as u64 {
        return Err(CodecError::InvalidMessage(format!(
            "tensor '{name}' ({} {shape:?}) claims {payload_bytes} payload bytes, its encoding takes {expected}",
            dtype.name()
        )));
    }
    Ok(TensorSpec { name, dtype, shape, payload_bytes: expected })
}

/// The length of a message whose payload ends at `payload_end`: `data` must be exactly that long (no
/// more, no less) and end in the CRC-32 of every byte before the trailer.
fn check_frame(data: &[u8], payload_end: usize) -> Result<usize> {
    let total = payload_end + CHECKSUM_LEN;
    if data.len() < total {
        return Err(CodecError::Truncated {
            what: "the message".to_string(),
            offset: 0,
            needed: total as u64,
            available: data.len(),
        });
    }
    if data.len() > total {
        return Err(CodecError::InvalidMessage(format!(
            "{} bytes after the end of the message ({total} bytes)",
            data.len() - total
        )));
    }
    let (body, trailer) = data.split_at(payload_end);
    let stored = u32::from_le_bytes([trailer[0], trailer[1], trailer[2], trailer[3]]);
    let computed = crc32fast::hash(body);
    if stored != computed {
        return Err(CodecError::ChecksumMismatch { stored, computed });
    }
    Ok(total)
}

/// The sparse maps of a verified table on `grid` (§4.1); version 1 knew none, so its names are only
/// names.
fn sparse_maps_of(
    tensors: &[TensorSpec],
    grid: &Grid,
    version: u16,
    limits: &DecodeLimits,
) -> Result<Vec<SparseMap>> {
    if version == 1 {
        return Ok(Vec::new());
    }
    sparse::sparse_maps(tensors, grid, limits.max_tensor_elements).map_err(|fault| match fault {
        Fault::Invalid(e) => CodecError::InvalidMessage(e),
        Fault::Limit { what, limit } => CodecError::limit(what, limit),
    })
}

fn bad_magic(data: &[u8]) -> CodecError {
    CodecError::BadMagic { expected: MAGIC, found: data[..data.len().min(4)].to_vec() }
}

/// Verifies a message against `limits` ([`DecodeLimits::DEFAULT`] are those of every encoder), then
/// decodes and dequantises its tensors.
pub fn decode(data: &[u8], limits: &DecodeLimits) -> Result<DecodedMessage> {
    let info = decode_header(data, limits)?;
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
        let values = match spec.dtype.is_real() {
            true => TensorValues::Real(quant::decode(
                spec.dtype,
                spec.shape[0],
                spec.elements(),
                bytes,
                &spec.name,
            )?),
            false => discrete::decode(spec.dtype, spec.elements(), bytes, &spec.name)?,
        };
        tensors.push(DecodedTensor {
            name: spec.name.clone(),
            dtype: spec.dtype,
            shape: spec.shape.clone(),
            values,
        });
    }
    for map in &info.sparse_maps {
        let cells = match &tensors[map.cells].values {
            TensorValues::Bits(mask) => Cells::Mask(mask),
            TensorValues::U32(indices) => Cells::Indices(indices),
            TensorValues::Real(_) | TensorValues::U8(_) => Cells::Neither,
        };
        sparse::check_cells(map, cells).map_err(CodecError::InvalidMessage)?;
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
