//! x86-64 kernels for CPUs with AVX2 and F16C (and, for the warp, AVX-512VL where present).
//!
//! [`Avx2`] is a token that only [`Avx2::detect`] makes, after the CPU reported both features (and
//! whether it has AVX-512F and VL, which it then records); its methods are the safe entry points, and
//! each calls a `#[target_feature]` function, which is sound exactly because the token exists. Most
//! kernels are the portable code compiled once more with AVX2 enabled (it is `#[inline(always)]`, so it
//! is inlined and vectorised 8 lanes wide); the f16 conversions use the F16C instructions, which round to
//! nearest-even as the software conversion does.

use crate::par::*;
use crate::quant;
use crate::warp::sealed::Kernels;
use crate::warp::{cell_coords_portable, split_row, CellCoords, EdgeTap, RowLine, Tap, WarpPlan, SNAP};
use std::arch::x86_64::*;
use std::mem::MaybeUninit;

/// Proof that this CPU supports AVX2 and F16C, and whether it also has AVX-512F and AVX-512VL, which
/// the warp kernels then use as well (see [`warp_kernels!`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Avx2 {
    avx512vl: bool,
}

impl Avx2 {
    /// The token, if the CPU supports AVX2 and F16C.
    pub(crate) fn detect() -> Option<Avx2> {
        (is_x86_feature_detected!("avx2") && is_x86_feature_detected!("f16c")).then(|| Avx2 {
            avx512vl: is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vl"),
        })
    }

    /// This token and, if it allows AVX-512VL, the same token without it: every x86 kernel this CPU can
    /// run, which the tests compare.
    #[cfg(test)]
    pub(crate) fn with_narrower(self) -> Vec<Avx2> {
        match self.avx512vl {
            true => vec![Avx2 { avx512vl: false }, self],
            false => vec![self],
        }
    }

    /// [`quant::f32_encode_portable`].
    pub(crate) fn f32_encode(self, src: &[f32], dst: &mut [MaybeUninit<u8>]) -> bool {
        // SAFETY: the token proves AVX2 (see the module docs).
        unsafe { f32_encode(src, dst) }
    }

    /// [`quant::f16_encode_portable`], with F16C.
    pub(crate) fn f16_encode(self, src: &[f32], dst: &mut [MaybeUninit<u8>]) -> bool {
        // SAFETY: the token proves AVX2 and F16C.
        unsafe { f16_encode(src, dst) }
    }

    /// [`quant::range_with_zero_portable`].
    pub(crate) fn range_with_zero(self, values: &[f32]) -> Option<(f32, f32)> {
        // SAFETY: the token proves AVX2.
        unsafe { range_with_zero(values) }
    }

    /// [`quant::quantise_portable`].
    pub(crate) fn quantise(self, x: &[f32], q: &mut [MaybeUninit<u8>], scale: f32, zero_point: i8) {
        // SAFETY: the token proves AVX2.
        unsafe { quantise(x, q, scale, zero_point) }
    }

    /// [`quant::f32_decode_portable`].
    pub(crate) fn f32_decode(self, src: &[u8], dst: &mut [MaybeUninit<f32>]) {
        // SAFETY: the token proves AVX2.
        unsafe { f32_decode(src, dst) }
    }

    /// [`quant::f16_decode_portable`], with F16C.
    pub(crate) fn f16_decode(self, src: &[u8], dst: &mut [MaybeUninit<f32>]) {
        // SAFETY: the token proves AVX2 and F16C.
        unsafe { f16_decode(src, dst) }
    }

    /// [`quant::dequantise_portable`].
    pub(crate) fn dequantise(self, q: &[u8], out: &mut [MaybeUninit<f32>], scale: f32, zero_point: i8) {
        // SAFETY: the token proves AVX2.
        unsafe { dequantise(q, out, scale, zero_point) }
    }

    /// [`cell_coords_portable`], four cells at a time.
    pub(crate) fn cell_coords(
        self,
        line: RowLine,
        first: usize,
        rows: usize,
        cols: usize,
        out: &mut [CellCoords],
    ) {
        // SAFETY: the token proves AVX2.
        unsafe { cell_coords(line, first, rows, cols, out) }
    }

