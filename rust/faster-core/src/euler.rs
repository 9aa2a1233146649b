//! Euler bookkeeping for one sampling step (eq. 3 with a per-index `dtau`, Alg. 2 lines 9-11).

use crate::error::{check_finite, check_len, Result};

/// One Euler step in place over a row-major `[H, D]` buffer:
/// `x[i, :] += v[i, :] * dtau[i]` with `dtau[i] = tau_i^{j+1} - tau_i^j <= 0`, then the first
/// `prefix.len() / D` rows are overwritten by the action prefix (prefix conditioning, Alg. 2).
///
/// All inputs are validated before `x` is touched: a wrong length, or a non-finite velocity
/// (a diverged model), returns an error and leaves `x` as it was.
pub fn euler_step(x: &mut [f32], v: &[f32], dtau: &[f32], action_dim: usize, prefix: Option<&[f32]>) -> Result<()> {
    let h = dtau.len();
    check_len("actions x (H * D)", x.len(), h * action_dim)?;
    check_len("velocity v (H * D)", v.len(), h * action_dim)?;
    check_finite("velocity", v)?;
    if let Some(p) = prefix {
        check_prefix(p, h, action_dim)?;
    }
    if action_dim == 0 {
        return Ok(());
    }
    for ((xr, vr), &dt) in x.chunks_exact_mut(action_dim).zip(v.chunks_exact(action_dim)).zip(dtau) {
        if dt != 0.0 {
            for (xe, &ve) in xr.iter_mut().zip(vr) {
                *xe += ve * dt;
            }
        }
    }
    if let Some(p) = prefix {
        x[..p.len()].copy_from_slice(p);
    }
    Ok(())
}

/// Overwrites the first rows of `x` with the action prefix (`[d, D]`, row-major).
pub fn apply_prefix(x: &mut [f32], prefix: &[f32], horizon: usize, action_dim: usize) -> Result<()> {
    check_len("actions x (H * D)", x.len(), horizon * action_dim)?;
    check_prefix(prefix, horizon, action_dim)?;
    x[..prefix.len()].copy_from_slice(prefix);
    Ok(())
}

fn check_prefix(prefix: &[f32], horizon: usize, action_dim: usize) -> Result<()> {
    if action_dim > 0 && (prefix.len() % action_dim != 0 || prefix.len() / action_dim >= horizon) {
        return Err(crate::Error::Shape {
            what: "action prefix",
            expected: format!("d * {action_dim} elements with d < H = {horizon}"),
            got: format!("{}", prefix.len()),
        });
    }
    check_finite("action prefix", prefix)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn updates_per_index_and_holds_prefix() {
        let mut x = vec![1.0f32; 3 * 2];
        let v = vec![2.0f32; 6];
        let dtau = [0.0, -0.5, -0.25];
        euler_step(&mut x, &v, &dtau, 2, Some(&[7.0, 8.0])).unwrap();
        assert_eq!(x, vec![7.0, 8.0, 0.0, 0.0, 0.5, 0.5]);
    }

    #[test]
    fn bad_input_leaves_x_untouched() {
        let mut x = vec![1.0f32; 6];
        let mut v = vec![2.0f32; 6];
        v[3] = f32::NAN;
        assert!(matches!(euler_step(&mut x, &v, &[-0.1; 3], 2, None), Err(crate::Error::NonFinite { index: 3, .. })));
        assert!(euler_step(&mut x, &v[..4], &[-0.1; 3], 2, None).is_err());
        assert!(euler_step(&mut x, &[0.0; 6], &[-0.1; 3], 2, Some(&[1.0; 6])).is_err());
        assert!(euler_step(&mut x, &[0.0; 6], &[-0.1; 3], 2, Some(&[1.0; 3])).is_err());
        assert_eq!(x, vec![1.0; 6]);
    }
}
