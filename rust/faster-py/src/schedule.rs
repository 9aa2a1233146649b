//! `faster._core.Schedule`: the Horizon-Aware and constant schedules of `faster_core::schedule`.

use faster_core as core;
use numpy::ndarray::Array2;
use numpy::prelude::*;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;

use crate::arrays::usize_arg;
use crate::errors::{raise, ErrorKind, OrRaise};

/// `(tau float32 [B, H], loss_mask bool [B, H])` of a training batch (Alg. 1).
type TrainingTimesteps<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<bool>>);

/// A timestep schedule (eq. 5 / supp2 / supp4). Construct it as `faster.HorizonAwareSchedule`,
/// `faster.ConstantSchedule` or `faster.DeadlineSchedule`.
#[pyclass(subclass, frozen, module = "faster._core")]
pub(crate) struct Schedule {
    pub(crate) inner: core::Schedule,
}

#[pymethods]
impl Schedule {
    #[new]
    #[pyo3(signature = (kind, horizon, steps, alpha=0.6, u0=None, *, dt_ctrl=None, t_vlm=None, t_ae=None, margin=0.0, execution_horizon=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        kind: &str,
        horizon: i64,
        steps: i64,
        alpha: f64,
        u0: Option<f64>,
        dt_ctrl: Option<f64>,
        t_vlm: Option<f64>,
        t_ae: Option<f64>,
        margin: f64,
        execution_horizon: Option<i64>,
    ) -> PyResult<Self> {
        let h = usize_arg(py, horizon, "horizon")?;
        let n = usize_arg(py, steps, "steps")?;
        let timed = [dt_ctrl.is_some(), t_vlm.is_some(), t_ae.is_some(), execution_horizon.is_some()];
        let inner = match kind {
            "has" | "constant" if timed.iter().any(|&t| t) => {
                return Err(raise(py, ErrorKind::InvalidArgument, format!("a {kind:?} schedule takes no timing")))
            }
            "has" => core::Schedule::horizon_aware(h, n, alpha, u0),
            "constant" => core::Schedule::constant(h, n),
            "deadline" => {
                let (Some(dt_ctrl), Some(t_vlm), Some(t_ae), Some(s)) = (dt_ctrl, t_vlm, t_ae, execution_horizon)
                else {
                    return Err(raise(
                        py,
                        ErrorKind::InvalidArgument,
                        "a 'deadline' schedule needs dt_ctrl, t_vlm, t_ae and execution_horizon",
                    ));
                };
                let s = usize_arg(py, s, "execution_horizon")?;
                let timing = core::DeadlineTiming { dt_ctrl, t_vlm, t_ae, margin, execution_horizon: s };
                core::Schedule::deadline(h, n, alpha, u0, timing)
            }
            other => {
                return Err(raise(
                    py,
                    ErrorKind::InvalidArgument,
                    format!("schedule kind must be 'has', 'constant' or 'deadline', got {other:?}"),
                ))
            }
        }
        .or_raise()?;
        Ok(Self { inner })
    }

    /// Prediction horizon H.
    #[getter]
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    /// Number of Euler steps N.
    #[getter]
    fn steps(&self) -> usize {
        self.inner.steps()
    }
    /// "has", "constant" or "deadline".
    #[getter]
    fn kind(&self) -> &'static str {
        match self.inner.kind() {
            core::ScheduleKind::HorizonAware { .. } => "has",
            core::ScheduleKind::Constant => "constant",
            core::ScheduleKind::Deadline { .. } => "deadline",
        }
    }
    /// HAS shape exponent alpha (None for the constant schedule).
    #[getter]
    fn alpha(&self) -> Option<f64> {
        match self.inner.kind() {
            core::ScheduleKind::HorizonAware { alpha, .. } | core::ScheduleKind::Deadline { alpha, .. } => Some(alpha),
            core::ScheduleKind::Constant => None,
        }
    }
    /// Hit time of the first valid action under HAS, u_d (None for the constant schedule).
    #[getter]
    fn u0(&self) -> Option<f64> {
        match self.inner.kind() {
            core::ScheduleKind::HorizonAware { u0, .. } | core::ScheduleKind::Deadline { u0, .. } => Some(u0),
            core::ScheduleKind::Constant => None,
        }
    }
    /// A deadline schedule's timing as a dict (dt_ctrl, t_vlm, t_ae, margin, execution_horizon); None otherwise.
    #[getter]
    fn timing<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, pyo3::types::PyDict>>> {
        let core::ScheduleKind::Deadline { timing: t, .. } = self.inner.kind() else { return Ok(None) };
        let d = pyo3::types::PyDict::new(py);
        d.set_item("dt_ctrl", t.dt_ctrl)?;
        d.set_item("t_vlm", t.t_vlm)?;
        d.set_item("t_ae", t.t_ae)?;
        d.set_item("margin", t.margin)?;
        d.set_item("execution_horizon", t.execution_horizon)?;
        Ok(Some(d))
    }

    /// Global progress rho^j = (N - j + 1) / N for j = 1..N+1.
    fn rho(&self, j: i64) -> PyResult<f64> {
        let j = usize::try_from(j).unwrap_or(0);
        self.inner.rho(j).or_raise()
    }

    /// Hit times u_i, float64 [H] (eq. supp2); 1.0 on the prefix.
    #[pyo3(signature = (delay=0))]
    fn hit_times<'py>(&self, py: Python<'py>, delay: i64) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let d = usize_arg(py, delay, "delay")?;
        Ok(self.inner.hit_times(d).or_raise()?.into_pyarray(py))
    }

    /// Local timesteps tau_i at global progress rho, float32 [H] (eq. supp4).
    #[pyo3(signature = (rho, delay=0))]
    fn local_timesteps<'py>(&self, py: Python<'py>, rho: f64, delay: i64) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let d = usize_arg(py, delay, "delay")?;
        Ok(self.inner.local_timesteps(rho, d).or_raise()?.into_pyarray(py))
    }

    /// The table of local timesteps tau^j (eq. supp4) for j = 1..N+1, float32 [N+1, H]; row k holds tau^{k+1}.
    #[pyo3(signature = (delay=0))]
    fn timestep_table<'py>(&self, py: Python<'py>, delay: i64) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let d = usize_arg(py, delay, "delay")?;
        let table = self.inner.timestep_table(d).or_raise()?;
        let arr = Array2::from_shape_vec((self.inner.steps() + 1, self.inner.horizon()), table)
            .map_err(|e| raise(py, ErrorKind::Shape, e.to_string()))?;
        Ok(arr.into_pyarray(py))
    }

    /// The Euler step (1-based) after which each index is final, int64 [H]; 0 on the prefix.
    #[pyo3(signature = (delay=0))]
    fn finalize_steps<'py>(&self, py: Python<'py>, delay: i64) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let d = usize_arg(py, delay, "delay")?;
        let f: Vec<i64> = self.inner.finalize_steps(d).or_raise()?.into_iter().map(|x| x as i64).collect();
        Ok(f.into_pyarray(py))
    }

    /// Early stop: Euler steps until every index in [delay, delay + horizon - 1] is final.
    fn steps_to_finalize(&self, py: Python<'_>, delay: i64, horizon: i64) -> PyResult<usize> {
        let d = usize_arg(py, delay, "delay")?;
        let s = usize_arg(py, horizon, "horizon")?;
        self.inner.steps_to_finalize(d, s).or_raise()
    }

    /// Training timesteps (Alg. 1) from float64 rho [B], int64 delay [B] and bool use_has [B]:
    /// returns (tau float32 [B, H], loss_mask bool [B, H]). `faster.HorizonAwareSchedule`
    /// wraps this with broadcasting and conversion.
    fn _training_timesteps<'py>(
        &self,
        py: Python<'py>,
        rho: numpy::PyReadonlyArray1<'py, f64>,
        delay: numpy::PyReadonlyArray1<'py, i64>,
        use_has: numpy::PyReadonlyArray1<'py, bool>,
    ) -> PyResult<TrainingTimesteps<'py>> {
        let h = self.inner.horizon();
        let rho = rho.as_array().to_vec();
        let b = rho.len();
        let delay = delay.as_array().iter().map(|&d| usize_arg(py, d, "delay")).collect::<PyResult<Vec<usize>>>()?;
        let flags = use_has.as_array().to_vec();
        let mut tau = vec![0.0f32; b * h];
        let mut mask = vec![false; b * h];
        self.inner.training_timesteps_into(&rho, &delay, &flags, &mut tau, &mut mask).or_raise()?;
        let tau = Array2::from_shape_vec((b, h), tau).map_err(|e| raise(py, ErrorKind::Shape, e.to_string()))?;
        let mask = Array2::from_shape_vec((b, h), mask).map_err(|e| raise(py, ErrorKind::Shape, e.to_string()))?;
        Ok((tau.into_pyarray(py), mask.into_pyarray(py)))
    }

    fn __repr__(&self) -> String {
        match self.inner.kind() {
            core::ScheduleKind::HorizonAware { alpha, u0 } => format!(
                "HorizonAwareSchedule(horizon={}, steps={}, alpha={alpha}, u0={u0})",
                self.inner.horizon(),
                self.inner.steps()
            ),
            core::ScheduleKind::Constant => {
                format!("ConstantSchedule(horizon={}, steps={})", self.inner.horizon(), self.inner.steps())
            }
            core::ScheduleKind::Deadline { alpha, u0, timing: t } => format!(
                "DeadlineSchedule(horizon={}, steps={}, alpha={alpha}, u0={u0}, dt_ctrl={}, t_vlm={}, t_ae={}, \
                 margin={}, execution_horizon={})",
                self.inner.horizon(),
                self.inner.steps(),
                t.dt_ctrl,
                t.t_vlm,
                t.t_ae,
                t.margin,
                t.execution_horizon
            ),
        }
    }
}

/// pi-R^2's staircase (`faster_core::staircase`) for each delay of int64 `delay` [B], chunk
/// size `horizon`: float32 [B, H], `clamp((i - d) / (H - 2d), 0, 1)` per row. Needs
/// `H >= 2d + 1` for every row (d = 0 included: `i / H`).
#[pyfunction]
pub(crate) fn staircase_timesteps<'py>(
    py: Python<'py>,
    horizon: i64,
    delay: numpy::PyReadonlyArray1<'py, i64>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let h = usize_arg(py, horizon, "horizon")?;
    let delays = delay.as_array().iter().map(|&d| usize_arg(py, d, "delay")).collect::<PyResult<Vec<usize>>>()?;
    let mut out = Vec::with_capacity(delays.len() * h);
    for &d in &delays {
        out.extend(core::Staircase::new(h, d).or_raise()?.timesteps());
    }
    let arr = Array2::from_shape_vec((delays.len(), h), out).map_err(|e| raise(py, ErrorKind::Shape, e.to_string()))?;
    Ok(arr.into_pyarray(py))
}