    /// [`WarpPlan::apply`] for f32 in blocks of [`BLOCK`] channels; writes every value of `out` (as long
    /// as `features`), the same bits as the portable kernel.
    pub(crate) fn warp(self, plan: &WarpPlan<f32>, features: &[f32], out: &mut [MaybeUninit<f32>]) {
        let plane = plan.plane();
        out.par_chunks_mut(BLOCK * plane).zip(features.par_chunks(BLOCK * plane)).for_each(
            |(out_block, in_block)| {
                f32::with_scratch(BLOCK * plane, |lanes| match self.avx512vl {
                    // SAFETY: the token proves AVX2, and AVX-512F and VL since it says so.
                    true => unsafe { warp_block_avx512vl(plan, in_block, out_block, lanes) },
                    // SAFETY: the token proves AVX2.
                    false => unsafe { warp_block(plan, in_block, out_block, lanes) },
                })
            },
        );
    }

    /// [`WarpPlan::apply_adjoint`] for f32 in blocks of [`BLOCK`] channels; writes every value of `out`
    /// (as long as `grad`), the same bits as the portable kernel.
    pub(crate) fn warp_adjoint(self, plan: &WarpPlan<f32>, grad: &[f32], out: &mut [MaybeUninit<f32>]) {
        let plane = plan.plane();
        out.par_chunks_mut(BLOCK * plane).zip(grad.par_chunks(BLOCK * plane)).for_each(|(out_block, g)| {
            // SAFETY: the token proves AVX2.
            f32::with_scratch(BLOCK * plane, |acc| unsafe { warp_adjoint_block(plan, g, out_block, acc) })
        });
    }
}

/// `(valid, floor, fraction)` of [`crate::warp::cell_taps`] for four coordinates `u` on a grid of `n`
/// cells, computed as the scalar code does: the same range check, the same snapping to the integer that
/// `floor(u + 1.5) − 1` gives, and `floor(u + 1) − 1` as the floor (after the range check `u + 1.5` and
/// `u + 1` are positive, so the scalar code's truncating casts are these floors).
#[inline]
#[target_feature(enable = "avx2")]
fn cell_taps4(u: __m256d, n: usize) -> (__m256d, __m256d, __m256d) {
    let (one, n) = (_mm256_set1_pd(1.0), n as f64);
    let in_range = _mm256_and_pd(
        _mm256_cmp_pd::<_CMP_GT_OQ>(u, _mm256_set1_pd(-1.0 - SNAP)),
        _mm256_cmp_pd::<_CMP_LT_OQ>(u, _mm256_set1_pd(n + SNAP)),
    );
    let nearest = _mm256_sub_pd(_mm256_floor_pd(_mm256_add_pd(u, _mm256_set1_pd(1.5))), one);
    let distance =
        _mm256_and_pd(_mm256_sub_pd(u, nearest), _mm256_castsi256_pd(_mm256_set1_epi64x(i64::MAX)));
    let u = _mm256_blendv_pd(u, nearest, _mm256_cmp_pd::<_CMP_LT_OQ>(distance, _mm256_set1_pd(SNAP)));
    let floor = _mm256_sub_pd(_mm256_floor_pd(_mm256_add_pd(u, one)), one);
    let valid = _mm256_and_pd(in_range, _mm256_cmp_pd::<_CMP_LT_OQ>(floor, _mm256_set1_pd(n)));
    (valid, floor, _mm256_sub_pd(u, floor))
}

