//! Euler bookkeeping for one sampling step (eq. 3 with a per-index `dtau`, Alg. 2 lines 9-11),
//! for one chunk `[H, D]` or a batch of chunks `[B, H, D]` sharing the step's `dtau`.

use crate::error::{check_finite, check_len_product, Error, Result};

/// The action prefix (prefix conditioning, Alg. 2) of a batched Euler step: `rows` (`d < H`)
/// rows of `D` values, row-major.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BatchPrefix<'a> {
    /// One prefix `[d, D]` held in every chunk of the batch.
    Shared {
        /// The prefix values, `d * D` of them.
        values: &'a [f32],
        /// The prefix length `d`.
        rows: usize,
    },
    /// One prefix per chunk, `[B, d, D]`.
    PerRow {
        /// The prefix values, `B * d * D` of them.
        values: &'a [f32],
        /// The prefix length `d` (the same for every chunk).
        rows: usize,
    },
}

impl<'a> BatchPrefix<'a> {
    /// The prefix length `d`.
    pub fn rows(&self) -> usize {
        match *self {
            Self::Shared { rows, .. } | Self::PerRow { rows, .. } => rows,
        }
    }

    fn values(&self) -> &'a [f32] {
        match *self {
            Self::Shared { values, .. } | Self::PerRow { values, .. } => values,
        }
    }

    /// The `[d, D]` prefix of chunk `k`. Valid once [`check`](Self::check) passed.
    fn of_chunk(&self, k: usize, len: usize) -> &'a [f32] {
        match *self {
            Self::Shared { values, .. } => values,
            Self::PerRow { values, .. } => &values[k * len..(k + 1) * len],
        }
    }

    /// Checks the length against `B`, `d` and `D`, `d < H`, and that every value is finite.
    /// Returns `d * D`, the length of one chunk's prefix.
    fn check(&self, batch: usize, horizon: usize, action_dim: usize) -> Result<usize> {
        let rows = self.rows();
        if rows >= horizon {
            return Err(Error::Shape {
                what: "action prefix",
                expected: format!("d < H = {horizon} rows"),
                got: format!("{rows} rows"),
            });
        }
        // rows < H, so d * D <= H * D, which the caller has already computed without overflow.
        let per = rows * action_dim;
        match self {
            Self::Shared { values, .. } => check_len_product("action prefix (d * D)", values.len(), rows, action_dim)?,
            Self::PerRow { values, .. } => check_len_product("action prefix (B * d * D)", values.len(), batch, per)?,
        }
        check_finite("action prefix", self.values())?;
        Ok(per)
    }
}

/// One Euler step in place over a row-major `[H, D]` buffer:
/// `x[i, :] += v[i, :] * dtau[i]` with `dtau[i] = tau_i^{j+1} - tau_i^j <= 0`, then the first
/// `prefix.len() / D` rows are overwritten by the action prefix (prefix conditioning, Alg. 2).
///
/// All inputs are validated before `x` is touched: a wrong length, or a non-finite velocity
/// (a diverged model), returns an error and leaves `x` as it was.
pub fn euler_step(x: &mut [f32], v: &[f32], dtau: &[f32], action_dim: usize, prefix: Option<&[f32]>) -> Result<()> {
    let prefix = prefix.map(|values| shared_prefix(values, action_dim)).transpose()?;
    euler_step_batch(x, v, dtau, 1, action_dim, prefix)
}

/// One Euler step in place over a row-major batch `[B, H, D]` of chunks that share the step's
/// `dtau` `[H]`: for every chunk `b`, `x[b, i, :] += v[b, i, :] * dtau[i]` (eq. 3 with a
/// per-index step), then the chunk's first `d` rows are overwritten by its action prefix
/// (Alg. 2), shared by the batch or one per chunk.
///
/// Each chunk gets exactly what [`euler_step`] gives it alone. All inputs, every chunk's
/// included, are validated before `x` is touched: a wrong length, a prefix with `d >= H`, or a
/// non-finite velocity or prefix (the error names the first bad flat index of the whole array)
/// returns an error and leaves every chunk of `x` as it was. A non-finite `dtau` is an error too.
pub fn euler_step_batch(
    x: &mut [f32],
    v: &[f32],
    dtau: &[f32],
    batch: usize,
    action_dim: usize,
    prefix: Option<BatchPrefix<'_>>,
) -> Result<()> {
    let h = dtau.len();
    let per = h.checked_mul(action_dim).ok_or_else(|| Error::Shape {
        what: "chunk (H * D)",
        expected: "H * D within usize".into(),
        got: format!("H = {h}, D = {action_dim}"),
    })?;
    check_len_product("actions x (B * H * D)", x.len(), batch, per)?;
    check_len_product("velocity v (B * H * D)", v.len(), batch, per)?;
    check_finite("dtau", dtau)?;
    check_finite("velocity", v)?;
    let prefix_len = prefix.map(|p| p.check(batch, h, action_dim)).transpose()?;
    if per == 0 {
        return Ok(());
    }
    for (k, (xc, vc)) in x.chunks_exact_mut(per).zip(v.chunks_exact(per)).enumerate() {
        euler_rows(xc, vc, dtau, action_dim);
        if let (Some(p), Some(len)) = (prefix, prefix_len) {
            // d < H, so the prefix's d * D values fit the chunk's H * D.
            xc[..len].copy_from_slice(p.of_chunk(k, len));
        }
    }
    Ok(())
}

