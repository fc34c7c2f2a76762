//! `rsdfm._codec`: thin PyO3 bindings of the `rsdfm-codec` crate (API: `python/rsdfm/_codec.pyi`).
//!
//! Every argument is checked here or by the crate, once: Python callers hand values straight through.
//! Every heavy call (encode, decode, warp, recording I/O) runs with the GIL released. Contiguous input
//! arrays are read in place while the GIL is released (numpy's read-only borrow is held), so callers must
//! not write to an array from another thread while it is being encoded or warped; a warp's `out=` array
//! is written in place the same way (numpy's writeable borrow held), so nothing may read or write it
//! from another thread until the call returns. Rayon's global pool is built by the first call, with
//! `RAYON_NUM_THREADS` threads if set; from the interpreter's main thread, that thread becomes the pool's
//! first worker (see `build_rayon_pool`).

use numpy::ndarray::{Array3, Dimension};
use numpy::{
    AllowTypeChange, Element, IntoPyArray, PyArray1, PyArray3, PyArrayDyn, PyArrayLike3, PyArrayLikeDyn,
    PyArrayMethods, PyReadonlyArray, PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::ffi;
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyBytes, PyDict, PyList, PyMapping, PyTuple, PyType};
use rsdfm_codec::recording::{self, Recorder, RecorderOptions, Recording};
use rsdfm_codec::warp::{Sample, WarpPlan};
use rsdfm_codec::wire::{self, DecodedMessage, Header, MessageInfo, Tensor, TensorData};
use rsdfm_codec::{sparse, CodecError as Error, Dtype, Grid, Pose, TensorValues};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::hash::{DefaultHasher, Hash, Hasher};
use std::mem::MaybeUninit;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, Once};

mod auth;

create_exception!(rsdfm._codec, CodecError, PyException, "Base class of every rsdfm codec error.");
create_exception!(
    rsdfm._codec,
    TruncatedError,
    CodecError,
    "The input ended before the message was complete."
);
create_exception!(
    rsdfm._codec,
    BadMagicError,
    CodecError,
    "The input does not start with the message magic."
);
create_exception!(
    rsdfm._codec,
    UnsupportedVersionError,
    CodecError,
    "A wire format version this build cannot read."
);
create_exception!(rsdfm._codec, ChecksumError, CodecError, "The CRC-32 trailer does not match the message.");
create_exception!(
    rsdfm._codec,
    LimitExceededError,
    CodecError,
    "A length or count is over the decoder's limits."
);
create_exception!(rsdfm._codec, InvalidMessageError, CodecError, "The message is structurally malformed.");
create_exception!(rsdfm._codec, EncodeError, CodecError, "encode() was given input it cannot represent.");
create_exception!(rsdfm._codec, RecordingError, CodecError, "MCAP I/O failed or a recording is malformed.");

/// `InvalidArgumentError(CodecError, ValueError)`, made on first use: `create_exception!` takes one base.
static INVALID_ARGUMENT: PyOnceLock<Py<PyType>> = PyOnceLock::new();

fn invalid_argument_type(py: Python<'_>) -> PyResult<&Bound<'_, PyType>> {
    let made = INVALID_ARGUMENT.get_or_try_init(py, || -> PyResult<Py<PyType>> {
        let bases = PyTuple::new(py, [py.get_type::<CodecError>(), py.get_type::<PyValueError>()])?;
        let namespace = PyDict::new(py);
        namespace.set_item("__module__", "rsdfm._codec")?;
        namespace.set_item(
            "__doc__",
            "A bad argument: a header field, pose, grid or map the crate cannot use (also a ValueError).",
        )?;
        let class = py.get_type::<PyType>().call1(("InvalidArgumentError", bases, namespace))?;
        Ok(class.cast_into::<PyType>()?.unbind())
    })?;
    Ok(made.bind(py))
}

/// An `InvalidArgumentError` carrying `text`.
fn invalid_argument(text: impl Into<String>) -> PyErr {
    let text = text.into();
    Python::attach(|py| match invalid_argument_type(py) {
        Ok(class) => PyErr::from_type(class.clone(), text),
        Err(failed) => failed,
    })
}

/// The Python exception of a crate error: one class per variant (the mapping the `.pyi` documents).
fn to_py(e: Error) -> PyErr {
    let text = e.to_string();
    match e {
        Error::Truncated(_) => TruncatedError::new_err(text),
        Error::BadMagic { .. } => BadMagicError::new_err(text),
        Error::UnsupportedVersion { .. } => UnsupportedVersionError::new_err(text),
        Error::ChecksumMismatch { .. } => ChecksumError::new_err(text),
        Error::LimitExceeded(_) => LimitExceededError::new_err(text),
        Error::InvalidMessage(_) => InvalidMessageError::new_err(text),
        Error::Encode(_) => EncodeError::new_err(text),
        Error::Recording(_) => RecordingError::new_err(text),
        Error::InvalidArgument(_) => invalid_argument(text),
        Error::Authentication { reason, .. } => auth::authentication_error(reason, text),
    }
}

// --- arguments ------------------------------------------------------------------------------------

fn repr(value: &Bound<'_, PyAny>) -> String {
    value.repr().map_or_else(|_| "<unprintable>".to_string(), |r| r.to_string())
}

/// An unsigned integer field (a Python int or a numpy integer) that fits `bits` bits.
fn unsigned<T: TryFrom<i128>>(field: &str, value: &Bound<'_, PyAny>, bits: u32) -> PyResult<T> {
    value.extract::<i128>().ok().and_then(|v| T::try_from(v).ok()).ok_or_else(|| {
        invalid_argument(format!("{field} must be an integer in [0, 2^{bits}), got {}", repr(value)))
    })
}

/// A real number (the crate checks that it is finite where that matters).
fn number(field: &str, value: &Bound<'_, PyAny>) -> PyResult<f64> {
    value
        .extract::<f64>()
        .map_err(|_| invalid_argument(format!("{field} must be a number, got {}", repr(value))))
}

/// `N` real numbers from any sequence (tuple, list, 1-D array); `meaning` names them for the error.
fn numbers<const N: usize>(field: &str, value: &Bound<'_, PyAny>, meaning: &str) -> PyResult<[f64; N]> {
    value.extract::<Vec<f64>>().ok().and_then(|v| <[f64; N]>::try_from(v).ok()).ok_or_else(|| {
        invalid_argument(format!("{field} must be {N} numbers {meaning}, got {}", repr(value)))
    })
}

fn pose_of(field: &str, value: &Bound<'_, PyAny>) -> PyResult<Pose> {
    numbers(field, value, "(x, y, yaw)").map(Pose::from_array)
}

fn grid_of(value: &Bound<'_, PyAny>) -> PyResult<Grid> {
    numbers("grid", value, "(x_min, x_max, y_min, y_max, resolution)").map(Grid::from_array)
}

/// What `value` is, for an error about it: its shape if it has one, else its type.
fn described(value: &Bound<'_, PyAny>) -> String {
    match value.getattr("shape") {
        Ok(shape) => format!("shape {}", repr(&shape)),
        Err(_) => value.get_type().name().map_or_else(|_| "?".to_string(), |n| n.to_string()),
    }
}

/// `value` as a `[C, Y, X]` float32 array (numpy casts other numeric dtypes), or `error` naming `what`.
fn float32_map<'py>(
    what: &str,
    value: &Bound<'py, PyAny>,
    error: fn(String) -> PyErr,
) -> PyResult<PyArrayLike3<'py, f32, AllowTypeChange>> {
    value.extract().map_err(|_| {
        error(format!("{what} must be a 3-D [C, Y, X] array of numbers, got {}", described(value)))
    })
}

