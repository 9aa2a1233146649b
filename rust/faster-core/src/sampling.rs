//! The sampling loop's bookkeeping (Alg. 2): per-step `dtau`, dispatch decisions and early stop.
//!
//! A [`SamplingPlan`] is computed once per (schedule, delay, execution horizon); a
//! [`SamplingRun`] walks it one Euler step at a time. The caller owns the network: it calls the
//! velocity field once per step and hands the velocity to [`SamplingRun::step`] (CPU buffers) or
//! applies [`SamplingRun::current_dtau`] itself on a device and calls [`SamplingRun::advance`].

use crate::error::{invalid, Error, Result};
use crate::euler::BatchPrefix;
use crate::schedule::Schedule;

/// Everything a sampling call needs that does not depend on the noise: the local-timestep table,
/// the per-step `dtau`, the finalize step of each index and the early-stop step count.
#[derive(Debug, Clone, PartialEq)]
pub struct SamplingPlan {
    horizon: usize,
    delay: usize,
    execution_horizon: Option<usize>,
    num_steps: usize,
    /// `[N+1, H]`, row `k` = `tau^{k+1}`.
    table: Vec<f32>,
    /// `[N, H]`, row `k` = `tau^{k+2} - tau^{k+1}` (the Euler increment of step `k + 1`).
    dtau: Vec<f32>,
    finalize: Vec<usize>,
}

impl SamplingPlan {
    /// Plans a sampling call with prefix length `delay` (`d`); with `execution_horizon = Some(s)`
    /// the run stops early after the step that finalizes `[d, d + s - 1]`, else after all `N`.
    pub fn new(schedule: &Schedule, delay: usize, execution_horizon: Option<usize>) -> Result<Self> {
        let h = schedule.horizon();
        let table = schedule.timestep_table(delay)?;
        let finalize = schedule.finalize_steps(delay)?;
        let num_steps = match execution_horizon {
            Some(s) => schedule.steps_to_finalize(delay, s)?,
            None => schedule.steps(),
        };
        let dtau = table
            .chunks_exact(h)
            .zip(table.chunks_exact(h).skip(1))
            .flat_map(|(now, next)| now.iter().zip(next).map(|(&a, &b)| (f64::from(b) - f64::from(a)) as f32))
            .collect();
        Ok(Self { horizon: h, delay, execution_horizon, num_steps, table, dtau, finalize })
    }

    /// A plan from an explicit timestep table (`[N+1, H]`, row `k` = `tau^{k+1}`), each index's
    /// finalize step (0 on the prefix `[0, d)`; a step past `num_steps` means "not final in this
    /// call") and the steps the run takes (`1..=N`): a schedule that is not a [`Schedule`], such
    /// as [`crate::staircase::Staircase`]. Checks the sizes, that every entry is finite and in
    /// [0, 1], and that the prefix rows are 0 and held (finalize 0) and no other index is.
    pub fn from_table(
        horizon: usize,
        delay: usize,
        table: Vec<f32>,
        finalize: Vec<usize>,
        num_steps: usize,
    ) -> Result<Self> {
        if horizon < 1 || delay >= horizon {
            return invalid(format!("need 0 <= d < H, got d = {delay}, H = {horizon}"));
        }
        if table.len() % horizon != 0 || table.len() / horizon < 2 {
            return invalid(format!("the table must be [N+1 >= 2, H = {horizon}], got {} entries", table.len()));
        }
        let n = table.len() / horizon - 1;
        if num_steps < 1 || num_steps > n {
            return invalid(format!("num_steps must lie in 1..={n}, got {num_steps}"));
        }
        crate::error::check_len("finalize steps", finalize.len(), horizon)?;
        if !table.iter().all(|t| t.is_finite() && (0.0..=1.0).contains(t)) {
            return invalid("every local timestep must be finite and in [0, 1]");
        }
        for (i, &f) in finalize.iter().enumerate() {
            let prefix = i < delay;
            if prefix != (f == 0) || (prefix && table.iter().skip(i).step_by(horizon).any(|&t| t != 0.0)) {
                return invalid(format!(
                    "index {i}: the prefix [0, {delay}) and only it is clean from the start (finalize 0)"
                ));
            }
        }
        let dtau = table
            .chunks_exact(horizon)
            .zip(table.chunks_exact(horizon).skip(1))
            .flat_map(|(now, next)| now.iter().zip(next).map(|(&a, &b)| (f64::from(b) - f64::from(a)) as f32))
            .collect();
        Ok(Self { horizon, delay, execution_horizon: None, num_steps, table, dtau, finalize })
    }

