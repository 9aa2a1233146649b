//! `faster._core`: the thin pyo3 layer over `faster-core`.
//!
//! Every core error goes through [`to_pyerr`] into the exception classes of `faster.errors`
//! (rooted at `faster.FasterError`). Inputs are checked here for type, dtype, contiguity and
//! shape before the core sees them; the core checks values. Work per call is microseconds, so
//! the GIL is held throughout (releasing it would cost more than the work).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use faster_core as core;
use numpy::ndarray::Array2;
use numpy::prelude::*;
use numpy::{PyArray1, PyArray2, PyArrayDyn, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::PyList;

// ---------------------------------------------------------------------------------------------
// Errors

/// Raises `faster.errors.<name>(message)`.
fn raise(py: Python<'_>, name: &str, message: String) -> PyErr {
    static ERRORS: PyOnceLock<Py<PyModule>> = PyOnceLock::new();
    let module = ERRORS.get_or_try_init(py, || py.import("faster.errors").map(Bound::unbind));
    match module.and_then(|m| m.bind(py).getattr(name)) {
        Ok(cls) => match cls.call1((message.clone(),)) {
            Ok(exc) => PyErr::from_value(exc),
            Err(e) => e,
        },
        // faster.errors could not be imported (a broken install): still say what went wrong.
        Err(_) => PyException::new_err(message),
    }
}

/// The one mapping from the core's error enum to Python exception classes.
fn to_pyerr(e: core::Error) -> PyErr {
    let name = match &e {
        core::Error::InvalidArgument(_) => "InvalidArgumentError",
        core::Error::Shape { .. } => "ShapeError",
        core::Error::NonFinite { .. } => "NonFiniteError",
        core::Error::BufferFull { .. } | core::Error::StepTooFarAhead { .. } => "BufferFullError",
        core::Error::InvalidState(_) => "StateError",
    };
    Python::attach(|py| raise(py, name, e.to_string()))
}

trait OrRaise<T> {
    fn or_raise(self) -> PyResult<T>;
}
impl<T> OrRaise<T> for core::Result<T> {
    fn or_raise(self) -> PyResult<T> {
        self.map_err(to_pyerr)
    }
}

// ---------------------------------------------------------------------------------------------
// Arrays

/// Turns `obj` into an ndarray: numpy arrays pass through; CPU torch tensors and other objects
/// with `__array__` go through `numpy.asarray` (which shares a CPU tensor's memory).
fn as_ndarray<'py>(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Bound<'py, PyUntypedArray>> {
    let py = obj.py();
    if let Ok(arr) = obj.cast::<PyUntypedArray>() {
        return Ok(arr.clone());
    }
    if let Ok(device) = obj.getattr("device") {
        let kind = device.getattr("type").and_then(|t| t.extract::<String>()).unwrap_or_default();
        if !kind.is_empty() && kind != "cpu" {
            return Err(raise(
                py,
                "DTypeError",
                format!("{what} is a tensor on device '{kind}'; the Rust core works on CPU memory (on a GPU apply SamplingRun.dtau() with torch)"),
            ));
        }
        if obj.getattr("requires_grad").and_then(|r| r.extract::<bool>()).unwrap_or(false) {
            return Err(raise(py, "DTypeError", format!("{what} requires grad; pass tensor.detach()")));
        }
    }
    if obj.hasattr("__array__")? {
        let np = py.import("numpy")?;
        if let Ok(arr) =
            np.call_method1("asarray", (obj,)).and_then(|a| a.cast_into::<PyUntypedArray>().map_err(Into::into))
        {
            return Ok(arr);
        }
    }
    Err(raise(
        py,
        "DTypeError",
        format!("{what} must be a numpy array or a CPU torch tensor, got {}", obj.get_type().name()?),
    ))
}

fn dtype_str(arr: &Bound<'_, PyUntypedArray>) -> String {
    arr.dtype().str().map(|s| s.to_string()).unwrap_or_else(|_| "?".into())
}

/// A C-contiguous float32 array of any rank, borrowed read-only.
fn f32_in<'py>(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let arr = as_ndarray(obj, what)?;
    let py = obj.py();
    let Ok(typed) = arr.cast::<PyArrayDyn<f32>>() else {
        return Err(raise(py, "DTypeError", format!("{what} must have dtype float32, got {}", dtype_str(&arr))));
    };
    if !arr.is_c_contiguous() {
        return Err(raise(
            py,
            "DTypeError",
            format!("{what} must be C-contiguous (use numpy.ascontiguousarray or tensor.contiguous())"),
        ));
    }
    Ok(typed.clone())
}