/// The values of an array in C order: borrowed when contiguous, else copied once.
fn c_order<'a, T: Element + Copy, D: Dimension>(
    array: &'a PyReadonlyArray<'_, T, D>,
) -> PyResult<Cow<'a, [T]>> {
    if array.is_c_contiguous() {
        Ok(Cow::Borrowed(array.as_slice().map_err(|e| CodecError::new_err(e.to_string()))?))
    } else {
        Ok(Cow::Owned(array.as_array().iter().copied().collect()))
    }
}

// --- the header -----------------------------------------------------------------------------------

/// The field names of a header, in wire order.
const HEADER_FIELDS: [&str; 7] = ["sender", "seq", "stamp_ns", "pose", "altitude", "grid", "window"];

/// The sender's metadata carried by every message, valid by construction.
#[pyclass(frozen, eq, module = "rsdfm._codec", name = "Header")]
#[derive(PartialEq)]
struct PyHeader(Header);

#[pymethods]
impl PyHeader {
    #[new]
    #[pyo3(signature = (*, sender, seq, stamp_ns, pose, altitude, grid, window))]
    fn new(
        sender: &Bound<'_, PyAny>,
        seq: &Bound<'_, PyAny>,
        stamp_ns: &Bound<'_, PyAny>,
        pose: &Bound<'_, PyAny>,
        altitude: &Bound<'_, PyAny>,
        grid: &Bound<'_, PyAny>,
        window: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let header = Header {
            sender: unsigned("sender", sender, 32)?,
            seq: unsigned("seq", seq, 64)?,
            stamp_ns: unsigned("stamp_ns", stamp_ns, 64)?,
            pose: pose_of("pose", pose)?,
            altitude: number("altitude", altitude)?,
            grid: grid_of(grid)?,
            window: unsigned("window", window, 32)?,
        };
        match header.problem() {
            Some(problem) => Err(invalid_argument(problem)),
            None => Ok(PyHeader(header)),
        }
    }

    /// The field names, in wire order (the keyword arguments of the constructor).
    #[classattr]
    #[pyo3(name = "FIELDS")]
    fn fields(py: Python<'_>) -> PyResult<Py<PyTuple>> {
        Ok(PyTuple::new(py, HEADER_FIELDS)?.unbind())
    }

    #[getter]
    fn sender(&self) -> u32 {
        self.0.sender
    }
    #[getter]
    fn seq(&self) -> u64 {
        self.0.seq
    }
    #[getter]
    fn stamp_ns(&self) -> u64 {
        self.0.stamp_ns
    }
    #[getter]
    fn pose(&self) -> (f64, f64, f64) {
        let p = self.0.pose;
        (p.x, p.y, p.yaw)
    }
    #[getter]
    fn altitude(&self) -> f64 {
        self.0.altitude
    }
    #[getter]
    fn grid(&self) -> (f64, f64, f64, f64, f64) {
        let g = self.0.grid;
        (g.x_min, g.x_max, g.y_min, g.y_max, g.resolution)
    }
    #[getter]
    fn window(&self) -> u32 {
        self.0.window
    }

    /// `{field: value}` in wire order; `Header(**h.as_dict()) == h`.
    fn as_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let h = &self.0;
        let dict = PyDict::new(py);
        dict.set_item("sender", h.sender)?;
        dict.set_item("seq", h.seq)?;
        dict.set_item("stamp_ns", h.stamp_ns)?;
        dict.set_item("pose", self.pose())?;
        dict.set_item("altitude", h.altitude)?;
        dict.set_item("grid", self.grid())?;
        dict.set_item("window", h.window)?;
        Ok(dict)
    }

    /// A copy with some fields changed, checked as the constructor checks.
    #[pyo3(signature = (**changes))]
    fn replace<'py>(
        &self,
        py: Python<'py>,
        changes: Option<&Bound<'py, PyDict>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let fields = self.as_dict(py)?;
        if let Some(changes) = changes {
            fields.update(changes.as_mapping())?;
        }
        py.get_type::<PyHeader>().call((), Some(&fields))
    }

    fn __hash__(&self) -> u64 {
        let h = &self.0;
        let mut hasher = DefaultHasher::new();
        (h.sender, h.seq, h.stamp_ns, h.window).hash(&mut hasher);
        // + 0.0 maps -0.0 to 0.0: equal headers hash alike (the values are finite by construction).
        for v in h.pose.to_array().into_iter().chain([h.altitude]).chain(h.grid.to_array()) {
            (v + 0.0).to_bits().hash(&mut hasher);
        }
        hasher.finish()
    }

    fn __repr__(&self) -> String {
        let h = &self.0;
        let (p, g) = (h.pose.to_array(), h.grid.to_array());
        format!(
            "Header(sender={}, seq={}, stamp_ns={}, pose=({:?}, {:?}, {:?}), altitude={:?}, \
             grid=({:?}, {:?}, {:?}, {:?}, {:?}), window={})",
            h.sender, h.seq, h.stamp_ns, p[0], p[1], p[2], h.altitude, g[0], g[1], g[2], g[3], g[4], h.window
        )
    }
}

