//! `faster._core.euler_step` and the array handling of every batched Euler step: shape checks
//! and borrows here, the update itself in `faster_core::euler`.

use faster_core as core;
use numpy::prelude::*;
use pyo3::prelude::*;

use crate::arrays::{f32_in, shape_err, shape_of, with_slice, with_slice_mut};
use crate::errors::OrRaise;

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

/// Checks and borrows the arrays of a batched Euler step over chunks of `h` actions, then calls
/// `f(x, v, batch, D, prefix)` with them as flat slices (`x` writable). The prefix's length
/// against the run's delay, its values and the velocity's are the core's to check.
pub(crate) fn with_euler_arrays<R>(
    py: Python<'_>,
    x: &Bound<'_, PyAny>,
    v: &Bound<'_, PyAny>,
    h: usize,
    prefix: Option<&Bound<'_, PyAny>>,
    f: impl FnOnce(&mut [f32], &[f32], usize, usize, Option<core::BatchPrefix<'_>>) -> PyResult<R>,
) -> PyResult<R> {
    let xa = f32_in(x, "actions x")?;
    let va = f32_in(v, "velocity v")?;
    let (b, dim) = check_xv(py, &shape_of(&xa), &shape_of(&va), h)?;
    let pa = prefix.map(|p| f32_in(p, "action prefix")).transpose()?;
    // (prefix rows d, one prefix per chunk?)
    let layout = match &pa {
        None => None,
        Some(p) => {
            let ps = shape_of(p);
            match ps.as_slice() {
                [r, dd] if *dd == dim => Some((*r, false)),
                [bb, r, dd] if *dd == dim && *bb == b && xa.ndim() == 3 => Some((*r, true)),
                _ => return Err(shape_err(py, "action prefix", format!("[d, D={dim}] or [B={b}, d, D={dim}]"), &ps)),
            }
        }
    };
    with_slice(&va, "velocity v", |vs| match (&pa, layout) {
        (Some(p), Some((rows, per_row))) => with_slice(p, "action prefix", |values| {
            let prefix = if per_row {
                core::BatchPrefix::PerRow { values, rows }
            } else {
                core::BatchPrefix::Shared { values, rows }
            };
            with_slice_mut(&xa, "actions x", |xs| f(xs, vs, b, dim, Some(prefix)))
        }),
        _ => with_slice_mut(&xa, "actions x", |xs| f(xs, vs, b, dim, None)),
    })
}

/// One Euler step in place: x += v * dtau per index (eq. 3), then the prefix rows := prefix.
/// x, v: float32 [H, D] or [B, H, D]; dtau: float32 [H]; prefix: float32 [d, D] or [B, d, D].
#[pyfunction]
#[pyo3(signature = (x, v, dtau, prefix=None))]
pub(crate) fn euler_step(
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
    // A copy (H floats), so that x may share memory with dtau's base without a borrow conflict.
    let dt = with_slice(&da, "dtau", |s| Ok(s.to_vec()))?;
    // Before x and v are converted, as this function always has (the core checks it again).
    core::error::check_finite("dtau", &dt).or_raise()?;
    with_euler_arrays(py, x, v, dt.len(), prefix, |xs, vs, b, dim, p| {
        core::euler_step_batch(xs, vs, &dt, b, dim, p).or_raise()
    })
}
