//! Command-line front ends: `commonfate serve`, `commonfate export`, `commonfate bench ingest`
//! (and the `commonfate-server` binary, which is `serve` alone). `main` is synchronous; each
//! `run` starts its own tokio runtime.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::config::ServerConfig;
use crate::http::dataset::CocoSelection;
use crate::label::ExampleKind;
use crate::startup::Application;
use crate::store::Store;

/// `commonfate serve`: run the server.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// Server configuration.
    #[command(flatten)]
    pub config: ServerConfig,
}

/// `commonfate export`: write the self-labelled dataset as a COCO directory.
#[derive(Debug, Clone, Args)]
pub struct ExportArgs {
    /// Server data directory.
    #[arg(long, env = "COMMONFATE_DATA")]
    pub data: PathBuf,
    /// The server's database, when it is not `DATA/commonfate.sqlite` (see `serve
    /// --database-url`).
    #[arg(long, env = "COMMONFATE_DATABASE_URL", hide_env_values = true)]
    pub database_url: Option<String>,
    /// The server's blob bucket, when it is not `DATA/blobs` (see `serve --blobs`).
    #[arg(long, env = "COMMONFATE_BLOBS")]
    pub blobs: Option<String>,
    /// Output directory (gets `annotations.json` and `images/`).
    #[arg(long)]
    pub coco: PathBuf,
    /// Only this camera.
    #[arg(long)]
    pub camera: Option<u32>,
    /// Only `pick` or `place` examples.
    #[arg(long, value_enum)]
    pub kind: Option<ExampleKind>,
    /// Also export negative examples (images without annotations; failed picks carry
    /// their `negative_windows`).
    #[arg(long)]
    pub include_negatives: bool,
    /// Also export the failed picks with their `negative_windows` (background at the
    /// window the robot acted on), which `train --coco` uses as score-head negatives; no
    /// other negative. This is what a training run on the export wants.
    #[arg(long)]
    pub background_windows: bool,
}

/// `commonfate migrate-store`: copy a server's rows into another database.
#[derive(Debug, Clone, Args)]
pub struct MigrateStoreArgs {
    /// Server data directory (its blobs and models are used as they are, not copied).
    #[arg(long, env = "COMMONFATE_DATA")]
    pub data: PathBuf,
    /// The database to copy from; default: the embedded `DATA/commonfate.sqlite`.
    #[arg(long)]
    pub from: Option<String>,
    /// The database to copy into, e.g. `postgres://user:password@host/db`. Migrations are
    /// applied to it; it must hold no rows. Afterwards start the server with
    /// `--database-url` set to it.
    #[arg(long)]
    pub to: String,
}

/// Copies every row of one store into another, keeping ids, in one transaction.
pub fn migrate_store(args: MigrateStoreArgs) -> anyhow::Result<()> {
    use crate::store::redact_url;
    runtime()?.block_on(async move {
        let source_name = match &args.from {
            Some(url) => redact_url(url),
            None => {
                let file = args.data.join("commonfate.sqlite");
                // Opening a missing file would create an empty store and copy nothing.
                anyhow::ensure!(
                    file.is_file(),
                    "{} does not exist: --data must be a server data directory (or give --from)",
                    file.display()
                );
                file.display().to_string()
            }
        };
        crate::store::Backend::of_url(&args.to)?;
        let source = Store::connect(args.from.as_deref(), &args.data)
            .await
            .with_context(|| format!("opening {source_name}"))?;
        let dest = Store::connect(Some(&args.to), &args.data)
            .await
            .with_context(|| format!("opening {}", redact_url(&args.to)))?;
        let total: u64 = source.table_counts().await?.iter().map(|(_, n)| n).sum();
        println!(
            "copying {total} rows from {source_name} to {}",
            redact_url(&args.to)
        );
        let bar = indicatif::ProgressBar::new(total).with_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} rows  {msg}")
                .expect("a valid template"),
        );
        let mut done_before = 0u64;
        let mut current = String::new();
        let mut last_in_table = 0u64;
        let counts = source
            .copy_into(&dest, |table, copied| {
                if table != current {
                    done_before += last_in_table;
                    current = table.to_string();
                }
                last_in_table = copied;
                bar.set_position(done_before + copied);
                bar.set_message(table.to_string());
            })
            .await
            .context("copying")?;
        bar.finish_and_clear();
        let check = dest.table_counts().await?;
        anyhow::ensure!(
            check == counts,
            "the destination holds {check:?} after copying {counts:?}"
        );
        source.close().await;
        dest.close().await;
        println!("| table | rows |");
        println!("|---|---|");
        for (t, n) in &counts {
            println!("| {t} | {n} |");
        }
        println!(
            "done: serve with --data {} --database-url <the --to URL>",
            args.data.display()
        );
        Ok(())
    })
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")
}

/// Runs the server until SIGINT/SIGTERM.
pub fn serve(args: ServeArgs) -> anyhow::Result<()> {
    crate::telemetry::init_tracing(args.config.log_json);
    runtime()?.block_on(async move {
        let app = Application::build(args.config).await?;
        // One machine-readable line on stdout, for scripts that start with port 0.
        println!("commonfate listening on http://{}", app.addr());
        app.run_until_stopped().await
    })
}

/// Exports the COCO directory.
pub fn export(args: ExportArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async move {
        let store = Store::connect_with_blobs(
            args.database_url.as_deref(),
            args.blobs.as_deref(),
            &args.data,
        )
        .await
        .with_context(|| format!("opening the store of {}", args.data.display()))?;
        let sel = CocoSelection {
            camera: args.camera,
            kind: args.kind,
            include_negatives: args.include_negatives,
            background_windows: args.background_windows,
        };
        let ds = crate::export::export_coco(&store, &args.coco, &sel).await?;
        store.close().await;
        println!(
            "wrote {} images, {} annotations to {}",
            ds.images.len(),
            ds.annotations.len(),
            args.coco.display()
        );
        Ok(())
    })
}