fn shape_of(arr: &Bound<'_, PyArrayDyn<f32>>) -> Vec<usize> {
    arr.shape().to_vec()
}

fn shape_err(py: Python<'_>, what: &str, expected: String, got: &[usize]) -> PyErr {
    raise(py, "ShapeError", format!("{what}: expected shape {expected}, got {got:?}"))
}

fn with_slice<R>(arr: &Bound<'_, PyArrayDyn<f32>>, what: &str, f: impl FnOnce(&[f32]) -> PyResult<R>) -> PyResult<R> {
    let py = arr.py();
    let ro = arr.try_readonly().map_err(|e| raise(py, "DTypeError", format!("{what}: {e}")))?;
    let s = ro.as_slice().map_err(|e| raise(py, "DTypeError", format!("{what}: {e}")))?;
    f(s)
}

fn with_slice_mut<R>(
    arr: &Bound<'_, PyArrayDyn<f32>>,
    what: &str,
    f: impl FnOnce(&mut [f32]) -> PyResult<R>,
) -> PyResult<R> {
    let py = arr.py();
    let mut rw = arr
        .try_readwrite()
        .map_err(|e| raise(py, "DTypeError", format!("{what} must be a writable array not borrowed elsewhere: {e}")))?;
    let s = rw.as_slice_mut().map_err(|e| raise(py, "DTypeError", format!("{what}: {e}")))?;
    f(s)
}

fn usize_arg(py: Python<'_>, value: i64, what: &str) -> PyResult<usize> {
    usize::try_from(value).map_err(|_| raise(py, "InvalidArgumentError", format!("{what} must be >= 0, got {value}")))
}

// ---------------------------------------------------------------------------------------------
// Schedules

/// A timestep schedule (eq. 5 / supp2 / supp4). Construct it as `faster.HorizonAwareSchedule`
/// or `faster.ConstantSchedule`.
#[pyclass(subclass, frozen, module = "faster._core")]
struct Schedule {
    inner: core::Schedule,
}