/// The update of eq. 3 on one chunk, after validation: `x[i, :] += v[i, :] * dtau[i]`; rows with
/// `dtau[i] = 0` (final, or on the prefix) are left bit for bit as they were.
#[inline]
fn euler_rows(x: &mut [f32], v: &[f32], dtau: &[f32], action_dim: usize) {
    for ((xr, vr), &dt) in x.chunks_exact_mut(action_dim).zip(v.chunks_exact(action_dim)).zip(dtau) {
        if dt != 0.0 {
            for (xe, &ve) in xr.iter_mut().zip(vr) {
                *xe += ve * dt;
            }
        }
    }
}

/// Overwrites the first rows of `x` with the action prefix (`[d, D]`, row-major).
pub fn apply_prefix(x: &mut [f32], prefix: &[f32], horizon: usize, action_dim: usize) -> Result<()> {
    check_len_product("actions x (H * D)", x.len(), horizon, action_dim)?;
    let p = shared_prefix(prefix, action_dim)?;
    let len = p.check(1, horizon, action_dim)?;
    x[..len].copy_from_slice(prefix);
    Ok(())
}

/// A single `[d, D]` prefix given as a flat slice: `d = len / D` (0 when `D = 0`, where only an
/// empty prefix fits).
fn shared_prefix(values: &[f32], action_dim: usize) -> Result<BatchPrefix<'_>> {
    let ok = if action_dim == 0 { values.is_empty() } else { values.len() % action_dim == 0 };
    if !ok {
        return Err(Error::Shape {
            what: "action prefix",
            expected: format!("d * {action_dim} elements"),
            got: format!("{}", values.len()),
        });
    }
    Ok(BatchPrefix::Shared { values, rows: values.len().checked_div(action_dim).unwrap_or(0) })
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

    #[test]
    fn zero_action_dim_takes_only_an_empty_prefix() {
        // D = 0 used to let a non-empty prefix through the shape check (and panic in apply_prefix).
        let mut x: Vec<f32> = vec![];
        assert!(matches!(apply_prefix(&mut x, &[1.0; 3], 4, 0), Err(Error::Shape { .. })));
        assert!(matches!(euler_step(&mut x, &[], &[-0.1; 4], 0, Some(&[1.0])), Err(Error::Shape { .. })));
        assert!(euler_step(&mut x, &[], &[-0.1; 4], 0, Some(&[])).is_ok());
        apply_prefix(&mut x, &[], 4, 0).unwrap();
    }

    #[test]
    fn overflowing_sizes_are_errors() {
        let mut x = vec![0.0f32; 4];
        assert!(matches!(euler_step(&mut x, &[0.0; 4], &[-0.1; 2], usize::MAX, None), Err(Error::Shape { .. })));
        assert!(matches!(apply_prefix(&mut x, &[0.0; 2], usize::MAX, 2), Err(Error::Shape { .. })));
        let p = BatchPrefix::PerRow { values: &[0.0; 2], rows: 1 };
        assert!(matches!(
            euler_step_batch(&mut x, &[0.0; 4], &[-0.1; 2], usize::MAX / 2, 2, Some(p)),
            Err(Error::Shape { .. })
        ));
        let p = BatchPrefix::Shared { values: &[0.0; 2], rows: usize::MAX };
        assert!(matches!(euler_step_batch(&mut x, &[0.0; 4], &[-0.1; 2], 1, 2, Some(p)), Err(Error::Shape { .. })));
    }

    /// Deterministic values in [-1, 1) that are never -0.0 (so `x + v * 0` is `x` bit for bit).
    fn values(seed: &mut u64, n: usize) -> Vec<f32> {
        (0..n)
            .map(|_| {
                *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0 + 1.0 / 64.0
            })
            .collect()
    }

    /// The per-chunk reference: eq. 3 written index by index, then the chunk's prefix rows.
    fn reference(x: &[f32], v: &[f32], dtau: &[f32], b: usize, dim: usize, prefix: Option<(&[f32], bool)>) -> Vec<f32> {
        let h = dtau.len();
        let mut out = x.to_vec();
        for k in 0..b {
            for (i, &dt) in dtau.iter().enumerate() {
                for e in 0..dim {
                    let at = (k * h + i) * dim + e;
                    out[at] = x[at] + v[at] * dt;
                }
            }
            if let Some((p, per_row)) = prefix {
                let rows = if per_row { p.len() / (b * dim) } else { p.len() / dim };
                for i in 0..rows {
                    for e in 0..dim {
                        let src = if per_row { (k * rows + i) * dim + e } else { i * dim + e };
                        out[(k * h + i) * dim + e] = p[src];
                    }
                }
            }
        }
        out
    }

    #[test]
    fn batch_matches_the_per_chunk_reference() {
        let mut seed = 7;
        for (b, h, dim, d) in [(1, 1, 1, 0), (3, 10, 4, 2), (5, 16, 7, 0), (2, 50, 32, 5), (4, 6, 1, 5), (0, 5, 3, 1)] {
            let n = b * h * dim;
            let x = values(&mut seed, n);
            let v = values(&mut seed, n);
            let mut dtau: Vec<f32> = values(&mut seed, h).iter().map(|t| -t.abs() / 4.0).collect();
            dtau[..d].iter_mut().for_each(|t| *t = 0.0); // as on a prefix
            let shared = values(&mut seed, d * dim);
            let per_row = values(&mut seed, b * d * dim);
            let cases = [
                (None, None),
                (Some(BatchPrefix::Shared { values: &shared, rows: d }), Some((shared.as_slice(), false))),
                (Some(BatchPrefix::PerRow { values: &per_row, rows: d }), Some((per_row.as_slice(), true))),
            ];
            for (prefix, reference_prefix) in cases {
                let mut got = x.clone();
                euler_step_batch(&mut got, &v, &dtau, b, dim, prefix).unwrap();
                let expected = reference(&x, &v, &dtau, b, dim, reference_prefix);
                let bits = |s: &[f32]| s.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&expected), "B={b} H={h} D={dim} d={d} {prefix:?}");
                // And chunk by chunk through the single-chunk entry point.
                let mut single = x.clone();
                for k in 0..b {
                    let p = prefix.map(|p| p.of_chunk(k, d * dim));
                    let r = k * h * dim..(k + 1) * h * dim;
                    euler_step(&mut single[r.clone()], &v[r], &dtau, dim, p).unwrap();
                }
                assert_eq!(bits(&got), bits(&single));
            }
        }
    }

    #[test]
    fn a_bad_chunk_changes_no_chunk() {
        let (b, h, dim) = (3, 6, 2);
        let x = vec![1.0f32; b * h * dim];
        let dtau = [-0.25f32; 6];
        let mut v = vec![1.0f32; b * h * dim];
        v[b * h * dim - 1] = f32::NAN; // the last value of the last chunk
        let mut got = x.clone();
        assert!(matches!(
            euler_step_batch(&mut got, &v, &dtau, b, dim, None),
            Err(Error::NonFinite { what: "velocity", index: 35 })
        ));
        let v = vec![1.0f32; b * h * dim];
        let mut p = vec![0.0f32; b * dim];
        p[b * dim - 1] = f32::INFINITY;
        let per_row = BatchPrefix::PerRow { values: &p, rows: 1 };
        assert!(matches!(euler_step_batch(&mut got, &v, &dtau, b, dim, Some(per_row)), Err(Error::NonFinite { .. })));
        let short = BatchPrefix::PerRow { values: &[0.0; 4], rows: 1 };
        assert!(matches!(euler_step_batch(&mut got, &v, &dtau, b, dim, Some(short)), Err(Error::Shape { .. })));
        let too_long = BatchPrefix::Shared { values: &[0.0; 12], rows: 6 };
        assert!(matches!(euler_step_batch(&mut got, &v, &dtau, b, dim, Some(too_long)), Err(Error::Shape { .. })));
        assert!(matches!(
            euler_step_batch(&mut got, &v, &[-0.25, f32::NAN, 0.0, 0.0, 0.0, 0.0], b, dim, None),
            Err(Error::NonFinite { what: "dtau", index: 1 })
        ));
        assert!(euler_step_batch(&mut got, &v[..12], &dtau, b, dim, None).is_err());
        assert!(euler_step_batch(&mut got[..12], &v, &dtau, b, dim, None).is_err());
        assert_eq!(got, x);
    }
}
