//! The Horizon-Aware Schedule (HAS) and the constant schedule, with action-prefix conditioning.
//!
//! Conventions (paper Sec. 3.1, Appendix C.1): flow time `tau = 1` is pure noise and `tau = 0`
//! the clean action. Sampling runs `N` Euler steps; step `j = 1..=N` starts at the global
//! progress `rho^j = (N - j + 1) / N`, and `rho^{N+1} = 0`.
//!
//! * Hit times (eq. supp2): with prefix length (delay) `d`,
//!   `u_d = u0` and `u_i = (1 - ((i - d) / max(H - 1 - d, 1))^alpha) * u0` for `i in [d+1, H-1]`.
//!   Prefix indices `i < d` are clean before sampling starts; we report their hit time as 1.
//! * Local timesteps (eq. supp4): `tau_i = 0` for `i < d`, else `max(0, (rho - u_i) / (1 - u_i))`.
//! * The constant schedule is the same formula with `u_i = 0` for every `i >= d`, i.e.
//!   `tau_i = rho` beyond the prefix. One code path serves both.
//! * The deadline schedule ([`Schedule::deadline`]) gives each index the Euler steps its due tick
//!   allows. Index `i` of a chunk runs `i` control periods after the observation. If it is final
//!   after `k` steps, it is final `t_vlm + k t_ae` after the observation. The step count is
//!   `k_i = max(k_i^HAS, min(N, floor((min(i, s) dt - t_vlm - margin) / t_ae)))`. Here `s` is the
//!   execution horizon, since the next request goes out `s` ticks after this one and the call
//!   must be over by then. Its hit time is HAS's where `k_i` is HAS's count, else the grid point
//!   `(N - k_i) / N`. With no slack it is HAS; with unlimited slack (`k_i = N`, `u_i = 0`) it is
//!   the constant schedule.
//!
//! # The finalization rule and its tolerance
//!
//! Action `i >= d` is final after Euler step `j` when `tau_i^{j+1} = 0`, i.e. when
//! `rho^{j+1} = (N - j) / N <= u_i`. Evaluated in floating point this is a trap: with the
//! default `u0 = (N - 1) / N` the comparison at `j = 1` compares two roundings of the same
//! rational number. We decide it in integers instead:
//!
//! `finalize_step(i) = clamp(N - floor(N * u_i + N * HIT_TOLERANCE), 1, N)`
//!
//! so a hit time within [`HIT_TOLERANCE`] (in global-time units) *above or below* a grid point
//! `k / N` counts as lying on it. Every local timestep is computed with the same tolerance
//! (`rho - u_i <= HIT_TOLERANCE` gives exactly 0), so the table and the finalize steps agree
//! exactly. Consequences: action `d` is final after step 1 when `u0 = (N-1)/N`, and an index
//! with `u_i = 0` (index `H - 1`, or any index under the constant schedule) after step `N`.

use crate::error::{invalid, Error, Result};

/// Hit times within this distance (global-time units) of a grid point `k / N` count as on it.
pub const HIT_TOLERANCE: f64 = 1e-9;

/// The largest timestep table a schedule may have: `H * (N + 1) <= 2^24` entries.
pub const MAX_TABLE: usize = 1 << 24;

/// Which timestep allocation a [`Schedule`] uses across the action chunk.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ScheduleKind {
    /// The Horizon-Aware Schedule (eq. 5 / supp2): hit times fall from `u0` at index `d`
    /// to 0 at index `H - 1`, with shape exponent `alpha`.
    HorizonAware {
        /// Shape exponent of the hit-time curve.
        alpha: f64,
        /// Hit time of the first valid action (`u_d` in eq. supp2).
        u0: f64,
    },
    /// The conventional schedule: every non-prefix action has hit time 0 (`tau_i = rho`).
    Constant,
    /// Hit times from deadlines (see the module docs): HAS with `alpha` and `u0`, then each
    /// index gets the Euler steps its due tick allows under `timing`.
    Deadline {
        /// Shape exponent of the HAS curve underneath.
        alpha: f64,
        /// `u_d` of the HAS curve underneath.
        u0: f64,
        /// The timing the deadlines are planned with.
        timing: DeadlineTiming,
    },
}

/// The timing a deadline schedule plans with, in seconds after the observation's capture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeadlineTiming {
    /// The control period `dt`: index `i` runs at `i dt`.
    pub dt_ctrl: f64,
    /// The backbone pass (and whatever precedes the first expert step).
    pub t_vlm: f64,
    /// One expert (Euler) step.
    pub t_ae: f64,
    /// What an action's delivery needs beyond its step: the wire, the jitter.
    pub margin: f64,
    /// The execution horizon `s`: the next request goes out `s` ticks after this one.
    pub execution_horizon: usize,
}

