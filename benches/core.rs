//! `cargo bench`: each core operation at (H, D) = (50, 32) and (16, 7), then a ratio report:
//! the bookkeeping of a whole 10-step HAS sample against ten action-expert forwards (1 ms each
//! until the model exists), and put+take throughput across two threads.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, Throughput};
use faster_core::{action_buffer, euler_step, euler_step_batch, BatchPrefix, SamplingPlan, SamplingRun, Schedule};

const SHAPES: [(usize, usize); 2] = [(50, 32), (16, 7)];
const STEPS: usize = 10;
const DELAY: usize = 2;
const EXEC: usize = 5;
const BATCH: usize = 8;

fn has(h: usize) -> Schedule {
    Schedule::horizon_aware(h, STEPS, 0.6, None).unwrap()
}

/// Everything the sampler's Rust side does for one sample: plan (schedule, table, finalize
/// steps), ten Euler updates with the prefix held, and the dispatch decision after each.
fn whole_sample(s: &Schedule, x: &mut [f32], v: &[f32], prefix: &[f32], dim: usize) -> usize {
    let mut run = SamplingRun::new(SamplingPlan::new(s, DELAY, None).unwrap());
    let mut dispatched = 0;
    while !run.is_done() {
        dispatched += run.step(x, v, dim, Some(prefix)).unwrap().len();
    }
    dispatched
}

fn bench_ops(c: &mut Criterion) {
    for (h, d) in SHAPES {
        let s = has(h);
        let mut g = c.benchmark_group(format!("H{h}_D{d}"));
        g.bench_function("hit_times", |b| b.iter(|| black_box(s.hit_times(black_box(DELAY)).unwrap())));
        g.bench_function("local_timesteps", |b| {
            let mut out = vec![0.0; h];
            b.iter(|| s.local_timesteps_into(black_box(0.55), DELAY, &mut out).unwrap())
        });
        g.bench_function("timestep_table", |b| b.iter(|| black_box(s.timestep_table(DELAY).unwrap())));
        g.bench_function("finalize_steps", |b| b.iter(|| black_box(s.finalize_steps(DELAY).unwrap())));
        g.bench_function("steps_to_finalize", |b| b.iter(|| black_box(s.steps_to_finalize(DELAY, EXEC).unwrap())));
        g.bench_function("sampling_plan", |b| b.iter(|| black_box(SamplingPlan::new(&s, DELAY, Some(EXEC)).unwrap())));
        g.bench_function("training_timesteps_B32", |b| {
            let rho: Vec<f64> = (0..32).map(|k| k as f64 / 31.0).collect();
            let delay: Vec<usize> = (0..32).map(|k| k % 5).collect();
            let flags: Vec<bool> = (0..32).map(|k| k % 2 == 0).collect();
            let (mut tau, mut mask) = (vec![0.0; 32 * h], vec![false; 32 * h]);
            b.iter(|| s.training_timesteps_into(&rho, &delay, &flags, &mut tau, &mut mask).unwrap())
        });
        let mut x = vec![0.5f32; h * d];
        let v = vec![0.01f32; h * d];
        let prefix = vec![0.5f32; DELAY * d];
        let plan = SamplingPlan::new(&s, DELAY, None).unwrap();
        let dtau = plan.dtau(3).unwrap();
        g.bench_function("euler_step", |b| {
            b.iter(|| euler_step(&mut x, black_box(&v), dtau, d, Some(&prefix)).unwrap())
        });
        // The batched update the Python binding runs for x [B, H, D] (one prefix per chunk).
        let mut xb = vec![0.5f32; BATCH * h * d];
        let vb = vec![0.01f32; BATCH * h * d];
        let prefixes = vec![0.5f32; BATCH * DELAY * d];
        g.bench_function(format!("euler_step_batch_B{BATCH}"), |b| {
            b.iter(|| {
                let p = BatchPrefix::PerRow { values: &prefixes, rows: DELAY };
                euler_step_batch(&mut xb, black_box(&vb), dtau, BATCH, d, Some(p)).unwrap()
            })
        });
        g.bench_function("dispatch_advance", |b| {
            b.iter_batched(
                || SamplingRun::new(plan.clone()),
                |mut run| black_box(run.advance().unwrap().len()),
                criterion::BatchSize::SmallInput,
            )
        });
        g.bench_function("whole_10_step_sample", |b| b.iter(|| whole_sample(&s, &mut x, &v, &prefix, d)));
        g.finish();
    }
    let mut g = c.benchmark_group("buffer");
    for d in [7usize, 32] {
        let n: u64 = 200_000;
        g.throughput(Throughput::Elements(n));
        g.bench_with_input(BenchmarkId::new("put_take_two_threads", d), &d, |b, &d| {
            b.iter_custom(|iters| (0..iters).map(|_| two_thread_transfer(n, d)).sum())
        });
    }
    g.finish();
}

