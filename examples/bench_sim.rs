//! `cargo run --release --example bench_sim [periods] [--set key=value ...]`:
//! prints simulator throughput (the `dsmc bench` CLI calls the same function).
fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let n = args
        .next()
        .and_then(|a| a.parse().ok())
        .unwrap_or(2_000_000u64);
    let sets: Vec<String> = args.filter(|a| a != "--set").collect();
    dsmc_can::sim::bench::bench_throughput_with(n, &sets)?;
    Ok(())
}
