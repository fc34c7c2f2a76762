//! SE(2) warp: against a direct per-cell reference, exact identity and shifts, and the adjoint identity.

mod common;

use common::Rng;
use rsdfm_codec::warp::{warp, warp_adjoint, WarpPlan};
use rsdfm_codec::{CodecError, Grid, Pose};

fn grid() -> Grid {
    Grid::new(-10.0, 14.0, -8.0, 10.0, 1.0).unwrap()
    // 18 × 24 cells
}

fn random_map(channels: usize, grid: &Grid, seed: u64) -> Vec<f64> {
    let (rows, cols) = grid.shape().unwrap();
    let mut rng = Rng::new(seed);
    (0..channels * rows * cols).map(|_| rng.range(-1.0, 1.0)).collect()
}

/// The warp written out cell by cell from docs/design.md §5, with explicit bounds checks.
fn reference_warp(features: &[f64], channels: usize, src: Pose, dst: Pose, grid: &Grid) -> Vec<f64> {
    let (rows, cols) = grid.shape().unwrap();
    let (cs, ss, cd, sd) = (src.yaw.cos(), src.yaw.sin(), dst.yaw.cos(), dst.yaw.sin());
    let mut out = vec![0.0; features.len()];
    for ch in 0..channels {
        for r in 0..rows {
            for c in 0..cols {
                // Receiver cell centre → world → sender frame.
                let px = grid.x_min() + (c as f64 + 0.5) * grid.resolution();
                let py = grid.y_min() + (r as f64 + 0.5) * grid.resolution();
                let (wx, wy) = (dst.x + cd * px - sd * py, dst.y + sd * px + cd * py);
                let (dx, dy) = (wx - src.x, wy - src.y);
                let (qx, qy) = (cs * dx + ss * dy, -ss * dx + cs * dy);
                let u = (qx - grid.x_min()) / grid.resolution() - 0.5;
                let v = (qy - grid.y_min()) / grid.resolution() - 0.5;
                let (x0, y0) = (u.floor(), v.floor());
                let (fx, fy) = (u - x0, v - y0);
                let mut sum = 0.0;
                for (dyi, wy) in [(0.0, 1.0 - fy), (1.0, fy)] {
                    for (dxi, wx) in [(0.0, 1.0 - fx), (1.0, fx)] {
                        let (xi, yi) = (x0 + dxi, y0 + dyi);
                        if xi >= 0.0 && yi >= 0.0 && xi < cols as f64 && yi < rows as f64 {
                            sum += wx * wy * features[(ch * rows + yi as usize) * cols + xi as usize];
                        }
                    }
                }
                out[(ch * rows + r) * cols + c] = sum;
            }
        }
    }
    out
}

fn random_pose(rng: &mut Rng) -> Pose {
    Pose { x: rng.range(-6.0, 6.0), y: rng.range(-6.0, 6.0), yaw: rng.range(-3.2, 3.2) }
}

#[test]
fn matches_the_reference_for_random_poses() {
    let g = grid();
    let mut rng = Rng::new(3);
    let features = random_map(3, &g, 5);
    for _ in 0..20 {
        let (src, dst) = (random_pose(&mut rng), random_pose(&mut rng));
        let expected = reference_warp(&features, 3, src, dst, &g);
        let got = warp(&features, 3, src, dst, &g).unwrap();
        let err = expected.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(err < 1e-9, "{err}");
        assert!(got.iter().any(|v| *v != 0.0));
        let features32: Vec<f32> = features.iter().map(|&v| v as f32).collect();
        let got32 = warp(&features32, 3, src, dst, &g).unwrap();
        let err32 = expected.iter().zip(&got32).map(|(a, b)| (a - f64::from(*b)).abs()).fold(0.0, f64::max);
        assert!(err32 < 1e-5, "{err32}");
    }
}

