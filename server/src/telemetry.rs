//! Tracing (EnvFilter, optional JSON lines) and the process-wide Prometheus recorder.

use std::sync::OnceLock;

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

/// Installs the tracing subscriber (`RUST_LOG`, default `info`); a no-op if one is already
/// installed (the `commonfate` binary installs its own).
pub fn init_tracing(json: bool) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}

/// The Prometheus handle; the recorder is installed globally on first use (once per process,
/// shared by every `Application` a test starts).
pub fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let seconds = [
                0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
            ];
            let recorder = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &seconds)
                .expect("non-empty bucket list; this is a bug")
                .build_recorder();
            let handle = recorder.handle();
            // Fails only if another recorder was installed first; metrics then go there.
            if metrics::set_global_recorder(recorder).is_err() {
                tracing::warn!("a metrics recorder was already installed; /metrics may be empty");
            }
            describe();
            handle
        })
        .clone()
}

fn describe() {
    metrics::describe_counter!(
        "commonfate_uploads_total",
        "POST /interactions by status (created, duplicate, rejected)"
    );
    metrics::describe_counter!(
        "commonfate_labels_total",
        "labels stored, by kind (pick, place) and outcome"
    );
    metrics::describe_histogram!(
        "commonfate_upload_duration_seconds",
        "POST /interactions latency"
    );
    metrics::describe_histogram!(
        "commonfate_label_duration_seconds",
        "labeling time of one camera (both examples)"
    );
    metrics::describe_counter!(
        "commonfate_http_requests_total",
        "HTTP requests by method, route, status"
    );
    metrics::describe_histogram!(
        "commonfate_http_request_duration_seconds",
        "HTTP latency by method and route"
    );
}