// --- messages -------------------------------------------------------------------------------------

/// A decoded (or header-only) message.
#[pyclass(frozen, module = "rsdfm._codec", name = "Message")]
struct Message {
    info: MessageInfo,
    tensors: Py<PyDict>,
}

#[pymethods]
impl Message {
    #[getter]
    fn header(&self) -> PyHeader {
        PyHeader(self.info.header)
    }
    /// Tensors by name in table order (empty for `decode_header`).
    #[getter]
    fn tensors<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.tensors.bind(py).copy()
    }
    /// Size of the message on the wire, bytes.
    #[getter]
    fn nbytes(&self) -> usize {
        self.info.nbytes
    }
    #[getter]
    fn version(&self) -> u16 {
        self.info.version
    }
    /// Whether the payload was zstd-compressed.
    #[getter]
    fn compressed(&self) -> bool {
        self.info.compressed
    }
    /// `[(name, dtype, shape, payload_bytes)]` in table order; payload bytes are uncompressed.
    #[getter]
    fn tensor_specs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let items = self
            .info
            .tensors
            .iter()
            .map(|t| Ok((t.name.as_str(), t.dtype.name(), PyTuple::new(py, &t.shape)?, t.payload_bytes)))
            .collect::<PyResult<Vec<_>>>()?;
        PyList::new(py, items)
    }
    /// `[(name, channels, count)]` of the sparse maps, in table order of their values.
    #[getter]
    fn sparse_maps(&self) -> Vec<(String, usize, usize)> {
        self.info.sparse_maps.iter().map(|m| (m.name.clone(), m.channels, m.count)).collect()
    }
    fn __repr__(&self) -> String {
        let specs: Vec<String> = self
            .info
            .tensors
            .iter()
            .map(|t| format!("{}: {} {:?}", t.name, t.dtype.name(), t.shape))
            .collect();
        format!(
            "Message(sender={}, seq={}, stamp_ns={}, nbytes={}, tensors=[{}])",
            self.info.header.sender,
            self.info.header.seq,
            self.info.header.stamp_ns,
            self.info.nbytes,
            specs.join(", ")
        )
    }
}

/// The names of the real dtypes (`quant=`), in wire-code order.
fn quant_names() -> Vec<&'static str> {
    Dtype::ALL.into_iter().filter(|d| d.is_real()).map(Dtype::name).collect()
}

/// One tensor argument of `encode`: a bool, uint8 or uint32 array as it is, anything else as float32.
enum Argument<'py> {
    Real(PyArrayLikeDyn<'py, f32, AllowTypeChange>),
    U8(PyReadonlyArrayDyn<'py, u8>),
    U32(PyReadonlyArrayDyn<'py, u32>),
    Bits(PyReadonlyArrayDyn<'py, bool>),
}

/// The values of an [`Argument`] in C order.
enum Values<'a> {
    Real(Cow<'a, [f32]>),
    U8(Cow<'a, [u8]>),
    U32(Cow<'a, [u32]>),
    Bits(Cow<'a, [bool]>),
}

/// `array` borrowed for reading, or an `EncodeError` naming tensor `name`.
fn readonly<'py, T: Element>(
    name: &str,
    array: &Bound<'py, PyArrayDyn<T>>,
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    array.try_readonly().map_err(|e| EncodeError::new_err(format!("tensor '{name}' cannot be read: {e}")))
}

impl<'py> Argument<'py> {
    fn of(name: &str, value: &Bound<'py, PyAny>) -> PyResult<Self> {
        if let Ok(array) = value.cast::<PyArrayDyn<bool>>() {
            return Ok(Argument::Bits(readonly(name, array)?));
        }
        if let Ok(array) = value.cast::<PyArrayDyn<u8>>() {
            return Ok(Argument::U8(readonly(name, array)?));
        }
        if let Ok(array) = value.cast::<PyArrayDyn<u32>>() {
            return Ok(Argument::U32(readonly(name, array)?));
        }
        value.extract().map(Argument::Real).map_err(|_| {
            EncodeError::new_err(format!(
                "tensor '{name}' must be an array of numbers, got {}",
                described(value)
            ))
        })
    }

    fn shape(&self) -> Vec<usize> {
        match self {
            Argument::Real(a) => a.shape().to_vec(),
            Argument::U8(a) => a.shape().to_vec(),
            Argument::U32(a) => a.shape().to_vec(),
            Argument::Bits(a) => a.shape().to_vec(),
        }
    }

    fn values(&self) -> PyResult<Values<'_>> {
        Ok(match self {
            Argument::Real(a) => Values::Real(c_order(a)?),
            Argument::U8(a) => Values::U8(c_order(a)?),
            Argument::U32(a) => Values::U32(c_order(a)?),
            Argument::Bits(a) => Values::Bits(c_order(a)?),
        })
    }
}

impl Values<'_> {
    /// The crate's view of these values, real ones stored as `quant`.
    fn data(&self, quant: Dtype) -> TensorData<'_> {
        match self {
            Values::Real(v) => TensorData::Real { values: v, dtype: quant },
            Values::U8(v) => TensorData::U8(v),
            Values::U32(v) => TensorData::U32(v),
            Values::Bits(v) => TensorData::Bits(v),
        }
    }
}

/// Encodes named arrays and the sender's header into one wire message: bool, uint8 and uint32 arrays as
/// bits, u8 and u32, every other array cast to float32 and stored as `quant`.
#[pyfunction]
#[pyo3(signature = (tensors, header, *, quant = "f32", zstd_level = 0))]
fn encode<'py>(
    py: Python<'py>,
    tensors: &Bound<'py, PyMapping>,
    header: &Bound<'py, PyHeader>,
    quant: &str,
    zstd_level: i64,
) -> PyResult<Bound<'py, PyBytes>> {
    let dtype = Dtype::from_name(quant).filter(|d| d.is_real()).ok_or_else(|| {
        EncodeError::new_err(format!(
            "unknown quant '{quant}' (expected one of {})",
            quant_names().join(", ")
        ))
    })?;
    let zstd_level = wire::checked_zstd_level(zstd_level).map_err(to_py)?;
    let items = tensors.items()?;
    let mut names = Vec::with_capacity(items.len());
    let mut arguments = Vec::with_capacity(items.len());
    for item in items.iter() {
        let (key, value) = item.extract::<(Bound<'py, PyAny>, Bound<'py, PyAny>)>()?;
        let name: String = key.extract().map_err(|_| EncodeError::new_err("tensor names must be str"))?;
        arguments.push(Argument::of(&name, &value)?);
        names.push(name);
    }
    let values = arguments.iter().map(Argument::values).collect::<PyResult<Vec<_>>>()?;
    let shapes: Vec<Vec<usize>> = arguments.iter().map(Argument::shape).collect();
    let views: Vec<Tensor<'_>> = (0..arguments.len())
        .map(|i| Tensor { name: &names[i], shape: &shapes[i], data: values[i].data(dtype) })
        .collect();
    let header = header.get().0;
    let layout = detach(py, || wire::MessageLayout::new(&header, &views, zstd_level)).map_err(to_py)?;
    match layout.raw_message_len() {
        // A raw message is written straight into the `bytes` object: no copy of the whole message.
        Some(len) => bytes_written_by(py, len, |out| detach(py, || layout.write_raw(out)).map_err(to_py)),
        None => Ok(PyBytes::new(py, &detach(py, || layout.to_vec()).map_err(to_py)?)),
    }
}

