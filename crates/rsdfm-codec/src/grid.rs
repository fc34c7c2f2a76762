//! BEV grids and SE(2) poses (docs/design.md §3–§4).

use crate::error::{CodecError, Result};
use nalgebra::{Isometry2, Vector2};

/// Largest number of cells a grid may have (rows × columns); guards against absurd allocations.
pub const MAX_GRID_CELLS: usize = 1 << 26;

/// An axis-aligned BEV grid `(x_min, x_max, y_min, y_max, resolution)` in metres, in a UAV ground frame;
/// valid by construction: finite values, a positive resolution and a non-empty extent.
///
/// Row `r` ↔ `y = y_min + (r + ½)·res`, column `c` ↔ `x = x_min + (c + ½)·res`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    x_min: f64,
    x_max: f64,
    y_min: f64,
    y_max: f64,
    resolution: f64,
}

impl Grid {
    /// The grid of these bounds and resolution, or [`CodecError::InvalidArgument`] saying why it is
    /// unusable: non-finite values, a resolution that is not positive or an empty extent.
    pub fn new(x_min: f64, x_max: f64, y_min: f64, y_max: f64, resolution: f64) -> Result<Self> {
        Self::from_array([x_min, x_max, y_min, y_max, resolution])
    }

    /// The grid from its wire/tuple form `[x_min, x_max, y_min, y_max, resolution]` ([`Grid::new`]).
    pub fn from_array(v: [f64; 5]) -> Result<Self> {
        Self::checked(v).map_err(CodecError::InvalidArgument)
    }

    /// The grid of `[x_min, x_max, y_min, y_max, resolution]`, or why it is unusable (a decoder reports
    /// that as an invalid message, a caller's argument as an invalid argument).
    pub(crate) fn checked(v: [f64; 5]) -> std::result::Result<Self, String> {
        let [x_min, x_max, y_min, y_max, resolution] = v;
        if !v.iter().all(|v| v.is_finite()) {
            return Err(format!("grid {v:?} has non-finite values"));
        }
        if resolution <= 0.0 {
            return Err(format!("grid resolution must be positive, got {resolution}"));
        }
        if x_max <= x_min || y_max <= y_min {
            return Err(format!("grid {v:?} has an empty extent"));
        }
        Ok(Grid { x_min, x_max, y_min, y_max, resolution })
    }

    /// `[x_min, x_max, y_min, y_max, resolution]`.
    pub fn to_array(&self) -> [f64; 5] {
        [self.x_min, self.x_max, self.y_min, self.y_max, self.resolution]
    }

    /// Lower bound of x, metres: the outer edge of column 0.
    pub fn x_min(&self) -> f64 {
        self.x_min
    }

    /// Upper bound of x, metres.
    pub fn x_max(&self) -> f64 {
        self.x_max
    }

    /// Lower bound of y, metres: the outer edge of row 0.
    pub fn y_min(&self) -> f64 {
        self.y_min
    }

    /// Upper bound of y, metres.
    pub fn y_max(&self) -> f64 {
        self.y_max
    }

    /// Metres per cell.
    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    /// `(rows Y, columns X)`: the rounded extents over the resolution, as `rsdfm.geometry.BevGrid.shape`;
    /// [`CodecError::InvalidArgument`] unless that is at least 1 × 1 and at most [`MAX_GRID_CELLS`] cells
    /// (what a map on the grid needs; a header's grid need not).
    pub fn shape(&self) -> Result<(usize, usize)> {
        let rows = ((self.y_max - self.y_min) / self.resolution).round();
        let cols = ((self.x_max - self.x_min) / self.resolution).round();
        if rows < 1.0 || cols < 1.0 || rows * cols > MAX_GRID_CELLS as f64 {
            return Err(CodecError::InvalidArgument(format!(
                "grid {:?} gives {rows} × {cols} cells (at least 1 × 1 and at most {MAX_GRID_CELLS} cells)",
                self.to_array()
            )));
        }
        Ok((rows as usize, cols as usize))
    }
}

/// An SE(2) pose `(x, y, yaw)` of a UAV ground frame in the world (metres, radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl Pose {
    /// The pose from `[x, y, yaw]`.
    pub fn from_array(v: [f64; 3]) -> Self {
        Pose { x: v[0], y: v[1], yaw: v[2] }
    }

    /// `[x, y, yaw]`.
    pub fn to_array(&self) -> [f64; 3] {
        [self.x, self.y, self.yaw]
    }

    /// Whether all three components are finite.
    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }

    /// G: maps points of this ground frame into the world.
    pub(crate) fn isometry(&self) -> Isometry2<f64> {
        Isometry2::new(Vector2::new(self.x, self.y), self.yaw)
    }
}