#[test]
fn identity_is_exact() {
    let g = Grid::new(-7.5, 7.5, -3.0, 3.0, 0.3).unwrap();
    let features = random_map(2, &g, 1);
    let pose = Pose { x: 3.7, y: -120.2, yaw: 2.1 };
    assert_eq!(warp(&features, 2, pose, pose, &g).unwrap(), features);
}

#[test]
fn one_cell_translations_shift_exactly() {
    let g = grid();
    let (rows, cols) = g.shape().unwrap();
    let features = random_map(2, &g, 2);
    let origin = Pose { x: 0.0, y: 0.0, yaw: 0.0 };
    // The sender sits one cell ahead along x: its cell c lands on the receiver's cell c + 1.
    let ahead = Pose { x: g.resolution(), ..origin };
    let out = warp(&features, 2, ahead, origin, &g).unwrap();
    for ch in 0..2 {
        for r in 0..rows {
            for c in 0..cols {
                let expected = if c == 0 { 0.0 } else { features[(ch * rows + r) * cols + c - 1] };
                assert_eq!(out[(ch * rows + r) * cols + c], expected);
            }
        }
    }
    // One cell along y, with both frames rotated by the same yaw: still a pure shift in the receiver.
    let yaw = std::f64::consts::FRAC_PI_2;
    let dst = Pose { x: 5.0, y: -2.0, yaw };
    // Sender's +y (in the receiver frame) is world −x for a receiver yawed by 90°.
    let src = Pose { x: dst.x - g.resolution(), y: dst.y, yaw };
    let out = warp(&features, 2, src, dst, &g).unwrap();
    for r in 0..rows {
        for c in 0..cols {
            let expected = if r == 0 { 0.0 } else { features[(r - 1) * cols + c] };
            assert_eq!(out[r * cols + c], expected, "row {r} col {c}");
        }
    }
}

#[test]
fn far_away_senders_give_zeros() {
    let g = grid();
    let features = random_map(1, &g, 4);
    let out = warp(&features, 1, Pose { x: 100.0, y: 0.0, yaw: 0.3 }, Pose { x: 0.0, y: 0.0, yaw: 0.0 }, &g)
        .unwrap();
    assert!(out.iter().all(|v| *v == 0.0));
}

#[test]
fn adjoint_satisfies_the_dot_product_identity() {
    let g = grid();
    let mut rng = Rng::new(9);
    for seed in 0..10 {
        let (src, dst) = (random_pose(&mut rng), random_pose(&mut rng));
        let x = random_map(4, &g, 100 + seed);
        let y = random_map(4, &g, 200 + seed);
        let plan = WarpPlan::<f64>::new(src, dst, &g).unwrap();
        let wx = plan.apply(&x, 4).unwrap();
        let wty = plan.apply_adjoint(&y, 4).unwrap();
        let lhs: f64 = wx.iter().zip(&y).map(|(a, b)| a * b).sum();
        let rhs: f64 = x.iter().zip(&wty).map(|(a, b)| a * b).sum();
        assert!((lhs - rhs).abs() <= 1e-12 * lhs.abs().max(1.0), "{lhs} vs {rhs}");
        assert_eq!(warp_adjoint(&y, 4, src, dst, &g).unwrap(), wty);
    }
}

#[test]
fn adjoint_is_the_transpose_entry_by_entry() {
    // Columns of the warp matrix (warps of unit maps) against rows of the adjoint (adjoints of unit maps).
    let g = Grid::new(0.0, 5.0, 0.0, 4.0, 1.0).unwrap();
    let plan =
        WarpPlan::<f64>::new(Pose { x: 0.4, y: -0.3, yaw: 0.5 }, Pose { x: 0.0, y: 0.2, yaw: 0.1 }, &g)
            .unwrap();
    let n = 20;
    let unit = |i: usize| (0..n).map(|j| if i == j { 1.0 } else { 0.0 }).collect::<Vec<f64>>();
    let forward: Vec<Vec<f64>> = (0..n).map(|i| plan.apply(&unit(i), 1).unwrap()).collect();
    let adjoint: Vec<Vec<f64>> = (0..n).map(|i| plan.apply_adjoint(&unit(i), 1).unwrap()).collect();
    for i in 0..n {
        for j in 0..n {
            assert!((forward[j][i] - adjoint[i][j]).abs() < 1e-15, "({i}, {j})");
        }
    }
}

