//! SE(2) bilinear warp of a sender's BEV map into a receiver's ground frame (DESIGN.md §5), and its
//! exact adjoint.
//!
//! `T_src→dst = G_dst⁻¹ ∘ G_src` maps sender ground-frame points into the receiver's. For each receiver
//! cell centre `p`, the output is the sender map sampled bilinearly at `T_src→dst⁻¹ p`, with cell centres
//! at integer cell coordinates and zeros outside the sender grid — what
//! `affine_grid` + `grid_sample(align_corners=False, padding_mode="zeros")` compute with the matching
//! normalised matrix. Both maps share one grid (shape `[Y, X]`).
//!
//! A [`WarpPlan`] holds the sampling taps of one pose pair; [`WarpPlan::apply`] gathers them for every
//! channel and [`WarpPlan::apply_adjoint`] scatters with the same weights, so it is the exact transpose.

use crate::error::{CodecError, Result};
use crate::grid::{Grid, Pose};
use nalgebra::Point2;
use rayon::prelude::*;
use std::ops::{Add, AddAssign, Mul, Sub};

/// Scalar types the warp runs in (f32 and f64).
pub trait Sample:
    Copy + Send + Sync + Default + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + AddAssign + 'static
{
    /// 1.
    const ONE: Self;
    /// `v` rounded to this type.
    fn from_f64(v: f64) -> Self;
}

impl Sample for f32 {
    const ONE: Self = 1.0;
    fn from_f64(v: f64) -> Self {
        v as f32
    }
}

impl Sample for f64 {
    const ONE: Self = 1.0;
    fn from_f64(v: f64) -> Self {
        v
    }
}

/// Cell coordinates closer than this to an integer are snapped to it, so identity warps and whole-cell
/// shifts reproduce the input exactly instead of blending in 1e-13 of a neighbour.
const SNAP: f64 = 1e-9;

/// Bilinear taps of one receiver cell: the top-left tap `base` in the zero-padded sender plane and the
/// fractional offsets `(fx, fy)` towards the next column and row.
#[derive(Debug, Clone, Copy)]
struct Tap<T> {
    base: u32,
    fx: T,
    fy: T,
}

/// Sampling taps for one (sender pose, receiver pose, grid), reusable across channels and calls.
///
/// The sender plane is addressed with one cell of zero padding on every side (`(Y+2) × (X+2)`), so each
/// receiver cell whose four taps touch the grid reads them without bounds checks; cells whose taps all
/// fall outside carry no tap and stay zero.
#[derive(Debug, Clone)]
pub struct WarpPlan<T> {
    rows: usize,
    cols: usize,
    /// `(receiver cell index, taps)` for every receiver cell that sees the sender grid, row-major.
    taps: Vec<(u32, Tap<T>)>,
    /// Start of each receiver row's entries in `taps` (`rows + 1` offsets).
    row_starts: Vec<usize>,
}

fn snap(v: f64) -> f64 {
    let r = v.round();
    if (v - r).abs() < SNAP {
        r
    } else {
        v
    }
}

impl<T: Sample> WarpPlan<T> {
    /// Taps that move maps from the sender's ground frame (pose `src`) into the receiver's (`dst`).
    pub fn new(src: Pose, dst: Pose, grid: &Grid) -> Result<Self> {
        let (rows, cols) = grid.shape()?;
        if !src.is_finite() || !dst.is_finite() {
            return Err(CodecError::InvalidArgument(format!(
                "poses must be finite, got {:?} and {:?}",
                src.to_array(),
                dst.to_array()
            )));
        }
        // T⁻¹ = G_src⁻¹ ∘ G_dst: receiver point → sender point.
        let receiver_to_sender = src.isometry().inverse() * dst.isometry();
        let padded_cols = cols + 2;
        let mut taps = Vec::with_capacity(rows * cols);
        let mut row_starts = Vec::with_capacity(rows + 1);
        for r in 0..rows {
            row_starts.push(taps.len());
            let y = grid.y_min + (r as f64 + 0.5) * grid.resolution;
            for c in 0..cols {
                let x = grid.x_min + (c as f64 + 0.5) * grid.resolution;
                let q = receiver_to_sender * Point2::new(x, y);
                let u = snap((q.x - grid.x_min) / grid.resolution - 0.5);
                let v = snap((q.y - grid.y_min) / grid.resolution - 0.5);
                let (x0, y0) = (u.floor(), v.floor());
                // Taps x0, x0 + 1 (y0, y0 + 1) touch the grid iff −1 ≤ x0 ≤ X − 1.
                if !(x0 >= -1.0 && x0 <= (cols - 1) as f64 && y0 >= -1.0 && y0 <= (rows - 1) as f64) {
                    continue;
                }
                let base = (y0 as i64 + 1) as usize * padded_cols + (x0 as i64 + 1) as usize;
                taps.push((
                    (r * cols + c) as u32,
                    Tap { base: base as u32, fx: T::from_f64(u - x0), fy: T::from_f64(v - y0) },
                ));
            }
        }
        row_starts.push(taps.len());
        Ok(WarpPlan { rows, cols, taps, row_starts })
    }

