use rsdfm_codec::warp::WarpPlan;
use rsdfm_codec::*;
use std::time::Instant;
fn min_ms<F: FnMut()>(mut f: F) -> f64 {
    let mut best = f64::MAX;
    for _ in 0..40 {
        let s = Instant::now();
        f();
        best = best.min(s.elapsed().as_secs_f64() * 1e3);
    }
    best
}
fn main() {
    let grid = Grid { x_min: -75.0, x_max: 75.0, y_min: -75.0, y_max: 75.0, resolution: 0.75 };
    let x: Vec<f32> = (0..64 * 200 * 200).map(|i| ((i * 7919) % 1000) as f32 / 1000.0).collect();
    let (src, dst) = (Pose { x: 3.0, y: -2.0, yaw: 0.4 }, Pose { x: 0.0, y: 1.0, yaw: -0.2 });
    println!(
        "plan {:.3}",
        min_ms(|| {
            std::hint::black_box(WarpPlan::<f32>::new(src, dst, &grid).unwrap());
        })
    );
    let plan = WarpPlan::<f32>::new(src, dst, &grid).unwrap();
    println!(
        "apply {:.3}",
        min_ms(|| {
            std::hint::black_box(plan.apply(&x, 64).unwrap());
        })
    );
    println!(
        "adjoint {:.3}",
        min_ms(|| {
            std::hint::black_box(plan.apply_adjoint(&x, 64).unwrap());
        })
    );
    println!(
        "alloc+zero out {:.3}",
        min_ms(|| {
            let v = vec![0f32; 64 * 200 * 200];
            std::hint::black_box(&v);
        })
    );
    println!(
        "memcpy {:.3}",
        min_ms(|| {
            std::hint::black_box(x.clone());
        })
    );
}
#[inline(never)]
pub fn lane_test(top: &[f32; 16], bottom: &[f32; 16], w: [f32; 4]) -> [f32; 8] {
    let mut out = [0.0f32; 8];
    for k in 0..8 {
        out[k] = top[k] * w[0] + top[8 + k] * w[1] + bottom[k] * w[2] + bottom[8 + k] * w[3];
    }
    out
}
#[used]
static KEEP: fn(&[f32; 16], &[f32; 16], [f32; 4]) -> [f32; 8] = lane_test;
