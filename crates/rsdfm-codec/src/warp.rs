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
use rayon::prelude::*;
use std::ops::{Add, AddAssign, Mul, Sub};

/// Scalar types the warp runs in (f32 and f64).
pub trait Sample:
    Copy
    + Send
    + Sync
    + Default
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + AddAssign
    + 'static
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

impl<T: Sample> Tap<T> {
    /// Weights of the taps at `base`, `base + 1`, `base + X + 2` and `base + X + 3`.
    #[inline]
    fn weights(&self) -> [T; 4] {
        let (gx, gy) = (T::ONE - self.fx, T::ONE - self.fy);
        [gx * gy, self.fx * gy, gx * self.fy, self.fx * self.fy]
    }
}

/// Bilinear interpolation of [`CHANNEL_BLOCK`] interleaved channels at once: `top` and `bottom` hold the
/// left and right taps of the upper and lower row, `w` the four weights.
#[inline(always)]
fn bilinear_lanes<T: Sample>(
    top: &[T; 2 * CHANNEL_BLOCK],
    bottom: &[T; 2 * CHANNEL_BLOCK],
    w: [T; 4],
) -> [T; CHANNEL_BLOCK] {
    const K: usize = CHANNEL_BLOCK;
    let mut value = [T::default(); K];
    for k in 0..K {
        value[k] = top[k] * w[0] + top[K + k] * w[1] + bottom[k] * w[2] + bottom[K + k] * w[3];
    }
    value
}

/// The transpose of [`bilinear_lanes`]: adds `value · w` onto the four taps of each lane.
#[inline(always)]
fn scatter_lanes<T: Sample>(
    top: &mut [T; 2 * CHANNEL_BLOCK],
    bottom: &mut [T; 2 * CHANNEL_BLOCK],
    value: &[T; CHANNEL_BLOCK],
    w: [T; 4],
) {
    const K: usize = CHANNEL_BLOCK;
    for k in 0..K {
        top[k] += value[k] * w[0];
        top[K + k] += value[k] * w[1];
        bottom[k] += value[k] * w[2];
        bottom[K + k] += value[k] * w[3];
    }
}

/// Channels warped together by one task (each tap is read once per block, its channels in SIMD lanes).
const CHANNEL_BLOCK: usize = 8;

/// Sampling taps for one (sender pose, receiver pose, grid), reusable across channels and calls.
///
/// The sender plane is addressed with one cell of zero padding on every side (`(Y+2) × (X+2)`), so each
/// receiver cell whose four taps touch the grid reads them without per-tap bounds logic; cells whose
/// taps all fall outside carry no tap and stay zero.
#[derive(Debug, Clone)]
pub struct WarpPlan<T> {
    rows: usize,
    cols: usize,
    /// `(receiver cell index, taps)` for every receiver cell that sees the sender grid, row-major.
    taps: Vec<(u32, Tap<T>)>,
}

