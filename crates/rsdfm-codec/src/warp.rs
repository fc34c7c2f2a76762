//! SE(2) bilinear warp of a sender's BEV map into a receiver's ground frame (docs/design.md §5), and its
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
use crate::par::*;
use crate::simd::{as_uninit, vec_written_by, Isa};
use std::mem::MaybeUninit;
use std::ops::{Add, AddAssign, Mul, Range, Sub};

/// Scalar types the warp runs in (f32 and f64).
pub trait Sample:
    sealed::Kernels
    + Copy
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
pub(crate) const SNAP: f64 = 1e-9;

/// Bilinear weights of the taps at `(x0, y0)`, `(x0 + 1, y0)`, `(x0, y0 + 1)` and `(x0 + 1, y0 + 1)` for
/// fractional offsets `(fx, fy)` towards the next column and row.
#[inline]
fn bilinear_weights<T: Sample>(fx: f64, fy: f64) -> [T; 4] {
    let (fx, fy) = (T::from_f64(fx), T::from_f64(fy));
    let (gx, gy) = (T::ONE - fx, T::ONE - fy);
    [gx * gy, fx * gy, gx * fy, fx * fy]
}

/// Bilinear interpolation of [`PORTABLE_BLOCK`] interleaved channels at once: `top` and `bottom` hold
/// the left and right taps of the upper and lower row, `w` the four weights. Every kernel sums the four
/// products in this order, so that all give the same bits.
#[inline(always)]
fn bilinear_lanes<T: Sample>(
    top: &[T; 2 * PORTABLE_BLOCK],
    bottom: &[T; 2 * PORTABLE_BLOCK],
    w: [T; 4],
) -> [T; PORTABLE_BLOCK] {
    const K: usize = PORTABLE_BLOCK;
    let mut value = [T::default(); K];
    for k in 0..K {
        value[k] = top[k] * w[0] + top[K + k] * w[1] + bottom[k] * w[2] + bottom[K + k] * w[3];
    }
    value
}

/// The transpose of [`bilinear_lanes`]: adds `value · w` onto the four taps of each lane.
#[inline(always)]
fn scatter_lanes<T: Sample>(
    top: &mut [T; 2 * PORTABLE_BLOCK],
    bottom: &mut [T; 2 * PORTABLE_BLOCK],
    value: &[T; PORTABLE_BLOCK],
    w: [T; 4],
) {
    const K: usize = PORTABLE_BLOCK;
    for k in 0..K {
        top[k] += value[k] * w[0];
        top[K + k] += value[k] * w[1];
        bottom[k] += value[k] * w[2];
        bottom[K + k] += value[k] * w[3];
    }
}

/// The value of an edge cell from its in-grid taps, `lane(i)` being the sampled value at sender plane
/// index `i`: the first product, then the others added in order (zero without taps), in every kernel.
#[inline(always)]
fn edge_value<T: Sample>(taps: &[(u32, T)], lane: impl Fn(usize) -> T) -> T {
    let mut taps = taps.iter();
    let Some(&(i, w)) = taps.next() else { return T::default() };
    let mut value = lane(i as usize) * w;
    for &(i, w) in taps {
        value += lane(i as usize) * w;
    }
    value
}

/// A receiver cell whose four taps all lie inside the sender grid: the top-left tap `base` (index into
/// the `[Y, X]` sender plane) and the weights of the taps at `base`, `base + 1`, `base + X`, `base + X + 1`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tap<T> {
    pub(crate) base: u32,
    pub(crate) w: [T; 4],
}

/// A receiver cell whose taps straddle the sender grid's edge: its `count` in-grid taps as
/// `(sender plane index, weight)`, in the order of [`Tap::w`]; the taps outside contribute nothing.
#[derive(Debug, Clone, Copy)]
pub(crate) struct EdgeTap<T> {
    count: u8,
    taps: [(u32, T); 4],
}

impl<T: Sample> EdgeTap<T> {
    /// The in-grid taps that this cell reads.
    #[inline]
    pub(crate) fn taps(&self) -> &[(u32, T)] {
        &self.taps[..usize::from(self.count)]
    }

