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
use std::ops::{Add, AddAssign, Mul, Range, Sub};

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

/// Bilinear weights of the taps at `(x0, y0)`, `(x0 + 1, y0)`, `(x0, y0 + 1)` and `(x0 + 1, y0 + 1)` for
/// fractional offsets `(fx, fy)` towards the next column and row.
fn bilinear_weights<T: Sample>(fx: f64, fy: f64) -> [T; 4] {
    let (fx, fy) = (T::from_f64(fx), T::from_f64(fy));
    let (gx, gy) = (T::ONE - fx, T::ONE - fy);
    [gx * gy, fx * gy, gx * fy, fx * fy]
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

/// A receiver cell whose four taps all lie inside the sender grid: the top-left tap `base` (index into
/// the `[Y, X]` sender plane) and the weights of the taps at `base`, `base + 1`, `base + X`, `base + X + 1`.
#[derive(Debug, Clone, Copy)]
struct Tap<T> {
    base: u32,
    w: [T; 4],
}

/// Consecutive receiver cells `cell .. cell + len` of one row whose taps are `interior[first .. first + len]`.
#[derive(Debug, Clone, Copy)]
struct Run {
    cell: u32,
    first: u32,
    len: u32,
}

/// A receiver cell whose taps straddle the sender grid's edge: its `count` in-grid taps as
/// `(sender plane index, weight)`, in the order of [`Tap::w`]; the taps outside contribute nothing.
#[derive(Debug, Clone, Copy)]
struct EdgeTap<T> {
    cell: u32,
    count: u8,
    taps: [(u32, T); 4],
}

impl<T: Sample> EdgeTap<T> {
    /// The in-grid taps that this cell reads.
    #[inline]
    fn taps(&self) -> &[(u32, T)] {
        &self.taps[..usize::from(self.count)]
    }
}

/// Channels warped together, interleaved into SIMD lanes (four f32 fill an SSE register): each tap is
/// read once per block. Four beat eight: the interleave and de-interleave are cheaper shuffles and a
/// tap's two cells of lanes mostly share one cache line.
const CHANNEL_BLOCK: usize = 4;

/// Sampling taps for one (sender pose, receiver pose, grid), reusable across channels and calls.
///
/// Receiver cells whose four taps lie inside the sender grid are kept as row runs over `interior`, so
/// the hot loops need neither per-tap bounds logic nor a zero-padded copy of the input, and write each
/// run's outputs contiguously; the few cells on the sender grid's edge are kept apart in `edges` with
/// their in-grid taps only. Cells whose taps all fall outside carry no tap and stay zero.
#[derive(Debug, Clone)]
pub struct WarpPlan<T> {
    rows: usize,
    cols: usize,
    /// Row runs of interior cells, row-major.
    runs: Vec<Run>,
    /// Taps of the interior cells, in run order.
    interior: Vec<Tap<T>>,
    /// Cells with one to three of their four taps outside the sender grid, row-major.
    edges: Vec<EdgeTap<T>>,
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

/// The receiver columns `c` of a row where the cell coordinate `u = a·c + u0` can pass [`cell_taps`]'s
/// range check for `n` cells: a superset, with two columns of slack on each side for rounding, so that
/// plan construction skips the cells far outside the sender grid.
fn columns_in_range(a: f64, u0: f64, n: usize, cols: usize) -> Range<usize> {
    // Below this slope `u` barely moves along a row, and the boundary columns are ill-conditioned.
    if a.abs() < 1e-6 {
        return 0..cols;
    }
    let (from, to) = ((-1.0 - SNAP - u0) / a, (n as f64 + SNAP - u0) / a);
    let (first, last) = if a > 0.0 { (from, to) } else { (to, from) };
    // Saturating casts send far-away (even infinite) columns to the ends.
    let end = ((last + 3.0).max(0.0) as usize).min(cols);
    ((first - 2.0).max(0.0) as usize).min(end)..end
}

/// The taps of one receiver row: interior taps with their receiver cell, and edge cells.
struct RowTaps<T> {
    interior: Vec<(u32, Tap<T>)>,
    edges: Vec<EdgeTap<T>>,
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
        // T⁻¹ = G_src⁻¹ ∘ G_dst: receiver point → sender point, rewritten in continuous cell coordinates
        // (cell centres at integers): (u, v) = A · (c, r) + t.
        let m = (src.isometry().inverse() * dst.isometry()).to_homogeneous();
        let (centre_x, centre_y) = (grid.x_min + 0.5 * grid.resolution, grid.y_min + 0.5 * grid.resolution);
        let translation = |row: usize| {
            (m[(row, 0)] * centre_x + m[(row, 1)] * centre_y + m[(row, 2)] - [centre_x, centre_y][row])
                / grid.resolution
        };
        let (tu, tv) = (translation(0), translation(1));
        let (last_row, last_col) = (rows as i64 - 1, cols as i64 - 1);
        let row_taps: Vec<RowTaps<T>> = (0..rows)
            .into_par_iter()
            .map(|r| {
                let (u_row, v_row) = (m[(0, 1)] * r as f64 + tu, m[(1, 1)] * r as f64 + tv);
                let mut taps = RowTaps { interior: Vec::with_capacity(cols), edges: Vec::new() };
                let (us, vs) = (
                    columns_in_range(m[(0, 0)], u_row, cols, cols),
                    columns_in_range(m[(1, 0)], v_row, rows, cols),
                );
                for c in us.start.max(vs.start)..us.end.min(vs.end) {
                    let (u, v) = (m[(0, 0)] * c as f64 + u_row, m[(1, 0)] * c as f64 + v_row);
                    let (Some((x0, fx)), Some((y0, fy))) = (cell_taps(u, cols), cell_taps(v, rows)) else {
                        continue;
                    };
                    let w = bilinear_weights::<T>(fx, fy);
                    let cell = (r * cols + c) as u32;
                    if x0 >= 0 && x0 < last_col && y0 >= 0 && y0 < last_row {
                        taps.interior.push((cell, Tap { base: (y0 * cols as i64 + x0) as u32, w }));
                        continue;
                    }
                    let mut edge = EdgeTap { cell, count: 0, taps: [(0, T::default()); 4] };
                    for (i, (dx, dy)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
                        let (xi, yi) = (x0 + dx, y0 + dy);
                        if (0..=last_col).contains(&xi) && (0..=last_row).contains(&yi) {
                            edge.taps[usize::from(edge.count)] = ((yi * cols as i64 + xi) as u32, w[i]);
                            edge.count += 1;
                        }
                    }
                    taps.edges.push(edge);
                }
                taps
            })
            .collect();
        let mut plan = WarpPlan {
            rows,
            cols,
            runs: Vec::new(),
            interior: Vec::with_capacity(row_taps.iter().map(|t| t.interior.len()).sum()),
            edges: Vec::with_capacity(row_taps.iter().map(|t| t.edges.len()).sum()),
        };
        for row in row_taps {
            for (cell, tap) in row.interior {
                let starts_row = (cell as usize).is_multiple_of(cols);
                match plan.runs.last_mut() {
                    Some(run) if run.cell + run.len == cell && !starts_row => run.len += 1,
                    _ => plan.runs.push(Run { cell, first: plan.interior.len() as u32, len: 1 }),
                }
                plan.interior.push(tap);
            }
            plan.edges.extend(row.edges);
        }
        Ok(plan)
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
        const K: usize = CHANNEL_BLOCK;
        let (plane, row_stride) = (self.rows * self.cols, self.cols * K);
        // Cells without taps are never written, so they keep these zeros.
        let mut out = vec![T::default(); features.len()];
        // Each task interleaves a block of channels into `[Y, X, K]` lanes, so a tap's K channels sit in
        // two short contiguous runs and are interpolated in SIMD lanes; a run's results are staged in
        // `staged` and written to the planar output channel by channel. A short last block fills its
        // missing lanes from its first channel; they are computed and never stored.
        out.par_chunks_mut(K * plane)
            .zip(features.par_chunks(K * plane))
            .with_min_len(per_thread(channels))
            .for_each_init(
                || (vec![T::default(); plane * K], vec![T::default(); self.cols * K]),
                |(lanes, staged), (out_block, in_block)| {
                    let count = in_block.len() / plane;
                    let planes: [&[T]; K] = std::array::from_fn(|k| {
                        let k = if k < count { k } else { 0 };
                        &in_block[k * plane..][..plane]
                    });
                    for (c, cell) in lanes.chunks_exact_mut(K).enumerate() {
                        for k in 0..K {
                            cell[k] = planes[k][c];
                        }
                    }
                    let lanes = &lanes[..];
                    for run in &self.runs {
                        let taps = &self.interior[run.first as usize..][..run.len as usize];
                        let staged = &mut staged[..taps.len() * K];
                        for (value, tap) in staged.chunks_exact_mut(K).zip(taps) {
                            let b = tap.base as usize * K;
                            // Fixed-size views (one bounds check each) let the lane loop vectorise.
                            let top: &[T; 2 * K] = lanes[b..b + 2 * K].try_into().expect("2K values");
                            let bottom: &[T; 2 * K] =
                                lanes[b + row_stride..b + row_stride + 2 * K].try_into().expect("2K values");
                            value.copy_from_slice(&bilinear_lanes(top, bottom, tap.w));
                        }
                        for (k, channel) in (0..K).zip(out_block.chunks_exact_mut(plane)) {
                            let dst = &mut channel[run.cell as usize..][..taps.len()];
                            for (v, value) in dst.iter_mut().zip(staged.chunks_exact(K)) {
                                *v = value[k];
                            }
                        }
                    }
                    for edge in &self.edges {
                        for (k, channel) in out_block.chunks_exact_mut(plane).enumerate() {
                            let mut taps = edge.taps().iter();
                            let Some(&(i, w)) = taps.next() else { continue };
                            let mut value = lanes[i as usize * K + k] * w;
                            for &(i, w) in taps {
                                value += lanes[i as usize * K + k] * w;
                            }
                            channel[edge.cell as usize] = value;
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
        let (plane, row_stride) = (self.rows * self.cols, self.cols * K);
        let mut out = vec![T::default(); grad.len()];
        // Each task accumulates a block of channels in a channel-interleaved `[Y, X, K]` buffer, so the
        // scatter adds whole SIMD lanes and neighbouring taps' read-modify-writes hit the same aligned
        // lanes; lanes past a short last block accumulate zeros and are never read.
        out.par_chunks_mut(K * plane)
            .zip(grad.par_chunks(K * plane))
            .with_min_len(per_thread(channels))
            .for_each_init(
                || vec![T::default(); plane * K],
                |acc, (out_block, g)| {
                    let count = g.len() / plane;
                    let grad_lanes = |cell: usize| {
                        let mut value = [T::default(); K];
                        for (k, v) in value.iter_mut().take(count).enumerate() {
                            *v = g[k * plane + cell];
                        }
                        value
                    };
                    acc.fill(T::default());
                    for run in &self.runs {
                        let taps = &self.interior[run.first as usize..][..run.len as usize];
                        for (cell, tap) in (run.cell as usize..).zip(taps) {
                            let value = grad_lanes(cell);
                            let b = tap.base as usize * K;
                            let (top, bottom) = acc[b..b + row_stride + 2 * K].split_at_mut(row_stride);
                            let top: &mut [T; 2 * K] = (&mut top[..2 * K]).try_into().expect("2K values");
                            let bottom: &mut [T; 2 * K] = bottom.try_into().expect("2K values");
                            scatter_lanes(top, bottom, &value, tap.w);
                        }
                    }
                    for edge in &self.edges {
                        let value = grad_lanes(edge.cell as usize);
                        for &(i, w) in edge.taps() {
                            let lane: &mut [T; K] =
                                (&mut acc[i as usize * K..][..K]).try_into().expect("K values");
                            for k in 0..K {
                                lane[k] += value[k] * w;
                            }
                        }
                    }
                    for (k, channel) in (0..K).zip(out_block.chunks_exact_mut(plane)) {
                        for (v, cell) in channel.iter_mut().zip(acc.chunks_exact(K)) {
                            *v = cell[k];
                        }
                    }
                },
            );
        Ok(out)
    }
}

/// Channel blocks per rayon task: an even share per thread, so each thread allocates its buffers once.
fn per_thread(channels: usize) -> usize {
    channels.div_ceil(CHANNEL_BLOCK).div_ceil(rayon::current_num_threads()).max(1)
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

    #[test]
    fn columns_in_range_keeps_every_column_with_taps() {
        let (n, cols) = (40, 60);
        let cases =
            [(0.7, -20.0), (-0.7, 30.0), (1.3, 5.0), (-2.0, 120.0), (1e-5, -1.0 - 0.9e-9), (1e-300, 3.0)];
        for (a, u0) in cases {
            let range = columns_in_range(a, u0, n, cols);
            for c in 0..cols {
                if cell_taps(a * c as f64 + u0, n).is_some() {
                    assert!(range.contains(&c), "a {a} u0 {u0}: column {c} outside {range:?}");
                }
            }
        }
        assert_eq!(columns_in_range(0.7, -20.0, n, cols), 25..60);
        assert_eq!(columns_in_range(0.5, 1e6, n, cols), 0..0);
    }
}
