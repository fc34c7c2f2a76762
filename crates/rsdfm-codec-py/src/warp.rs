//! The SE(2) warp: `warp`, `warp_adjoint` (planned per call), `WarpPlan` (planned once per pose pair),
//! and `grid_shape`.

use numpy::ndarray::Array3;
use numpy::{Element, IntoPyArray, PyArray3, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use rsdfm_codec::warp::{Sample, WarpPlan};
use rsdfm_codec::{CodecError as Error, Grid, Pose};

use crate::arguments::{c_order, described, float32_map, grid_of, pose_of};
use crate::errors::{invalid_argument, to_py, CodecError};
use crate::pool::detach;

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
        self.grid.to_array().into()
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

/// Adds the warp functions and `WarpPlan` to the module.
pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(grid_shape, m)?)?;
    m.add_function(wrap_pyfunction!(warp, m)?)?;
    m.add_function(wrap_pyfunction!(warp_adjoint, m)?)?;
    m.add_class::<PyWarpPlan>()?;
    Ok(())
}