    /// Prediction horizon `H`.
    pub fn horizon(&self) -> usize {
        self.horizon
    }
    /// Prefix length `d`.
    pub fn delay(&self) -> usize {
        self.delay
    }
    /// Execution horizon `s`, if early stopping was asked for.
    pub fn execution_horizon(&self) -> Option<usize> {
        self.execution_horizon
    }
    /// Number of Euler steps the run takes (`N`, or fewer after an early stop).
    pub fn num_steps(&self) -> usize {
        self.num_steps
    }
    /// Number of Euler steps `N` of the schedule (the table has `N + 1` rows, whatever the
    /// early stop).
    pub fn schedule_steps(&self) -> usize {
        self.dtau.len() / self.horizon
    }
    /// Local timesteps `tau^j` (eq. supp4) fed to the network at step `j` (1-based), `[H]`, for
    /// `j = 1..=N+1` (`tau^{N+1}` is all zeros); any other `j` is an
    /// [`Error::InvalidArgument`].
    pub fn tau(&self, j: usize) -> Result<&[f32]> {
        Self::row(&self.table, j, self.horizon, self.schedule_steps() + 1, "tau")
    }
    /// Euler increment `tau^{j+1} - tau^j` of step `j` (1-based), `[H]`, for `j = 1..=N`; any
    /// other `j` is an [`Error::InvalidArgument`].
    pub fn dtau(&self, j: usize) -> Result<&[f32]> {
        Self::row(&self.dtau, j, self.horizon, self.schedule_steps(), "dtau")
    }
    /// Row `j` (1-based, `1..=rows`) of a row-major `[rows, h]` table.
    fn row<'a>(table: &'a [f32], j: usize, h: usize, rows: usize, what: &str) -> Result<&'a [f32]> {
        if j == 0 || j > rows {
            return invalid(format!("{what}: step j must lie in 1..={rows}, got {j}"));
        }
        // j <= rows and rows * h == table.len(), so neither product overflows nor runs past the end.
        Ok(&table[(j - 1) * h..j * h])
    }
    /// The local-timestep table, row-major `[N+1, H]` (row `k` = `tau^{k+1}`).
    pub fn table(&self) -> &[f32] {
        &self.table
    }
    /// Finalize step of every index (0 on the prefix).
    pub fn finalize_steps(&self) -> &[usize] {
        &self.finalize
    }
}

/// The state of one sampling call: which step comes next and which actions were dispatched.
/// Allocation happens in [`SamplingRun::new`] only.
#[derive(Debug, Clone)]
pub struct SamplingRun {
    plan: SamplingPlan,
    /// The next step to run, 1-based; `num_steps + 1` once done.
    next: usize,
    dispatched: Vec<bool>,
    newly_final: Vec<usize>,
}

impl SamplingRun {
    /// Starts a run at step 1 with nothing dispatched.
    pub fn new(plan: SamplingPlan) -> Self {
        let h = plan.horizon;
        Self { plan, next: 1, dispatched: vec![false; h], newly_final: Vec::with_capacity(h) }
    }

    /// The plan this run walks.
    pub fn plan(&self) -> &SamplingPlan {
        &self.plan
    }
    /// The step the next call of [`step`](Self::step) or [`advance`](Self::advance) runs (1-based).
    pub fn next_step(&self) -> usize {
        self.next
    }
    /// Whether the run has taken all its steps (every index of the execution horizon is final).
    pub fn is_done(&self) -> bool {
        self.next > self.plan.num_steps
    }