/// A new `bytes` object of `len` bytes, every one of them written by `write` when it returns `Ok` (the
/// object's memory is handed over uninitialised: `PyBytes::new_with` would zero it first).
fn bytes_written_by<'py>(
    py: Python<'py>,
    len: usize,
    write: impl FnOnce(&mut [MaybeUninit<u8>]) -> PyResult<()>,
) -> PyResult<Bound<'py, PyBytes>> {
    let size = ffi::Py_ssize_t::try_from(len).map_err(|_| EncodeError::new_err("message too large"))?;
    // SAFETY: `PyBytes_FromStringAndSize(NULL, n)` returns a new reference to a bytes object of `n`
    // uninitialised bytes, or NULL with an exception set, which `from_owned_ptr_or_err` turns into the
    // error.
    let bytes =
        unsafe { Bound::from_owned_ptr_or_err(py, ffi::PyBytes_FromStringAndSize(std::ptr::null(), size))? };
    // SAFETY: the object is new and reachable only through `bytes`, held here until it is returned, so
    // nothing reads or writes its `len`-byte buffer (which `PyBytes_AsString` returns for a bytes
    // object) but `write`, through a slice of `MaybeUninit<u8>` that claims no byte initialised; on an
    // error the object is dropped unread.
    let buffer = unsafe {
        std::slice::from_raw_parts_mut(ffi::PyBytes_AsString(bytes.as_ptr()).cast::<MaybeUninit<u8>>(), len)
    };
    write(buffer)?;
    // SAFETY: `bytes` was made by `PyBytes_FromStringAndSize`, so it is a bytes object.
    Ok(unsafe { bytes.cast_into_unchecked() })
}

/// `values` as a numpy array of `shape`.
fn array_of<'py, T: Element>(
    py: Python<'py>,
    values: Vec<T>,
    shape: Vec<usize>,
) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_vec(py, values).reshape(shape)?.into_any())
}

fn message_of(py: Python<'_>, decoded: DecodedMessage) -> PyResult<Message> {
    let dict = PyDict::new(py);
    for tensor in decoded.tensors {
        let array = match tensor.values {
            TensorValues::Real(v) => array_of(py, v, tensor.shape)?,
            TensorValues::U8(v) => array_of(py, v, tensor.shape)?,
            TensorValues::U32(v) => array_of(py, v, tensor.shape)?,
            TensorValues::Bits(v) => array_of(py, v, tensor.shape)?,
        };
        dict.set_item(tensor.name, array)?;
    }
    Ok(Message { info: decoded.info, tensors: dict.unbind() })
}

/// Verifies and decodes a wire message (`bytes` or `bytearray`); real tensors come back as float32
/// arrays, u8 / u32 / bits ones as uint8 / uint32 / bool arrays.
#[pyfunction]
fn decode(py: Python<'_>, data: Cow<'_, [u8]>) -> PyResult<Message> {
    let decoded = detach(py, || wire::decode(&data)).map_err(to_py)?;
    message_of(py, decoded)
}

/// Verifies a wire message (structure, limits, checksum) and returns its header; `.tensors` is empty.
#[pyfunction]
fn decode_header(py: Python<'_>, data: Cow<'_, [u8]>) -> PyResult<Message> {
    let info = detach(py, || wire::decode_header(&data)).map_err(to_py)?;
    Ok(Message { info, tensors: PyDict::new(py).unbind() })
}

