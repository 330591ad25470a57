//! The size and range limits of the control math, each defined once here and
//! used by every floor above (wire format, config, simulator, daemons).

/// Largest state dimension: the models, the laws' and propagators' stack
/// arrays, and one sensor sample on the wire (8 classic packets or one FD frame).
pub const MAX_STATES: usize = 8;

/// Longest delay accepted, in control periods: a sample delayed by this much
/// or more is a loss (the laws reject it, the daemons count it as too late).
pub const MAX_DELAY_PERIODS: f64 = 16.0;

/// The longest delay accepted for period `h` (s): [`MAX_DELAY_PERIODS`] · h.
pub fn max_delay(h: f64) -> f64 {
    MAX_DELAY_PERIODS * h
}

/// Largest number Λ of output samples per period of the multirate estimator (5.3).
pub const MAX_LAMBDA: usize = 16;

/// Largest order N of the Thiran allpass surface.
pub const MAX_THIRAN_ORDER: usize = 4;
