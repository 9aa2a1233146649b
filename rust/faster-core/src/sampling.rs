//! The sampling loop's bookkeeping (Alg. 2): per-step `dtau`, dispatch decisions and early stop.
//!
//! A [`SamplingPlan`] is computed once per (schedule, delay, execution horizon); a
//! [`SamplingRun`] walks it one Euler step at a time. The caller owns the network: it calls the
//! velocity field once per step and hands the velocity to [`SamplingRun::step`] (CPU buffers) or
//! applies [`SamplingRun::dtau`] itself on a device and calls [`SamplingRun::advance`].

use crate::error::{invalid, Error, Result};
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
    /// Local timesteps `tau^j` fed to the network at step `j` (1-based), `[H]`.
    pub fn tau(&self, j: usize) -> &[f32] {
        &self.table[(j - 1) * self.horizon..j * self.horizon]
    }
    /// Euler increment `tau^{j+1} - tau^j` of step `j` (1-based), `[H]`.
    pub fn dtau(&self, j: usize) -> &[f32] {
        &self.dtau[(j - 1) * self.horizon..j * self.horizon]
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
        Ok(self.plan.tau(self.next))
    }
    /// Euler increment of the next step (for callers that update on a device).
    pub fn current_dtau(&self) -> Result<&[f32]> {
        self.check_running()?;
        Ok(self.plan.dtau(self.next))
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
    /// holding the prefix rows, then [`advance`](Self::advance). On error nothing changes.
    pub fn step(&mut self, x: &mut [f32], v: &[f32], action_dim: usize, prefix: Option<&[f32]>) -> Result<&[usize]> {
        self.check_running()?;
        if let Some(p) = prefix {
            if p.len() != self.plan.delay * action_dim {
                return invalid(format!(
                    "action prefix must have delay * D = {} * {action_dim} elements, got {}",
                    self.plan.delay,
                    p.len()
                ));
            }
        }
        crate::euler::euler_step(x, v, self.plan.dtau(self.next), action_dim, prefix)?;
        self.advance()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