/// Four [`CellCoords`] at a time; the tail (fewer than 4) with the portable code.
#[target_feature(enable = "avx2")]
fn cell_coords(line: RowLine, first: usize, rows: usize, cols: usize, out: &mut [CellCoords]) {
    let head = out.len() / 4 * 4;
    let (head_out, tail_out) = out.split_at_mut(head);
    let (du, u0, dv, v0) =
        (_mm256_set1_pd(line.du), _mm256_set1_pd(line.u0), _mm256_set1_pd(line.dv), _mm256_set1_pd(line.v0));
    for (i, out) in head_out.chunks_exact_mut(4).enumerate() {
        let c = (first + 4 * i) as f64;
        let c = _mm256_setr_pd(c, c + 1.0, c + 2.0, c + 3.0);
        // Products and sums rounded one by one, as in the scalar `du * c + u0`.
        let (u, v) = (_mm256_add_pd(_mm256_mul_pd(du, c), u0), _mm256_add_pd(_mm256_mul_pd(dv, c), v0));
        let ((u_valid, x0, fx), (v_valid, y0, fy)) = (cell_taps4(u, cols), cell_taps4(v, rows));
        // Cells without taps get `CellCoords::OUTSIDE` and zeros, as the scalar code writes them.
        let valid = _mm256_and_pd(u_valid, v_valid);
        let x0 = _mm_blendv_epi8(
            _mm_set1_epi32(CellCoords::OUTSIDE),
            _mm256_cvttpd_epi32(x0),
            _mm256_castsi256_si128(_mm256_permutevar8x32_epi32(
                _mm256_castpd_si256(valid),
                _mm256_setr_epi32(0, 2, 4, 6, 0, 2, 4, 6),
            )),
        );
        let y0 = _mm256_cvttpd_epi32(_mm256_and_pd(valid, y0));
        let (fx, fy) = (_mm256_and_pd(valid, fx), _mm256_and_pd(valid, fy));
        let (mut x, mut y, mut fxs, mut fys) = ([0i32; 4], [0i32; 4], [0.0f64; 4], [0.0f64; 4]);
        // SAFETY: each array holds 4 writable values of the stored width (unaligned stores allowed).
        unsafe {
            _mm_storeu_si128(x.as_mut_ptr().cast(), x0);
            _mm_storeu_si128(y.as_mut_ptr().cast(), y0);
            _mm256_storeu_pd(fxs.as_mut_ptr(), fx);
            _mm256_storeu_pd(fys.as_mut_ptr(), fy);
        }
        for (j, out) in out.iter_mut().enumerate() {
            *out = CellCoords { x0: x[j], y0: y[j], fx: fxs[j], fy: fys[j] };
        }
    }
    cell_coords_portable(line, first + head, rows, cols, tail_out);
}

/// Channels the AVX2 warp handles together: one f32 lane each in a 256-bit register, so a tap's 8
/// channels are 32 contiguous bytes of the interleaved buffer (1.25 MiB for a 200 × 200 block, which
/// stays in L2).
const BLOCK: usize = 8;

/// Transposes 8 × 8 f32: lane `j` of result `i` is lane `i` of input `j`.
#[inline]
#[target_feature(enable = "avx2")]
fn transpose(r: &[__m256; 8]) -> [__m256; 8] {
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(s0, s4),
        _mm256_permute2f128_ps::<0x20>(s1, s5),
        _mm256_permute2f128_ps::<0x20>(s2, s6),
        _mm256_permute2f128_ps::<0x20>(s3, s7),
        _mm256_permute2f128_ps::<0x31>(s0, s4),
        _mm256_permute2f128_ps::<0x31>(s1, s5),
        _mm256_permute2f128_ps::<0x31>(s2, s6),
        _mm256_permute2f128_ps::<0x31>(s3, s7),
    ]
}

/// Eight f32 from the start of `values` (at least 8 long).
#[inline]
#[target_feature(enable = "avx2")]
fn load(values: &[f32]) -> __m256 {
    let values = &values[..8];
    // SAFETY: `values` holds 8 f32 (unaligned loads allowed).
    unsafe { _mm256_loadu_ps(values.as_ptr()) }
}

/// Stores eight f32 at the start of `out` (at least 8 long; `MaybeUninit<f32>` or f32 slots).
#[inline]
#[target_feature(enable = "avx2")]
fn store<V: F32Slot>(out: &mut [V], v: __m256) {
    let out = &mut out[..8];
    // SAFETY: `out` is 8 writable f32 slots (both slot types have the layout of f32); unaligned stores
    // are allowed.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr().cast(), v) }
}

/// Where the kernels store f32: initialised values or not-yet-initialised output.
trait F32Slot {}
impl F32Slot for f32 {}
impl F32Slot for MaybeUninit<f32> {}

/// The planes of a block of `count ≤ 8` channels (`block` holds `count` planes of `plane` values);
/// missing channels are empty.
fn planes_of(block: &[f32], plane: usize) -> [&[f32]; BLOCK] {
    let mut planes: [&[f32]; BLOCK] = [&[]; BLOCK];
    for (p, values) in planes.iter_mut().zip(block.chunks_exact(plane)) {
        *p = values;
    }
    planes
}

