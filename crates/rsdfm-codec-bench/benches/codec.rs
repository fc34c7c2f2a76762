//! Paper-size hot paths next to a memcpy of the same input: the 64 × 200 × 200 warp (plan, apply into a
//! fresh and into a reused buffer, adjoint) and the message `high` 32 × 200 × 200 + `low` 32 × 50 × 50
//! encoded and decoded as int8, f16 and int8 + zstd 3.
//!
//! `cargo bench -p rsdfm-codec-bench` (the Python-side `rsdfm bench codec` reports the same operations as
//! ratios to a memcpy timed in the same rounds, next to torch and numpy).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rsdfm_codec::warp::WarpPlan;
use rsdfm_codec::{decode, encode, DecodeLimits, Dtype, Grid, Header, Pose, Tensor};
use std::hint::black_box;

/// The paper's 200 × 200 BEV grid.
fn grid() -> Grid {
    Grid::new(-75.0, 75.0, -75.0, 75.0, 0.75).unwrap()
}

/// Deterministic values in [0, 1) without an RNG dependency.
fn values(n: usize, seed: usize) -> Vec<f32> {
    (0..n).map(|i| ((i.wrapping_mul(2_654_435_761).wrapping_add(seed)) % 10_007) as f32 / 10_007.0).collect()
}

fn bench_warp(c: &mut Criterion) {
    let (features, grid) = (values(64 * 200 * 200, 1), grid());
    let (src, dst) = (Pose { x: 3.0, y: -2.0, yaw: 0.4 }, Pose { x: 0.0, y: 1.0, yaw: -0.2 });
    let mut group = c.benchmark_group("warp 64x200x200 f32");
    group.throughput(Throughput::Bytes((features.len() * 4) as u64));
    let mut out = vec![0.0f32; features.len()];
    group.bench_function("memcpy of the input", |b| b.iter(|| out.copy_from_slice(black_box(&features))));
    group.bench_function("plan", |b| b.iter(|| WarpPlan::<f32>::new(src, dst, &grid).unwrap()));
    group.bench_function("plan + apply", |b| {
        b.iter(|| WarpPlan::<f32>::new(src, dst, &grid).unwrap().apply(black_box(&features), 64).unwrap())
    });
    let plan = WarpPlan::<f32>::new(src, dst, &grid).unwrap();
    group.bench_function("apply", |b| b.iter(|| plan.apply(black_box(&features), 64).unwrap()));
    group.bench_function("apply into a reused buffer", |b| {
        b.iter(|| plan.apply_into(black_box(&features), 64, &mut out).unwrap())
    });
    group.bench_function("adjoint", |b| b.iter(|| plan.apply_adjoint(black_box(&features), 64).unwrap()));
    group.bench_function("adjoint into a reused buffer", |b| {
        b.iter(|| plan.apply_adjoint_into(black_box(&features), 64, &mut out).unwrap())
    });
    group.finish();
}

fn bench_message(c: &mut Criterion) {
    let (high, low) = (values(32 * 200 * 200, 2), values(32 * 50 * 50, 3));
    let tensors = |dtype| {
        [Tensor::real("high", &[32, 200, 200], &high, dtype), Tensor::real("low", &[32, 50, 50], &low, dtype)]
    };
    let header = Header {
        sender: 1,
        seq: 0,
        stamp_ns: 0,
        pose: Pose { x: 0.0, y: 0.0, yaw: 0.0 },
        altitude: 60.0,
        grid: grid(),
        window: 4,
    };
    let mut group = c.benchmark_group("message high+low");
    group.throughput(Throughput::Bytes(((high.len() + low.len()) * 4) as u64));
    let (mut high_copy, mut low_copy) = (vec![0.0f32; high.len()], vec![0.0f32; low.len()]);
    group.bench_function("memcpy of the input", |b| {
        b.iter(|| {
            high_copy.copy_from_slice(black_box(&high));
            low_copy.copy_from_slice(black_box(&low));
        })
    });
    for (name, dtype, zstd_level) in
        [("int8", Dtype::Int8, 0), ("f16", Dtype::F16, 0), ("int8+zstd3", Dtype::Int8, 3)]
    {
        let tensors = tensors(dtype);
        let message = encode(&header, &tensors, zstd_level).unwrap();
        group.bench_function(format!("encode {name}"), |b| {
            b.iter(|| encode(&header, black_box(&tensors), zstd_level).unwrap())
        });
        group.bench_function(format!("decode {name}"), |b| {
            b.iter(|| decode(black_box(&message), &DecodeLimits::DEFAULT).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, bench_warp, bench_message);
criterion_main!(benches);