#[pymethods]
impl Schedule {
    #[new]
    #[pyo3(signature = (kind, horizon, steps, alpha=0.6, u0=None))]
    fn new(py: Python<'_>, kind: &str, horizon: i64, steps: i64, alpha: f64, u0: Option<f64>) -> PyResult<Self> {
        let h = usize_arg(py, horizon, "horizon")?;
        let n = usize_arg(py, steps, "steps")?;
        let inner = match kind {
            "has" => core::Schedule::horizon_aware(h, n, alpha, u0),
            "constant" => core::Schedule::constant(h, n),
            other => {
                return Err(raise(
                    py,
                    "InvalidArgumentError",
                    format!("schedule kind must be 'has' or 'constant', got {other:?}"),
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
    /// "has" or "constant".
    #[getter]
    fn kind(&self) -> &'static str {
        match self.inner.kind() {
            core::ScheduleKind::HorizonAware { .. } => "has",
            core::ScheduleKind::Constant => "constant",
        }
    }
    /// HAS shape exponent alpha (None for the constant schedule).
    #[getter]
    fn alpha(&self) -> Option<f64> {
        match self.inner.kind() {
            core::ScheduleKind::HorizonAware { alpha, .. } => Some(alpha),
            core::ScheduleKind::Constant => None,
        }
    }
    /// Hit time of the first valid action, u_d (None for the constant schedule).
    #[getter]
    fn u0(&self) -> Option<f64> {
        match self.inner.kind() {
            core::ScheduleKind::HorizonAware { u0, .. } => Some(u0),
            core::ScheduleKind::Constant => None,
        }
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
            .map_err(|e| raise(py, "ShapeError", e.to_string()))?;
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
    ) -> PyResult<(Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<bool>>)> {
        let h = self.inner.horizon();
        let rho = rho.as_array().to_vec();
        let b = rho.len();
        let delay = delay.as_array().iter().map(|&d| usize_arg(py, d, "delay")).collect::<PyResult<Vec<usize>>>()?;
        let flags = use_has.as_array().to_vec();
        let mut tau = vec![0.0f32; b * h];
        let mut mask = vec![false; b * h];
        self.inner.training_timesteps_into(&rho, &delay, &flags, &mut tau, &mut mask).or_raise()?;
        let tau = Array2::from_shape_vec((b, h), tau).map_err(|e| raise(py, "ShapeError", e.to_string()))?;
        let mask = Array2::from_shape_vec((b, h), mask).map_err(|e| raise(py, "ShapeError", e.to_string()))?;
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
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Euler step and the sampling run

/// Shape checks shared by the Euler entry points: x and v are [H, D] or [B, H, D]; the prefix is
/// [d, D] (shared by the batch) or [B, d, D]. Returns (batch, D).
fn check_xv(py: Python<'_>, xs: &[usize], vs: &[usize], h: usize) -> PyResult<(usize, usize)> {
    let (b, hh, d) = match xs {
        [hh, d] => (1, *hh, *d),
        [b, hh, d] => (*b, *hh, *d),
        _ => return Err(shape_err(py, "actions x", format!("[H={h}, D] or [B, H={h}, D]"), xs)),
    };
    if hh != h {
        return Err(shape_err(py, "actions x", format!("[.., H={h}, D]"), xs));
    }
    if vs != xs {
        return Err(shape_err(py, "velocity v", format!("{xs:?} (the shape of x)"), vs));
    }
    Ok((b, d))
}

fn euler_batch(
    py: Python<'_>,
    x: &Bound<'_, PyAny>,
    v: &Bound<'_, PyAny>,
    dtau: &[f32],
    prefix: Option<&Bound<'_, PyAny>>,
    delay: Option<usize>,
) -> PyResult<()> {
    let h = dtau.len();
    let xa = f32_in(x, "actions x")?;
    let va = f32_in(v, "velocity v")?;
    let (b, dim) = check_xv(py, &shape_of(&xa), &shape_of(&va), h)?;
    let pa = prefix.map(|p| f32_in(p, "action prefix")).transpose()?;
    let prefix_rows = match &pa {
        None => None,
        Some(p) => {
            let ps = shape_of(p);
            let rows = match ps.as_slice() {
                [r, dd] if *dd == dim => *r,
                [bb, r, dd] if *dd == dim && *bb == b && xa.ndim() == 3 => *r,
                _ => return Err(shape_err(py, "action prefix", format!("[d, D={dim}] or [B={b}, d, D={dim}]"), &ps)),
            };
            if let Some(d) = delay {
                if rows != d {
                    return Err(shape_err(py, "action prefix", format!("[d={d}, D={dim}] (d = the run's delay)"), &ps));
                }
            }
            Some((rows, ps.len() == 3))
        }
    };
    let per = h * dim;
    with_slice(&va, "velocity v", |vs| {
        core::error::check_finite("velocity", vs).or_raise()?;
        let run = |xs: &mut [f32], ps: Option<&[f32]>| -> PyResult<()> {
            for k in 0..b {
                let p = match (ps, prefix_rows) {
                    (Some(p), Some((rows, true))) => Some(&p[k * rows * dim..(k + 1) * rows * dim]),
                    (Some(p), Some((_, false))) => Some(p),
                    _ => None,
                };
                core::euler_step(&mut xs[k * per..(k + 1) * per], &vs[k * per..(k + 1) * per], dtau, dim, p)
                    .or_raise()?;
            }
            Ok(())
        };
        match &pa {
            Some(p) => with_slice(p, "action prefix", |ps| {
                core::error::check_finite("action prefix", ps).or_raise()?;
                with_slice_mut(&xa, "actions x", |xs| run(xs, Some(ps)))
            }),
            None => with_slice_mut(&xa, "actions x", |xs| run(xs, None)),
        }
    })
}

/// One Euler step in place: x += v * dtau per index (eq. 3), then the prefix rows := prefix.
/// x, v: float32 [H, D] or [B, H, D]; dtau: float32 [H]; prefix: float32 [d, D] or [B, d, D].
#[pyfunction]
#[pyo3(signature = (x, v, dtau, prefix=None))]
fn euler_step(
    py: Python<'_>,
    x: &Bound<'_, PyAny>,
    v: &Bound<'_, PyAny>,
    dtau: &Bound<'_, PyAny>,
    prefix: Option<&Bound<'_, PyAny>>,
) -> PyResult<()> {
    let da = f32_in(dtau, "dtau")?;
    if da.ndim() != 1 {
        return Err(shape_err(py, "dtau", "[H]".into(), &shape_of(&da)));
    }
    let dt = with_slice(&da, "dtau", |s| Ok(s.to_vec()))?;
    core::error::check_finite("dtau", &dt).or_raise()?;
    euler_batch(py, x, v, &dt, prefix, None)
}

/// Raises NonFiniteError (naming `what` and the first bad flat index) unless every value of the
/// C-contiguous float32 array `x` is finite. A few hundred ns where numpy's isfinite costs us.
#[pyfunction]
#[pyo3(signature = (x, what="array"))]
fn check_finite(x: &Bound<'_, PyAny>, what: &str) -> PyResult<()> {
    let xa = f32_in(x, what)?;
    with_slice(&xa, what, |xs| {
        if let Err(core::Error::NonFinite { index, .. }) = core::error::check_finite("array", xs) {
            return Err(raise(x.py(), "NonFiniteError", format!("{what} holds NaN or inf (first at flat index {index})")));
        }
        Ok(())
    })
}

/// The state of one sampling call (Alg. 2): the timesteps to feed the network at each step, the
/// Euler update, which actions become final after each step, and the early stop.
#[pyclass(module = "faster._core")]
struct SamplingRun {
    inner: core::SamplingRun,
}

#[pymethods]
impl SamplingRun {
    /// Plans a run of `schedule` with prefix length `delay`; with `horizon=s` it stops after the
    /// step that finalizes [delay, delay + s - 1] (early stop).
    #[new]
    #[pyo3(signature = (schedule, delay=0, horizon=None))]
    fn new(py: Python<'_>, schedule: PyRef<'_, Schedule>, delay: i64, horizon: Option<i64>) -> PyResult<Self> {
        let d = usize_arg(py, delay, "delay")?;
        let s = horizon.map(|s| usize_arg(py, s, "horizon")).transpose()?;
        let plan = core::SamplingPlan::new(&schedule.inner, d, s).or_raise()?;
        Ok(Self { inner: core::SamplingRun::new(plan) })
    }

    /// Prefix length d.
    #[getter]
    fn delay(&self) -> usize {
        self.inner.plan().delay()
    }
    /// Prediction horizon H.
    #[getter]
    fn chunk_horizon(&self) -> usize {
        self.inner.plan().horizon()
    }
    /// Execution horizon s, or None without early stop.
    #[getter]
    fn execution_horizon(&self) -> Option<usize> {
        self.inner.plan().execution_horizon()
    }
    /// Euler steps this run takes (N, or fewer after an early stop).
    #[getter]
    fn num_steps(&self) -> usize {
        self.inner.plan().num_steps()
    }
    /// The step the next call runs (1-based).
    #[getter]
    fn next_step(&self) -> usize {
        self.inner.next_step()
    }
    /// Whether every index of the execution horizon is final.
    #[getter]
    fn done(&self) -> bool {
        self.inner.is_done()
    }
    /// Finalize step of each index, int64 [H] (0 on the prefix).
    fn finalize_steps<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        let f: Vec<i64> = self.inner.plan().finalize_steps().iter().map(|&x| x as i64).collect();
        f.into_pyarray(py)
    }
    /// Local timesteps tau^j to feed the network at the next step, float32 [H].
    fn tau<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<f32>>> {
        Ok(PyArray1::from_slice(py, self.inner.current_tau().or_raise()?))
    }
    /// Euler increment tau^{j+1} - tau^j of the next step, float32 [H] (for device-side updates).
    fn dtau<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray1<f32>>> {
        Ok(PyArray1::from_slice(py, self.inner.current_dtau().or_raise()?))
    }
    /// Marks the next step done (after a device-side update) and returns the indices that
    /// became final with it, in index order.
    fn advance<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let new = self.inner.advance().or_raise()?;
        PyList::new(py, new)
    }
    /// One Euler step in place on a CPU buffer x (float32 [H, D] or [B, H, D]) with velocity v of
    /// the same shape, holding the prefix rows (float32 [d, D] or [B, d, D]); returns the indices
    /// that became final. On error nothing changes.
    #[pyo3(signature = (x, v, prefix=None))]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        x: &Bound<'py, PyAny>,
        v: &Bound<'py, PyAny>,
        prefix: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyList>> {
        let delay = self.inner.plan().delay();
        euler_batch(py, x, v, self.inner.current_dtau().or_raise()?, prefix, Some(delay))?;
        self.advance(py)
    }
}

// ---------------------------------------------------------------------------------------------
// The action buffer

static NEXT_THREAD: AtomicU64 = AtomicU64::new(1);
thread_local! {
    static THREAD_TOKEN: u64 = NEXT_THREAD.fetch_add(1, Ordering::Relaxed);
}

/// One half of the buffer, bound to the first thread that uses it. The mutex is never contended
/// by correct use (only the owner thread gets past the owner check); it makes the half `Sync`
/// without unsafe code, and `try_lock` means a call never waits.
struct Side<T> {
    name: &'static str,
    owner: AtomicU64,
    inner: Mutex<T>,
}

impl<T> Side<T> {
    fn new(name: &'static str, inner: T) -> Self {
        Self { name, owner: AtomicU64::new(0), inner: Mutex::new(inner) }
    }

    fn with<R>(&self, py: Python<'_>, f: impl FnOnce(&mut T) -> PyResult<R>) -> PyResult<R> {
        let me = THREAD_TOKEN.with(|t| *t);
        // The owner's own calls (every control tick) take the plain load; only a claim pays the CAS.
        let owner = self.owner.load(Ordering::Acquire);
        let claimed = owner == me
            || (owner == 0 && self.owner.compare_exchange(0, me, Ordering::AcqRel, Ordering::Acquire).is_ok());
        if !claimed {
            return Err(raise(
                py,
                "ConcurrencyError",
                format!(
                    "the {} side of this ActionBuffer belongs to another thread: one thread may put and one may take (call release_{}() on the old thread's behalf to hand it over)",
                    self.name, self.name
                ),
            ));
        }
        let mut guard = self.inner.try_lock().map_err(|_| {
            raise(
                py,
                "ConcurrencyError",
                format!("the {} side of this ActionBuffer is in use by another thread", self.name),
            )
        })?;
        f(&mut guard)
    }

    fn release(&self) {
        self.owner.store(0, Ordering::Release);
    }
}

/// The lock-free action buffer between a receiving thread (`put`) and a fixed-rate control
/// thread (`take`), keyed by absolute control step; see `faster_core::buffer` for its invariants.
#[pyclass(subclass, frozen, module = "faster._core")]
struct ActionBuffer {
    producer: Side<core::ActionProducer>,
    consumer: Side<core::ActionConsumer>,
    action_dim: usize,
    capacity: usize,
}

fn step_arg(py: Python<'_>, step: i64) -> PyResult<u64> {
    u64::try_from(step).map_err(|_| raise(py, "InvalidArgumentError", format!("step must be >= 0, got {step}")))
}

impl ActionBuffer {
    /// A fresh [D] array filled by `read` (take or peek) on the consumer side, or None.
    fn read_step<'py>(
        &self,
        py: Python<'py>,
        step: i64,
        read: impl FnOnce(&mut core::ActionConsumer, u64, &mut [f32]) -> core::Result<bool>,
    ) -> PyResult<Option<Bound<'py, PyArray1<f32>>>> {
        let step = step_arg(py, step)?;
        let out = PyArray1::<f32>::zeros(py, self.action_dim, false);
        let found = {
            let mut rw = out.readwrite();
            let s = rw.as_slice_mut().map_err(|e| raise(py, "DTypeError", e.to_string()))?;
            self.consumer.with(py, |c| read(c, step, s).or_raise())?
        };
        Ok(found.then_some(out))
    }
}

#[pymethods]
impl ActionBuffer {
    #[new]
    #[pyo3(signature = (action_dim, capacity=1024))]
    fn new(py: Python<'_>, action_dim: i64, capacity: i64) -> PyResult<Self> {
        let dim = usize_arg(py, action_dim, "action_dim")?;
        let cap = usize_arg(py, capacity, "capacity")?;
        let (tx, rx) = core::action_buffer(dim, cap).or_raise()?;
        Ok(Self {
            producer: Side::new("producer", tx),
            consumer: Side::new("consumer", rx),
            action_dim: dim,
            capacity: cap,
        })
    }

    /// Action dimension D.
    #[getter]
    fn action_dim(&self) -> usize {
        self.action_dim
    }
    /// Steps the buffer holds.
    #[getter]
    fn capacity(&self) -> usize {
        self.capacity
    }

    /// Producer side: stores the action (float32 [D]) for control step `step`, replacing any
    /// earlier one. Returns False if the step is already behind the consumer (dropped).
    /// Raises BufferFullError when the consumer has not drained enough, or the step lies
    /// `capacity` or more steps ahead of it.
    fn put(&self, py: Python<'_>, step: i64, action: &Bound<'_, PyAny>) -> PyResult<bool> {
        let step = step_arg(py, step)?;
        let a = f32_in(action, "action")?;
        if a.ndim() != 1 || a.shape()[0] != self.action_dim {
            return Err(shape_err(py, "action", format!("[D={}]", self.action_dim), a.shape()));
        }
        with_slice(&a, "action", |s| self.producer.with(py, |p| p.put(step, s).or_raise()))
    }

    /// Producer side: stores n consecutive actions (float32 [n, D]) for steps first_step ..
    /// first_step + n - 1 in one commit (the consumer sees all or none). Returns how many were
    /// stored (steps behind the consumer are skipped).
    fn put_many(&self, py: Python<'_>, first_step: i64, actions: &Bound<'_, PyAny>) -> PyResult<usize> {
        let step = step_arg(py, first_step)?;
        let a = f32_in(actions, "actions")?;
        if a.ndim() != 2 || a.shape()[1] != self.action_dim {
            return Err(shape_err(py, "actions", format!("[n, D={}]", self.action_dim), a.shape()));
        }
        with_slice(&a, "actions", |s| self.producer.with(py, |p| p.put_many(step, s).or_raise()))
    }

    /// Consumer side: the action for control step `step` (float32 [D]), or None if there is none.
    /// Never blocks. Entries for earlier steps are dropped; steps must not go backwards.
    fn take<'py>(&self, py: Python<'py>, step: i64) -> PyResult<Option<Bound<'py, PyArray1<f32>>>> {
        self.read_step(py, step, |c, step, out| c.take(step, out))
    }

