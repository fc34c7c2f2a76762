//! `Header`: the sender's metadata of one message, valid by construction.

use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};
use rsdfm_codec::Header;
use std::hash::{DefaultHasher, Hash, Hasher};

use crate::arguments::{grid_of, number, pose_of, unsigned};
use crate::errors::invalid_argument;

/// The field names of a header, in wire order.
const HEADER_FIELDS: [&str; 7] = ["sender", "seq", "stamp_ns", "pose", "altitude", "grid", "window"];

/// The sender's metadata carried by every message, valid by construction.
#[pyclass(frozen, eq, module = "rsdfm._codec", name = "Header")]
#[derive(PartialEq)]
pub(crate) struct PyHeader(pub(crate) Header);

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
        self.0.grid.to_array().into()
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