impl DeadlineTiming {
    /// Checks the timing: `dt > 0`; `t_vlm`, `t_ae` and `margin` finite and `>= 0`; `s >= 1`.
    pub fn check(&self) -> Result<()> {
        let Self { dt_ctrl, t_vlm, t_ae, margin, execution_horizon } = *self;
        if !(dt_ctrl.is_finite() && dt_ctrl > 0.0) {
            return invalid(format!("the control period must be a finite number > 0, got {dt_ctrl}"));
        }
        for (name, v) in [("t_vlm", t_vlm), ("t_ae", t_ae), ("margin", margin)] {
            if !(v.is_finite() && v >= 0.0) {
                return invalid(format!("{name} must be a finite number >= 0, got {v}"));
            }
        }
        if execution_horizon == 0 {
            return invalid("the execution horizon s must be >= 1");
        }
        Ok(())
    }

    /// The most Euler steps (of `n`) after which index `i` can still be final before its due
    /// tick and before the next request (`min(i, s)` periods after the observation); 0 if none.
    pub fn steps_allowed(&self, i: usize, n: usize) -> usize {
        let slack = i.min(self.execution_horizon) as f64 * self.dt_ctrl - self.t_vlm - self.margin;
        if slack < 0.0 {
            return 0;
        }
        if self.t_ae == 0.0 {
            return n;
        }
        // the same tolerance as a hit time on a grid point: a step that ends on the tick fits
        let k = (slack / self.t_ae + HIT_TOLERANCE).floor();
        if k >= n as f64 {
            n
        } else {
            k as usize
        }
    }
}

/// A timestep schedule for chunks of `horizon` actions sampled in `steps` Euler steps.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    horizon: usize,
    steps: usize,
    kind: ScheduleKind,
}

impl Schedule {
    /// The Horizon-Aware Schedule. `u0 = None` takes the paper's default `(N - 1) / N`, which
    /// finalizes the first valid action after one step. With `N = 1` that default is `u0 = 0`:
    /// every hit time is 0, so every action is final after the single step.
    pub fn horizon_aware(horizon: usize, steps: usize, alpha: f64, u0: Option<f64>) -> Result<Self> {
        check_sizes(horizon, steps)?;
        if !(alpha.is_finite() && alpha > 0.0) {
            return invalid(format!("alpha must be a finite number > 0, got {alpha}"));
        }
        let u0 = u0.unwrap_or((steps as f64 - 1.0) / steps as f64);
        // With N = 1 the default u0 = (N - 1) / N is 0: every hit time is 0 and the one Euler
        // step takes every action from tau = 1 to tau = 0 (a one-step flow policy). That is also
        // the limit u0 -> 0 of eq. supp2, so it is accepted, as the default or passed
        // explicitly (a resolved config round-trips); any other N needs u0 in (0, 1).
        let one_step_default = steps == 1 && u0 == 0.0;
        if !(u0.is_finite() && (one_step_default || (u0 > 0.0 && u0 < 1.0))) {
            return invalid(format!(
                "u0 must lie in the open interval (0, 1) (or be 0 = (N-1)/N when steps N = 1), got {u0}"
            ));
        }
        let u0 = if one_step_default { 0.0 } else { u0 }; // not -0.0
        Ok(Self { horizon, steps, kind: ScheduleKind::HorizonAware { alpha, u0 } })
    }

    /// The constant schedule (`tau_i = rho` beyond the prefix).
    pub fn constant(horizon: usize, steps: usize) -> Result<Self> {
        check_sizes(horizon, steps)?;
        Ok(Self { horizon, steps, kind: ScheduleKind::Constant })
    }

    /// The deadline schedule (module docs): the HAS of [`Schedule::horizon_aware`] with `alpha`
    /// and `u0`, each index then given every Euler step its due tick allows under `timing`.
    pub fn deadline(horizon: usize, steps: usize, alpha: f64, u0: Option<f64>, timing: DeadlineTiming) -> Result<Self> {
        let base = Self::horizon_aware(horizon, steps, alpha, u0)?;
        timing.check()?;
        let ScheduleKind::HorizonAware { alpha, u0 } = base.kind else { unreachable!("built as HAS") };
        Ok(Self { horizon, steps, kind: ScheduleKind::Deadline { alpha, u0, timing } })
    }

