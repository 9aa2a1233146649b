"""Python-side benchmark: the sampler's per-step bookkeeping through the Rust bindings vs the
numpy reference, side by side in one run, and ActionBuffer put+take across two Python threads.

    .venv/bin/python benches/bench_bookkeeping.py      (or: make bench)

Prints medians over repeats (after warm-up) and ratios. The expert forward it compares against
is a stand-in of 1 ms until the model of the policy issue exists.
"""

from __future__ import annotations

import os
import statistics
import threading
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

import faster  # noqa: E402
from faster import reference as ref  # noqa: E402

STEPS, DELAY, FORWARD_S = 10, 2, 1e-3


def median_time(fn, reps: int, repeats: int = 21, warmup: int = 3) -> float:
    for _ in range(warmup):
        for _ in range(reps):
            fn()
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        samples.append((time.perf_counter() - t) / reps)
    return statistics.median(samples)


def numpy_sample(u, x, v, prefix):
    """Alg. 2 bookkeeping in numpy: tau^j, tau^{j+1}, Euler with held prefix, dispatch."""
    dispatched = np.zeros(len(u), bool)
    dispatched[:DELAY] = True
    for j in range(1, STEPS + 1):
        tau = ref.local_timesteps(u, (STEPS - j + 1) / STEPS, DELAY)
        tau_next = ref.local_timesteps(u, (STEPS - j) / STEPS, DELAY)
        x = ref.euler_step(x, v, tau_next - tau, prefix)
        new = np.flatnonzero((tau_next == 0) & ~dispatched)
        dispatched[new] = True
    return x


def rust_sample(sched, x, v, prefix):
    run = faster.SamplingRun(sched, delay=DELAY)
    while not run.done:
        run.tau()
        run.step(x, v, prefix)
    return x


def bookkeeping_rows():
    rows = []
    for h, d in ((50, 32), (16, 7)):
        rng = np.random.default_rng(0)
        sched = faster.HorizonAwareSchedule(h, STEPS)
        u = ref.hit_times(h, STEPS, delay=DELAY)
        x = rng.standard_normal((h, d)).astype(np.float32)
        v = (0.01 * rng.standard_normal((h, d))).astype(np.float32)
        prefix = x[:DELAY].copy()
        # (the loop's values bound as defaults, though median_time calls each within this iteration)
        t_np = median_time(lambda u=u, x=x, v=v, prefix=prefix: numpy_sample(u, x, v, prefix), 50)
        t_rs = median_time(lambda sched=sched, x=x, v=v, prefix=prefix: rust_sample(sched, x.copy(), v, prefix), 200)
        rows.append((h, d, t_np / STEPS, t_rs / STEPS, t_np, t_rs))
    return rows


def buffer_rate(n: int = 100_000, dim: int = 7) -> float:
    buf = faster.ActionBuffer(dim, capacity=1024)
    a = np.ones(dim, np.float32)

    def producer():
        for step in range(n):
            while True:
                try:
                    buf.put(step, a)
                    break
                except faster.BufferFullError:
                    time.sleep(0)

    th = threading.Thread(target=producer)
    t0 = time.perf_counter()
    th.start()
    t = 0
    while t < n:
        if buf.take(t) is not None:
            t += 1
        else:
            time.sleep(0)  # nothing yet: yield the GIL, as a control loop's sleep would
    th.join()
    return n / (time.perf_counter() - t0)


def main() -> None:
    print(f"faster {faster.__version__}: sampler bookkeeping, Rust bindings vs numpy reference (medians)\n")
    print(
        f"| H | D | numpy / step (us) | Rust / step (us) | speed-up | 10-step sample, Rust (us) "
        f"| share of 10 x {FORWARD_S * 1e3:.0f} ms forwards |"
    )
    print("|---|---|---|---|---|---|---|")
    for h, d, np_step, rs_step, _np_all, rs_all in bookkeeping_rows():
        share = rs_all / (STEPS * FORWARD_S)
        print(
            f"| {h} | {d} | {np_step * 1e6:.1f} | {rs_step * 1e6:.1f} | {np_step / rs_step:.1f}x "
            f"| {rs_all * 1e6:.1f} | {share:.2%} |"
        )
    buffer_rate(20_000)
    rates = [buffer_rate() for _ in range(5)]
    print(
        f"\nActionBuffer put+take across two Python threads (D=7): {statistics.median(rates) / 1e3:.0f} k actions/s "
        f"(target > 200 k/s)"
    )


if __name__ == "__main__":
    main()
