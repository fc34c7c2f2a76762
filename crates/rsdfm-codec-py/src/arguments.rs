//! Arguments from Python: integers, numbers, poses, grids and arrays, checked once, with an error that
//! names the argument.

use numpy::ndarray::Dimension;
use numpy::{AllowTypeChange, Element, PyArrayLike3, PyReadonlyArray, PyUntypedArrayMethods};
use pyo3::prelude::*;
use rsdfm_codec::{Grid, Pose};
use std::borrow::Cow;

use crate::errors::{invalid_argument, to_py, CodecError};

fn repr(value: &Bound<'_, PyAny>) -> String {
    value.repr().map_or_else(|_| "<unprintable>".to_string(), |r| r.to_string())
}

/// An unsigned integer field (a Python int or a numpy integer) that fits `bits` bits.
pub(crate) fn unsigned<T: TryFrom<i128>>(field: &str, value: &Bound<'_, PyAny>, bits: u32) -> PyResult<T> {
    value.extract::<i128>().ok().and_then(|v| T::try_from(v).ok()).ok_or_else(|| {
        invalid_argument(format!("{field} must be an integer in [0, 2^{bits}), got {}", repr(value)))
    })
}

/// A real number (the crate checks that it is finite where that matters).
pub(crate) fn number(field: &str, value: &Bound<'_, PyAny>) -> PyResult<f64> {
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

pub(crate) fn pose_of(field: &str, value: &Bound<'_, PyAny>) -> PyResult<Pose> {
    numbers(field, value, "(x, y, yaw)").map(Pose::from_array)
}

pub(crate) fn grid_of(value: &Bound<'_, PyAny>) -> PyResult<Grid> {
    Grid::from_array(numbers("grid", value, "(x_min, x_max, y_min, y_max, resolution)")?).map_err(to_py)
}

/// What `value` is, for an error about it: its shape if it has one, else its type.
pub(crate) fn described(value: &Bound<'_, PyAny>) -> String {
    match value.getattr("shape") {
        Ok(shape) => format!("shape {}", repr(&shape)),
        Err(_) => value.get_type().name().map_or_else(|_| "?".to_string(), |n| n.to_string()),
    }
}

/// `value` as a `[C, Y, X]` float32 array (numpy casts other numeric dtypes), or `error` naming `what`.
pub(crate) fn float32_map<'py>(
    what: &str,
    value: &Bound<'py, PyAny>,
    error: fn(String) -> PyErr,
) -> PyResult<PyArrayLike3<'py, f32, AllowTypeChange>> {
    value.extract().map_err(|_| {
        error(format!("{what} must be a 3-D [C, Y, X] array of numbers, got {}", described(value)))
    })
}

/// The values of an array in C order: borrowed when contiguous, else copied once.
pub(crate) fn c_order<'a, T: Element + Copy, D: Dimension>(
    array: &'a PyReadonlyArray<'_, T, D>,
) -> PyResult<Cow<'a, [T]>> {
    if array.is_c_contiguous() {
        Ok(Cow::Borrowed(array.as_slice().map_err(|e| CodecError::new_err(e.to_string()))?))
    } else {
        Ok(Cow::Owned(array.as_array().iter().copied().collect()))
    }
}
