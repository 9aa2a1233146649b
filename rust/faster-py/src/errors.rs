//! The one mapping from the core's error enum (and the binding's own checks) to the exception
//! classes of `faster.errors`, rooted at `faster.FasterError`.
//!
//! The classes are looked up once per interpreter, on the first error raised (so loading the
//! extension never imports Python code), and cached in a [`PyOnceLock`]; every call site names
//! an [`ErrorKind`], never a string.

use faster_core as core;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::PyType;

use crate::arrays::{f32_in, with_slice};

/// The `faster.errors` classes the binding raises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ErrorKind {
    /// `InvalidArgumentError` (also a `ValueError`).
    InvalidArgument,
    /// `ShapeError`.
    Shape,
    /// `DTypeError` (also a `TypeError`): wrong dtype, not contiguous or writable, not an array.
    DType,
    /// `NonFiniteError`.
    NonFinite,
    /// `BufferFullError`.
    BufferFull,
    /// `StateError` (also a `RuntimeError`).
    State,
    /// `ConcurrencyError`: a single-producer / single-consumer half used from a second thread.
    Concurrency,
}

impl ErrorKind {
    /// The class a core error is raised as.
    pub(crate) fn of(e: &core::Error) -> Self {
        match e {
            core::Error::InvalidArgument(_) => Self::InvalidArgument,
            core::Error::Shape { .. } => Self::Shape,
            core::Error::NonFinite { .. } => Self::NonFinite,
            core::Error::BufferFull { .. } | core::Error::StepTooFarAhead { .. } => Self::BufferFull,
            core::Error::InvalidState(_) => Self::State,
        }
    }

    /// The class's name in `faster.errors`.
    pub(crate) const fn class_name(self) -> &'static str {
        match self {
            Self::InvalidArgument => "InvalidArgumentError",
            Self::Shape => "ShapeError",
            Self::DType => "DTypeError",
            Self::NonFinite => "NonFiniteError",
            Self::BufferFull => "BufferFullError",
            Self::State => "StateError",
            Self::Concurrency => "ConcurrencyError",
        }
    }
}

/// The resolved classes, one field per [`ErrorKind`].
struct Classes {
    invalid_argument: Py<PyType>,
    shape: Py<PyType>,
    dtype: Py<PyType>,
    non_finite: Py<PyType>,
    buffer_full: Py<PyType>,
    state: Py<PyType>,
    concurrency: Py<PyType>,
}

impl Classes {
    fn import(py: Python<'_>) -> PyResult<Self> {
        let module = py.import("faster.errors")?;
        let class = |kind: ErrorKind| -> PyResult<Py<PyType>> {
            Ok(module.getattr(kind.class_name())?.cast_into::<PyType>()?.unbind())
        };
        Ok(Self {
            invalid_argument: class(ErrorKind::InvalidArgument)?,
            shape: class(ErrorKind::Shape)?,
            dtype: class(ErrorKind::DType)?,
            non_finite: class(ErrorKind::NonFinite)?,
            buffer_full: class(ErrorKind::BufferFull)?,
            state: class(ErrorKind::State)?,
            concurrency: class(ErrorKind::Concurrency)?,
        })
    }

    fn get(&self, kind: ErrorKind) -> &Py<PyType> {
        match kind {
            ErrorKind::InvalidArgument => &self.invalid_argument,
            ErrorKind::Shape => &self.shape,
            ErrorKind::DType => &self.dtype,
            ErrorKind::NonFinite => &self.non_finite,
            ErrorKind::BufferFull => &self.buffer_full,
            ErrorKind::State => &self.state,
            ErrorKind::Concurrency => &self.concurrency,
        }
    }
}

static CLASSES: PyOnceLock<Classes> = PyOnceLock::new();

/// `faster.errors.<kind>(message)`, to be raised.
pub(crate) fn raise(py: Python<'_>, kind: ErrorKind, message: impl Into<String>) -> PyErr {
    match CLASSES.get_or_try_init(py, || Classes::import(py)) {
        Ok(classes) => PyErr::from_type(classes.get(kind).bind(py).clone(), message.into()),
        // faster.errors could not be imported (a broken install; not cached, so the next error
        // tries again): still say what went wrong.
        Err(_) => PyException::new_err(message.into()),
    }
}

/// A core error as the `faster.errors` exception of its kind.
pub(crate) fn to_pyerr(e: core::Error) -> PyErr {
    Python::attach(|py| raise(py, ErrorKind::of(&e), e.to_string()))
}

/// `core::Result` to `PyResult` through [`to_pyerr`].
pub(crate) trait OrRaise<T> {
    fn or_raise(self) -> PyResult<T>;
}

impl<T> OrRaise<T> for core::Result<T> {
    fn or_raise(self) -> PyResult<T> {
        self.map_err(to_pyerr)
    }
}

/// Raises NonFiniteError (naming `what` and the first bad flat index) unless every value of the
/// C-contiguous float32 array `x` is finite. A few hundred ns where numpy's isfinite costs us.
#[pyfunction]
#[pyo3(signature = (x, what="array"))]
pub(crate) fn check_finite(x: &Bound<'_, PyAny>, what: &str) -> PyResult<()> {
    let xa = f32_in(x, what)?;
    with_slice(&xa, what, |xs| {
        if let Err(core::Error::NonFinite { index, .. }) = core::error::check_finite("array", xs) {
            return Err(raise(
                x.py(),
                ErrorKind::NonFinite,
                format!("{what} holds NaN or inf (first at flat index {index})"),
            ));
        }
        Ok(())
    })
}
