//! BEV grids and SE(2) poses (docs/design.md §3–§4).

use crate::error::{CodecError, Result};
use nalgebra::{Isometry2, Vector2};

/// Largest number of cells a grid may have (rows × columns); guards against absurd allocations.
pub const MAX_GRID_CELLS: usize = 1 << 26;

/// An axis-aligned BEV grid `(x_min, x_max, y_min, y_max, resolution)` in metres, in a UAV ground frame.
///
/// Row `r` ↔ `y = y_min + (r + ½)·res`, column `c` ↔ `x = x_min + (c + ½)·res`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    pub x_min: f64,
    pub x_max: f64,
    pub y_min: f64,
    pub y_max: f64,
    pub resolution: f64,
}

impl Grid {
    /// The grid from its wire/tuple form `[x_min, x_max, y_min, y_max, resolution]`.
    pub fn from_array(v: [f64; 5]) -> Self {
        Grid { x_min: v[0], x_max: v[1], y_min: v[2], y_max: v[3], resolution: v[4] }
    }

    /// `[x_min, x_max, y_min, y_max, resolution]`.
    pub fn to_array(&self) -> [f64; 5] {
        [self.x_min, self.x_max, self.y_min, self.y_max, self.resolution]
    }

    /// Why this grid is unusable, if it is: non-finite values, non-positive resolution or an empty extent.
    pub fn problem(&self) -> Option<String> {
        if !self.to_array().iter().all(|v| v.is_finite()) {
            return Some(format!("grid {:?} has non-finite values", self.to_array()));
        }
        if self.resolution <= 0.0 {
            return Some(format!("grid resolution must be positive, got {}", self.resolution));
        }
        if self.x_max <= self.x_min || self.y_max <= self.y_min {
            return Some(format!("grid {:?} has an empty extent", self.to_array()));
        }
        None
    }

    /// `(rows Y, columns X)`: the rounded extents over the resolution, as `rsdfm.geometry.BevGrid.shape`.
    pub fn shape(&self) -> Result<(usize, usize)> {
        if let Some(problem) = self.problem() {
            return Err(CodecError::InvalidArgument(problem));
        }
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
    pub fn isometry(&self) -> Isometry2<f64> {
        Isometry2::new(Vector2::new(self.x, self.y), self.yaw)
    }
}