    /// Prediction horizon `H`.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Number of Euler steps `N`.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The schedule's kind and parameters.
    pub fn kind(&self) -> ScheduleKind {
        self.kind
    }

    /// Global progress `rho^j = (N - j + 1) / N` for `j = 1..=N+1` (so `rho^{N+1} = 0`).
    pub fn rho(&self, j: usize) -> Result<f64> {
        if j == 0 || j > self.steps + 1 {
            return invalid(format!("step j must lie in 1..={}, got {j}", self.steps + 1));
        }
        Ok((self.steps + 1 - j) as f64 / self.steps as f64)
    }

    /// Checks that a delay (prefix length) leaves at least one action to generate: `d < H`.
    pub fn check_delay(&self, delay: usize) -> Result<()> {
        if delay >= self.horizon {
            return invalid(format!("delay (prefix length) must be < horizon = {}, got {delay}", self.horizon));
        }
        Ok(())
    }

    /// Calls `f(i, u_i)` for every index `i` in `d..H` with its hit time (eq. supp2; 0 for
    /// the constant schedule; the deadline rule of the module docs, kept non-increasing in `i`
    /// by a running minimum, which moves no index's finalize step). Prefix indices are the
    /// caller's. Caller guarantees `d < H`.
    #[inline]
    fn for_each_hit_time(&self, delay: usize, mut f: impl FnMut(usize, f64)) {
        let mut prev = f64::INFINITY;
        for i in delay..self.horizon {
            let u = match self.kind {
                ScheduleKind::Constant => 0.0,
                ScheduleKind::HorizonAware { alpha, u0 } => self.has_hit_time(i, delay, alpha, u0),
                ScheduleKind::Deadline { alpha, u0, timing } => {
                    let has = self.has_hit_time(i, delay, alpha, u0);
                    let k_has = self.finalize_step_for(has);
                    let k = timing.steps_allowed(i, self.steps).max(k_has);
                    let u = if k == k_has { has } else { (self.steps - k) as f64 / self.steps as f64 };
                    u.min(prev)
                }
            };
            prev = u;
            f(i, u);
        }
    }

    /// HAS's hit time of index `i >= delay` (eq. supp2).
    #[inline]
    fn has_hit_time(&self, i: usize, delay: usize, alpha: f64, u0: f64) -> f64 {
        if i == delay {
            u0
        } else {
            let span = (self.horizon - 1 - delay).max(1) as f64;
            let x = (i - delay) as f64 / span;
            (1.0 - x.powf(alpha)) * u0
        }
    }

    /// The Euler step (1-based) after which an index with hit time `u` is final (module docs).
    #[inline]
    fn finalize_step_for(&self, u: f64) -> usize {
        // floor(N * (u + tol)) grid points lie at or below u; they are passed after step N - k.
        let below = (self.steps as f64 * (u + HIT_TOLERANCE)).floor().max(0.0) as usize;
        self.steps.saturating_sub(below).clamp(1, self.steps)
    }

    /// Hit times `u` for every index, `[H]` (eq. supp2).
    pub fn hit_times(&self, delay: usize) -> Result<Vec<f64>> {
        self.check_delay(delay)?;
        let mut u = vec![1.0; self.horizon];
        self.for_each_hit_time(delay, |i, ui| u[i] = ui);
        Ok(u)
    }

    /// Local timestep for hit time `u` at global progress `rho` (eq. supp4, non-prefix branch),
    /// with the tolerance of the module docs.
    #[inline]
    fn tau_for(u: f64, rho: f64) -> f64 {
        if rho - u <= HIT_TOLERANCE {
            0.0
        } else {
            ((rho - u) / (1.0 - u)).min(1.0)
        }
    }

    /// Local timesteps `tau` for every index at global progress `rho` (eq. supp4), into `out` `[H]`.
    pub fn local_timesteps_into(&self, rho: f64, delay: usize, out: &mut [f32]) -> Result<()> {
        check_rho(rho)?;
        self.check_delay(delay)?;
        crate::error::check_len("local timesteps output", out.len(), self.horizon)?;
        out[..delay].fill(0.0);
        self.for_each_hit_time(delay, |i, u| out[i] = Self::tau_for(u, rho) as f32);
        Ok(())
    }

    /// Local timesteps `tau` at global progress `rho` (eq. supp4), `[H]`.
    pub fn local_timesteps(&self, rho: f64, delay: usize) -> Result<Vec<f32>> {
        let mut out = vec![0.0; self.horizon];
        self.local_timesteps_into(rho, delay, &mut out)?;
        Ok(out)
    }