/// Cells `c .. c + 8` of each plane (zeros for the missing channels), transposed: result `j` holds the
/// eight channels of cell `c + j`.
#[inline]
#[target_feature(enable = "avx2")]
fn cells_of(planes: &[&[f32]; BLOCK], c: usize) -> [__m256; 8] {
    let mut rows = [_mm256_setzero_ps(); 8];
    for (row, p) in rows.iter_mut().zip(planes) {
        if !p.is_empty() {
            *row = load(&p[c..]);
        }
    }
    transpose(&rows)
}

/// The eight channels of cell `c` of each plane (zeros for the missing channels).
#[inline]
#[target_feature(enable = "avx2")]
fn cell_of(planes: &[&[f32]; BLOCK], c: usize) -> __m256 {
    let mut value = [0.0f32; BLOCK];
    for (v, p) in value.iter_mut().zip(planes) {
        if !p.is_empty() {
            *v = p[c];
        }
    }
    load(&value)
}

/// Stores eight cells' channels `values` (one vector per cell) at cells `c .. c + 8` of the first
/// `count` planes at `out` (planes of `plane` values), transposed back to planar order.
///
/// # Safety
/// Cells `c .. c + 8` of planes `0 .. count` must be writable f32 at `out`.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn store_cells(out: *mut f32, plane: usize, count: usize, c: usize, values: &[__m256; 8]) {
    for (k, v) in transpose(values).into_iter().enumerate().take(count) {
        // SAFETY: the caller's promise (unaligned stores allowed).
        unsafe { _mm256_storeu_ps(out.add(k * plane + c), v) };
    }
}

/// Stores one cell's channels `value` at cell `c` of the first `count` planes of `out`.
#[inline]
#[target_feature(enable = "avx2")]
fn store_cell(out: &mut [MaybeUninit<f32>], plane: usize, count: usize, c: usize, value: __m256) {
    let mut lanes = [0.0f32; BLOCK];
    store(&mut lanes, value);
    for (k, v) in lanes.into_iter().enumerate().take(count) {
        out[k * plane + c].write(v);
    }
}

/// Interleaves the planes of a block into `lanes` (`[Y·X, 8]`); missing channels become zeros.
#[target_feature(enable = "avx2")]
fn interleave(planes: &[&[f32]; BLOCK], plane: usize, lanes: &mut [f32]) {
    let head = plane / 8 * 8;
    for c in (0..head).step_by(8) {
        for (j, v) in cells_of(planes, c).into_iter().enumerate() {
            store(&mut lanes[(c + j) * BLOCK..], v);
        }
    }
    for c in head..plane {
        store(&mut lanes[c * BLOCK..], cell_of(planes, c));
    }
}

/// Eight channels of one interior cell from the interleaved buffer at `lanes` (a plan's `[Y·X, 8]`
/// buffer): the four products summed in the order of the portable kernel.
///
/// # Safety
/// `lanes` must point to `8 · Y · X` readable f32 of the plan whose interior tap `tap` is, with
/// `row_stride = 8 · X`: the plan's invariant then keeps the four taps inside.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn bilinear(lanes: *const f32, tap: &Tap<f32>, row_stride: usize) -> __m256 {
    // SAFETY: taps `base`, `base + 1`, `base + X`, `base + X + 1` are inside the plane (the plan's
    // invariant), so all 32 values read lie inside the buffer (the caller's promise).
    let (top, bottom) = unsafe {
        let top = lanes.add(tap.base as usize * BLOCK);
        let bottom = top.add(row_stride);
        (
            [_mm256_loadu_ps(top), _mm256_loadu_ps(top.add(BLOCK))],
            [_mm256_loadu_ps(bottom), _mm256_loadu_ps(bottom.add(BLOCK))],
        )
    };
    let sum = _mm256_add_ps(
        _mm256_mul_ps(top[0], _mm256_set1_ps(tap.w[0])),
        _mm256_mul_ps(top[1], _mm256_set1_ps(tap.w[1])),
    );
    let sum = _mm256_add_ps(sum, _mm256_mul_ps(bottom[0], _mm256_set1_ps(tap.w[2])));
    _mm256_add_ps(sum, _mm256_mul_ps(bottom[1], _mm256_set1_ps(tap.w[3])))
}