/// The dtype of the cells of a sparse map with `count` of `grid_cells` cells sent: `"u32"` (an index
/// list) when it is smaller than the bitmap, else `"bits"`.
#[pyfunction]
fn sparse_cells_dtype(grid_cells: usize, count: usize) -> &'static str {
    sparse::cells_dtype(grid_cells, count).name()
}

// --- SE(2) warp -----------------------------------------------------------------------------------

/// `(Y, X)` cells of a grid `(x_min, x_max, y_min, y_max, resolution)`.
#[pyfunction]
fn grid_shape(grid: &Bound<'_, PyAny>) -> PyResult<(usize, usize)> {
    grid_of(grid)?.shape().map_err(to_py)
}

/// Which way a warp moves maps: from the sender's ground frame into the receiver's, or back by the exact
/// adjoint.
#[derive(Clone, Copy)]
enum Direction {
    Forward,
    Adjoint,
}

impl Direction {
    /// `plan` in this direction over `values` (`[channels, Y, X]`), into a new vector.
    fn run<T: Sample>(self, plan: &WarpPlan<T>, values: &[T], channels: usize) -> Result<Vec<T>, Error> {
        match self {
            Direction::Forward => plan.apply(values, channels),
            Direction::Adjoint => plan.apply_adjoint(values, channels),
        }
    }

    /// [`Direction::run`] into `out`, every value of which is overwritten.
    fn run_into<T: Sample>(
        self,
        plan: &WarpPlan<T>,
        values: &[T],
        channels: usize,
        out: &mut [T],
    ) -> Result<(), Error> {
        match self {
            Direction::Forward => plan.apply_into(values, channels, out),
            Direction::Adjoint => plan.apply_adjoint_into(values, channels, out),
        }
    }
}

/// Checks that `[C, Y, X]` maps of `shape` (named `what`) lie on a grid of `cells` `(Y, X)`.
fn check_cells(what: &str, shape: &[usize], cells: (usize, usize)) -> PyResult<()> {
    if cells != (shape[1], shape[2]) {
        return Err(invalid_argument(format!(
            "{what} of shape {shape:?} do not match the grid's {cells:?} cells"
        )));
    }
    Ok(())
}

/// The caller's `out` for a warp of `values` (`[C, Y, X]` of `shape`), borrowed for writing: an array of
/// exactly dtype `T` and `shape`, C-contiguous, writeable, and sharing no memory with `values` (the
/// kernels read the one while they write the other).
fn output_of<'py, T: Element>(
    out: &Bound<'py, PyAny>,
    shape: &[usize],
    values: &[T],
) -> PyResult<numpy::PyReadwriteArray3<'py, T>> {
    let dtype = numpy::dtype::<T>(out.py());
    let array = out.cast::<PyArray3<T>>().map_err(|_| {
        invalid_argument(format!("out must be a 3-D {dtype} array, got {}", described_array(out)))
    })?;
    if array.shape() != shape {
        return Err(invalid_argument(format!(
            "out has shape {:?}, the warped maps have {shape:?}",
            array.shape()
        )));
    }
    if !array.is_c_contiguous() {
        return Err(invalid_argument("out must be C-contiguous"));
    }
    // Compared as addresses before any reference to `out` exists: an `&mut` over memory that `values`
    // also borrows would be undefined behaviour even unused.
    let start = array.data() as *const T as usize;
    let end = start + std::mem::size_of_val(values);
    let input = values.as_ptr_range();
    if start < input.end as usize && (input.start as usize) < end {
        return Err(invalid_argument("out shares memory with the maps it would be warped from"));
    }
    array.try_readwrite().map_err(|e| invalid_argument(format!("out cannot be written: {e}")))
}

/// What `value` is, for an error about an array argument: its dtype and shape if it has them.
fn described_array(value: &Bound<'_, PyAny>) -> String {
    match value.getattr("dtype") {
        Ok(dtype) => format!("{} {}", dtype, described(value)),
        Err(_) => described(value),
    }
}

/// `plan` in `direction` over `maps` (named `what` in errors), into the caller's `out` (returned) or a
/// new array; the warp itself runs with the GIL released.
fn warp_with<'py, T: Sample + Element>(
    py: Python<'py>,
    plan: &WarpPlan<T>,
    direction: Direction,
    what: &str,
    maps: &numpy::PyReadonlyArray3<'py, T>,
    out: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let shape = maps.shape().to_vec();
    check_cells(what, &shape, plan.shape())?;
    let values = c_order(maps)?;
    let Some(out) = out else {
        let warped = detach(py, || direction.run(plan, &values, shape[0])).map_err(to_py)?;
        let array = Array3::from_shape_vec((shape[0], shape[1], shape[2]), warped)
            .map_err(|e| CodecError::new_err(e.to_string()))?;
        return Ok(array.into_pyarray(py).into_any());
    };
    let mut target = output_of::<T>(out, &shape, &values)?;
    let slice = target.as_slice_mut().map_err(|e| CodecError::new_err(e.to_string()))?;
    detach(py, || direction.run_into(plan, &values, shape[0], slice)).map_err(to_py)?;
    Ok(out.clone())
}

/// One call's warp: checks that `maps` fit `grid`, builds the plan of `src` → `dst` and applies it.
fn warp_once<'py, T: Sample + Element>(
    py: Python<'py>,
    (src, dst, grid): (Pose, Pose, Grid),
    direction: Direction,
    what: &str,
    maps: &numpy::PyReadonlyArray3<'py, T>,
    out: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    // Checked before the plan is built: a wrong grid must not cost a plan's allocation for its cells.
    check_cells(what, maps.shape(), grid.shape().map_err(to_py)?)?;
    let plan = detach(py, || WarpPlan::<T>::new(src, dst, &grid)).map_err(to_py)?;
    warp_with(py, &plan, direction, what, maps, out)
}