    /// The in-grid taps of a cell at `cell` (any cell: interior, on the edge or outside) on a sender grid
    /// whose last row and column are `last_row` and `last_col`.
    fn at(cell: &CellCoords, last_row: i32, last_col: i32) -> Self {
        let mut edge = EdgeTap { count: 0, taps: [(0, T::default()); 4] };
        if cell.x0 == CellCoords::OUTSIDE {
            return edge;
        }
        let w = bilinear_weights::<T>(cell.fx, cell.fy);
        for (i, (dx, dy)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
            let (xi, yi) = (cell.x0 + dx, cell.y0 + dy);
            if (0..=last_col).contains(&xi) && (0..=last_row).contains(&yi) {
                edge.taps[usize::from(edge.count)] = ((yi * (last_col + 1) + xi) as u32, w[i]);
                edge.count += 1;
            }
        }
        edge
    }
}

/// How the cells of one receiver row are computed, in column order: `0..first` have no tap inside the
/// sender grid (zeros), `first..run` are edge cells, `run..run_end` interior cells, `run_end..end` edge
/// cells again, and `end..X` zeros. An affine map crosses the sender grid along a row once, so a row has
/// no other shape; the interior taps are `interior[tap..]`, the edge cells' taps `edges[edge..]`, each in
/// column order.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct RowSpan {
    pub(crate) first: u32,
    pub(crate) run: u32,
    pub(crate) run_end: u32,
    pub(crate) end: u32,
    tap: u32,
    edge: u32,
}

/// Channels warped together by the portable kernels, interleaved into lanes (four f32 fill an SSE
/// register): each tap is read once per block.
const PORTABLE_BLOCK: usize = 4;

/// Sampling taps for one (sender pose, receiver pose, grid), reusable across channels, tensors and
/// calls: build it once per pose pair and apply it to every map sent between that pair.
///
/// Receiver cells whose four taps lie inside the sender grid form one run per row (see `RowSpan`), so
/// the hot loops need neither per-tap bounds logic nor a zero-padded copy of the input, and write each
/// run's outputs contiguously; the few cells on the sender grid's edge are kept apart in `edges` with
/// their in-grid taps only. Cells whose taps all fall outside carry no tap and are written as zeros.
#[derive(Debug, Clone)]
pub struct WarpPlan<T> {
    rows: usize,
    cols: usize,
    /// The receiver rows in consecutive chunks (built in parallel), each with its own tap lists.
    parts: Vec<PlanRows<T>>,
}

/// The spans and taps of consecutive receiver rows, with offsets into their own tap lists.
#[derive(Debug, Clone)]
struct PlanRows<T> {
    /// One span per row.
    spans: Vec<RowSpan>,
    /// Taps of the interior cells, row by row. Invariant, relied on by the SIMD kernels for memory
    /// safety: `base % X < X − 1` and `base / X < Y − 1`, so all four taps `base`, `base + 1`,
    /// `base + X`, `base + X + 1` are inside the sender plane. [`PlanRows::push_row`] makes interior taps
    /// only from such cells, and a plan is never changed once built.
    interior: Vec<Tap<T>>,
    /// Taps of the edge cells, row by row.
    edges: Vec<EdgeTap<T>>,
}

/// The taps of one receiver row, as the kernels read them.
pub(crate) struct RowTaps<'a, T> {
    pub(crate) span: RowSpan,
    /// The interior run's taps.
    pub(crate) interior: &'a [Tap<T>],
    /// The edge cells `first..run`.
    pub(crate) left: &'a [EdgeTap<T>],
    /// The edge cells `run_end..end`.
    pub(crate) right: &'a [EdgeTap<T>],
}

impl<T> PlanRows<T> {
    /// The taps of the row with span `span`.
    fn row_taps(&self, span: RowSpan) -> RowTaps<'_, T> {
        let left = (span.run - span.first) as usize;
        let edges = &self.edges[span.edge as usize..][..left + (span.end - span.run_end) as usize];
        let (left, right) = edges.split_at(left);
        RowTaps {
            span,
            interior: &self.interior[span.tap as usize..][..(span.run_end - span.run) as usize],
            left,
            right,
        }
    }
}