/// Eight channels of one edge cell, summed as the portable kernel's `edge_value` does.
#[inline]
#[target_feature(enable = "avx2")]
fn edge_value(lanes: &[f32], edge: &EdgeTap<f32>) -> __m256 {
    let Some((&(i, w), rest)) = edge.taps().split_first() else { return _mm256_setzero_ps() };
    let mut value = _mm256_mul_ps(load(&lanes[i as usize * BLOCK..]), _mm256_set1_ps(w));
    for &(i, w) in rest {
        value = _mm256_add_ps(value, _mm256_mul_ps(load(&lanes[i as usize * BLOCK..]), _mm256_set1_ps(w)));
    }
    value
}

/// Adds `g · w` onto the eight lanes at `acc[at..]`.
#[inline]
#[target_feature(enable = "avx2")]
fn scatter(acc: &mut [f32], at: usize, g: __m256, w: f32) {
    let lane = &mut acc[at..at + BLOCK];
    store(lane, _mm256_add_ps(load(lane), _mm256_mul_ps(g, _mm256_set1_ps(w))));
}

/// Scatters one interior cell's gradient `g` onto its four taps in the interleaved accumulator at `acc`
/// (a plan's `[Y·X, 8]` buffer), each tap's lanes read, added to and written back in turn.
///
/// # Safety
/// As for [`bilinear`], with `acc` writable.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn scatter_interior(acc: *mut f32, tap: &Tap<f32>, row_stride: usize, g: __m256) {
    let top = tap.base as usize * BLOCK;
    for (i, at) in [top, top + BLOCK, top + row_stride, top + row_stride + BLOCK].into_iter().enumerate() {
        // SAFETY: the four taps are inside the plane (the plan's invariant), so the 8 lanes at each lie
        // inside the buffer (the caller's promise).
        unsafe {
            let lane = acc.add(at);
            _mm256_storeu_ps(
                lane,
                _mm256_add_ps(_mm256_loadu_ps(lane), _mm256_mul_ps(g, _mm256_set1_ps(tap.w[i]))),
            );
        }
    }
}

/// Scatters one edge cell's gradient `g` onto its in-grid taps.
#[inline]
#[target_feature(enable = "avx2")]
fn scatter_edge(acc: &mut [f32], edge: &EdgeTap<f32>, g: __m256) {
    for &(i, w) in edge.taps() {
        scatter(acc, i as usize * BLOCK, g, w);
    }
}

/// Defines the warp's block kernel once for each set of target features given: the same source
/// compiled with AVX2 alone and with AVX-512F and VL as well. The second computes with the same 8-lane
/// instructions (the same bits); it gets 32 vector registers instead of 16, which hold the gather's
/// eight cells and their transpose without spilling, and broadcast operands for the weights.
macro_rules! warp_kernels {
    ($($features:literal => $warp:ident;)*) => {$(
        /// Warps one block of `count ≤ 8` channels (`in_block`, planar) into `out_block` (planar,
        /// every value written), through the interleaved buffer `lanes`.
        #[target_feature(enable = $features)]
        fn $warp(
            plan: &WarpPlan<f32>,
            in_block: &[f32],
            out_block: &mut [MaybeUninit<f32>],
            lanes: &mut [f32],
        ) {
            let (plane, cols) = (plan.plane(), plan.shape().1);
            let (count, row_stride) = (in_block.len() / plane, cols * BLOCK);
            assert!(lanes.len() == BLOCK * plane && out_block.len() == count * plane);
            interleave(&planes_of(in_block, plane), plane, lanes);
            let zero = MaybeUninit::new(0.0);
            for (r, row_taps) in plan.row_taps().enumerate() {
                let (row, span, taps) = (r * cols, &row_taps.span, row_taps.interior);
                assert!(span.run_end as usize <= cols);
                // Eight cells at a time: their 8 × 8 values transposed into eight contiguous runs of a
                // plane.
                let groups = taps.chunks_exact(8);
                let tail = groups.remainder();
                let mut cell = row + span.run as usize;
                for group in groups {
                    let mut values = [_mm256_setzero_ps(); 8];
                    for (v, tap) in values.iter_mut().zip(group) {
                        // SAFETY: `lanes` is the block's `[Y·X, 8]` buffer (asserted above) and `tap`
                        // the plan's.
                        *v = unsafe { bilinear(lanes.as_ptr(), tap, row_stride) };
                    }
                    // SAFETY: cells `cell .. cell + 8` lie in this row's interior run, which ends at or
                    // before the row's end (asserted above), hence inside every one of the `count`
                    // planes of `out_block`.
                    unsafe { store_cells(out_block.as_mut_ptr().cast(), plane, count, cell, &values) };
                    cell += 8;
                }
                for tap in tail {
                    // SAFETY: as for the groups.
                    let value = unsafe { bilinear(lanes.as_ptr(), tap, row_stride) };
                    store_cell(out_block, plane, count, cell, value);
                    cell += 1;
                }
                let (left, right) = (row_taps.left, row_taps.right);
                for (cell, edge) in
                    (row + span.first as usize..).zip(left).chain((row + span.run_end as usize..).zip(right))
                {
                    store_cell(out_block, plane, count, cell, edge_value(lanes, edge));
                }
                for k in 0..count {
                    let [zeros_left, _, _, _, zeros_right] =
                        split_row(&mut out_block[k * plane + row..][..cols], span);
                    zeros_left.fill(zero);
                    zeros_right.fill(zero);
                }
            }
        }

    )*};
}