/// `(floor, fraction)` of a continuous cell coordinate `u` (snapped to an integer within [`SNAP`]) when
/// its two taps `floor(u)`, `floor(u) + 1` touch a grid of `n` cells, i.e. `−1 ≤ floor(u) ≤ n − 1`.
fn cell_taps(u: f64, n: usize) -> Option<(i64, f64)> {
    // Also rejects NaN. The range check keeps every sum below positive, so truncating casts are floors
    // (and cheaper than libm's floor/round on baseline x86-64).
    if !(u > -1.0 - SNAP && u < n as f64 + SNAP) {
        return None;
    }
    let nearest = (u + 1.5) as i64 - 1;
    let u = if (u - nearest as f64).abs() < SNAP { nearest as f64 } else { u };
    let floor = (u + 1.0) as i64 - 1;
    (floor < n as i64).then_some((floor, u - floor as f64))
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
        let m = (src.isometry().inverse() * dst.isometry()).to_homogeneous();
        let padded_cols = cols + 2;
        let row_taps: Vec<Vec<(u32, Tap<T>)>> = (0..rows)
            .into_par_iter()
            .map(|r| {
                let y = grid.y_min + (r as f64 + 0.5) * grid.resolution;
                let mut taps = Vec::with_capacity(cols);
                for c in 0..cols {
                    let x = grid.x_min + (c as f64 + 0.5) * grid.resolution;
                    let (qx, qy) = (
                        m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)],
                        m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)],
                    );
                    let u = (qx - grid.x_min) / grid.resolution - 0.5;
                    let v = (qy - grid.y_min) / grid.resolution - 0.5;
                    let (Some((x0, fx)), Some((y0, fy))) = (cell_taps(u, cols), cell_taps(v, rows)) else {
                        continue;
                    };
                    let base = (y0 + 1) as usize * padded_cols + (x0 + 1) as usize;
                    let tap = Tap { base: base as u32, fx: T::from_f64(fx), fy: T::from_f64(fy) };
                    taps.push(((r * cols + c) as u32, tap));
                }
                taps
            })
            .collect();
        let taps: Vec<(u32, Tap<T>)> = row_taps.into_iter().flatten().collect();
        Ok(WarpPlan { rows, cols, taps })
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

    /// Writes a block of `[k, Y, X]` planes (k ≤ [`CHANNEL_BLOCK`]) into the interior of a zero-bordered,
    /// channel-interleaved `[Y + 2, X + 2, CHANNEL_BLOCK]` buffer, so that the 2 × 2 taps of all channels
    /// of a cell sit in two short contiguous runs.
    fn interleave_into(&self, block: &[T], padded: &mut [T]) {
        let plane = self.rows * self.cols;
        let padded_cols = self.cols + 2;
        // Row by row, so that the destination row (X · CHANNEL_BLOCK values) stays in L1.
        for r in 0..self.rows {
            let start = ((r + 1) * padded_cols + 1) * CHANNEL_BLOCK;
            let dst = &mut padded[start..start + self.cols * CHANNEL_BLOCK];
            for (k, channel) in block.chunks_exact(plane).enumerate() {
                let src = &channel[r * self.cols..(r + 1) * self.cols];
                for (c, &v) in src.iter().enumerate() {
                    dst[c * CHANNEL_BLOCK + k] = v;
                }
            }
        }
    }

    /// Warps `features` (`[channels, Y, X]`, row-major, sender frame) into the receiver frame.
    pub fn apply(&self, features: &[T], channels: usize) -> Result<Vec<T>> {
        self.check_len(features.len(), channels, "features")?;
        const K: usize = CHANNEL_BLOCK;
        let plane = self.rows * self.cols;
        let row_stride = (self.cols + 2) * K;
        let padded_len = (self.rows + 2) * row_stride;
        let mut out = vec![T::default(); channels * plane];
        // Each task warps a block of channels through per-thread channel-interleaved buffers, reading
        // each tap once per block and computing its channels in SIMD lanes. The padding border is never
        // written, so it stays zero; neither are the output cells without taps (the same for every
        // block), so they stay zero too. Lanes past a short last block hold stale values never stored.
        out.par_chunks_mut(K * plane).zip(features.par_chunks(K * plane)).for_each_init(
            || (vec![T::default(); padded_len], vec![T::default(); plane * K]),
            |(padded, gathered), (out_block, in_block)| {
                self.interleave_into(in_block, padded);
                for &(cell, tap) in &self.taps {
                    let w = tap.weights();
                    let b = tap.base as usize * K;
                    // Fixed-size views (one bounds check each) let the lane loop vectorise.
                    let top: &[T; 2 * K] = padded[b..b + 2 * K].try_into().expect("2K values");
                    let bottom: &[T; 2 * K] =
                        padded[b + row_stride..b + row_stride + 2 * K].try_into().expect("2K values");
                    gathered[cell as usize * K..(cell as usize + 1) * K]
                        .copy_from_slice(&bilinear_lanes(top, bottom, w));
                }
                for (r, row) in gathered.chunks_exact(self.cols * K).enumerate() {
                    for (k, channel) in out_block.chunks_exact_mut(plane).enumerate() {
                        let dst = &mut channel[r * self.cols..(r + 1) * self.cols];
                        for (c, v) in dst.iter_mut().enumerate() {
                            *v = row[c * K + k];
                        }
                    }
                }
            },
        );
        Ok(out)
    }

    /// The exact adjoint (transpose) of [`Self::apply`]: scatters `grad` (`[channels, Y, X]`, receiver
    /// frame) back onto the sender grid with the same weights.
    pub fn apply_adjoint(&self, grad: &[T], channels: usize) -> Result<Vec<T>> {
        self.check_len(grad.len(), channels, "grad")?;
        const K: usize = CHANNEL_BLOCK;
        let plane = self.rows * self.cols;
        let row_stride = (self.cols + 2) * K;
        let padded_len = (self.rows + 2) * row_stride;
        let mut out = vec![T::default(); channels * plane];
        out.par_chunks_mut(K * plane).zip(grad.par_chunks(K * plane)).for_each_init(
            || vec![T::default(); padded_len],
            |acc, (out_block, g)| {
                let count = g.len() / plane;
                acc.fill(T::default());
                for &(cell, tap) in &self.taps {
                    let w = tap.weights();
                    let mut value = [T::default(); K];
                    for (k, v) in value.iter_mut().take(count).enumerate() {
                        *v = g[k * plane + cell as usize];
                    }
                    let b = tap.base as usize * K;
                    let (top, bottom) = acc[b..b + row_stride + 2 * K].split_at_mut(row_stride);
                    let top: &mut [T; 2 * K] = (&mut top[..2 * K]).try_into().expect("2K values");
                    let bottom: &mut [T; 2 * K] = bottom.try_into().expect("2K values");
                    scatter_lanes(top, bottom, &value, w);
                }
                // De-interleave the interior; padding cells are zeros in the forward map, so their
                // gradient is dropped.
                for (k, channel) in out_block.chunks_exact_mut(plane).enumerate() {
                    for (r, row) in channel.chunks_exact_mut(self.cols).enumerate() {
                        let start = (r + 1) * row_stride + K + k;
                        for (c, v) in row.iter_mut().enumerate() {
                            *v = acc[start + c * K];
                        }
                    }
                }
            },
        );
        Ok(out)
    }
}

