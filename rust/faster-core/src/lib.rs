//! `faster-core`: the exact, allocation-light bookkeeping behind FASTER
//! ("FASTER: Rethinking Real-Time Flow VLAs").
//!
//! * [`schedule`]: hit times (eq. 5 / supp2), local timesteps (eq. supp4), the timestep table,
//!   finalize steps, early-stop step counts and training timesteps (Alg. 1).
//! * [`euler`]: the per-index Euler update with prefix conditioning (eq. 3, Alg. 2), for one
//!   chunk or a batch of chunks.
//! * [`sampling`]: one sampling call's plan and state: dispatch decisions and early stop (Alg. 2).
//! * [`staircase`]: pi-R^2's staircase of flow times, a fixed point of the execution shift (a
//!   baseline of the benchmark: one Euler step per call finishes the next `d` actions).
//! * [`buffer`]: the lock-free action buffer between a receiver and a fixed-rate control thread.
//!
//! Flow time follows openpi: `tau = 1` is noise, `tau = 0` the clean action. No pyo3 here; the
//! binding crate `faster-py` exposes this crate to Python as `faster._core`.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod buffer;
pub mod error;
pub mod euler;
pub mod sampling;
pub mod schedule;
pub mod staircase;

pub use buffer::{action_buffer, ActionConsumer, ActionProducer};
pub use error::{Error, Result};
pub use euler::{apply_prefix, euler_step, euler_step_batch, BatchPrefix};
pub use sampling::{SamplingPlan, SamplingRun};
pub use schedule::{DeadlineTiming, Schedule, ScheduleKind, HIT_TOLERANCE, MAX_TABLE};
pub use staircase::Staircase;
