//! The loop's physical range (`[limits]`, docs/config.md): the actuator's
//! input limit and the state bounds, as both daemons apply them.
//!
//! Rule for commands (stated once, here): the controller never sends more
//! than ±u_max (it clips, the period is flagged saturated); the plant
//! **rejects** a command outside ±u_max (a controller following the protocol
//! cannot send one, so it is forged, random or broken; counted `u_range`, it
//! counts towards the fail-safe) and **clips** what its actuator compensator
//! makes of an accepted command to ±u_max (a drive's current limit; counted,
//! not an error).

use crate::config::LoopConfig;
use crate::control::model::MAX_STATES;

use super::Implausible;

/// `limits.u_max` and `limits.x_max` resolved for one loop.
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    n: usize,
    u_max: f64,
    x_max: [f64; MAX_STATES],
}

impl Bounds {
    /// From a validated config with a plant of `n` states.
    pub fn new(cfg: &LoopConfig, n: usize) -> Bounds {
        let mut x_max = [f64::INFINITY; MAX_STATES];
        for (i, x) in x_max.iter_mut().enumerate().take(n) {
            *x = cfg.limits.x_max(i);
        }
        Bounds {
            n,
            u_max: cfg.limits.u_max(cfg.law.u_max()),
            x_max,
        }
    }

    pub fn u_max(&self) -> f64 {
        self.u_max
    }
    pub fn x_max(&self, i: usize) -> f64 {
        self.x_max[i]
    }

    /// A received command value: inside ±u_max, or implausible.
    pub fn check_command(&self, u: f32) -> Result<(), Implausible> {
        if f64::from(u).abs() <= self.u_max {
            Ok(())
        } else {
            Err(Implausible::CommandRange { u })
        }
    }

    /// `u` limited to ±u_max, and whether it was beyond.
    pub fn clip(&self, u: f64) -> (f64, bool) {
        let c = u.clamp(-self.u_max, self.u_max);
        (c, c != u)
    }

    /// A received state component i: inside ±x_max(i), or implausible.
    pub fn check_component(&self, i: usize, v: f32) -> Result<(), Implausible> {
        if i < self.n && f64::from(v).abs() <= self.x_max[i] {
            Ok(())
        } else {
            Err(Implausible::StateRange {
                index: i as u8,
                value: v,
            })
        }
    }

    /// The largest |y| = |C x| of a state inside the bounds: Σ |c_i| x_max(i).
    pub fn output_max(&self, c: &[f64]) -> f64 {
        c.iter()
            .take(self.n)
            .zip(&self.x_max)
            .map(|(c, x)| c.abs() * x)
            .sum()
    }

    /// A received output sample y (multirate, kind = output): inside
    /// ±`bound` ([`output_max`](Self::output_max)), or implausible.
    pub fn check_output(bound: f64, y: f32) -> Result<(), Implausible> {
        if f64::from(y).abs() <= bound {
            Ok(())
        } else {
            Err(Implausible::OutputRange { value: y, bound })
        }
    }

    /// The first component of the true state `x` (emulated plant) outside its
    /// bound at time `t` (s), as the fault that ends the run.
    pub fn state_fault(&self, x: &[f64], t: f64) -> Option<LimitFault> {
        x.iter()
            .take(self.n)
            .enumerate()
            .find(|(i, v)| v.is_nan() || v.abs() > self.x_max[*i])
            .map(|(i, v)| LimitFault {
                index: i,
                value: *v,
                bound: self.x_max[i],
                t,
            })
    }
}

/// The emulated plant left its physical range: the run ends with this fault.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LimitFault {
    pub index: usize,
    pub value: f64,
    pub bound: f64,
    /// Plant time, s.
    pub t: f64,
}

impl std::fmt::Display for LimitFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "plant fault: state x[{}] = {:e} crossed its physical bound ±{:e} (limits.x_max[{}]) at \
                t = {:.6} s; the emulated plant stops here instead of running on outside its range",
            self.index, self.value, self.bound, self.index, self.t
        )
    }
}

impl std::error::Error for LimitFault {}

#[cfg(test)]
mod tests {
    use super::*;

    fn bounds_with(law: &str, extra: &str) -> Bounds {
        let src = format!(
            "[plant]\npreset = \"dc-motor\"\nx0 = [0.0, 0.0]\n[timing]\nh = 0.03\n[law]\nkind = \
                \"bartoszewicz\"\npsi = 1500.0\n{law}\n{extra}"
        );
        let cfg = LoopConfig::from_toml_str(&src).expect("config");
        Bounds::new(&cfg, 2)
    }

    fn bounds(extra: &str) -> Bounds {
        bounds_with("", extra)
    }

    #[test]
    fn defaults_are_generous_and_finite() {
        let b = bounds("");
        assert_eq!(b.u_max(), crate::config::daemon::DEFAULT_U_MAX);
        assert_eq!(b.x_max(1), crate::config::daemon::DEFAULT_X_MAX);
        // a law saturating above the default lifts it; below, the default stays
        assert_eq!(bounds_with("u_max = 50000.0", "").u_max(), 50000.0);
        assert_eq!(
            bounds_with("u_max = 12.0", "").u_max(),
            crate::config::daemon::DEFAULT_U_MAX
        );
        assert_eq!(
            bounds_with("u_max = 12.0", "[limits]\nu_max = 20.0").u_max(),
            20.0
        );
    }

    #[test]
    fn commands_are_rejected_beyond_u_max_and_clipped_to_it() {
        let b = bounds("[limits]\nu_max = 24.0\nx_max = [100.0, 10.0]\n");
        assert!(b.check_command(24.0).is_ok());
        assert!(b.check_command(-24.0).is_ok());
        assert_eq!(
            b.check_command(24.5),
            Err(Implausible::CommandRange { u: 24.5 })
        );
        assert!(b.check_command(f32::MAX).is_err());
        assert!(b.check_command(f32::NAN).is_err(), "NaN is never in range");
        assert_eq!(b.clip(30.0), (24.0, true));
        assert_eq!(b.clip(-30.0), (-24.0, true));
        assert_eq!(b.clip(3.0), (3.0, false));
    }

    #[test]
    fn states_are_checked_per_component() {
        let b = bounds("[limits]\nx_max = [100.0, 10.0]\n");
        assert!(b.check_component(0, 99.0).is_ok());
        assert!(b.check_component(1, 99.0).is_err());
        assert!(b.check_component(2, 0.0).is_err(), "no such component");
        assert_eq!(b.state_fault(&[50.0, -9.0], 1.0), None);
        let f = b.state_fault(&[50.0, -11.0], 2.5).expect("fault");
        assert_eq!((f.index, f.value, f.bound), (1, -11.0, 10.0));
        let msg = f.to_string();
        assert!(
            msg.contains("x[1]") && msg.contains("limits.x_max[1]") && msg.contains("t = 2.5"),
            "{msg}"
        );
        assert!(
            b.state_fault(&[f64::NAN, 0.0], 0.0).is_some(),
            "NaN is a fault"
        );
    }
}