/// `(floor, fraction)` of a continuous cell coordinate `u` (snapped to an integer within [`SNAP`]) when
/// its two taps `floor(u)`, `floor(u) + 1` touch a grid of `n` cells, i.e. `−1 ≤ floor(u) ≤ n − 1`.
#[inline]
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

/// Where one receiver cell samples the sender grid: the top-left tap `(x0, y0)` of its four taps and
/// the fractions `(fx, fy)` towards the next column and row ([`cell_taps`] of both coordinates), or
/// `x0 == `[`CellCoords::OUTSIDE`] when no tap touches the sender grid.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct CellCoords {
    pub(crate) x0: i32,
    pub(crate) y0: i32,
    pub(crate) fx: f64,
    pub(crate) fy: f64,
}

impl CellCoords {
    pub(crate) const OUTSIDE: i32 = i32::MIN;

    /// The coordinates of a cell at continuous sender cell coordinates `(u, v)` on a `rows × cols` grid.
    #[inline(always)]
    pub(crate) fn at(u: f64, v: f64, rows: usize, cols: usize) -> Self {
        match (cell_taps(u, cols), cell_taps(v, rows)) {
            (Some((x0, fx)), Some((y0, fy))) => CellCoords { x0: x0 as i32, y0: y0 as i32, fx, fy },
            _ => CellCoords { x0: Self::OUTSIDE, ..CellCoords::default() },
        }
    }
}

/// The continuous sender cell coordinates along one receiver row: `u(c) = du·c + u0`, `v(c) = dv·c + v0`
/// at receiver column `c`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RowLine {
    pub(crate) du: f64,
    pub(crate) u0: f64,
    pub(crate) dv: f64,
    pub(crate) v0: f64,
}

/// Writes the [`CellCoords`] of receiver columns `columns.start ..` of a row into `out` (one per column)
/// on a `rows × cols` sender grid; the portable kernel of [`cell_coords`].
#[inline(always)]
pub(crate) fn cell_coords_portable(
    line: RowLine,
    first: usize,
    rows: usize,
    cols: usize,
    out: &mut [CellCoords],
) {
    for (c, out) in (first..).zip(out) {
        *out = CellCoords::at(line.du * c as f64 + line.u0, line.dv * c as f64 + line.v0, rows, cols);
    }
}

/// [`cell_coords_portable`] with the best instruction set (the same values from each).
fn cell_coords(isa: Isa, line: RowLine, first: usize, rows: usize, cols: usize, out: &mut [CellCoords]) {
    match isa {
        Isa::Portable => cell_coords_portable(line, first, rows, cols, out),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2(avx2) => avx2.cell_coords(line, first, rows, cols, out),
    }
}

/// Receiver cell `(c, r)` → continuous sender cell coordinates `(u, v) = A · (c, r) + t` (cell centres
/// at integers) for one pose pair and grid.
struct CellMap {
    m: nalgebra::Matrix3<f64>,
    tu: f64,
    tv: f64,
    rows: usize,
    cols: usize,
}

impl CellMap {
    fn new(src: Pose, dst: Pose, grid: &Grid, rows: usize, cols: usize) -> Self {
        // T⁻¹ = G_src⁻¹ ∘ G_dst: receiver point → sender point, rewritten in cell coordinates.
        let m = (src.isometry().inverse() * dst.isometry()).to_homogeneous();
        let resolution = grid.resolution();
        let (centre_x, centre_y) = (grid.x_min() + 0.5 * resolution, grid.y_min() + 0.5 * resolution);
        let translation = |row: usize| {
            (m[(row, 0)] * centre_x + m[(row, 1)] * centre_y + m[(row, 2)] - [centre_x, centre_y][row])
                / resolution
        };
        CellMap { m, tu: translation(0), tv: translation(1), rows, cols }
    }