/// Time for a producer thread to stream `n` actions through the buffer to a consumer that takes
/// them in step order.
fn two_thread_transfer(n: u64, dim: usize) -> Duration {
    two_thread_transfer_batched(n, dim, 1)
}

/// As [`two_thread_transfer`], the producer putting `batch` consecutive actions per commit
/// (`put_many`, as a streamed partial frame carrying several actions would).
fn two_thread_transfer_batched(n: u64, dim: usize, batch: u64) -> Duration {
    let (mut tx, mut rx) = action_buffer(dim, 1024).unwrap();
    let start = Instant::now();
    let producer = std::thread::spawn(move || {
        let a = vec![1.0f32; dim * batch as usize];
        for first in (0..n).step_by(batch as usize) {
            let k = batch.min(n - first) as usize;
            while tx.put_many(first, &a[..k * dim]).is_err() {
                std::hint::spin_loop();
            }
        }
    });
    let mut out = vec![0.0f32; dim];
    let mut t = 0;
    while t < n {
        if rx.take(t, &mut out).unwrap() {
            t += 1;
        } else {
            // Back off before polling again, as a control loop would, so that polling an empty
            // ring does not keep stealing the producer's cache line.
            for _ in 0..64 {
                std::hint::spin_loop();
            }
        }
    }
    producer.join().unwrap();
    start.elapsed()
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    xs[xs.len() / 2]
}

fn report() {
    println!("\n== faster-core ratios (medians) ==");
    let forward_s = 1e-3;
    for (h, d) in SHAPES {
        let s = has(h);
        let mut x = vec![0.5f32; h * d];
        let v = vec![0.01f32; h * d];
        let prefix = vec![0.5f32; DELAY * d];
        for _ in 0..1000 {
            whole_sample(&s, &mut x, &v, &prefix, d);
        }
        let per = median(
            (0..51)
                .map(|_| {
                    let t = Instant::now();
                    for _ in 0..200 {
                        black_box(whole_sample(&s, &mut x, &v, &prefix, d));
                    }
                    t.elapsed().as_secs_f64() / 200.0
                })
                .collect(),
        );
        println!(
            "H={h:>2} D={d:>2}: bookkeeping of a 10-step HAS sample {:.2} us = {:.3}% of ten 1 ms expert forwards (target < 1%)",
            per * 1e6,
            100.0 * per / (STEPS as f64 * forward_s)
        );
    }
    for d in [7usize, 32] {
        let (mut tx, mut rx) = action_buffer(d, 1024).unwrap();
        let (a, mut out) = (vec![1.0f32; d], vec![0.0f32; d]);
        let t0 = Instant::now();
        for step in 0..1_000_000u64 {
            tx.put(step, &a).unwrap();
            black_box(rx.take(step, &mut out).unwrap());
        }
        println!("buffer D={d:>2}: put+take on one thread {:.1} M actions/s", 1.0 / t0.elapsed().as_secs_f64());
        two_thread_transfer(100_000, d);
        let rate = median((0..7).map(|_| 500_000.0 / two_thread_transfer(500_000, d).as_secs_f64()).collect());
        println!("buffer D={d:>2}: put+take across two threads {:.1} M actions/s (target > 10 M/s)", rate / 1e6);
        let rate =
            median((0..7).map(|_| 500_000.0 / two_thread_transfer_batched(500_000, d, 5).as_secs_f64()).collect());
        println!("buffer D={d:>2}: put_many(5)+take across two threads {:.1} M actions/s", rate / 1e6);
    }
}

fn main() {
    let mut c = Criterion::default()
        .configure_from_args()
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1))
        .sample_size(20);
    bench_ops(&mut c);
    c.final_summary();
    report();
}