#[test]
fn bad_arguments_are_rejected() {
    let g = grid();
    let features = random_map(2, &g, 1);
    let origin = Pose { x: 0.0, y: 0.0, yaw: 0.0 };
    assert!(matches!(warp(&features[1..], 2, origin, origin, &g), Err(CodecError::InvalidArgument(_))));
    let nan = Pose { x: f64::NAN, ..origin };
    assert!(matches!(warp(&features, 2, nan, origin, &g), Err(CodecError::InvalidArgument(_))));
    let [x_min, x_max, y_min, y_max, _] = g.to_array();
    let huge = Grid::new(x_min, x_max, y_min, y_max, 1e-6).unwrap();
    assert!(matches!(warp(&features, 2, origin, origin, &huge), Err(CodecError::InvalidArgument(_))));
}

#[test]
fn f32_blocks_of_every_width_match_the_reference() {
    // 19 channels: two full blocks of the 8-channel kernels and a short one (and four 4-channel ones
    // and a short one for the portable kernels), on a grid whose width is no multiple of 8.
    let g = Grid::new(-9.5, 13.0, -7.0, 10.5, 0.5).unwrap();
    let (channels, mut rng) = (19, Rng::new(21));
    let features = random_map(channels, &g, 8);
    let features32: Vec<f32> = features.iter().map(|&v| v as f32).collect();
    for _ in 0..5 {
        let (src, dst) = (random_pose(&mut rng), random_pose(&mut rng));
        let expected = reference_warp(&features, channels, src, dst, &g);
        let plan = WarpPlan::<f32>::new(src, dst, &g).unwrap();
        let got = plan.apply(&features32, channels).unwrap();
        let err = expected.iter().zip(&got).map(|(a, b)| (a - f64::from(*b)).abs()).fold(0.0, f64::max);
        assert!(err < 1e-5, "{err}");
        // One plan serves every map sent between the pair; `apply_into` overwrites a reused buffer.
        let mut reused = vec![f32::NAN; got.len()];
        plan.apply_into(&features32, channels, &mut reused).unwrap();
        assert_eq!(reused, got);
        let other: Vec<f32> = features32.iter().map(|v| 2.0 * v + 1.0).collect();
        plan.apply_into(&other, channels, &mut reused).unwrap();
        assert_eq!(reused, warp(&other, channels, src, dst, &g).unwrap());
    }
}

#[test]
fn f32_adjoint_satisfies_the_dot_product_identity() {
    let g = Grid::new(-9.5, 13.0, -7.0, 10.5, 0.5).unwrap();
    let (channels, mut rng) = (11, Rng::new(5));
    for seed in 0..4 {
        let (src, dst) = (random_pose(&mut rng), random_pose(&mut rng));
        let x: Vec<f32> = random_map(channels, &g, 300 + seed).iter().map(|&v| v as f32).collect();
        let y: Vec<f32> = random_map(channels, &g, 400 + seed).iter().map(|&v| v as f32).collect();
        let plan = WarpPlan::<f32>::new(src, dst, &g).unwrap();
        let (wx, wty) = (plan.apply(&x, channels).unwrap(), plan.apply_adjoint(&y, channels).unwrap());
        let lhs: f64 = wx.iter().zip(&y).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum();
        let rhs: f64 = x.iter().zip(&wty).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum();
        // f32 rounding of ~10⁴ products of order one.
        assert!((lhs - rhs).abs() <= 1e-4 * lhs.abs().max(1.0), "{lhs} vs {rhs}");
        let mut reused = vec![f32::NAN; x.len()];
        plan.apply_adjoint_into(&y, channels, &mut reused).unwrap();
        assert_eq!(reused, wty);
    }
}