    /// The spans and taps of receiver rows `rows`, with the kernels of `isa`.
    fn plan_rows<T: Sample>(&self, isa: Isa, rows: Range<usize>) -> PlanRows<T> {
        // Room for every cell as an interior cell: no regrowth copies (pages never touched are free).
        let mut part = PlanRows {
            spans: Vec::with_capacity(rows.len()),
            interior: Vec::with_capacity(rows.len() * self.cols),
            edges: Vec::new(),
        };
        let mut coords = vec![CellCoords::default(); self.cols];
        for r in rows {
            let line = RowLine {
                du: self.m[(0, 0)],
                u0: self.m[(0, 1)] * r as f64 + self.tu,
                dv: self.m[(1, 0)],
                v0: self.m[(1, 1)] * r as f64 + self.tv,
            };
            let (us, vs) = (
                columns_in_range(line.du, line.u0, self.cols, self.cols),
                columns_in_range(line.dv, line.v0, self.rows, self.cols),
            );
            let first = us.start.max(vs.start);
            let coords = &mut coords[..us.end.min(vs.end).saturating_sub(first)];
            cell_coords(isa, line, first, self.rows, self.cols, coords);
            let span = part.push_row(coords, first, self.rows, self.cols);
            part.spans.push(span);
        }
        part
    }
}

impl<T: Sample> PlanRows<T> {
    /// Appends the taps of one row whose cells from column `start` on sample the `rows × cols` sender grid
    /// at `coords` (the others have no taps) and returns its span. The row's cells with taps are edge
    /// cells, one interior run and edge cells again (`u` and `v` are monotonic along a row, and so are
    /// their snapped floors); should rounding ever break that shape, the cells past the first interior run
    /// are kept as edge cells (with all their taps, or none), which compute the same values.
    fn push_row(&mut self, coords: &[CellCoords], start: usize, rows: usize, cols: usize) -> RowSpan {
        let (tap, edge) = (self.interior.len() as u32, self.edges.len() as u32);
        let has_taps = |cell: &CellCoords| cell.x0 != CellCoords::OUTSIDE;
        let Some(lo) = coords.iter().position(has_taps) else {
            return RowSpan { tap, edge, ..RowSpan::default() };
        };
        let hi = coords.iter().rposition(has_taps).expect("a cell has taps") + 1;
        let coords = &coords[lo..hi];
        let (last_row, last_col) = (rows as i32 - 1, cols as i32 - 1);
        let is_interior =
            |cell: &&CellCoords| (0..last_col).contains(&cell.x0) && (0..last_row).contains(&cell.y0);
        let run = coords.iter().position(|cell| is_interior(&cell)).unwrap_or(coords.len());
        let run_end = run + coords[run..].iter().take_while(is_interior).count();
        let (before, rest) = coords.split_at(run);
        let (interior, after) = rest.split_at(run_end - run);
        // Every cell here passed `is_interior`: the invariant of `PlanRows::interior`.
        self.interior.extend(interior.iter().map(|cell| Tap {
            base: (cell.y0 * cols as i32 + cell.x0) as u32,
            w: bilinear_weights(cell.fx, cell.fy),
        }));
        self.edges.extend(before.iter().chain(after).map(|cell| EdgeTap::at(cell, last_row, last_col)));
        let at = |i: usize| (start + lo + i) as u32;
        RowSpan { first: at(0), run: at(run), run_end: at(run_end), end: at(coords.len()), tap, edge }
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
        let map = CellMap::new(src, dst, grid, rows, cols);
        // One chunk of rows per thread, built in parallel.
        let chunk = rows.div_ceil(current_num_threads()).max(16);
        let parts = (0..rows.div_ceil(chunk))
            .into_par_iter()
            .map(|i| map.plan_rows(Isa::detect(), i * chunk..((i + 1) * chunk).min(rows)))
            .collect();
        Ok(WarpPlan { rows, cols, parts })
    }

