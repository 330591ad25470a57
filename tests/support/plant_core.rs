//! What the plant-core host tests share: the DC motor loop with x0 = [0.3, −0.2]
//! (h = 30 ms), scipy's c2d and split-input matrices of it for τ = 6.4 ms
//! (tests/data/references.json, scripts/gen-references.py), the exact step they
//! give, a command frame and a relative tolerance check. Included with `#[path]`;
//! the including binary declares `mod loop_toml` too.
#![allow(dead_code)] // each test binary uses its own part

use dsmc_can::can::CommandFrame;
use dsmc_can::config::LoopConfig;

pub const H: f64 = 0.03;
/// The input-switch delay of the reference's split matrices.
pub const TAU: f64 = 0.0064;

/// The DC motor loop at x0 = [0.3, −0.2] with `extra` tables merged in.
pub fn cfg(extra: &str) -> LoopConfig {
    let src = crate::loop_toml::dc_motor_loop(&format!("[plant]\nx0 = [0.3, -0.2]\n{extra}"));
    LoopConfig::from_toml_str(&src).unwrap_or_else(|e| panic!("test config: {e}"))
}

/// DC motor c2d (F, G) and split-input (G0(τ), G1(τ)) matrices at h = H, τ = TAU.
pub struct Ref {
    pub f: [[f64; 2]; 2],
    pub g: [f64; 2],
    pub g0: [f64; 2],
    pub g1: [f64; 2],
}

/// The DC motor matrices from scipy (references.json).
pub fn reference() -> Ref {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/references.json");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).expect("references.json"))
            .expect("json");
    let p = v["plants"]
        .as_array()
        .expect("plants")
        .iter()
        .find(|p| p["name"] == "dc-motor")
        .expect("dc-motor");
    assert_eq!(p["h"].as_f64(), Some(H));
    assert_eq!(p["split"]["tau"].as_f64(), Some(TAU));
    let vec2 = |x: &serde_json::Value| [x[0].as_f64().expect("num"), x[1].as_f64().expect("num")];
    Ref {
        f: [vec2(&p["c2d"]["f"][0]), vec2(&p["c2d"]["f"][1])],
        g: vec2(&p["c2d"]["g"]),
        g0: vec2(&p["split"]["g0"]),
        g1: vec2(&p["split"]["g1"]),
    }
}

impl Ref {
    /// x⁺ = F x + G0 u_new + G1 u_old: the input switched from u_old to u_new τ
    /// after the sample.
    pub fn step(&self, x: [f64; 2], u_new: f64, u_old: f64) -> [f64; 2] {
        let mut o = [0.0; 2];
        for (i, o) in o.iter_mut().enumerate() {
            *o =
                self.f[i][0] * x[0] + self.f[i][1] * x[1] + self.g0[i] * u_new + self.g1[i] * u_old;
        }
        o
    }
}

/// A command answering sample `sample` (its 4-bit sample_ref).
pub fn cmd(seq: u8, sample: u64, u: f32) -> CommandFrame {
    CommandFrame {
        seq,
        index: 0,
        sample_ref: (sample as u8) & 0x0F,
        t_us: 0,
        u,
    }
}

/// Every element of `a` within `tol` of `b`'s, relative to 1 + |b|.
pub fn close(a: &[f64], b: &[f64], tol: f64) {
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{a:?} vs {b:?}");
    }
}
