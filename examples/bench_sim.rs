//! `cargo run --release --example bench_sim [periods]`: prints simulator throughput.
fn main() -> anyhow::Result<()> {
    let n = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(2_000_000u64);
    dsmc_can::sim::bench_throughput(n)?;
    Ok(())
}
