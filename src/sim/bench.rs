//! Throughput figure for `dsmc bench` (the bench CLI calls [`bench_throughput`]).

use std::time::Instant;

use crate::config::LoopConfig;

/// The benchmark loop: DC motor, Bartoszewicz law with Thiran surface and
/// actuator (3.33), thesis Poisson random total delay (3–55 ms, split evenly, late = lost) and, 10 %
/// Bernoulli loss, sine disturbance (held per sub-interval), exact
/// propagation. No trace is kept (rows go to a sink that folds them).
pub const BENCH_CONFIG: &str = r#"
title = "bench: DC motor, random delays"
[plant]
preset = "dc-motor"
x0 = [0.0, 0.0]
[timing]
h = 0.03
[design]
cs = [2.5156, 31.6288]
[law]
kind = "bartoszewicz"
psi = 1500.0
[actuator]
kind = "thesis-3.33"
[network]
total = { kind = "thesis_poisson", h = 0.03 }
[network.sc]
loss = { kind = "bernoulli", p = 0.1 }
[disturbance]
kind = "sine"
amplitude = 0.2
freq = 0.5
[reference]
kind = "square"
amplitude = 1.0
period = 4.0
[sim]
duration = 30000.0
"#;

/// Result of [`bench_throughput`].
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Throughput {
    pub periods: u64,
    /// Wall-clock seconds.
    pub seconds: f64,
    pub periods_per_second: f64,
    /// CPU seconds of the calling thread (immune to other load on the machine).
    pub cpu_seconds: f64,
    pub periods_per_cpu_second: f64,
}

/// CPU time of the calling thread (s).
fn thread_cpu_seconds() -> f64 {
    crate::rt::thread_cpu_ns() as f64 * 1e-9
}

/// Simulate `periods` periods of [`BENCH_CONFIG`] on the calling thread and
/// print and return the throughput (periods simulated per wall-clock second).
pub fn bench_throughput(periods: u64) -> anyhow::Result<Throughput> {
    bench_throughput_with(periods, &[])
}

/// [`bench_throughput`] with `--set`-style overrides on [`BENCH_CONFIG`].
pub fn bench_throughput_with(periods: u64, overrides: &[String]) -> anyhow::Result<Throughput> {
    let h = 0.03;
    let mut o = overrides.to_vec();
    o.push(format!("sim.duration={}", periods as f64 * h));
    let cfg = LoopConfig::parse_with(BENCH_CONFIG, None, &o)?;
    let mut sim = super::Simulation::new(&cfg, None)?;
    let mut acc = 0.0f64;
    let start = Instant::now();
    let cpu0 = thread_cpu_seconds();
    let stats = sim.run(|r| acc += r.e.abs())?;
    let cpu_seconds = thread_cpu_seconds() - cpu0;
    let seconds = start.elapsed().as_secs_f64();
    let p = stats.periods as f64;
    let t = Throughput {
        periods: stats.periods,
        seconds,
        periods_per_second: p / seconds,
        cpu_seconds,
        periods_per_cpu_second: p / cpu_seconds,
    };
    println!(
        "sim throughput: {} periods in {:.3} s wall = {:.3e} periods/s; {:.3} s CPU = {:.3e} periods per \
            CPU-second \
         (DC motor, Bartoszewicz + Thiran, thesis Poisson delays, 10 % loss, exact propagation; checksum \
             {acc:.6e})",
        t.periods, t.seconds, t.periods_per_second, t.cpu_seconds, t.periods_per_cpu_second
    );
    Ok(t)
}
