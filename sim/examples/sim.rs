//! `sim`: the simulator commands without the rest of commonfate (for a robot PC or
//! quick iteration): the same as `commonfate sim …`.

use clap::Parser;
use commonfate_sim::cli::{SimArgs, SimCommand, run};

/// The simulated tabletop world.
#[derive(Debug, Parser)]
#[command(name = "sim")]
struct Cli {
    #[command(subcommand)]
    command: SimCommand,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    run(SimArgs {
        command: cli.command,
    })
}