    /// The full table `tau^j` for `j = 1..=N+1`, row-major `[N+1, H]`: row `k` holds `tau^{k+1}`,
    /// so row 0 is pure noise (1 beyond the prefix) and row `N` is all zeros.
    pub fn timestep_table(&self, delay: usize) -> Result<Vec<f32>> {
        self.check_delay(delay)?;
        let h = self.horizon;
        let u = self.hit_times(delay)?;
        let mut table = vec![0.0f32; (self.steps + 1) * h];
        for (k, row) in table.chunks_exact_mut(h).enumerate() {
            let rho = self.rho(k + 1)?;
            for (i, t) in row.iter_mut().enumerate().skip(delay) {
                *t = Self::tau_for(u[i], rho) as f32;
            }
        }
        Ok(table)
    }

    /// For every index, the Euler step after which it is final (`[H]`, 0 for prefix indices).
    pub fn finalize_steps(&self, delay: usize) -> Result<Vec<usize>> {
        self.check_delay(delay)?;
        let mut f = vec![0; self.horizon];
        self.for_each_hit_time(delay, |i, u| f[i] = self.finalize_step_for(u));
        Ok(f)
    }

    /// Checks an execution horizon `s` against delay `d`: `1 <= s <= H - d`.
    pub fn check_execution_horizon(&self, delay: usize, execution_horizon: usize) -> Result<()> {
        self.check_delay(delay)?;
        // `delay < H` (checked above), so `H - delay` cannot underflow; `delay + s` could overflow.
        if execution_horizon == 0 || execution_horizon > self.horizon - delay {
            return invalid(format!(
                "execution horizon s must satisfy 1 <= s <= H - d = {}, got s = {execution_horizon} (d = {delay})",
                self.horizon - delay
            ));
        }
        Ok(())
    }

    /// Early stop: the number of Euler steps after which every index of the execution horizon
    /// `[d, d + s - 1]` is final (Alg. 2, "Early stopping").
    pub fn steps_to_finalize(&self, delay: usize, execution_horizon: usize) -> Result<usize> {
        self.check_execution_horizon(delay, execution_horizon)?;
        let mut most = 0;
        self.for_each_hit_time(delay, |i, u| {
            if i < delay + execution_horizon {
                most = most.max(self.finalize_step_for(u));
            }
        });
        Ok(most)
    }

    /// Training timesteps for a batch (Alg. 1): for each sample `b`, given its global timestep
    /// `rho[b]`, prefix length `delay[b]` and schedule flag `use_has[b]`, writes the local
    /// timesteps `tau_out` `[B, H]` (0 on the prefix; HAS where the flag is set, else constant)
    /// and the loss mask `mask_out` `[B, H]` (eq. supp3: `1(i >= d)`).
    ///
    /// On a constant [`Schedule`] every row is constant whatever its flag. All inputs are
    /// validated before anything is written.
    pub fn training_timesteps_into(
        &self,
        rho: &[f64],
        delay: &[usize],
        use_has: &[bool],
        tau_out: &mut [f32],
        mask_out: &mut [bool],
    ) -> Result<()> {
        let b = rho.len();
        let h = self.horizon;
        crate::error::check_len("delay", delay.len(), b)?;
        crate::error::check_len("use_has", use_has.len(), b)?;
        crate::error::check_len_product("tau output", tau_out.len(), b, h)?;
        crate::error::check_len_product("loss mask output", mask_out.len(), b, h)?;
        for (&r, &d) in rho.iter().zip(delay) {
            check_rho(r)?;
            self.check_delay(d)?;
        }
        let rows = tau_out.chunks_exact_mut(h).zip(mask_out.chunks_exact_mut(h));
        for (((taus, masks), &r), (&d, &has)) in rows.zip(rho).zip(delay.iter().zip(use_has)) {
            for (i, m) in masks.iter_mut().enumerate() {
                *m = i >= d;
            }
            taus[..d].fill(0.0);
            if has {
                self.for_each_hit_time(d, |i, u| taus[i] = Self::tau_for(u, r) as f32);
            } else {
                taus[d..].fill(Self::tau_for(0.0, r) as f32);
            }
        }
        Ok(())
    }
}

fn check_sizes(horizon: usize, steps: usize) -> Result<()> {
    if horizon < 1 {
        return invalid(format!("horizon H must be >= 1, got {horizon}"));
    }
    if steps < 1 {
        return invalid(format!("steps N must be >= 1, got {steps}"));
    }
    // Bounds the timestep table `[N+1, H]` (and with it every `H`- or `(N+1) * H`-sized
    // allocation and index product) so no size arithmetic can overflow.
    if steps.checked_add(1).and_then(|rows| rows.checked_mul(horizon)).is_none_or(|n| n > MAX_TABLE) {
        return invalid(format!(
            "horizon H * (steps N + 1) must be at most {MAX_TABLE} (the timestep table's size), got H = {horizon}, N = {steps}"
        ));
    }
    Ok(())
}

