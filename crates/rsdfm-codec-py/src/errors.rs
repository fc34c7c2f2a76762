//! The Python exceptions of the crate's errors: one class per `rsdfm_codec::CodecError` kind, all under
//! `CodecError` (the mapping `python/rsdfm/_codec.pyi` documents).

use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyTuple, PyType};
use rsdfm_codec::CodecError as Error;

use crate::auth;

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
pub(crate) fn invalid_argument(text: impl Into<String>) -> PyErr {
    let text = text.into();
    Python::attach(|py| match invalid_argument_type(py) {
        Ok(class) => PyErr::from_type(class.clone(), text),
        Err(failed) => failed,
    })
}

/// The Python exception of a crate error: one class per variant (the mapping the `.pyi` documents), its
/// message the error's own followed by those of the errors beneath it (an I/O error's, say).
pub(crate) fn to_py(e: Error) -> PyErr {
    let mut text = e.to_string();
    let mut source = std::error::Error::source(&e);
    while let Some(cause) = source {
        text = format!("{text}: {cause}");
        source = cause.source();
    }
    match e {
        Error::Truncated { .. } => TruncatedError::new_err(text),
        Error::BadMagic { .. } => BadMagicError::new_err(text),
        Error::UnsupportedVersion { .. } => UnsupportedVersionError::new_err(text),
        Error::ChecksumMismatch { .. } => ChecksumError::new_err(text),
        Error::LimitExceeded { .. } => LimitExceededError::new_err(text),
        Error::InvalidMessage(_) => InvalidMessageError::new_err(text),
        Error::Encode(_) => EncodeError::new_err(text),
        Error::Recording { .. } => RecordingError::new_err(text),
        Error::InvalidArgument(_) => invalid_argument(text),
        Error::Authentication { reason, .. } => auth::authentication_error(reason, text),
        // A kind newer than these bindings: the base class, until it has its own.
        _ => CodecError::new_err(text),
    }
}

/// Adds the exception classes to the module.
pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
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
    Ok(())
}