warp_kernels! {
    "avx2" => warp_block;
    "avx2,avx512f,avx512vl" => warp_block_avx512vl;
}

/// The adjoint of [`warp_block`]: scatters one block of `count ≤ 8` gradient channels (`g`, planar,
/// receiver frame) into the interleaved accumulator `acc`, visiting receiver cells in row-major order as
/// the portable kernel does, then writes every value of `out_block` (planar, sender frame).
#[target_feature(enable = "avx2")]
fn warp_adjoint_block(plan: &WarpPlan<f32>, g: &[f32], out_block: &mut [MaybeUninit<f32>], acc: &mut [f32]) {
    let (plane, cols) = (plan.plane(), plan.shape().1);
    let (count, row_stride) = (g.len() / plane, cols * BLOCK);
    let planes = planes_of(g, plane);
    assert!(acc.len() == BLOCK * plane && out_block.len() == count * plane);
    acc.fill(0.0);
    for (r, row_taps) in plan.row_taps().enumerate() {
        let (row, span) = (r * cols, &row_taps.span);
        for (cell, edge) in (row + span.first as usize..).zip(row_taps.left) {
            scatter_edge(acc, edge, cell_of(&planes, cell));
        }
        let groups = row_taps.interior.chunks_exact(8);
        let tail = groups.remainder();
        let mut cell = row + span.run as usize;
        for group in groups {
            for (tap, g) in group.iter().zip(cells_of(&planes, cell)) {
                // SAFETY: `acc` is the block's `[Y·X, 8]` buffer (asserted above) and `tap` the plan's.
                unsafe { scatter_interior(acc.as_mut_ptr(), tap, row_stride, g) };
            }
            cell += 8;
        }
        for tap in tail {
            // SAFETY: as for the groups.
            unsafe { scatter_interior(acc.as_mut_ptr(), tap, row_stride, cell_of(&planes, cell)) };
            cell += 1;
        }
        for (cell, edge) in (row + span.run_end as usize..).zip(row_taps.right) {
            scatter_edge(acc, edge, cell_of(&planes, cell));
        }
    }
    // De-interleave, eight cells at a time.
    let head = plane / 8 * 8;
    for c in (0..head).step_by(8) {
        let mut values = [_mm256_setzero_ps(); 8];
        for (j, v) in values.iter_mut().enumerate() {
            *v = load(&acc[(c + j) * BLOCK..]);
        }
        // SAFETY: `c + 8 ≤ plane`, and `out_block` holds `count` planes (asserted above).
        unsafe { store_cells(out_block.as_mut_ptr().cast(), plane, count, c, &values) };
    }
    for c in head..plane {
        store_cell(out_block, plane, count, c, load(&acc[c * BLOCK..]));
    }
}

#[target_feature(enable = "avx2")]
fn f32_encode(src: &[f32], dst: &mut [MaybeUninit<u8>]) -> bool {
    quant::f32_encode_portable(src, dst)
}

