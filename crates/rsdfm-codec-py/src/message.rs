//! Messages: `encode`, `decode`, `decode_header` and the `Message` they return.

use numpy::{
    AllowTypeChange, Element, PyArray1, PyArrayDyn, PyArrayLikeDyn, PyArrayMethods, PyReadonlyArrayDyn,
    PyUntypedArrayMethods,
};
use pyo3::ffi;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList, PyMapping, PyTuple};
use rsdfm_codec::wire::{self, DecodeLimits, DecodedMessage, MessageInfo, Tensor, TensorData};
use rsdfm_codec::{sparse, Dtype, TensorValues};
use std::borrow::Cow;
use std::mem::MaybeUninit;

use crate::arguments::{c_order, described};
use crate::errors::{to_py, EncodeError};
use crate::header::PyHeader;
use crate::pool::detach;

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
    let decoded = detach(py, || wire::decode(&data, &DecodeLimits::DEFAULT)).map_err(to_py)?;
    message_of(py, decoded)
}

/// Verifies a wire message (structure, limits, checksum) and returns its header; `.tensors` is empty.
#[pyfunction]
fn decode_header(py: Python<'_>, data: Cow<'_, [u8]>) -> PyResult<Message> {
    let info = detach(py, || wire::decode_header(&data, &DecodeLimits::DEFAULT)).map_err(to_py)?;
    Ok(Message { info, tensors: PyDict::new(py).unbind() })
}

/// The dtype of the cells of a sparse map with `count` of `grid_cells` cells sent: `"u32"` (an index
/// list) when it is smaller than the bitmap, else `"bits"`.
#[pyfunction]
fn sparse_cells_dtype(grid_cells: usize, count: usize) -> &'static str {
    sparse::cells_dtype(grid_cells, count).name()
}

/// Adds the message functions, `Message` and the format's constants to the module.
pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_function(wrap_pyfunction!(encode, m)?)?;
    m.add_function(wrap_pyfunction!(decode, m)?)?;
    m.add_function(wrap_pyfunction!(decode_header, m)?)?;
    m.add_function(wrap_pyfunction!(sparse_cells_dtype, m)?)?;
    m.add_class::<Message>()?;
    m.add("FORMAT_VERSION", wire::FORMAT_VERSION)?;
    m.add("MIN_FORMAT_VERSION", wire::MIN_FORMAT_VERSION)?;
    m.add("MAGIC", PyBytes::new(py, &wire::MAGIC))?;
    m.add("MESSAGE_ENCODING", wire::MESSAGE_ENCODING)?;
    m.add("MAX_ZSTD_LEVEL", wire::MAX_ZSTD_LEVEL)?;
    m.add("QUANTS", PyTuple::new(py, quant_names())?)?;
    m.add("DTYPES", PyTuple::new(py, Dtype::ALL.map(Dtype::name))?)?;
    m.add("CELLS_SUFFIX", sparse::CELLS_SUFFIX)?;
    m.add("VALUES_SUFFIX", sparse::VALUES_SUFFIX)?;
    Ok(())
}
