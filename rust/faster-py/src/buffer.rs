//! `faster._core.ActionBuffer`: the lock-free action buffer of `faster_core::buffer`, with each
//! half bound to one thread at run time.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use faster_core as core;
use numpy::prelude::*;
use numpy::PyArray1;
use pyo3::prelude::*;

use crate::arrays::{f32_in, shape_err, usize_arg, with_slice};
use crate::errors::{raise, ErrorKind, OrRaise};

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
                ErrorKind::Concurrency,
                format!(
                    "the {} side of this ActionBuffer belongs to another thread: one thread may put and one may take (call release_{}() on the old thread's behalf to hand it over)",
                    self.name, self.name
                ),
            ));
        }
        let mut guard = self.inner.try_lock().map_err(|_| {
            raise(
                py,
                ErrorKind::Concurrency,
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
pub(crate) struct ActionBuffer {
    producer: Side<core::ActionProducer>,
    consumer: Side<core::ActionConsumer>,
    action_dim: usize,
    capacity: usize,
}

fn step_arg(py: Python<'_>, step: i64) -> PyResult<u64> {
    u64::try_from(step).map_err(|_| raise(py, ErrorKind::InvalidArgument, format!("step must be >= 0, got {step}")))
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
            let s = rw.as_slice_mut().map_err(|e| raise(py, ErrorKind::DType, e.to_string()))?;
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