/// The poses and grid of a warp, checked.
fn warp_geometry(
    src_pose: &Bound<'_, PyAny>,
    dst_pose: &Bound<'_, PyAny>,
    grid: &Bound<'_, PyAny>,
) -> PyResult<(Pose, Pose, Grid)> {
    Ok((pose_of("src_pose", src_pose)?, pose_of("dst_pose", dst_pose)?, grid_of(grid)?))
}

/// float64 maps are warped in float64, every other numeric map in float32.
fn warp_any<'py>(
    py: Python<'py>,
    what: &str,
    maps: &Bound<'py, PyAny>,
    geometry: (Pose, Pose, Grid),
    direction: Direction,
    out: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    if let Ok(array) = maps.cast::<PyArray3<f64>>() {
        return warp_once(py, geometry, direction, what, &array.readonly(), out);
    }
    let array = float32_map(what, maps, invalid_argument)?;
    warp_once::<f32>(py, geometry, direction, what, &array, out)
}

/// Warps `features` `[C, Y, X]` from the sender's ground frame (`src_pose`) into the receiver's (`dst_pose`).
#[pyfunction]
#[pyo3(signature = (features, src_pose, dst_pose, grid, *, out = None))]
fn warp<'py>(
    py: Python<'py>,
    features: &Bound<'py, PyAny>,
    src_pose: &Bound<'py, PyAny>,
    dst_pose: &Bound<'py, PyAny>,
    grid: &Bound<'py, PyAny>,
    out: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let geometry = warp_geometry(src_pose, dst_pose, grid)?;
    warp_any(py, "features", features, geometry, Direction::Forward, out)
}

/// The exact adjoint (transpose) of `warp` for the same poses and grid.
#[pyfunction]
#[pyo3(signature = (grad, src_pose, dst_pose, grid, *, out = None))]
fn warp_adjoint<'py>(
    py: Python<'py>,
    grad: &Bound<'py, PyAny>,
    src_pose: &Bound<'py, PyAny>,
    dst_pose: &Bound<'py, PyAny>,
    grid: &Bound<'py, PyAny>,
    out: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let geometry = warp_geometry(src_pose, dst_pose, grid)?;
    warp_any(py, "grad", grad, geometry, Direction::Adjoint, out)
}

// --- warp plans: the taps of one pose pair, reused across tensors and frames ----------------------

/// The warp of one (sender pose, receiver pose, grid), planned once: its taps serve every map sent
/// between that pair, forward and adjoint.
#[pyclass(frozen, module = "rsdfm._codec", name = "WarpPlan")]
struct PyWarpPlan {
    src: Pose,
    dst: Pose,
    grid: Grid,
    /// The float32 taps, built with the plan (which checks the poses and grid).
    single: WarpPlan<f32>,
    /// The float64 taps, built on the first float64 map.
    double: PyOnceLock<WarpPlan<f64>>,
}

impl PyWarpPlan {
    /// The plan in `direction` over `maps` (named `what` in errors): float64 maps in float64, every
    /// other numeric map in float32.
    fn run<'py>(
        &self,
        py: Python<'py>,
        what: &str,
        maps: &Bound<'py, PyAny>,
        direction: Direction,
        out: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        if let Ok(array) = maps.cast::<PyArray3<f64>>() {
            let (src, dst, grid) = (self.src, self.dst, self.grid);
            let plan = self
                .double
                .get_or_try_init(py, || detach(py, || WarpPlan::new(src, dst, &grid)))
                .map_err(to_py)?;
            return warp_with(py, plan, direction, what, &array.readonly(), out);
        }
        let array = float32_map(what, maps, invalid_argument)?;
        warp_with(py, &self.single, direction, what, &array, out)
    }
}

#[pymethods]
impl PyWarpPlan {
    #[new]
    fn new(
        py: Python<'_>,
        src_pose: &Bound<'_, PyAny>,
        dst_pose: &Bound<'_, PyAny>,
        grid: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let (src, dst, grid) = warp_geometry(src_pose, dst_pose, grid)?;
        let single = detach(py, || WarpPlan::new(src, dst, &grid)).map_err(to_py)?;
        Ok(PyWarpPlan { src, dst, grid, single, double: PyOnceLock::new() })
    }

    #[getter]
    fn src_pose(&self) -> (f64, f64, f64) {
        let p = self.src;
        (p.x, p.y, p.yaw)
    }
    #[getter]
    fn dst_pose(&self) -> (f64, f64, f64) {
        let p = self.dst;
        (p.x, p.y, p.yaw)
    }
    #[getter]
    fn grid(&self) -> (f64, f64, f64, f64, f64) {
        let g = self.grid;
        (g.x_min, g.x_max, g.y_min, g.y_max, g.resolution)
    }
    /// `(Y, X)` of the maps the plan warps.
    #[getter]
    fn shape(&self) -> (usize, usize) {
        self.single.shape()
    }

    /// Warps `maps` `[C, Y, X]` from the sender's ground frame into the receiver's.
    #[pyo3(signature = (maps, *, out = None))]
    fn apply<'py>(
        &self,
        py: Python<'py>,
        maps: &Bound<'py, PyAny>,
        out: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.run(py, "maps", maps, Direction::Forward, out)
    }

    /// The exact adjoint of `apply`: `grad` `[C, Y, X]` in the receiver's frame → the sender's.
    #[pyo3(signature = (grad, *, out = None))]
    fn apply_adjoint<'py>(
        &self,
        py: Python<'py>,
        grad: &Bound<'py, PyAny>,
        out: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.run(py, "grad", grad, Direction::Adjoint, out)
    }

    fn __repr__(&self) -> String {
        let (s, d, g) = (self.src.to_array(), self.dst.to_array(), self.grid.to_array());
        format!(
            "WarpPlan(src_pose=({:?}, {:?}, {:?}), dst_pose=({:?}, {:?}, {:?}), \
             grid=({:?}, {:?}, {:?}, {:?}, {:?}))",
            s[0], s[1], s[2], d[0], d[1], d[2], g[0], g[1], g[2], g[3], g[4]
        )
    }
}

