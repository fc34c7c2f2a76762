//! `rsdfm._codec`: thin PyO3 bindings of the `rsdfm-codec` crate (API: `python/rsdfm/_codec.pyi`).
//!
//! Every heavy call (encode, decode, warp, recording I/O) runs with the GIL released. Contiguous input
//! arrays are read in place while the GIL is released (numpy's read-only borrow is held), so callers must
//! not write to an array from another thread while it is being encoded or warped.

use numpy::ndarray::Array3;
use numpy::{Element, IntoPyArray, PyArray1, PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList, PyTuple};
use rsdfm_codec::recording::{Recorder, RecorderOptions, Recording};
use rsdfm_codec::warp::{Sample, WarpPlan};
use rsdfm_codec::wire::{self, DecodedMessage, EncodeOptions, Header, MessageInfo, TensorView};
use rsdfm_codec::{CodecError as Error, Dtype, Grid, Pose};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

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

/// The Python exception of a crate error (invalid arguments raise the base `CodecError`).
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
        Error::InvalidArgument(_) => CodecError::new_err(text),
    }
}

type PoseTuple = (f64, f64, f64);
type GridTuple = (f64, f64, f64, f64, f64);

fn pose_of(p: PoseTuple) -> Pose {
    Pose { x: p.0, y: p.1, yaw: p.2 }
}

fn grid_of(g: GridTuple) -> Grid {
    Grid { x_min: g.0, x_max: g.1, y_min: g.2, y_max: g.3, resolution: g.4 }
}

/// A decoded (or header-only) message.
#[pyclass(frozen, module = "rsdfm._codec", name = "Message")]
struct Message {
    info: MessageInfo,
    tensors: Py<PyDict>,
}

#[pymethods]
impl Message {
    /// Tensors by name, float32 arrays in table order (empty for `decode_header`).
    #[getter]
    fn tensors<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        self.tensors.bind(py).copy()
    }
    #[getter]
    fn sender(&self) -> u32 {
        self.info.header.sender
    }
    #[getter]
    fn seq(&self) -> u64 {
        self.info.header.seq
    }
    #[getter]
    fn stamp_ns(&self) -> u64 {
        self.info.header.stamp_ns
    }
    #[getter]
    fn pose(&self) -> PoseTuple {
        let p = self.info.header.pose;
        (p.x, p.y, p.yaw)
    }
    #[getter]
    fn altitude(&self) -> f64 {
        self.info.header.altitude
    }
    #[getter]
    fn grid(&self) -> GridTuple {
        let g = self.info.header.grid;
        (g.x_min, g.x_max, g.y_min, g.y_max, g.resolution)
    }
    #[getter]
    fn window(&self) -> u32 {
        self.info.header.window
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

/// Encodes float32 tensors `[C, Y, X]` and the sender's header into one wire message.
#[pyfunction]
#[pyo3(signature = (tensors, *, sender, seq, stamp_ns, pose, altitude, grid, window, quant = "f32", zstd_level = 0))]
#[allow(clippy::too_many_arguments)]
fn encode<'py>(
    py: Python<'py>,
    tensors: &Bound<'py, PyDict>,
    sender: u32,
    seq: u64,
    stamp_ns: u64,
    pose: PoseTuple,
    altitude: f64,
    grid: GridTuple,
    window: u32,
    quant: &str,
    zstd_level: i32,
) -> PyResult<Bound<'py, PyBytes>> {
    let dtype = Dtype::from_name(quant).ok_or_else(|| {
        EncodeError::new_err(format!("unknown quant '{quant}' (expected f32, f16 or int8)"))
    })?;
    let mut names = Vec::with_capacity(tensors.len());
    let mut arrays = Vec::with_capacity(tensors.len());
    for (key, value) in tensors.iter() {
        let name: String = key.extract().map_err(|_| EncodeError::new_err("tensor names must be str"))?;
        let array = value.cast::<PyArray3<f32>>().map_err(|_| {
            EncodeError::new_err(format!("tensor '{name}' must be a 3-D float32 numpy array [C, Y, X]"))
        })?;
        names.push(name);
        arrays.push(array.readonly());
    }
    // Contiguous arrays are read in place; others are copied once into C order.
    let copies: Vec<Option<Vec<f32>>> = arrays
        .iter()
        .map(|a| if a.is_c_contiguous() { None } else { Some(a.as_array().iter().copied().collect()) })
        .collect();
    let shapes: Vec<[usize; 3]> = arrays
        .iter()
        .map(|a| {
            let s = a.shape();
            [s[0], s[1], s[2]]
        })
        .collect();
    let mut views = Vec::with_capacity(arrays.len());
    for (i, array) in arrays.iter().enumerate() {
        let values = match &copies[i] {
            Some(copy) => copy.as_slice(),
            None => array.as_slice().map_err(|e| EncodeError::new_err(e.to_string()))?,
        };
        views.push(TensorView { name: &names[i], shape: &shapes[i], values });
    }
    let header = Header { sender, seq, stamp_ns, pose: pose_of(pose), altitude, grid: grid_of(grid), window };
    let bytes =
        py.detach(|| wire::encode(&header, &views, EncodeOptions { dtype, zstd_level })).map_err(to_py)?;
    Ok(PyBytes::new(py, &bytes))
}

