//! The check of a measured delay (closed-loop floor), one rule for the
//! controller's τsc and the plant's τca: a delay that is not finite or not
//! below [`MAX_DELAY_PERIODS`](crate::control::limits::MAX_DELAY_PERIODS)·h (what the laws accept) is not used, a
//! negative one (clock offset, stamp truncation) counts as 0.

use crate::control::limits::max_delay;

/// What a raw delay measurement is worth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MeasuredDelay {
    /// Usable as it is, seconds (0 ≤ τ < 16 h).
    Valid(f64),
    /// Negative: use 0.
    Negative,
    /// NaN, infinite or ≥ 16 h: keep the previous value.
    Implausible,
}

/// Classify the measured delay `raw` (seconds) for period `h`.
pub fn check_measured_delay(raw: f64, h: f64) -> MeasuredDelay {
    if !raw.is_finite() || raw >= max_delay(h) {
        MeasuredDelay::Implausible
    } else if raw < 0.0 {
        MeasuredDelay::Negative
    } else {
        MeasuredDelay::Valid(raw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_are_classified_at_the_16_h_limit_and_at_zero() {
        let h = 0.01;
        assert_eq!(check_measured_delay(0.003, h), MeasuredDelay::Valid(0.003));
        assert_eq!(check_measured_delay(0.0, h), MeasuredDelay::Valid(0.0));
        assert_eq!(check_measured_delay(-1e-6, h), MeasuredDelay::Negative);
        assert_eq!(check_measured_delay(0.16, h), MeasuredDelay::Implausible);
        assert!(matches!(
            check_measured_delay(0.159, h),
            MeasuredDelay::Valid(_)
        ));
        assert_eq!(
            check_measured_delay(f64::NAN, h),
            MeasuredDelay::Implausible
        );
        assert_eq!(
            check_measured_delay(f64::INFINITY, h),
            MeasuredDelay::Implausible
        );
        assert_eq!(
            check_measured_delay(f64::NEG_INFINITY, h),
            MeasuredDelay::Implausible
        );
    }
}