    fn check_running(&self) -> Result<()> {
        if self.is_done() {
            return Err(Error::InvalidState(format!(
                "the sampling run is done after {} steps; start a new run",
                self.plan.num_steps
            )));
        }
        Ok(())
    }

    /// Local timesteps for the network at the next step.
    pub fn current_tau(&self) -> Result<&[f32]> {
        self.check_running()?;
        self.plan.tau(self.next)
    }
    /// Euler increment of the next step (for callers that update on a device).
    pub fn current_dtau(&self) -> Result<&[f32]> {
        self.check_running()?;
        self.plan.dtau(self.next)
    }

    /// Marks the next step as done and returns the indices that became final with it, in index
    /// order, each exactly once over the run (Alg. 2, "Dispatch"); indices past the plan's
    /// `H - 1` or on the prefix are never returned.
    pub fn advance(&mut self) -> Result<&[usize]> {
        self.check_running()?;
        let j = self.next;
        self.newly_final.clear();
        for i in self.plan.delay..self.plan.horizon {
            if !self.dispatched[i] && self.plan.finalize[i] <= j {
                self.dispatched[i] = true;
                self.newly_final.push(i);
            }
        }
        self.next += 1;
        Ok(&self.newly_final)
    }

    /// One Euler step over a CPU buffer `x` `[H, D]` with the network's velocity `v` `[H, D]`,
    /// holding the prefix rows (`[d, D]`, `d` the plan's delay), then
    /// [`advance`](Self::advance). On error nothing changes.
    pub fn step(&mut self, x: &mut [f32], v: &[f32], action_dim: usize, prefix: Option<&[f32]>) -> Result<&[usize]> {
        let rows = self.plan.delay;
        self.step_batch(x, v, 1, action_dim, prefix.map(|values| BatchPrefix::Shared { values, rows }))
    }

