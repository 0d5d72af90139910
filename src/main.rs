//! `commonfate`: one binary over the server, worker and simulator libraries.

use clap::{Parser, Subcommand};

/// Learning instance segmentation by interaction.
#[derive(Debug, Parser)]
#[command(name = "commonfate", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The simulated tabletop world: COCO benchmark sets, previews, pick statistics.
    Sim(commonfate_worker::sim::cli::SimArgs),
    /// Run a robot worker (sim or HTTP robot bridge): segment, pick, place, spool, upload.
    Work(commonfate_worker::cli_work::WorkArgs),
    /// Run the server (interaction store, labeling, dataset API).
    Serve(commonfate_server::cli::ServeArgs),
    /// Export the self-labelled examples of a server data dir as a COCO directory.
    Export(commonfate_server::cli::ExportArgs),
    /// Benchmark ingest over HTTP on loopback (interactions/s, labeling ms per camera).
    BenchIngest(commonfate_server::bench::BenchIngestArgs),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Sim(args) => commonfate_worker::sim::cli::run(args),
        Command::Work(args) => commonfate_worker::cli_work::run(args),
        Command::Serve(args) => commonfate_server::cli::serve(args),
        Command::Export(args) => commonfate_server::cli::export(args),
        Command::BenchIngest(args) => commonfate_server::bench::run(args),
    }
}