/// Warps `features` `[channels, Y, X]` from the sender's ground frame into the receiver's.
pub fn warp<T: Sample>(features: &[T], channels: usize, src: Pose, dst: Pose, grid: &Grid) -> Result<Vec<T>> {
    WarpPlan::new(src, dst, grid)?.apply(features, channels)
}

/// The exact adjoint of [`warp`] for the same poses and grid.
pub fn warp_adjoint<T: Sample>(
    grad: &[T],
    channels: usize,
    src: Pose,
    dst: Pose,
    grid: &Grid,
) -> Result<Vec<T>> {
    WarpPlan::new(src, dst, grid)?.apply_adjoint(grad, channels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cell_taps_floor_snap_and_range() {
        assert_eq!(cell_taps(2.25, 5), Some((2, 0.25)));
        assert_eq!(cell_taps(-0.75, 5), Some((-1, 0.25)));
        assert_eq!(cell_taps(3.0 - 1e-12, 5), Some((3, 0.0)));
        assert_eq!(cell_taps(-1.0 - 1e-12, 5), Some((-1, 0.0)));
        assert_eq!(cell_taps(4.5, 5), Some((4, 0.5)));
        assert_eq!(cell_taps(5.0, 5), None);
        assert_eq!(cell_taps(-1.5, 5), None);
        assert_eq!(cell_taps(f64::NAN, 5), None);
        assert_eq!(cell_taps(1e300, 5), None);
    }
}
