//! Array conversion: numpy arrays and CPU torch tensors to borrowed `f32` slices, with the
//! type, dtype, contiguity and writability checks that come before the core sees them.

use numpy::prelude::*;
use numpy::{PyArrayDyn, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::{raise, ErrorKind};

/// Turns `obj` into an ndarray: numpy arrays pass through; CPU torch tensors and other objects
/// with `__array__` go through `numpy.asarray` (which shares a CPU tensor's memory).
pub(crate) fn as_ndarray<'py>(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Bound<'py, PyUntypedArray>> {
    let py = obj.py();
    if let Ok(arr) = obj.cast::<PyUntypedArray>() {
        return Ok(arr.clone());
    }
    if let Ok(device) = obj.getattr("device") {
        let kind = device.getattr("type").and_then(|t| t.extract::<String>()).unwrap_or_default();
        if !kind.is_empty() && kind != "cpu" {
            return Err(raise(
                py,
                ErrorKind::DType,
                format!("{what} is a tensor on device '{kind}'; the Rust core works on CPU memory (on a GPU apply SamplingRun.dtau() with torch)"),
            ));
        }
        if obj.getattr("requires_grad").and_then(|r| r.extract::<bool>()).unwrap_or(false) {
            return Err(raise(py, ErrorKind::DType, format!("{what} requires grad; pass tensor.detach()")));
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
        ErrorKind::DType,
        format!("{what} must be a numpy array or a CPU torch tensor, got {}", obj.get_type().name()?),
    ))
}

fn dtype_str(arr: &Bound<'_, PyUntypedArray>) -> String {
    arr.dtype().str().map(|s| s.to_string()).unwrap_or_else(|_| "?".into())
}

/// A C-contiguous float32 array of any rank, borrowed read-only.
pub(crate) fn f32_in<'py>(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let arr = as_ndarray(obj, what)?;
    let py = obj.py();
    let Ok(typed) = arr.cast::<PyArrayDyn<f32>>() else {
        return Err(raise(py, ErrorKind::DType, format!("{what} must have dtype float32, got {}", dtype_str(&arr))));
    };
    if !arr.is_c_contiguous() {
        return Err(raise(
            py,
            ErrorKind::DType,
            format!("{what} must be C-contiguous (use numpy.ascontiguousarray or tensor.contiguous())"),
        ));
    }
    Ok(typed.clone())
}

pub(crate) fn shape_of(arr: &Bound<'_, PyArrayDyn<f32>>) -> Vec<usize> {
    arr.shape().to_vec()
}

pub(crate) fn shape_err(py: Python<'_>, what: &str, expected: String, got: &[usize]) -> PyErr {
    raise(py, ErrorKind::Shape, format!("{what}: expected shape {expected}, got {got:?}"))
}

pub(crate) fn with_slice<R>(
    arr: &Bound<'_, PyArrayDyn<f32>>,
    what: &str,
    f: impl FnOnce(&[f32]) -> PyResult<R>,
) -> PyResult<R> {
    let py = arr.py();
    let ro = arr.try_readonly().map_err(|e| raise(py, ErrorKind::DType, format!("{what}: {e}")))?;
    let s = ro.as_slice().map_err(|e| raise(py, ErrorKind::DType, format!("{what}: {e}")))?;
    f(s)
}

pub(crate) fn with_slice_mut<R>(
    arr: &Bound<'_, PyArrayDyn<f32>>,
    what: &str,
    f: impl FnOnce(&mut [f32]) -> PyResult<R>,
) -> PyResult<R> {
    let py = arr.py();
    let mut rw = arr.try_readwrite().map_err(|e| {
        raise(py, ErrorKind::DType, format!("{what} must be a writable array not borrowed elsewhere: {e}"))
    })?;
    let s = rw.as_slice_mut().map_err(|e| raise(py, ErrorKind::DType, format!("{what}: {e}")))?;
    f(s)
}

pub(crate) fn usize_arg(py: Python<'_>, value: i64, what: &str) -> PyResult<usize> {
    usize::try_from(value)
        .map_err(|_| raise(py, ErrorKind::InvalidArgument, format!("{what} must be >= 0, got {value}")))
}
