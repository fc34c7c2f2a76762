//! MCAP recordings: `Recorder`, `RecordingReader` and the collaboration topics.

use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};
use rsdfm_codec::recording::{self, Recorder, RecorderOptions, Recording};
use rsdfm_codec::CodecError as Error;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use crate::errors::{to_py, RecordingError};
use crate::pool::detach;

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
            let mut recorder = self
                .inner
                .lock()
                .map_err(|_| Error::Recording { context: "recorder lock poisoned".into(), source: None })?;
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

/// Adds the recording classes, the topic functions, `MCAP_MAGIC` and the wire-message channels' schema
/// (`COLLAB_SCHEMA_*`) to the module.
pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(collab_topic, m)?)?;
    m.add_function(wrap_pyfunction!(sender_of_topic, m)?)?;
    m.add_class::<PyRecorder>()?;
    m.add_class::<PyRecordingReader>()?;
    m.add("MCAP_MAGIC", PyBytes::new(m.py(), recording::MCAP_MAGIC))?;
    m.add("COLLAB_SCHEMA_NAME", recording::COLLAB_SCHEMA_NAME)?;
    m.add("COLLAB_SCHEMA_ENCODING", recording::COLLAB_SCHEMA_ENCODING)?;
    m.add("COLLAB_SCHEMA_DATA", recording::COLLAB_SCHEMA_DATA)?;
    Ok(())
}