/// Sixteen lanes in two registers (as the portable code's 16 lanes); min/max instructions, which differ
/// from `f32::min`/`max` only for NaN (caught by the finiteness lanes) and in the sign of a zero result
/// (which the int8 parameters do not depend on).
#[target_feature(enable = "avx2")]
fn range_with_zero(values: &[f32]) -> Option<(f32, f32)> {
    let zero = _mm256_setzero_ps();
    let (mut lo, mut hi, mut nan_if_non_finite) = ([zero; 2], [zero; 2], [zero; 2]);
    let chunks = values.chunks_exact(16);
    let rest = chunks.remainder();
    for chunk in chunks {
        for i in 0..2 {
            let x = load(&chunk[8 * i..]);
            lo[i] = _mm256_min_ps(lo[i], x);
            hi[i] = _mm256_max_ps(hi[i], x);
            // x · 0 is ±0 for finite x and NaN for ±∞ and NaN.
            nan_if_non_finite[i] = _mm256_add_ps(nan_if_non_finite[i], _mm256_mul_ps(x, zero));
        }
    }
    let non_finite = _mm256_add_ps(nan_if_non_finite[0], nan_if_non_finite[1]);
    if _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_UNORD_Q>(non_finite, non_finite)) != 0 {
        return None;
    }
    let (mut lo_lanes, mut hi_lanes) = ([0.0f32; 8], [0.0f32; 8]);
    store(&mut lo_lanes, _mm256_min_ps(lo[0], lo[1]));
    store(&mut hi_lanes, _mm256_max_ps(hi[0], hi[1]));
    let (rest_lo, rest_hi) = quant::range_with_zero_portable(rest)?;
    Some((lo_lanes.into_iter().fold(rest_lo, f32::min), hi_lanes.into_iter().fold(rest_hi, f32::max)))
}

#[target_feature(enable = "avx2")]
fn quantise(x: &[f32], q: &mut [MaybeUninit<u8>], scale: f32, zero_point: i8) {
    quant::quantise_portable(x, q, scale, zero_point)
}

#[target_feature(enable = "avx2")]
fn f32_decode(src: &[u8], dst: &mut [MaybeUninit<f32>]) {
    quant::f32_decode_portable(src, dst)
}

#[target_feature(enable = "avx2")]
fn dequantise(q: &[u8], out: &mut [MaybeUninit<f32>], scale: f32, zero_point: i8) {
    quant::dequantise_portable(q, out, scale, zero_point)
}

/// Eight values at a time with F16C; the tail (fewer than 8) in software.
#[target_feature(enable = "avx2,f16c")]
fn f16_encode(src: &[f32], dst: &mut [MaybeUninit<u8>]) -> bool {
    let (limit, magnitude) = (_mm256_set1_ps(65520.0), _mm256_castsi256_ps(_mm256_set1_epi32(i32::MAX)));
    // Lanes where some value is not below the f16 limit; NaN compares unordered and is caught too.
    let mut too_large = _mm256_setzero_ps();
    let (src_head, src_tail) = src.split_at(src.len() / 8 * 8);
    let (dst_head, dst_tail) = dst.split_at_mut(src_head.len() * 2);
    for (s, d) in src_head.chunks_exact(8).zip(dst_head.chunks_exact_mut(16)) {
        // SAFETY: `s` holds 8 f32 (unaligned loads allowed).
        let x = unsafe { _mm256_loadu_ps(s.as_ptr()) };
        too_large = _mm256_or_ps(too_large, _mm256_cmp_ps::<_CMP_NLT_UQ>(_mm256_and_ps(x, magnitude), limit));
        let h = _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(x);
        // SAFETY: `d` is 16 writable bytes (unaligned stores allowed); the halves are little-endian.
        unsafe { _mm_storeu_si128(d.as_mut_ptr().cast(), h) };
    }
    let tail_fits = quant::f16_encode_portable(src_tail, dst_tail);
    _mm256_movemask_ps(too_large) == 0 && tail_fits
}

/// Eight values at a time with F16C; the tail (fewer than 8) in software.
#[target_feature(enable = "avx2,f16c")]
fn f16_decode(src: &[u8], dst: &mut [MaybeUninit<f32>]) {
    let (dst_head, dst_tail) = dst.split_at_mut(dst.len() / 8 * 8);
    let (src_head, src_tail) = src.split_at(dst_head.len() * 2);
    for (s, d) in src_head.chunks_exact(16).zip(dst_head.chunks_exact_mut(8)) {
        // SAFETY: `s` holds 16 bytes: 8 little-endian halves.
        let h = unsafe { _mm_loadu_si128(s.as_ptr().cast()) };
        // SAFETY: `d` is 8 writable f32 (`MaybeUninit<f32>` has the layout of f32).
        unsafe { _mm256_storeu_ps(d.as_mut_ptr().cast(), _mm256_cvtph_ps(h)) };
    }
    quant::f16_decode_portable(src_tail, dst_tail);
}
