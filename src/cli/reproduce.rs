//! `dsmc reproduce` (not built yet; see the open issues).

#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`dsmc reproduce` is not implemented yet")
}