fn check_rho(rho: f64) -> Result<()> {
    if !(rho.is_finite() && (0.0..=1.0).contains(&rho)) {
        return Err(Error::InvalidArgument(format!("rho must lie in [0, 1], got {rho}")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn has(h: usize, n: usize) -> Schedule {
        Schedule::horizon_aware(h, n, 0.6, None).unwrap()
    }

    fn timing(dt: f64, t_vlm: f64, t_ae: f64, margin: f64, s: usize) -> DeadlineTiming {
        DeadlineTiming { dt_ctrl: dt, t_vlm, t_ae, margin, execution_horizon: s }
    }

    /// (H, N, d, alpha, hit times, finalize steps, [(s, early-stop steps)], j, tau at rho^j), worked
    /// by hand from eq. supp2, eq. supp4 and the finalization rule (`tests/test_schedule.py`
    /// holds the same values against the Python side).
    type Hand = (usize, usize, usize, f64, Vec<f64>, Vec<usize>, Vec<(usize, usize)>, usize, Vec<f64>);

    fn hand_worked() -> Vec<Hand> {
        let (a, b) = (0.75 * (1.0 - (1.0f64 / 3.0).sqrt()), 0.75 * (1.0 - (2.0f64 / 3.0).sqrt()));
        vec![
            // span 4, alpha 1: u = (1 - i/4) 3/4; at rho^2 = 3/4: 0, 3/7, 3/5, 9/13, 3/4
            (
                5,
                4,
                0,
                1.0,
                vec![0.75, 0.5625, 0.375, 0.1875, 0.0],
                vec![1, 2, 3, 4, 4],
                vec![(1, 1), (2, 2), (3, 3), (5, 4)],
                2,
                vec![0.0, 3.0 / 7.0, 0.6, 9.0 / 13.0, 0.75],
            ),
            // span 3, alpha 2, u0 9/10: u = 0.9, 0.8, 0.5, 0; at rho^3 = 0.8: 0, 0, 0, 0, 0.6, 0.8
            (
                6,
                10,
                2,
                2.0,
                vec![1.0, 1.0, 0.9, 0.8, 0.5, 0.0],
                vec![0, 0, 1, 2, 5, 10],
                vec![(1, 1), (2, 2), (3, 5), (4, 10)],
                3,
                vec![0.0, 0.0, 0.0, 0.0, 0.6, 0.8],
            ),
            // span 3, alpha 1/2: u = 0.75, 0.75 (1 - sqrt(1/3)), 0.75 (1 - sqrt(2/3)), 0
            (
                5,
                4,
                1,
                0.5,
                vec![1.0, 0.75, a, b, 0.0],
                vec![0, 1, 3, 4, 4],
                vec![(1, 1), (2, 3), (4, 4)],
                2,
                vec![0.0, 0.0, (0.75 - a) / (1.0 - a), (0.75 - b) / (1.0 - b), 0.75],
            ),
        ]
    }

    #[test]
    fn has_matches_values_worked_by_hand() {
        for (h, n, d, alpha, hits, steps, early, j, tau) in hand_worked() {
            let s = Schedule::horizon_aware(h, n, alpha, None).unwrap();
            let u = s.hit_times(d).unwrap();
            assert!(u.iter().zip(&hits).all(|(a, b)| (a - b).abs() < 1e-12), "{u:?} against {hits:?}");
            assert_eq!(s.finalize_steps(d).unwrap(), steps);
            for (horizon, k) in early {
                assert_eq!(s.steps_to_finalize(d, horizon).unwrap(), k, "H = {h}, d = {d}, s = {horizon}");
            }
            let got = s.local_timesteps(s.rho(j).unwrap(), d).unwrap();
            assert!(got.iter().zip(&tau).all(|(a, b)| (*a as f64 - b).abs() < 1e-6), "{got:?} against {tau:?}");
        }
    }

    #[test]
    fn deadline_gives_each_index_the_steps_its_tick_allows() {
        // pi0.5 on an RTX 4060: t_VLM = 231.4 ms, t_AE = 7.2 ms; FASTER's d = 8, s = 10, N = 10.
        // Index 8 is due at 266.7 ms: 35.3 ms after the backbone, 4 steps of 7.2 ms (HAS: 1).
        // Index 9 is due at 300 ms: 68.6 ms, 9 steps. Index 10 and on are capped by the next
        // request at s = 10 ticks (333.3 ms: 14 steps) and by N: 10.
        let t = timing(1.0 / 30.0, 0.2314, 0.0072, 0.0, 10);
        let s = Schedule::deadline(30, 10, 0.6, None, t).unwrap();
        let f = s.finalize_steps(8).unwrap();
        assert_eq!(&f[..8], &[0; 8]);
        assert_eq!(&f[8..11], &[4, 9, 10]);
        assert!(f[11..].iter().all(|&k| k == 10));
        let plain = has(30, 10).finalize_steps(8).unwrap();
        assert_eq!(plain[8], 1);
        assert_eq!(s.steps_to_finalize(8, 10).unwrap(), 10);
        // on the grid: index 8's hit time is (N - 4) / N, index 9's (N - 9) / N
        let u = s.hit_times(8).unwrap();
        assert!((u[8] - 0.6).abs() < 1e-12 && (u[9] - 0.1).abs() < 1e-12 && u[10] == 0.0);
        // a 5 ms margin costs index 8 a step: floor(30.3 / 7.2) = 4 -> floor((35.3 - 5) / 7.2) = 4; 15 ms: 2
        let tight = Schedule::deadline(30, 10, 0.6, None, timing(1.0 / 30.0, 0.2314, 0.0072, 0.015, 10)).unwrap();
        assert_eq!(tight.finalize_steps(8).unwrap()[8], 2);
    }

    #[test]
    fn deadline_without_slack_is_has_and_with_unlimited_slack_is_constant() {
        for d in [0, 3, 7] {
            let none = Schedule::deadline(16, 10, 0.6, None, timing(1.0 / 30.0, 10.0, 0.01, 0.0, 8)).unwrap();
            assert_eq!(none.hit_times(d).unwrap(), has(16, 10).hit_times(d).unwrap());
            assert_eq!(none.timestep_table(d).unwrap(), has(16, 10).timestep_table(d).unwrap());
        }
        // index i is due i ticks after the observation, so with d = 0 index 0 has no time at
        // all: unlimited slack makes the constant schedule from d = 1 on
        for d in [1, 3, 7] {
            let all = Schedule::deadline(16, 10, 0.6, None, timing(10.0, 0.0, 0.01, 0.0, 8)).unwrap();
            let constant = Schedule::constant(16, 10).unwrap();
            assert_eq!(all.timestep_table(d).unwrap(), constant.timestep_table(d).unwrap());
            assert_eq!(all.finalize_steps(d).unwrap(), constant.finalize_steps(d).unwrap());
            let free = Schedule::deadline(16, 10, 0.6, None, timing(1.0 / 30.0, 0.0, 0.0, 0.0, 8)).unwrap();
            assert_eq!(free.timestep_table(d).unwrap(), constant.timestep_table(d).unwrap());
            // t_ae = 0
        }
    }

    #[test]
    fn steps_allowed_at_its_edges() {
        // values exact in binary: index 1 has 0.5 - 0.25 = 0.25 s after the backbone, exactly
        // two steps of 0.125 s: a step that ends on the tick fits
        let t = timing(0.5, 0.25, 0.125, 0.0, 8);
        assert_eq!((t.steps_allowed(0, 10), t.steps_allowed(1, 10), t.steps_allowed(2, 10)), (0, 2, 6));
        assert_eq!(t.steps_allowed(3, 4), 4, "capped at N");
        // t_ae = 0: every step fits once the backbone is done, none before it; no slack at all
        // (on the tick) still fits every step
        let free = timing(0.5, 0.25, 0.0, 0.0, 8);
        assert_eq!((free.steps_allowed(0, 10), free.steps_allowed(1, 10)), (0, 10));
        let on_the_tick = timing(0.5, 0.5, 0.0, 0.0, 8);
        assert_eq!(on_the_tick.steps_allowed(1, 10), 10);
        // the next request caps the deadline at s ticks
        let short = timing(0.5, 0.25, 0.125, 0.0, 1);
        assert_eq!(short.steps_allowed(5, 10), 2);
    }

    #[test]
    fn deadline_rejects_bad_timing() {
        let ok = timing(1.0 / 30.0, 0.1, 0.01, 0.0, 4);
        for bad in [
            DeadlineTiming { dt_ctrl: 0.0, ..ok },
            DeadlineTiming { dt_ctrl: f64::NAN, ..ok },
            DeadlineTiming { t_vlm: -0.1, ..ok },
            DeadlineTiming { t_ae: f64::INFINITY, ..ok },
            DeadlineTiming { margin: -1e-3, ..ok },
            DeadlineTiming { execution_horizon: 0, ..ok },
        ] {
            assert!(matches!(Schedule::deadline(8, 4, 0.6, None, bad), Err(Error::InvalidArgument(_))), "{bad:?}");
        }
        assert!(Schedule::deadline(8, 4, -1.0, None, ok).is_err()); // HAS's own checks hold too
    }

    #[test]
    fn first_valid_action_is_final_after_one_step() {
        for n in 2..=64 {
            for h in 1..=40 {
                for d in 0..h {
                    let f = has(h, n).finalize_steps(d).unwrap();
                    assert_eq!(f[d], 1, "H={h} N={n} d={d}");
                    assert!(f[..d].iter().all(|&x| x == 0));
                    if d < h - 1 {
                        assert_eq!(f[h - 1], n, "last index follows the constant schedule");
                    }
                }
            }
        }
    }

    #[test]
    fn one_step_default_finalizes_everything_after_the_step() {
        // N = 1: u0 = (N - 1) / N = 0, so every hit time is 0 and the single Euler step runs
        // from rho^1 = 1 (tau = 1 beyond the prefix) to rho^2 = 0 (tau = 0 everywhere).
        for h in 1..=40 {
            for alpha in [0.05, 0.6, 1.0, 2.0] {
                let s = Schedule::horizon_aware(h, 1, alpha, None).unwrap();
                assert_eq!(s.kind(), ScheduleKind::HorizonAware { alpha, u0: 0.0 });
                let c = Schedule::constant(h, 1).unwrap();
                for d in 0..h {
                    let u = s.hit_times(d).unwrap();
                    assert!(u[..d].iter().all(|&x| x == 1.0) && u[d..].iter().all(|&x| x == 0.0));
                    let f = s.finalize_steps(d).unwrap();
                    assert!(f[..d].iter().all(|&x| x == 0) && f[d..].iter().all(|&x| x == 1), "H={h} d={d}: {f:?}");
                    let t = s.timestep_table(d).unwrap();
                    assert!(t[..d].iter().all(|&x| x == 0.0) && t[d..h].iter().all(|&x| x == 1.0));
                    assert!(t[h..].iter().all(|&x| x == 0.0));
                    assert_eq!(t, c.timestep_table(d).unwrap(), "u_i = 0 is the constant schedule");
                    assert_eq!(s.steps_to_finalize(d, h - d).unwrap(), 1);
                }
            }
        }
        // An explicit u0 = 0 (a resolved config passed back in) is the same schedule.
        assert_eq!(
            Schedule::horizon_aware(7, 1, 0.6, Some(0.0)).unwrap(),
            Schedule::horizon_aware(7, 1, 0.6, None).unwrap()
        );
        let ScheduleKind::HorizonAware { u0, .. } = Schedule::horizon_aware(7, 1, 0.6, Some(-0.0)).unwrap().kind()
        else {
            unreachable!()
        };
        assert!(u0 == 0.0 && u0.is_sign_positive(), "-0.0 is stored as 0.0");
    }

    #[test]
    fn table_rows_are_pure_noise_then_clean() {
        let s = has(50, 10);
        let t = s.timestep_table(3).unwrap();
        assert_eq!(t.len(), 11 * 50);
        assert!(t[..3].iter().all(|&x| x == 0.0));
        assert!(t[3..50].iter().all(|&x| x == 1.0));
        assert!(t[10 * 50..].iter().all(|&x| x == 0.0));
    }

    #[test]
    fn table_agrees_with_finalize_steps() {
        for n in [1usize, 2, 3, 5, 10, 16] {
            for (alpha, u0) in [(0.6, None), (1.0, None), (0.4, Some(0.55)), (1.7, Some(0.3))] {
                let s = Schedule::horizon_aware(17, n, alpha, u0).unwrap();
                for d in 0..17 {
                    let t = s.timestep_table(d).unwrap();
                    let f = s.finalize_steps(d).unwrap();
                    for i in d..17 {
                        let first_zero = (1..=n).find(|&j| t[j * 17 + i] == 0.0).unwrap();
                        assert_eq!(first_zero, f[i], "n={n} alpha={alpha} d={d} i={i}");
                    }
                }
            }
        }
    }

    #[test]
    fn constant_finalizes_everything_at_step_n() {
        let s = Schedule::constant(16, 10).unwrap();
        let f = s.finalize_steps(4).unwrap();
        assert_eq!(&f[..4], &[0; 4]);
        assert!(f[4..].iter().all(|&x| x == 10));
        assert_eq!(s.steps_to_finalize(4, 3).unwrap(), 10);
        assert_eq!(s.local_timesteps(0.37, 2).unwrap()[5], 0.37f32);
    }

    #[test]
    fn early_stop_counts_positions() {
        let s = has(50, 10);
        let f = s.finalize_steps(0).unwrap();
        assert_eq!(s.steps_to_finalize(0, 1).unwrap(), 1);
        assert_eq!(s.steps_to_finalize(0, 4).unwrap(), f[3]);
        assert_eq!(s.steps_to_finalize(0, 50).unwrap(), 10);
        assert!(s.steps_to_finalize(0, 4).unwrap() < 10);
    }

    #[test]
    fn delay_h_minus_one_has_a_single_valid_action() {
        let s = has(8, 10);
        let u = s.hit_times(7).unwrap();
        assert_eq!(u[7], 0.9);
        assert_eq!(s.finalize_steps(7).unwrap()[7], 1);
        assert_eq!(s.steps_to_finalize(7, 1).unwrap(), 1);
    }

    #[test]
    fn rejects_bad_arguments() {
        assert!(Schedule::horizon_aware(0, 10, 0.6, None).is_err());
        assert!(Schedule::horizon_aware(5, 0, 0.6, None).is_err());
        assert!(Schedule::horizon_aware(5, 10, 0.0, None).is_err());
        assert!(Schedule::horizon_aware(5, 10, f64::NAN, None).is_err());
        assert!(Schedule::horizon_aware(5, 10, 0.6, Some(1.0)).is_err());
        assert!(Schedule::horizon_aware(5, 10, 0.6, Some(0.0)).is_err());
        assert!(Schedule::horizon_aware(5, 1, 0.6, Some(0.5)).is_ok());
        // u0 = 0 is the one-step default only; for N >= 2 it stays out of range.
        assert!(Schedule::horizon_aware(5, 2, 0.6, Some(0.0)).is_err());
        assert!(Schedule::horizon_aware(5, 1, 0.6, Some(-0.1)).is_err());
        assert!(Schedule::horizon_aware(5, 1, 0.6, Some(1.0)).is_err());
        assert!(Schedule::horizon_aware(5, 1, 0.0, None).is_err(), "alpha is still checked for N = 1");
        // Sizes whose table would overflow (or be absurdly large) are refused, not a panic.
        assert!(Schedule::constant(usize::MAX, 1).is_err());
        assert!(Schedule::constant(1, usize::MAX).is_err());
        assert!(Schedule::horizon_aware(1 << 12, 1 << 12, 0.6, None).is_err());
        assert!(Schedule::constant(MAX_TABLE / 2, 1).is_ok());
        assert!(Schedule::constant(MAX_TABLE / 2 + 1, 1).is_err());
        let s = has(5, 10);
        assert!(s.hit_times(5).is_err());
        assert!(s.local_timesteps(1.5, 0).is_err());
        assert!(s.local_timesteps(f64::NAN, 0).is_err());
        assert!(s.steps_to_finalize(2, 4).is_err());
        assert!(s.steps_to_finalize(2, 0).is_err());
        assert!(s.steps_to_finalize(2, usize::MAX).is_err(), "d + s overflowing is an error");
        assert!(s.check_execution_horizon(4, 1).is_ok());
        assert!(s.rho(0).is_err());
        assert!(s.rho(12).is_err());
    }

    #[test]
    fn training_rows_follow_their_flags() {
        let s = has(6, 10);
        let rho = [0.5, 0.5, 1.0];
        let delay = [0, 2, 5];
        let flags = [true, false, true];
        let mut tau = [9.0f32; 18];
        let mut mask = [false; 18];
        s.training_timesteps_into(&rho, &delay, &flags, &mut tau, &mut mask).unwrap();
        assert_eq!(&tau[..6], s.local_timesteps(0.5, 0).unwrap().as_slice());
        assert_eq!(&tau[6..12], &[0.0, 0.0, 0.5, 0.5, 0.5, 0.5]);
        assert_eq!(&tau[12..], &[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(&mask[6..12], &[false, false, true, true, true, true]);
        // Validation happens before any write.
        let mut tau2 = [9.0f32; 18];
        assert!(s.training_timesteps_into(&[0.5, 0.5, 2.0], &delay, &flags, &mut tau2, &mut mask).is_err());
        assert!(tau2.iter().all(|&x| x == 9.0));
    }
}
