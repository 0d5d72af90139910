//! Build, then run: [`Application::build`] opens the store, binds the listener (port 0 in
//! tests) and reports the real port; [`Application::run_until_stopped`] serves until
//! SIGINT/SIGTERM (or a given future) and then drains in-flight requests.

use std::future::Future;
use std::net::SocketAddr;

use anyhow::Context;
use tokio::net::TcpListener;

use crate::config::ServerConfig;
use crate::http::{AppState, router};
use crate::store::Store;

/// A bound, ready server.
#[derive(Debug)]
pub struct Application {
    listener: TcpListener,
    state: AppState,
    addr: SocketAddr,
    scheduler: crate::scheduler::Scheduler,
}

/// How often a server on PostgreSQL checks which version the database marks active.
pub const FOLLOW_ACTIVE_EVERY: std::time::Duration = std::time::Duration::from_secs(2);

impl Application {
    /// Opens the store in `config.data` (applying migrations) and binds `config.addr`.
    pub async fn build(config: ServerConfig) -> anyhow::Result<Application> {
        let label_config = config.load_label_config()?;
        // Training settings are checked now, not at the first scheduled run.
        commonfate_model::loss::MaskLoss::from_name(&config.train_loss).context("--train-loss")?;
        commonfate_model::config::NetConfig::preset(&config.train_preset)
            .context("--train-preset")?;
        for dir in &config.replay_coco {
            let ds = commonfate_proto::coco::CocoDataset::load(dir)
                .with_context(|| format!("--replay-coco {}", dir.display()))?;
            if ds.annotations.is_empty() {
                anyhow::bail!(
                    "--replay-coco {}: no annotation to replay (a set with objects is needed)",
                    dir.display()
                );
            }
        }
        let database_url = config.database_url.as_ref().map(|u| u.expose());
        let store = Store::connect_with_blobs(database_url, config.blobs.as_deref(), &config.data)
            .await
            .with_context(|| match database_url {
                Some(url) => format!(
                    "opening the store at {} (blobs in {})",
                    crate::store::redact_url(url),
                    config.data.display()
                ),
                None => format!("opening the store in {}", config.data.display()),
            })?;
        let listener = TcpListener::bind(config.addr)
            .await
            .with_context(|| format!("binding {}", config.addr))?;
        let addr = listener.local_addr().context("reading the bound address")?;
        // One server per SQLite file: a run left `running` was interrupted by its last stop.
        // On PostgreSQL another server may be training now; the next holder of the training
        // lease marks a dead holder's runs instead (crate::leadership).
        let interrupted = match store.backend() {
            crate::store::Backend::Sqlite => store
                .fail_interrupted_runs()
                .await
                .context("marking interrupted training runs")?,
            crate::store::Backend::Postgres => 0,
        };
        if interrupted > 0 {
            tracing::warn!(
                runs = interrupted,
                "training runs interrupted by the last stop marked failed"
            );
        }
        let cli_model = config.model.clone();
        let state = AppState::new(store, config, label_config);
        state
            .registry
            .restore(cli_model.as_deref())
            .await
            .context("activating the model")?;
        let scheduler = crate::scheduler::Scheduler::new(
            state.store.clone(),
            state.registry.clone(),
            state.config.clone(),
            state.leadership.clone(),
        );
        if !state.auth.enabled() {
            tracing::warn!("no worker or admin tokens configured: authentication is OFF");
        }
        tracing::info!(%addr, data = %state.config.data.display(), labeler = %state.label_config.fingerprint(), "commonfate server ready");
        Ok(Application {
            listener,
            state,
            addr,
            scheduler,
        })
    }

    /// The bound address (with the real port when built with port 0).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The bound port.
    pub fn port(&self) -> u16 {
        self.addr.port()
    }

    /// The shared state (tests inspect the store through it).
    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// The training scheduler (tests drive it with `step`).
    pub fn scheduler(&self) -> &crate::scheduler::Scheduler {
        &self.scheduler
    }

    /// Serves until SIGINT or SIGTERM.
    pub async fn run_until_stopped(self) -> anyhow::Result<()> {
        self.run_until(shutdown_signal()).await
    }

    /// Serves until `stop` completes, then stops accepting, finishes in-flight requests and
    /// closes the store.
    pub async fn run_until(
        self,
        stop: impl Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        let store = self.state.store.clone();
        let leadership = self.state.leadership.clone();
        let mut background = Vec::new();
        if self.state.config.update_interval > 0 {
            // Take (or wait for) the training lease before the first run can be due.
            leadership.renew(&store).await;
            background.push(leadership.clone().spawn(store.clone()));
            background.push(self.scheduler.clone().spawn(
                self.state.ingested.clone(),
                std::time::Duration::from_secs(5),
            ));
        }
        if store.blobs().is_bucket() {
            // Versions whose files are only in this server's directory (registered while the
            // blobs were in a directory) go into the bucket, for replicas on other machines.
            let registry = self.state.registry.clone();
            background.push(tokio::spawn(async move {
                if let Err(e) = registry.publish_local_versions().await {
                    tracing::error!(error = %e, "putting this server's model versions into the bucket failed");
                }
            }));
        }
        if store.backend() == crate::store::Backend::Postgres {
            // Serve what another server on the database activates.
            background.push(
                self.state
                    .registry
                    .clone()
                    .spawn_follower(FOLLOW_ACTIVE_EVERY),
            );
        }
        let app = router(self.state);
        axum::serve(self.listener, app)
            .with_graceful_shutdown(stop)
            .await
            .context("serving HTTP")?;
        for task in background {
            // A run in progress is abandoned; the next holder of the lease marks it failed.
            task.abort();
        }
        leadership.release(&store).await;
        store.close().await;
        tracing::info!("server stopped");
        Ok(())
    }

    /// Serves on a task of the current tokio runtime until [`InProcessServer::stop`]: the
    /// in-process server of the demo, the experiments and the benches.
    pub fn spawn(self) -> InProcessServer {
        let (addr, state, scheduler) = (self.addr, self.state.clone(), self.scheduler.clone());
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(self.run_until(async {
            let _ = stopped.await;
        }));
        InProcessServer {
            url: format!("http://{addr}"),
            addr,
            state,
            scheduler,
            stop,
            task,
        }
    }
}

/// A server running on a task of this process ([`Application::spawn`]). Keep it until
/// [`InProcessServer::stop`]: dropping it drops the stop channel, which starts the graceful
/// shutdown at once.
#[derive(Debug)]
pub struct InProcessServer {
    /// `http://ADDR`.
    pub url: String,
    /// The bound address.
    pub addr: SocketAddr,
    /// Its state (store, registry, engine), for callers that look inside.
    pub state: AppState,
    /// Its training scheduler (the demo asks it for a last run when the robots are done).
    pub scheduler: crate::scheduler::Scheduler,
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl InProcessServer {
    /// Builds the server from `config` and serves it on a task of the current runtime.
    pub async fn start(config: ServerConfig) -> anyhow::Result<InProcessServer> {
        Ok(Application::build(config).await?.spawn())
    }

    /// Stops accepting, finishes in-flight requests, closes the store and waits for it.
    pub async fn stop(self) -> anyhow::Result<()> {
        let _ = self.stop.send(());
        self.task.await.context("the server task")?
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT: shutting down"),
        _ = term => tracing::info!("SIGTERM: shutting down"),
    }
}
