//! `commonfate`: one binary over the server, worker and simulator libraries.

use clap::{Parser, Subcommand};

mod abuse;
mod bench;
mod curve;
mod demo;
mod experiments;
mod grasps;
mod harness;
mod progress;
mod pull;
mod rearrange;
mod report;

/// Learning instance segmentation by interaction.
#[derive(Debug, Parser)]
#[command(name = "commonfate", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The main job: server + simulated robots, passive pretraining, the active loop with
    /// retraining, evaluation of every model version, and OUT/report.html.
    Demo(demo::DemoArgs),
    /// Run the server (interaction store, labeling, dataset API).
    Serve(commonfate_server::cli::ServeArgs),
    /// Export the self-labelled examples of a server data dir as a COCO directory.
    Export(commonfate_server::cli::ExportArgs),
    /// Copy a server's rows into another database (SQLite to PostgreSQL or back), keeping
    /// ids; the blobs and models stay in the data directory.
    MigrateStore(commonfate_server::cli::MigrateStoreArgs),
    /// Benchmarks: `bench segment`, `bench ingest`, `bench train`, `bench abuse`,
    /// `bench experiments`, `bench curve`.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Train the segmentation network on COCO directories, or on a server's labelled
    /// examples (--from-server, pulled over HTTP; --push uploads the result), and write a
    /// model directory.
    Train(TrainCommand),
    /// Run a robot worker (sim or HTTP robot bridge): segment, pick, place, spool, upload.
    Work(commonfate_worker::cli_work::WorkArgs),
    /// The simulated tabletop: COCO benchmark sets, preview sheet, pick error-mode mix.
    Sim(commonfate_sim::cli::SimArgs),
    /// Average the weights of model directories of one configuration into a new model.
    Average(commonfate_model::soup::AverageArgs),
    /// Evaluate an exported model on a COCO directory: AP@0.3/0.5 and per-stage timings.
    Eval(commonfate_model::eval_cli::EvalArgs),
    /// The downstream task: move objects (sim robot) until the table looks like a target
    /// image, with the learned segmentation, ground-truth masks and bottom-up proposals.
    Rearrange(rearrange::RearrangeArgs),
}

/// `commonfate train`: the training options, and where the data comes from.
#[derive(Debug, clap::Args)]
struct TrainCommand {
    #[command(flatten)]
    train: commonfate_model::train_cli::TrainArgs,
    #[command(flatten)]
    pull: pull::PullArgs,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    // Long jobs with progress bars (and an in-process server): only warnings interleave
    // with the bars unless RUST_LOG says.
    let default = match cli.command {
        Command::Demo(_)
        | Command::Rearrange(_)
        | Command::Bench(bench::BenchCommand::Experiments(_))
        | Command::Bench(bench::BenchCommand::Curve(_))
        | Command::Bench(bench::BenchCommand::Grasps(_)) => "warn",
        _ => "info",
    };
    // `serve` installs its own subscriber (text or JSON lines, `--log-json`).
    if !matches!(cli.command, Command::Serve(_)) {
        tracing_subscriber::fmt()
            .with_env_filter(
                tracing_subscriber::EnvFilter::try_from_default_env()
                    .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default)),
            )
            .with_writer(std::io::stderr)
            .init();
    }
    match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Serve(args) => commonfate_server::cli::serve(args),
        Command::Export(args) => commonfate_server::cli::export(args),
        Command::MigrateStore(args) => commonfate_server::cli::migrate_store(args),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Train(args) => pull::train(args.pull, args.train),
        Command::Work(args) => commonfate_worker::cli_work::run(args),
        Command::Sim(args) => commonfate_sim::cli::run(args),
        Command::Average(args) => commonfate_model::soup::run(args),
        Command::Eval(args) => commonfate_model::eval_cli::run(args),
        Command::Rearrange(args) => rearrange::run(args),
    }
}
