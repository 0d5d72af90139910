//! `commonfate-worker`: the robot PC's binary. The same as `commonfate work`, without the
//! server and the ML stack (the robot PC installs only this crate).

use clap::Parser;

/// commonfate robot worker: segment, pick, place, spool, upload.
#[derive(Debug, Parser)]
#[command(name = "commonfate-worker", version, about, long_about = None)]
struct Cli {
    #[command(flatten)]
    work: commonfate_worker::cli_work::WorkArgs,
}

fn main() -> anyhow::Result<()> {
    commonfate_worker::cli_work::init_tracing();
    commonfate_worker::cli_work::run(Cli::parse().work)
}