// --- recordings -----------------------------------------------------------------------------------

/// The MCAP topic of a sender's collaboration messages, `/uav/<sender>/collab`.
#[pyfunction]
fn collab_topic(sender: u32) -> String {
    recording::collab_topic(sender)
}

/// The sender of a `/uav/<id>/collab` topic, None for any other topic.
#[pyfunction]
fn sender_of_topic(topic: &str) -> Option<u32> {
    recording::sender_of_collab_topic(topic)
}

/// Writes a session's MCAP recording; a context manager.
#[pyclass(frozen, module = "rsdfm._codec", name = "Recorder")]
struct PyRecorder {
    inner: Mutex<Recorder>,
}

impl PyRecorder {
    fn with<T: Send>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&mut Recorder) -> Result<T, Error> + Send,
    ) -> PyResult<T> {
        detach(py, || {
            let mut recorder =
                self.inner.lock().map_err(|_| Error::Recording("recorder lock poisoned".into()))?;
            f(&mut recorder)
        })
        .map_err(to_py)
    }
}

#[pymethods]
impl PyRecorder {
    /// `chunk_size`: uncompressed bytes per MCAP chunk (a killed writer loses at most the open chunk);
    /// 1 MiB, written out so that the signature Python sees shows it.
    #[new]
    #[pyo3(signature = (path, metadata, *, name = "session", chunk_size = 1048576))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        metadata: BTreeMap<String, String>,
        name: &str,
        chunk_size: u64,
    ) -> PyResult<Self> {
        let options = RecorderOptions { chunk_size, ..RecorderOptions::default() };
        let recorder = detach(py, || Recorder::create(&path, &metadata, name, options)).map_err(to_py)?;
        Ok(PyRecorder { inner: Mutex::new(recorder) })
    }

    /// Records a wire message on `topic`, by default `/uav/<sender>/collab` (the sender comes from its
    /// verified header).
    #[pyo3(signature = (data, log_time_ns, *, topic = None))]
    fn write(&self, py: Python<'_>, data: &[u8], log_time_ns: u64, topic: Option<&str>) -> PyResult<()> {
        self.with(py, |r| r.write_message_on(topic, data, log_time_ns))
    }

    /// Records a JSON message on `topic` with a `jsonschema` schema.
    fn write_json(
        &self,
        py: Python<'_>,
        topic: &str,
        schema_name: &str,
        schema_json: &str,
        message_json: &[u8],
        log_time_ns: u64,
    ) -> PyResult<()> {
        self.with(py, |r| r.write_json(topic, schema_name, schema_json, message_json, log_time_ns))
    }

    /// Writes a metadata record.
    fn add_metadata(&self, py: Python<'_>, name: &str, values: BTreeMap<String, String>) -> PyResult<()> {
        self.with(py, |r| r.add_metadata(name, &values))
    }

    /// Finishes and closes the file; calling it again does nothing.
    fn close(&self, py: Python<'_>) -> PyResult<()> {
        self.with(py, |r| r.close())
    }

    /// Whether `close` has been called.
    #[getter]
    fn closed(&self) -> PyResult<bool> {
        let recorder = self.inner.lock().map_err(|_| RecordingError::new_err("recorder lock poisoned"))?;
        Ok(recorder.is_closed())
    }

    fn __enter__(slf: Py<Self>) -> Py<Self> {
        slf
    }

    #[pyo3(signature = (_exc_type = None, _exc = None, _traceback = None))]
    fn __exit__(
        &self,
        py: Python<'_>,
        _exc_type: Option<Bound<'_, PyAny>>,
        _exc: Option<Bound<'_, PyAny>>,
        _traceback: Option<Bound<'_, PyAny>>,
    ) -> PyResult<bool> {
        self.close(py)?;
        Ok(false)
    }
}

/// Reads an MCAP recording linearly; tolerates a file cut at any byte.
#[pyclass(frozen, module = "rsdfm._codec", name = "RecordingReader")]
struct PyRecordingReader {
    recording: Recording,
}

#[pymethods]
impl PyRecordingReader {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let recording = detach(py, || Recording::read(&path)).map_err(to_py)?;
        Ok(PyRecordingReader { recording })
    }

    /// Metadata records by name.
    #[getter]
    fn metadata(&self) -> BTreeMap<String, BTreeMap<String, String>> {
        self.recording.metadata.clone()
    }

    /// `[{"topic", "schema_name", "message_encoding", "count"}]` in order of first appearance.
    #[getter]
    fn channels<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let list = PyList::empty(py);
        for c in &self.recording.channels {
            let d = PyDict::new(py);
            d.set_item("topic", &c.topic)?;
            d.set_item("schema_name", &c.schema_name)?;
            d.set_item("message_encoding", &c.message_encoding)?;
            d.set_item("count", c.count)?;
            list.append(d)?;
        }
        Ok(list)
    }

    /// Whether the file ended (or broke) before its end; iteration still yields every complete chunk.
    #[getter]
    fn truncated(&self) -> bool {
        self.recording.truncated
    }

    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.recording.warnings.clone()
    }

    fn __len__(&self) -> usize {
        self.recording.messages.len()
    }

    /// `(topic, log_time_ns, data)` in log-time order.
    fn __iter__(slf: Py<Self>) -> RecordingIter {
        RecordingIter { reader: slf, next: AtomicUsize::new(0) }
    }
}

/// Iterator over a [`PyRecordingReader`]'s messages.
#[pyclass(frozen, module = "rsdfm._codec")]
struct RecordingIter {
    reader: Py<PyRecordingReader>,
    next: AtomicUsize,
}

#[pymethods]
impl RecordingIter {
    fn __iter__(slf: Py<Self>) -> Py<Self> {
        slf
    }