    /// `(Y, X)` of the maps this plan warps.
    pub fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    fn check_len(&self, len: usize, channels: usize, what: &str) -> Result<()> {
        if len != channels * self.rows * self.cols {
            return Err(CodecError::InvalidArgument(format!(
                "{what} has {len} values, expected {channels} × {} × {}",
                self.rows, self.cols
            )));
        }
        Ok(())
    }

    /// Warps `features` (`[channels, Y, X]`, row-major, sender frame) into the receiver frame.
    pub fn apply(&self, features: &[T], channels: usize) -> Result<Vec<T>> {
        self.check_len(features.len(), channels, "features")?;
        let plane = self.rows * self.cols;
        let padded_cols = self.cols + 2;
        let padded_plane = (self.rows + 2) * padded_cols;
        let mut padded = vec![T::default(); channels * padded_plane];
        padded.par_chunks_mut(padded_plane).zip(features.par_chunks(plane)).for_each(|(dst, src)| {
            for (r, row) in src.chunks_exact(self.cols).enumerate() {
                let start = (r + 1) * padded_cols + 1;
                dst[start..start + self.cols].copy_from_slice(row);
            }
        });
        let mut out = vec![T::default(); channels * plane];
        out.par_chunks_mut(self.cols).enumerate().for_each(|(row_index, out_row)| {
            let (channel, r) = (row_index / self.rows, row_index % self.rows);
            let src = &padded[channel * padded_plane..(channel + 1) * padded_plane];
            let row_offset = r * self.cols;
            for &(cell, tap) in &self.taps[self.row_starts[r]..self.row_starts[r + 1]] {
                let b = tap.base as usize;
                let (gx, gy) = (T::ONE - tap.fx, T::ONE - tap.fy);
                let top = src[b] * gx + src[b + 1] * tap.fx;
                let bottom = src[b + padded_cols] * gx + src[b + padded_cols + 1] * tap.fx;
                out_row[cell as usize - row_offset] = top * gy + bottom * tap.fy;
            }
        });
        Ok(out)
    }

    /// The exact adjoint (transpose) of [`Self::apply`]: scatters `grad` (`[channels, Y, X]`, receiver
    /// frame) back onto the sender grid with the same weights.
    pub fn apply_adjoint(&self, grad: &[T], channels: usize) -> Result<Vec<T>> {
        self.check_len(grad.len(), channels, "grad")?;
        let plane = self.rows * self.cols;
        let padded_cols = self.cols + 2;
        let padded_plane = (self.rows + 2) * padded_cols;
        let mut out = vec![T::default(); channels * plane];
        out.par_chunks_mut(plane).zip(grad.par_chunks(plane)).for_each(|(out_plane, g)| {
            let mut acc = vec![T::default(); padded_plane];
            for &(cell, tap) in &self.taps {
                let b = tap.base as usize;
                let v = g[cell as usize];
                let (gx, gy) = (T::ONE - tap.fx, T::ONE - tap.fy);
                let (top, bottom) = (v * gy, v * tap.fy);
                acc[b] += top * gx;
                acc[b + 1] += top * tap.fx;
                acc[b + padded_cols] += bottom * gx;
                acc[b + padded_cols + 1] += bottom * tap.fx;
            }
            // Padding cells are zeros in the forward map, so their gradient is dropped.
            for (r, row) in out_plane.chunks_exact_mut(self.cols).enumerate() {
                let start = (r + 1) * padded_cols + 1;
                row.copy_from_slice(&acc[start..start + self.cols]);
            }
        });
        Ok(out)
    }
}

/// Warps `features` `[channels, Y, X]` from the sender's ground frame into the receiver's.
pub fn warp<T: Sample>(features: &[T], channels: usize, src: Pose, dst: Pose, grid: &Grid) -> Result<Vec<T>> {
    WarpPlan::new(src, dst, grid)?.apply(features, channels)
}

/// The exact adjoint of [`warp`] for the same poses and grid.
pub fn warp_adjoint<T: Sample>(grad: &[T], channels: usize, src: Pose, dst: Pose, grid: &Grid) -> Result<Vec<T>> {
    WarpPlan::new(src, dst, grid)?.apply_adjoint(grad, channels)
}