    /// Consumer side: the action held for `step` (float32 [D]) without moving the floor, or None.
    fn peek<'py>(&self, py: Python<'py>, step: i64) -> PyResult<Option<Bound<'py, PyArray1<f32>>>> {
        self.read_step(py, step, |c, step, out| c.peek(step, out))
    }

    /// Consumer side: the number of actions held for the current step and later.
    fn pending(&self, py: Python<'_>) -> PyResult<usize> {
        self.consumer.with(py, |c| Ok(c.pending()))
    }

    /// Consumer side: the last step asked for with take().
    fn floor(&self, py: Python<'_>) -> PyResult<u64> {
        self.consumer.with(py, |c| Ok(c.floor()))
    }

    /// Frees the producer side so that another thread may claim it with its next put().
    fn release_producer(&self) {
        self.producer.release();
    }
    /// Frees the consumer side so that another thread may claim it with its next take().
    fn release_consumer(&self) {
        self.consumer.release();
    }

    fn __repr__(&self) -> String {
        format!("ActionBuffer(action_dim={}, capacity={})", self.action_dim, self.capacity)
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Schedule>()?;
    m.add_class::<SamplingRun>()?;
    m.add_class::<ActionBuffer>()?;
    m.add_function(wrap_pyfunction!(euler_step, m)?)?;
    m.add_function(wrap_pyfunction!(check_finite, m)?)?;
    m.add("HIT_TOLERANCE", core::HIT_TOLERANCE)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