    fn __next__<'py>(&self, py: Python<'py>) -> Option<(String, u64, Bound<'py, PyBytes>)> {
        let recording = &self.reader.get().recording;
        let index = self.next.fetch_add(1, Ordering::Relaxed);
        let message = recording.messages.get(index)?;
        let topic = recording.channels[message.channel].topic.clone();
        Some((topic, message.log_time_ns, PyBytes::new(py, &message.data)))
    }
}

/// `py.detach(work)` (the GIL released while `work` runs), the first call building rayon's global pool
/// with [`build_rayon_pool`]: every call of the module that releases the GIL goes through here, so the
/// pool is built when the first one runs, as rayon would build it itself (reading `RAYON_NUM_THREADS`
/// then).
fn detach<T: Send>(py: Python<'_>, work: impl Send + FnOnce() -> T) -> T {
    static POOL: Once = Once::new();
    let from_main_thread = !POOL.is_completed() && is_main_thread(py);
    py.detach(|| {
        POOL.call_once(|| build_rayon_pool(from_main_thread));
        work()
    })
}

/// Whether the calling thread is the interpreter's main thread (`False` if that cannot be told).
fn is_main_thread(py: Python<'_>) -> bool {
    let main_and_current = py.import("threading").and_then(|threading| {
        Ok((threading.call_method0("main_thread")?, threading.call_method0("current_thread")?))
    });
    main_and_current.is_ok_and(|(main, current)| main.is(&current))
}

/// Builds rayon's global pool with the calling thread as its first worker, when the call comes from the
/// interpreter's main thread and the pool is to have two or more threads: a parallel call from that
/// thread then starts working at once, where it used to hand its work to a pool thread and sleep until
/// that thread had woken up (40–160 µs a call on the VMs measured, whenever the pool had gone idle).
/// Otherwise rayon builds its pool itself on its first use, as before. Calls from other threads are
/// served by the pool's own threads (one fewer than the pool counts). The main thread only, because the
/// slot is its for good: a short-lived thread would leave the pool a worker short. Not with one thread:
/// its only worker would be a thread that runs Python between calls, and a call from another thread
/// would wait for it. A process forked after the pool is built still runs calls from this thread
/// (alone), and, as before, a call from another thread there would wait for workers the fork left
/// behind.
fn build_rayon_pool(from_main_thread: bool) {
    // The variables rayon reads, in its order, else the CPU count.
    let configured = ["RAYON_NUM_THREADS", "RAYON_RS_NUM_CPUS"]
        .into_iter()
        .find_map(|name| std::env::var(name).ok()?.parse::<usize>().ok().filter(|&n| n > 0));
    let threads = configured.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from));
    if from_main_thread && threads >= 2 {
        // An error means that the pool exists already (another extension built it): it stays as it is.
        let _ = rayon::ThreadPoolBuilder::new().num_threads(threads).use_current_thread().build_global();
    }
}

#[pymodule]
fn _codec(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_function(wrap_pyfunction!(encode, m)?)?;
    m.add_function(wrap_pyfunction!(decode, m)?)?;
    m.add_function(wrap_pyfunction!(decode_header, m)?)?;
    m.add_function(wrap_pyfunction!(grid_shape, m)?)?;
    m.add_function(wrap_pyfunction!(sparse_cells_dtype, m)?)?;
    m.add_function(wrap_pyfunction!(warp, m)?)?;
    m.add_function(wrap_pyfunction!(warp_adjoint, m)?)?;
    m.add_function(wrap_pyfunction!(collab_topic, m)?)?;
    m.add_function(wrap_pyfunction!(sender_of_topic, m)?)?;
    m.add_class::<PyHeader>()?;
    m.add_class::<Message>()?;
    m.add_class::<PyRecorder>()?;
    m.add_class::<PyRecordingReader>()?;
    m.add_class::<PyWarpPlan>()?;
    m.add("CodecError", py.get_type::<CodecError>())?;
    m.add("TruncatedError", py.get_type::<TruncatedError>())?;
    m.add("BadMagicError", py.get_type::<BadMagicError>())?;
    m.add("UnsupportedVersionError", py.get_type::<UnsupportedVersionError>())?;
    m.add("ChecksumError", py.get_type::<ChecksumError>())?;
    m.add("LimitExceededError", py.get_type::<LimitExceededError>())?;
    m.add("InvalidMessageError", py.get_type::<InvalidMessageError>())?;
    m.add("EncodeError", py.get_type::<EncodeError>())?;
    m.add("RecordingError", py.get_type::<RecordingError>())?;
    m.add("InvalidArgumentError", invalid_argument_type(py)?)?;
    m.add("FORMAT_VERSION", wire::FORMAT_VERSION)?;
    m.add("MAGIC", PyBytes::new(py, &wire::MAGIC))?;
    m.add("MESSAGE_ENCODING", wire::MESSAGE_ENCODING)?;
    m.add("MAX_ZSTD_LEVEL", wire::MAX_ZSTD_LEVEL)?;
    m.add("QUANTS", PyTuple::new(py, quant_names())?)?;
    m.add("DTYPES", PyTuple::new(py, Dtype::ALL.map(Dtype::name))?)?;
    m.add("MIN_FORMAT_VERSION", wire::MIN_FORMAT_VERSION)?;
    m.add("CELLS_SUFFIX", sparse::CELLS_SUFFIX)?;
    m.add("VALUES_SUFFIX", sparse::VALUES_SUFFIX)?;
    m.add("MCAP_MAGIC", PyBytes::new(py, recording::MCAP_MAGIC))?;
    m.add("COLLAB_SCHEMA_NAME", recording::COLLAB_SCHEMA_NAME)?;
    m.add("COLLAB_SCHEMA_ENCODING", recording::COLLAB_SCHEMA_ENCODING)?;
    m.add("COLLAB_SCHEMA_DATA", recording::COLLAB_SCHEMA_DATA)?;
    auth::register(m)?;
    Ok(())
}