    /// Every receiver row's taps, row by row.
    pub(crate) fn row_taps(&self) -> impl Iterator<Item = RowTaps<'_, T>> {
        self.parts.iter().flat_map(|part| part.spans.iter().map(move |&span| part.row_taps(span)))
    }

    /// `(Y, X)` of the maps this plan warps.
    pub fn shape(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    /// Cells per channel, `Y · X`.
    pub(crate) fn plane(&self) -> usize {
        self.rows * self.cols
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
        // SAFETY: `T::apply_with` writes every value of its output (see `sealed::Kernels`).
        Ok(unsafe { vec_written_by(features.len(), |out| T::apply_with(self, Isa::detect(), features, out)) })
    }

    /// [`Self::apply`] into a caller's buffer `out` (`[channels, Y, X]`, receiver frame; every value is
    /// overwritten), e.g. one reused across frames so that no fresh pages are faulted in per call.
    pub fn apply_into(&self, features: &[T], channels: usize, out: &mut [T]) -> Result<()> {
        self.check_len(features.len(), channels, "features")?;
        self.check_len(out.len(), channels, "out")?;
        // SAFETY: the kernels only store initialised values.
        T::apply_with(self, Isa::detect(), features, unsafe { as_uninit(out) });
        Ok(())
    }

    /// The exact adjoint (transpose) of [`Self::apply`]: scatters `grad` (`[channels, Y, X]`, receiver
    /// frame) back onto the sender grid with the same weights.
    pub fn apply_adjoint(&self, grad: &[T], channels: usize) -> Result<Vec<T>> {
        self.check_len(grad.len(), channels, "grad")?;
        // SAFETY: `T::adjoint_with` writes every value of its output (see `sealed::Kernels`).
        Ok(unsafe { vec_written_by(grad.len(), |out| T::adjoint_with(self, Isa::detect(), grad, out)) })
    }

    /// [`Self::apply_adjoint`] into a caller's buffer `out` (`[channels, Y, X]`, sender frame; every value
    /// is overwritten).
    pub fn apply_adjoint_into(&self, grad: &[T], channels: usize, out: &mut [T]) -> Result<()> {
        self.check_len(grad.len(), channels, "grad")?;
        self.check_len(out.len(), channels, "out")?;
        // SAFETY: the kernels only store initialised values.
        T::adjoint_with(self, Isa::detect(), grad, unsafe { as_uninit(out) });
        Ok(())
    }

    /// The portable [`Self::apply`]: writes every value of `out` (as long as `features`).
    fn apply_portable(&self, features: &[T], out: &mut [MaybeUninit<T>]) {
        const K: usize = PORTABLE_BLOCK;
        let (plane, cols) = (self.plane(), self.cols);
        let row_stride = cols * K;
        let zero = MaybeUninit::new(T::default());
        // Each task interleaves a block of channels into `[Y, X, K]` lanes, so a tap's K channels sit in
        // two short contiguous runs and are interpolated in SIMD lanes; a run's results are staged in
        // `staged` and written to the planar output channel by channel. A short last block fills its
        // missing lanes from its first channel; they are computed and never stored.
        out.par_chunks_mut(K * plane).zip(features.par_chunks(K * plane)).for_each(
            |(out_block, in_block)| {
                T::with_scratch((plane + cols) * K, |scratch| {
                    let (lanes, staged) = scratch.split_at_mut(plane * K);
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
                    for (r, row_taps) in self.row_taps().enumerate() {
                        let (span, taps) = (&row_taps.span, row_taps.interior);
                        let staged = &mut staged[..taps.len() * K];
                        for (value, tap) in staged.chunks_exact_mut(K).zip(taps) {
                            let b = tap.base as usize * K;
                            // Fixed-size views (one bounds check each) let the lane loop vectorise.
                            let top: &[T; 2 * K] = lanes[b..b + 2 * K].try_into().expect("2K values");
                            let bottom: &[T; 2 * K] =
                                lanes[b + row_stride..b + row_stride + 2 * K].try_into().expect("2K values");
                            value.copy_from_slice(&bilinear_lanes(top, bottom, tap.w));
                        }
                        let (left_taps, right_taps) = (row_taps.left, row_taps.right);
                        for (k, channel) in (0..K).zip(out_block.chunks_exact_mut(plane)) {
                            let [zeros_left, left, run, right, zeros_right] =
                                split_row(&mut channel[r * cols..][..cols], span);
                            zeros_left.fill(zero);
                            zeros_right.fill(zero);
                            for (v, value) in run.iter_mut().zip(staged.chunks_exact(K)) {
                                v.write(value[k]);
                            }
                            for (v, edge) in
                                left.iter_mut().zip(left_taps).chain(right.iter_mut().zip(right_taps))
                            {
                                v.write(edge_value(edge.taps(), |i| lanes[i * K + k]));
                            }
                        }
                    }
                })
            },
        );
    }

    /// The portable [`Self::apply_adjoint`]: writes every value of `out` (as long as `grad`).
    fn adjoint_portable(&self, grad: &[T], out: &mut [MaybeUninit<T>]) {
        const K: usize = PORTABLE_BLOCK;
        let (plane, cols) = (self.plane(), self.cols);
        let row_stride = cols * K;
        // Each task accumulates a block of channels in a channel-interleaved `[Y, X, K]` buffer, so the
        // scatter adds whole SIMD lanes; receiver cells are visited in row-major order, which fixes the
        // order of the sums. Lanes past a short last block accumulate zeros and are never read.
        out.par_chunks_mut(K * plane).zip(grad.par_chunks(K * plane)).for_each(|(out_block, g)| {
            T::with_scratch(plane * K, |acc| {
                let count = g.len() / plane;
                let grad_lanes = |cell: usize| {
                    let mut value = [T::default(); K];
                    for (k, v) in value.iter_mut().take(count).enumerate() {
                        *v = g[k * plane + cell];
                    }
                    value
                };
                let scatter_edge = |acc: &mut [T], cell: usize, edge: &EdgeTap<T>| {
                    let value = grad_lanes(cell);
                    for &(i, w) in edge.taps() {
                        let lane: &mut [T; K] =
                            (&mut acc[i as usize * K..][..K]).try_into().expect("K values");
                        for k in 0..K {
                            lane[k] += value[k] * w;
                        }
                    }
                };
                acc.fill(T::default());
                for (r, row_taps) in self.row_taps().enumerate() {
                    let (row, span) = (r * cols, &row_taps.span);
                    for (cell, edge) in (row + span.first as usize..).zip(row_taps.left) {
                        scatter_edge(acc, cell, edge);
                    }
                    for (cell, tap) in (row + span.run as usize..).zip(row_taps.interior) {
                        let value = grad_lanes(cell);
                        let b = tap.base as usize * K;
                        let (top, bottom) = acc[b..b + row_stride + 2 * K].split_at_mut(row_stride);
                        let top: &mut [T; 2 * K] = (&mut top[..2 * K]).try_into().expect("2K values");
                        let bottom: &mut [T; 2 * K] = bottom.try_into().expect("2K values");
                        scatter_lanes(top, bottom, &value, tap.w);
                    }
                    for (cell, edge) in (row + span.run_end as usize..).zip(row_taps.right) {
                        scatter_edge(acc, cell, edge);
                    }
                }
                for (k, channel) in (0..K).zip(out_block.chunks_exact_mut(plane)) {
                    for (v, cell) in channel.iter_mut().zip(acc.chunks_exact(K)) {
                        v.write(cell[k]);
                    }
                }
            })
        });
    }
}

