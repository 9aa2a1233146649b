//! The pi-R^2 staircase of flow times: a per-index schedule that is a fixed point of the
//! execution shift, so one denoising step per call finishes the next `d` actions.
//!
//! Conventions as in [`crate::schedule`]: `tau = 1` is noise, `tau = 0` clean. With chunk size
//! `H` and stride `d` (the delay: the actions the robot executes while a call runs), the
//! staircase before a call is
//!
//! `sigma_i = clamp((i - d) / (H - 2d), 0, 1)`:
//!
//! clean for `i <= d` (`[0, d)` the committed prefix, executed during the call), a ramp of slope
//! `1 / (H - 2d)` after it, and pure noise for the last `d` indices (`i >= H - d`).
//!
//! One Euler step moves every index from `sigma_i` to `sigma_{i-d}`: the schedule shifted right
//! by `d`, so `[d, 2d)` are clean after it (the call's output). After the robot has executed `d`
//! actions the buffer slides by `d` and `d` fresh-noise rows are appended: the staircase is back
//! where it started. Each ramp index falls by `d / (H - 2d)` per call.
//!
//! Needs `H >= 2d + 1` (a ramp); a sampling call needs `d >= 1`. Training draws `d = 0` too
//! (`sigma_i = i / H`).

use crate::error::{invalid, Result};
use crate::sampling::SamplingPlan;

/// The staircase schedule of chunk size `horizon` (`H`) and stride `stride` (`d`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Staircase {
    horizon: usize,
    stride: usize,
}

impl Staircase {
    /// A staircase for chunks of `horizon` actions emitting `stride` per call; refuses
    /// `horizon < 2 * stride + 1`.
    pub fn new(horizon: usize, stride: usize) -> Result<Self> {
        if stride.checked_mul(2).is_none_or(|two_d| horizon <= two_d) {
            return invalid(format!(
                "the staircase needs H >= 2d + 1 (a ramp between the clean prefix and the noise), got H = {horizon}, d = {stride}"
            ));
        }
        if horizon > crate::schedule::MAX_TABLE {
            return invalid(format!("horizon H must be at most {}, got {horizon}", crate::schedule::MAX_TABLE));
        }
        Ok(Self { horizon, stride })
    }

    /// Chunk size `H`.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Stride `d`: actions each call finishes (and the robot executes while it runs).
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// `sigma_i` at index `i` (any `i`; negative positions are clean).
    fn sigma(&self, i: isize) -> f32 {
        let (h, d) = (self.horizon as isize, self.stride as isize);
        ((i - d) as f64 / (h - 2 * d) as f64).clamp(0.0, 1.0) as f32
    }

    /// The staircase before a call, `[H]`: `sigma_i` (see the module).
    pub fn timesteps(&self) -> Vec<f32> {
        (0..self.horizon as isize).map(|i| self.sigma(i)).collect()
    }

    /// Each index's flow time after the call's step, `[H]`: `sigma_{i-d}` for `i >= d`, 0 on
    /// the prefix.
    pub fn after_step(&self) -> Vec<f32> {
        let d = self.stride as isize;
        (0..self.horizon as isize).map(|i| if i < d { 0.0 } else { self.sigma(i - d) }).collect()
    }

    /// The plan of one steady call: one Euler step from [`timesteps`](Self::timesteps) (the
    /// buffer carried from the previous call, slid by `d`) to [`after_step`](Self::after_step).
    /// `[d, 2d)` are final after it; the rest is carried to the next call, so its finalize step
    /// is reported as 2 (not in this call). No early stop. Refuses `d = 0`.
    pub fn plan(&self) -> Result<SamplingPlan> {
        let (h, d) = (self.horizon, self.stride);
        if d < 1 {
            return invalid("a staircase call needs a stride d >= 1");
        }
        let table = [self.timesteps(), self.after_step()].concat();
        let finalize = (0..h)
            .map(|i| {
                if i < d {
                    0
                } else if i < 2 * d {
                    1
                } else {
                    2
                }
            })
            .collect();
        SamplingPlan::from_table(h, d, table, finalize, 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_a_staircase_without_a_ramp() {
        assert!(Staircase::new(8, 4).is_err());
        let ok = Staircase::new(9, 4).unwrap();
        assert_eq!((ok.horizon(), ok.stride()), (9, 4));
        assert!(Staircase::new(9, 0).unwrap().plan().is_err(), "a call needs d >= 1");
        assert_eq!(Staircase::new(3, 1).unwrap().plan().unwrap().finalize_steps(), &[0, 1, 2], "d = 1 is a call");
        assert!(Staircase::new(usize::MAX, usize::MAX / 2 + 1).is_err());
    }

    #[test]
    fn shape_of_the_staircase() {
        let s = Staircase::new(10, 2).unwrap();
        let t = s.timesteps();
        assert_eq!(&t[..3], &[0.0, 0.0, 0.0]);
        assert_eq!(&t[8..], &[1.0, 1.0]);
        for (k, &v) in t[2..9].iter().enumerate() {
            assert!((v - k as f32 / 6.0).abs() < 1e-6, "ramp at {}: {v}", k + 2);
        }
        let d0 = Staircase::new(4, 0).unwrap().timesteps();
        assert_eq!(d0, vec![0.0, 0.25, 0.5, 0.75]);
    }

    /// The fixed point (pi-R^2): after one step and a shift by d (the d executed actions
    /// dropped, d fresh-noise rows appended), the flow times are the staircase again.
    #[test]
    fn one_step_and_a_shift_by_d_is_the_identity() {
        for h in 3..=40 {
            for d in 1..=(h - 1) / 2 {
                let s = Staircase::new(h, d).unwrap();
                let after = s.after_step();
                let mut shifted = after[d..].to_vec();
                shifted.extend(std::iter::repeat_n(1.0, d));
                assert_eq!(shifted, s.timesteps(), "H={h} d={d}");
                assert!(after[..=2 * d].iter().all(|&v| v == 0.0), "[0, 2d] clean after the step");
                assert!(after[2 * d + 1..].iter().all(|&v| v > 0.0), "nothing else is clean");
            }
        }
    }

    #[test]
    fn a_call_finalizes_exactly_the_next_d() {
        let s = Staircase::new(12, 3).unwrap();
        let p = s.plan().unwrap();
        assert_eq!(p.num_steps(), 1);
        let f = p.finalize_steps();
        assert!(f[..3].iter().all(|&x| x == 0));
        assert!(f[3..6].iter().all(|&x| x == 1));
        assert!(f[6..].iter().all(|&x| x == 2));
        assert_eq!(p.tau(1).unwrap(), s.timesteps().as_slice());
        assert_eq!(p.tau(2).unwrap(), s.after_step().as_slice());
    }
}
