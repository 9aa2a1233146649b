//! The one error type of the core. The Python binding maps each variant onto the exception
//! hierarchy rooted at `faster.FasterError`; nothing in the core panics on bad input.

/// Everything that can go wrong in the core, by cause.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// An argument is out of range or inconsistent with another (H < 1, delay >= H, ...).
    #[error("{0}")]
    InvalidArgument(String),
    /// An array has the wrong length or shape.
    #[error("{what}: expected {expected}, got {got}")]
    Shape {
        /// Which argument.
        what: &'static str,
        /// What it should have been.
        expected: String,
        /// What it was.
        got: String,
    },
    /// A value that must be finite is NaN or infinite.
    #[error("{what} contains a non-finite value (NaN or inf) at flat index {index}")]
    NonFinite {
        /// Which argument.
        what: &'static str,
        /// Flat index of the first bad value.
        index: usize,
    },
    /// The action buffer's ring has no room for another action until the consumer drains it.
    #[error("action buffer is full ({capacity} pending actions); the consumer must take() before more can be put()")]
    BufferFull {
        /// The buffer's capacity in steps.
        capacity: usize,
    },
    /// A step lies beyond the window the consumer can hold.
    #[error("step {step} is too far ahead: the consumer is at step {floor} and holds at most {capacity} steps")]
    StepTooFarAhead {
        /// The step that was put.
        step: u64,
        /// The consumer's current step.
        floor: u64,
        /// The buffer's capacity in steps.
        capacity: usize,
    },
    /// An operation was called in a state where it is not allowed (a finished sampling run, ...).
    #[error("{0}")]
    InvalidState(String),
}

/// Result alias used throughout the core.
pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn invalid<T>(msg: impl Into<String>) -> Result<T> {
    Err(Error::InvalidArgument(msg.into()))
}

pub(crate) fn check_len(what: &'static str, got: usize, expected: usize) -> Result<()> {
    if got == expected {
        Ok(())
    } else {
        Err(Error::Shape { what, expected: format!("{expected} elements"), got: format!("{got}") })
    }
}

/// As [`check_len`] with `expected = a * b`; a product that overflows `usize` is a shape error
/// (no slice can have that many elements), not a panic.
pub(crate) fn check_len_product(what: &'static str, got: usize, a: usize, b: usize) -> Result<()> {
    match a.checked_mul(b) {
        Some(expected) => check_len(what, got, expected),
        None => {
            Err(Error::Shape { what, expected: format!("{a} * {b} elements (overflows usize)"), got: format!("{got}") })
        }
    }
}

/// Checks that every value is finite; the error names `what` and the first bad flat index.
pub fn check_finite(what: &'static str, values: &[f32]) -> Result<()> {
    // A branch-free pass (vectorizes) for the common all-finite case; locate the culprit only on failure.
    const EXP: u32 = 0x7f80_0000;
    if values.iter().fold(0u32, |acc, v| acc | u32::from(v.to_bits() & EXP == EXP)) == 0 {
        return Ok(());
    }
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(index) => Err(Error::NonFinite { what, index }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_finite_finds_any_number_of_bad_values() {
        assert!(check_finite("x", &[0.0, 1.0, -3.5, f32::MAX, f32::MIN_POSITIVE / 2.0]).is_ok());
        // one, two or three non-finite values: each pass names the first (an even count must not
        // cancel out in the branch-free pass)
        for (values, first) in [
            (vec![0.0, f32::NAN, 1.0], 1),
            (vec![f32::INFINITY, 0.0, f32::NAN], 0),
            (vec![0.0, 1.0, f32::NEG_INFINITY, f32::NAN, f32::INFINITY], 2),
        ] {
            assert!(
                matches!(check_finite("x", &values), Err(Error::NonFinite { what: "x", index }) if index == first),
                "{values:?}"
            );
        }
    }
}
