//! Paper-size hot paths: the 64 × 200 × 200 warp (plan + apply, and apply alone) and int8 encode/decode
//! of `high` 32 × 200 × 200 + `low` 32 × 50 × 50, next to a memcpy of the same input.
//!
//! `cargo bench -p rsdfm-codec` (the Python-side `rsdfm bench codec` compares against torch and numpy).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rsdfm_codec::warp::WarpPlan;
use rsdfm_codec::{decode, encode, Dtype, EncodeOptions, Grid, Header, Pose, TensorView};
use std::hint::black_box;

const GRID: Grid = Grid { x_min: -75.0, x_max: 75.0, y_min: -75.0, y_max: 75.0, resolution: 0.75 };

/// Deterministic values in [0, 1) without an RNG dependency.
fn values(n: usize, seed: usize) -> Vec<f32> {
    (0..n).map(|i| ((i.wrapping_mul(2_654_435_761).wrapping_add(seed)) % 10_007) as f32 / 10_007.0).collect()
}

fn bench_warp(c: &mut Criterion) {
    let features = values(64 * 200 * 200, 1);
    let (src, dst) = (Pose { x: 3.0, y: -2.0, yaw: 0.4 }, Pose { x: 0.0, y: 1.0, yaw: -0.2 });
    let mut group = c.benchmark_group("warp 64x200x200 f32");
    group.throughput(Throughput::Bytes((features.len() * 4) as u64));
    group.bench_function("plan + apply", |b| {
        b.iter(|| WarpPlan::<f32>::new(src, dst, &GRID).unwrap().apply(black_box(&features), 64).unwrap())
    });
    let plan = WarpPlan::<f32>::new(src, dst, &GRID).unwrap();
    group.bench_function("apply", |b| b.iter(|| plan.apply(black_box(&features), 64).unwrap()));
    group.bench_function("adjoint", |b| b.iter(|| plan.apply_adjoint(black_box(&features), 64).unwrap()));
    group.finish();
}

fn bench_int8(c: &mut Criterion) {
    let (high, low) = (values(32 * 200 * 200, 2), values(32 * 50 * 50, 3));
    let tensors = [
        TensorView { name: "high", shape: &[32, 200, 200], values: &high },
        TensorView { name: "low", shape: &[32, 50, 50], values: &low },
    ];
    let header = Header {
        sender: 1,
        seq: 0,
        stamp_ns: 0,
        pose: Pose { x: 0.0, y: 0.0, yaw: 0.0 },
        altitude: 60.0,
        grid: GRID,
        window: 4,
    };
    let options = EncodeOptions { dtype: Dtype::Int8, zstd_level: 0 };
    let message = encode(&header, &tensors, options).unwrap();
    let mut group = c.benchmark_group("int8 high+low");
    group.throughput(Throughput::Bytes(((high.len() + low.len()) * 4) as u64));
    group.bench_function("encode", |b| b.iter(|| encode(&header, black_box(&tensors), options).unwrap()));
    group.bench_function("decode", |b| b.iter(|| decode(black_box(&message)).unwrap()));
    group.bench_function("memcpy of the input", |b| {
        b.iter(|| (black_box(&high).clone(), black_box(&low).clone()))
    });
    group.finish();
}

criterion_group!(benches, bench_warp, bench_int8);
criterion_main!(benches);