fn message_of(py: Python<'_>, decoded: DecodedMessage) -> PyResult<Message> {
    let dict = PyDict::new(py);
    for tensor in decoded.tensors {
        let array = PyArray1::from_vec(py, tensor.values).reshape(tensor.shape)?;
        dict.set_item(tensor.name, array)?;
    }
    Ok(Message { info: decoded.info, tensors: dict.unbind() })
}

/// Verifies and decodes a wire message; tensors come back as float32 arrays.
#[pyfunction]
fn decode(py: Python<'_>, data: &[u8]) -> PyResult<Message> {
    let decoded = py.detach(|| wire::decode(data)).map_err(to_py)?;
    message_of(py, decoded)
}

/// Verifies a wire message (structure, limits, checksum) and returns its header; `.tensors` is empty.
#[pyfunction]
fn decode_header(py: Python<'_>, data: &[u8]) -> PyResult<Message> {
    let info = py.detach(|| wire::decode_header(data)).map_err(to_py)?;
    Ok(Message { info, tensors: PyDict::new(py).unbind() })
}

fn warp_typed<'py, T: Sample + Element>(
    py: Python<'py>,
    features: &Bound<'py, PyArray3<T>>,
    src_pose: PoseTuple,
    dst_pose: PoseTuple,
    grid: GridTuple,
    adjoint: bool,
) -> PyResult<Bound<'py, PyAny>> {
    let readonly = features.readonly();
    let shape = readonly.shape().to_vec();
    let copy: Option<Vec<T>> =
        if readonly.is_c_contiguous() { None } else { Some(readonly.as_array().iter().copied().collect()) };
    let values = match &copy {
        Some(copy) => copy.as_slice(),
        None => readonly.as_slice().map_err(|e| CodecError::new_err(e.to_string()))?,
    };
    let grid = grid_of(grid);
    // Checked before the plan is built: a wrong grid must not cost a plan's allocation for its cells.
    let cells = grid.shape().map_err(to_py)?;
    if cells != (shape[1], shape[2]) {
        return Err(to_py(Error::InvalidArgument(format!(
            "features of shape {shape:?} do not match the grid's {cells:?} cells"
        ))));
    }
    let out = py
        .detach(|| {
            let plan = WarpPlan::<T>::new(pose_of(src_pose), pose_of(dst_pose), &grid)?;
            if adjoint {
                plan.apply_adjoint(values, shape[0])
            } else {
                plan.apply(values, shape[0])
            }
        })
        .map_err(to_py)?;
    let array = Array3::from_shape_vec((shape[0], shape[1], shape[2]), out)
        .map_err(|e| CodecError::new_err(e.to_string()))?;
    Ok(array.into_pyarray(py).into_any())
}