/// A receiver row's cells split as its span says: zeros, edge cells, the interior run, edge cells, zeros.
#[inline]
pub(crate) fn split_row<'a, V>(row: &'a mut [V], span: &RowSpan) -> [&'a mut [V]; 5] {
    let (rest, zeros_right) = row.split_at_mut(span.end as usize);
    let (rest, right) = rest.split_at_mut(span.run_end as usize);
    let (rest, run) = rest.split_at_mut(span.run as usize);
    let (zeros_left, left) = rest.split_at_mut(span.first as usize);
    [zeros_left, left, run, right, zeros_right]
}

pub(crate) mod sealed {
    use super::*;

    /// The warp kernels of one scalar type, chosen per instruction set. Each writes every value of its
    /// output (as long as its input) and stores only initialised values.
    pub trait Kernels: Sized {
        fn apply_with(plan: &WarpPlan<Self>, isa: Isa, features: &[Self], out: &mut [MaybeUninit<Self>]);
        fn adjoint_with(plan: &WarpPlan<Self>, isa: Isa, grad: &[Self], out: &mut [MaybeUninit<Self>]);

        /// Runs `f` on this thread's scratch buffer of at least `len` values, whose contents are left
        /// over from earlier calls. Kept per thread (rayon's threads live on), it saves every call the
        /// faulting-in or zeroing of megabytes of interleaved lanes; it holds the largest size used.
        fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R;
    }