    /// One Euler step (eq. 3) over a batch of CPU buffers `x` `[B, H, D]` with the velocity `v`
    /// `[B, H, D]`, all chunks on this run's schedule, holding their prefix rows (shared `[d, D]`
    /// or per chunk `[B, d, D]`, `d` the plan's delay), then [`advance`](Self::advance). On error
    /// (the run is done, a shape or a prefix length is wrong, a value is not finite) nothing
    /// changes: neither `x` nor the run.
    pub fn step_batch(
        &mut self,
        x: &mut [f32],
        v: &[f32],
        batch: usize,
        action_dim: usize,
        prefix: Option<BatchPrefix<'_>>,
    ) -> Result<&[usize]> {
        self.check_running()?;
        if let Some(p) = prefix {
            if p.rows() != self.plan.delay {
                return Err(Error::Shape {
                    what: "action prefix",
                    expected: format!("d = {} rows of D = {action_dim} (d = the run's delay)", self.plan.delay),
                    got: format!("{} rows", p.rows()),
                });
            }
        }
        crate::euler::euler_step_batch(x, v, self.plan.dtau(self.next)?, batch, action_dim, prefix)?;
        self.advance()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plan_from_a_table_checks_what_it_is_given() {
        let ok = SamplingPlan::from_table(3, 1, vec![0.0, 0.5, 1.0, 0.0, 0.0, 0.5], vec![0, 1, 2], 1).unwrap();
        assert_eq!(ok.dtau(1).unwrap(), &[0.0, -0.5, -0.5]);
        assert_eq!((ok.num_steps(), ok.schedule_steps(), ok.table().len()), (1, 1, 6));
        for (table, finalize, steps) in [
            (vec![0.0, 0.5, 1.0], vec![0, 1, 2], 1),                     // one row: no step
            (vec![0.0, 0.5, 1.0, 0.0, 0.0, 1.5], vec![0, 1, 2], 1),      // outside [0, 1]
            (vec![0.0, 0.5, 1.0, 0.0, 0.0, f32::NAN], vec![0, 1, 2], 1), // not finite
            (vec![0.0, 0.5, 1.0, 0.0, 0.0, 0.5], vec![0, 0, 2], 1),      // a held index past the prefix
            (vec![0.1, 0.5, 1.0, 0.0, 0.0, 0.5], vec![0, 1, 2], 1),      // a prefix that moves
            (vec![0.0, 0.5, 1.0, 0.0, 0.0, 0.5], vec![0, 1], 1),         // finalize of the wrong size
            (vec![0.0, 0.5, 1.0, 0.0, 0.0, 0.5], vec![0, 1, 2], 2),      // more steps than rows
        ] {
            assert!(SamplingPlan::from_table(3, 1, table, finalize, steps).is_err());
        }
        assert!(SamplingPlan::from_table(3, 3, vec![0.0; 6], vec![0, 0, 0], 1).is_err(), "d < H");
    }

    /// The message of a refused table (it must be an `InvalidArgument` or a `Shape`).
    fn refusal(plan: Result<SamplingPlan>) -> String {
        match plan {
            Err(Error::InvalidArgument(m)) => m,
            Err(e @ Error::Shape { .. }) => e.to_string(),
            Err(e) => panic!("another error: {e}"),
            Ok(_) => panic!("accepted"),
        }
    }

    #[test]
    fn each_refusal_of_a_table_names_its_reason() {
        let good = || vec![0.0, 0.5, 1.0, 0.0, 0.0, 0.5];
        for (h, d, table, finalize, steps, reason) in [
            (0, 0, vec![], vec![], 1, "need 0 <= d < H"),
            (3, 3, vec![0.0; 6], vec![0, 0, 0], 1, "need 0 <= d < H"),
            (3, 1, vec![], vec![0, 1, 2], 1, "the table must be"),
            (3, 1, vec![0.0; 7], vec![0, 1, 2], 1, "the table must be"),
            (3, 1, vec![0.0, 0.5, 1.0], vec![0, 1, 2], 1, "the table must be"),
            (3, 1, good(), vec![0, 1, 2], 0, "num_steps must lie in 1..=1"),
            (3, 1, good(), vec![0, 1, 2], 2, "num_steps must lie in 1..=1"),
            (3, 1, good(), vec![0, 1], 1, "finalize steps"),
            (3, 1, vec![0.0, 0.5, 1.0, 0.0, 0.0, 1.5], vec![0, 1, 2], 1, "finite and in [0, 1]"),
            (3, 1, good(), vec![0, 0, 2], 1, "index 1: the prefix"),
            (3, 1, good(), vec![1, 1, 2], 1, "index 0: the prefix"),
            (3, 1, vec![0.1, 0.5, 1.0, 0.0, 0.0, 0.5], vec![0, 1, 2], 1, "index 0: the prefix"),
            (3, 1, vec![0.0, 0.5, 1.0, 0.1, 0.0, 0.5], vec![0, 1, 2], 1, "index 0: the prefix"),
        ] {
            let got = refusal(SamplingPlan::from_table(h, d, table, finalize, steps));
            assert!(got.contains(reason), "{reason:?} not in {got:?}");
        }
        // the edges that are fine: H = 1, and any num_steps in 1..=N
        let one = SamplingPlan::from_table(1, 0, vec![1.0, 0.0], vec![1], 1).unwrap();
        assert_eq!((one.horizon(), one.delay(), one.num_steps()), (1, 0, 1));
        let three = vec![1.0, 1.0, 0.5, 0.5, 0.0, 0.25, 0.0, 0.0];
        let plan = SamplingPlan::from_table(2, 0, three, vec![2, 3], 2).unwrap();
        assert_eq!((plan.num_steps(), plan.schedule_steps(), plan.execution_horizon()), (2, 3, None));
    }

    #[test]
    fn the_current_rows_follow_the_run_and_end_with_it() {
        let s = Schedule::horizon_aware(6, 4, 0.6, None).unwrap();
        let table = s.timestep_table(1).unwrap();
        let mut run = SamplingRun::new(SamplingPlan::new(&s, 1, None).unwrap());
        for j in 1..=4 {
            assert_eq!(run.current_tau().unwrap(), &table[(j - 1) * 6..j * 6], "tau^{j}");
            let dtau: Vec<f32> =
                (0..6).map(|i| (f64::from(table[j * 6 + i]) - f64::from(table[(j - 1) * 6 + i])) as f32).collect();
            assert_eq!(run.current_dtau().unwrap(), dtau.as_slice(), "step {j}");
            run.advance().unwrap();
        }
        assert!(matches!(run.current_tau(), Err(Error::InvalidState(_))));
        assert!(matches!(run.current_dtau(), Err(Error::InvalidState(_))));
    }

    #[test]
    fn a_plan_reports_what_it_was_made_with() {
        let s = Schedule::horizon_aware(8, 4, 0.6, None).unwrap();
        let plan = SamplingPlan::new(&s, 2, Some(3)).unwrap();
        assert_eq!((plan.horizon(), plan.delay(), plan.execution_horizon()), (8, 2, Some(3)));
        assert_eq!(plan.num_steps(), s.steps_to_finalize(2, 3).unwrap());
        let full = SamplingPlan::new(&s, 0, None).unwrap();
        assert_eq!((full.delay(), full.execution_horizon(), full.num_steps()), (0, None, 4));
    }

    #[test]
    fn dispatches_each_index_once_and_stops_early() {
        let s = Schedule::horizon_aware(50, 10, 0.6, None).unwrap();
        let plan = SamplingPlan::new(&s, 2, Some(4)).unwrap();
        let f = plan.finalize_steps().to_vec();
        let mut run = SamplingRun::new(plan);
        let mut seen = vec![];
        while !run.is_done() {
            let j = run.next_step();
            let new = run.advance().unwrap().to_vec();
            assert!(new.iter().all(|&i| f[i] == j));
            seen.extend(new);
        }
        assert!(seen.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(seen[0], 2);
        assert!((2..6).all(|i| seen.contains(&i)));
        assert_eq!(run.next_step() - 1, f[5]);
        assert!(run.advance().is_err());
    }

    #[test]
    fn plan_rows_out_of_range_are_errors_not_panics() {
        let s = Schedule::horizon_aware(6, 4, 0.6, None).unwrap();
        let plan = SamplingPlan::new(&s, 1, Some(1)).unwrap();
        assert_eq!(plan.schedule_steps(), 4);
        let table = s.timestep_table(1).unwrap();
        for j in 1..=5 {
            assert_eq!(plan.tau(j).unwrap(), &table[(j - 1) * 6..j * 6]);
        }
        for j in 1..=4 {
            let expected: Vec<f32> =
                (0..6).map(|i| (f64::from(table[j * 6 + i]) - f64::from(table[(j - 1) * 6 + i])) as f32).collect();
            assert_eq!(plan.dtau(j).unwrap(), expected.as_slice());
        }
        for j in [0, 6, 7, usize::MAX] {
            assert!(matches!(plan.tau(j), Err(Error::InvalidArgument(_))), "tau({j})");
        }
        for j in [0, 5, usize::MAX] {
            assert!(matches!(plan.dtau(j), Err(Error::InvalidArgument(_))), "dtau({j})");
        }
        // N = 1 (the one-step default): one dtau row, -1 beyond the prefix.
        let one = SamplingPlan::new(&Schedule::horizon_aware(4, 1, 0.6, None).unwrap(), 1, None).unwrap();
        assert_eq!(one.dtau(1).unwrap(), &[0.0, -1.0, -1.0, -1.0]);
        assert!(one.dtau(2).is_err());
    }

    #[test]
    fn step_checks_the_prefix_length_and_changes_nothing_on_error() {
        let s = Schedule::horizon_aware(6, 4, 0.6, None).unwrap();
        let mut run = SamplingRun::new(SamplingPlan::new(&s, 2, None).unwrap());
        let mut x = vec![1.0f32; 12];
        for bad in [&[0.0f32; 2][..], &[0.0; 6], &[0.0; 3]] {
            assert!(matches!(run.step(&mut x, &[1.0; 12], 2, Some(bad)), Err(Error::Shape { .. })));
        }
        // A huge D must not overflow d * D.
        assert!(run.step(&mut x, &[1.0; 12], usize::MAX, Some(&[0.0; 4])).is_err());
        let per_row = BatchPrefix::PerRow { values: &[0.0; 8], rows: 2 }; // B = 1 needs 1 * 2 * 2
        assert!(matches!(run.step_batch(&mut x, &[1.0; 12], 1, 2, Some(per_row)), Err(Error::Shape { .. })));
        assert_eq!(x, vec![1.0; 12]);
        assert_eq!(run.next_step(), 1);
        run.step(&mut x, &[1.0; 12], 2, Some(&[0.0; 4])).unwrap();
        assert_eq!(run.next_step(), 2);
    }

    #[test]
    fn batched_run_matches_runs_of_single_chunks() {
        let (b, h, dim, d) = (3, 12, 3, 2);
        let s = Schedule::horizon_aware(h, 6, 0.6, None).unwrap();
        let plan = SamplingPlan::new(&s, d, Some(4)).unwrap();
        let x0: Vec<f32> = (0..b * h * dim).map(|k| ((k * 37) % 11) as f32 / 11.0 - 0.5).collect();
        let v: Vec<f32> = (0..b * h * dim).map(|k| ((k * 13) % 7) as f32 / 7.0 - 0.5).collect();
        let prefix: Vec<f32> = (0..b * d * dim).map(|k| k as f32).collect();
        let mut batched = SamplingRun::new(plan.clone());
        let mut x = x0.clone();
        let mut dispatched = vec![];
        while !batched.is_done() {
            let p = BatchPrefix::PerRow { values: &prefix, rows: d };
            dispatched.push(batched.step_batch(&mut x, &v, b, dim, Some(p)).unwrap().to_vec());
        }
        for k in 0..b {
            let mut single = SamplingRun::new(plan.clone());
            let r = k * h * dim..(k + 1) * h * dim;
            let mut xk = x0[r.clone()].to_vec();
            for new in &dispatched {
                assert_eq!(
                    single.step(&mut xk, &v[r.clone()], dim, Some(&prefix[k * d * dim..(k + 1) * d * dim])).unwrap(),
                    new.as_slice()
                );
            }
            assert!(single.is_done());
            assert_eq!(xk, x[r]);
        }
    }

    #[test]
    fn full_run_reaches_clean_actions_on_a_straight_field() {
        // x_tau = tau * eps + (1 - tau) * a has velocity eps - a: Euler is exact on it.
        let (h, d) = (16, 3);
        let s = Schedule::horizon_aware(h, 10, 0.6, None).unwrap();
        let target: Vec<f32> = (0..h * 2).map(|k| k as f32 * 0.1).collect();
        let eps: Vec<f32> = (0..h * 2).map(|k| ((k * 7) % 5) as f32 - 2.0).collect();
        let mut x = eps.clone();
        let prefix = &target[..d * 2];
        crate::euler::apply_prefix(&mut x, prefix, h, 2).unwrap();
        let mut run = SamplingRun::new(SamplingPlan::new(&s, d, None).unwrap());
        while !run.is_done() {
            let v: Vec<f32> = eps.iter().zip(&target).map(|(e, a)| e - a).collect();
            run.step(&mut x, &v, 2, Some(prefix)).unwrap();
        }
        for (a, b) in x.iter().zip(&target) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }
}