fn warp_any<'py>(
    py: Python<'py>,
    features: &Bound<'py, PyAny>,
    src_pose: PoseTuple,
    dst_pose: PoseTuple,
    grid: GridTuple,
    adjoint: bool,
) -> PyResult<Bound<'py, PyAny>> {
    if let Ok(a) = features.cast::<PyArray3<f32>>() {
        return warp_typed(py, a, src_pose, dst_pose, grid, adjoint);
    }
    if let Ok(a) = features.cast::<PyArray3<f64>>() {
        return warp_typed(py, a, src_pose, dst_pose, grid, adjoint);
    }
    Err(CodecError::new_err("warp needs a 3-D float32 or float64 numpy array [C, Y, X]"))
}

/// Warps `features` `[C, Y, X]` from the sender's ground frame (`src_pose`) into the receiver's (`dst_pose`).
#[pyfunction]
fn warp<'py>(
    py: Python<'py>,
    features: &Bound<'py, PyAny>,
    src_pose: PoseTuple,
    dst_pose: PoseTuple,
    grid: GridTuple,
) -> PyResult<Bound<'py, PyAny>> {
    warp_any(py, features, src_pose, dst_pose, grid, false)
}

/// The exact adjoint (transpose) of `warp` for the same poses and grid.
#[pyfunction]
fn warp_adjoint<'py>(
    py: Python<'py>,
    grad: &Bound<'py, PyAny>,
    src_pose: PoseTuple,
    dst_pose: PoseTuple,
    grid: GridTuple,
) -> PyResult<Bound<'py, PyAny>> {
    warp_any(py, grad, src_pose, dst_pose, grid, true)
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
        py.detach(|| {
            let mut recorder =
                self.inner.lock().map_err(|_| Error::Recording("recorder lock poisoned".into()))?;
            f(&mut recorder)
        })
        .map_err(to_py)
    }
}

#[pymethods]
impl PyRecorder {
    /// `chunk_size`: uncompressed bytes per MCAP chunk (a killed writer loses at most the open chunk).
    #[new]
    #[pyo3(signature = (path, metadata, *, name = "session", chunk_size = 1 << 20))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        metadata: BTreeMap<String, String>,
        name: &str,
        chunk_size: u64,
    ) -> PyResult<Self> {
        let options = RecorderOptions { chunk_size, ..RecorderOptions::default() };
        let recorder = py.detach(|| Recorder::create(&path, &metadata, name, options)).map_err(to_py)?;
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
        let recording = py.detach(|| Recording::read(&path)).map_err(to_py)?;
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

#[pymodule]
fn _codec(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_function(wrap_pyfunction!(encode, m)?)?;
    m.add_function(wrap_pyfunction!(decode, m)?)?;
    m.add_function(wrap_pyfunction!(decode_header, m)?)?;
    m.add_function(wrap_pyfunction!(warp, m)?)?;
    m.add_function(wrap_pyfunction!(warp_adjoint, m)?)?;
    m.add_class::<Message>()?;
    m.add_class::<PyRecorder>()?;
    m.add_class::<PyRecordingReader>()?;
    m.add("CodecError", py.get_type::<CodecError>())?;
    m.add("TruncatedError", py.get_type::<TruncatedError>())?;
    m.add("BadMagicError", py.get_type::<BadMagicError>())?;
    m.add("UnsupportedVersionError", py.get_type::<UnsupportedVersionError>())?;
    m.add("ChecksumError", py.get_type::<ChecksumError>())?;
    m.add("LimitExceededError", py.get_type::<LimitExceededError>())?;
    m.add("InvalidMessageError", py.get_type::<InvalidMessageError>())?;
    m.add("EncodeError", py.get_type::<EncodeError>())?;
    m.add("RecordingError", py.get_type::<RecordingError>())?;
    m.add("FORMAT_VERSION", wire::FORMAT_VERSION)?;
    m.add("MAGIC", PyBytes::new(py, &wire::MAGIC))?;
    m.add("MESSAGE_ENCODING", wire::MESSAGE_ENCODING)?;
    Ok(())
}
