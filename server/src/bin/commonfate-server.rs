//! `commonfate-server`: the server alone, for deployment (same flags and `COMMONFATE_*`
//! variables as `commonfate serve`).

use clap::Parser;

/// commonfate server: interaction store, labeling, dataset API.
#[derive(Debug, Parser)]
#[command(name = "commonfate-server", version, about)]
struct Cli {
    #[command(flatten)]
    serve: commonfate_server::cli::ServeArgs,
}

fn main() -> anyhow::Result<()> {
    commonfate_server::cli::serve(Cli::parse().serve)
}