    /// [`Kernels::with_scratch`] of one type, from its thread-local buffer.
    macro_rules! scratch {
        ($t:ty) => {
            fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [$t]) -> R) -> R {
                thread_local! {
                    static SCRATCH: std::cell::RefCell<Vec<$t>> = const { std::cell::RefCell::new(Vec::new()) };
                }
                SCRATCH.with_borrow_mut(|scratch| {
                    if scratch.len() < len {
                        scratch.resize(len, 0.0);
                    }
                    f(&mut scratch[..len])
                })
            }
        };
    }

    impl Kernels for f64 {
        scratch!(f64);

        fn apply_with(plan: &WarpPlan<f64>, _: Isa, features: &[f64], out: &mut [MaybeUninit<f64>]) {
            plan.apply_portable(features, out)
        }
        fn adjoint_with(plan: &WarpPlan<f64>, _: Isa, grad: &[f64], out: &mut [MaybeUninit<f64>]) {
            plan.adjoint_portable(grad, out)
        }
    }

    impl Kernels for f32 {
        scratch!(f32);
        fn apply_with(plan: &WarpPlan<f32>, isa: Isa, features: &[f32], out: &mut [MaybeUninit<f32>]) {
            match isa {
                Isa::Portable => plan.apply_portable(features, out),
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2(avx2) => avx2.warp(plan, features, out),
            }
        }
        fn adjoint_with(plan: &WarpPlan<f32>, isa: Isa, grad: &[f32], out: &mut [MaybeUninit<f32>]) {
            match isa {
                Isa::Portable => plan.adjoint_portable(grad, out),
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2(avx2) => avx2.warp_adjoint(plan, grad, out),
            }
        }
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
    use super::sealed::Kernels;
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

    /// Deterministic values in [-1, 1) from a 64-bit LCG.
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut state = seed;
        (0..n)
            .map(|_| {
                state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    #[test]
    fn every_kernel_gives_the_same_bits() {
        // 23 columns and 18 rows: neither is a multiple of the 8-cell groups; yaws from 0 to 3.
        let grid = Grid::new(-11.0, 12.0, -8.0, 10.0, 1.0).unwrap();
        let poses = [
            (Pose { x: 0.0, y: 0.0, yaw: 0.0 }, Pose { x: 0.0, y: 0.0, yaw: 0.0 }),
            (Pose { x: 2.3, y: -1.1, yaw: 0.4 }, Pose { x: -0.5, y: 0.7, yaw: -0.2 }),
            (Pose { x: -6.0, y: 3.0, yaw: 3.0 }, Pose { x: 1.0, y: 0.0, yaw: 1.1 }),
            (Pose { x: 9.0, y: 0.3, yaw: std::f64::consts::FRAC_PI_2 }, Pose { x: 0.0, y: 0.0, yaw: 0.0 }),
        ];
        for (src, dst) in poses {
            let plan = WarpPlan::<f32>::new(src, dst, &grid).unwrap();
            for channels in [1, 3, 8, 9, 17] {
                let x = values(channels * plan.plane(), channels as u64);
                let run = |isa: Isa, adjoint: bool| {
                    // SAFETY: the kernels write every value of their output (see `sealed::Kernels`).
                    unsafe {
                        vec_written_by(x.len(), |out| match adjoint {
                            false => f32::apply_with(&plan, isa, &x, out),
                            true => f32::adjoint_with(&plan, isa, &x, out),
                        })
                    }
                };
                for adjoint in [false, true] {
                    let portable = run(Isa::Portable, adjoint);
                    assert!(portable.iter().any(|v| *v != 0.0));
                    for isa in Isa::available() {
                        let got = run(isa, adjoint);
                        let same = got.iter().zip(&portable).all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(
                            same,
                            "{isa:?}, {channels} channels, adjoint {adjoint}, poses {src:?} {dst:?}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn cell_coordinates_are_the_same_on_every_path() {
        // Lines through cell centres (identity, whole-cell shifts), within the snapping distance of them,
        // off-grid, steep and nearly flat, over 4k + 1..3 columns so that every tail length is exercised.
        let lines = [
            RowLine { du: 1.0, u0: 0.0, dv: 0.0, v0: 3.0 },
            RowLine { du: 1.0, u0: -1.0 + 4e-10, dv: 0.0, v0: 7.0 - 3e-10 },
            RowLine { du: 0.8, u0: -3.3, dv: -0.6, v0: 12.5 },
            RowLine { du: -2.0, u0: 40.0, dv: 0.1, v0: -1.0 - 2e-9 },
            RowLine { du: 1e-7, u0: 19.0 + 1e-10, dv: 1.0, v0: -5.0 },
            RowLine { du: 0.5, u0: -30.0, dv: 0.5, v0: -0.5 },
        ];
        for line in lines {
            for len in [37, 38, 39, 40] {
                let mut want = vec![CellCoords::default(); len];
                cell_coords_portable(line, 2, 17, 21, &mut want);
                for isa in Isa::available() {
                    let mut got = vec![CellCoords { x0: 7, y0: 7, fx: 0.3, fy: 0.3 }; len];
                    cell_coords(isa, line, 2, 17, 21, &mut got);
                    assert_eq!(got, want, "{isa:?} {line:?}");
                }
            }
        }
        // By hand: the second line snaps column 3 onto cell (2, 7); on the third, column 5 samples
        // (0.8 · 5 − 3.3, −0.6 · 5 + 12.5) = (0.7, 9.5) and column 0 lies outside (u = −3.3).
        let mut coords = vec![CellCoords::default(); 6];
        cell_coords(Isa::detect(), lines[1], 3, 17, 21, &mut coords);
        assert_eq!(coords[0], CellCoords { x0: 2, y0: 7, fx: 0.0, fy: 0.0 });
        cell_coords(Isa::detect(), lines[2], 0, 17, 21, &mut coords);
        assert_eq!(coords[0].x0, CellCoords::OUTSIDE);
        let c = coords[5];
        assert!((c.x0, c.y0) == (0, 9) && (c.fx - 0.7).abs() < 1e-12 && c.fy == 0.5, "{c:?}");
    }

    #[test]
    fn into_variants_overwrite_every_value() {
        let grid = Grid::new(-5.0, 6.0, -4.0, 5.0, 0.5).unwrap();
        let plan = WarpPlan::<f32>::new(
            Pose { x: 1.2, y: -0.4, yaw: 0.9 },
            Pose { x: -1.0, y: 0.5, yaw: 0.1 },
            &grid,
        )
        .unwrap();
        let x = values(5 * plan.plane(), 7);
        let mut out = vec![f32::NAN; x.len()];
        plan.apply_into(&x, 5, &mut out).unwrap();
        assert_eq!(out, plan.apply(&x, 5).unwrap());
        out.fill(f32::NAN);
        plan.apply_adjoint_into(&x, 5, &mut out).unwrap();
        assert_eq!(out, plan.apply_adjoint(&x, 5).unwrap());
        assert!(matches!(plan.apply_into(&x, 5, &mut out[1..]), Err(CodecError::InvalidArgument(_))));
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
