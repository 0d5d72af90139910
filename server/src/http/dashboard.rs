//! `GET /`: the dashboard. Plain server-rendered HTML (no script, no build step): counts,
//! the recent interactions with their label overlays, model versions with their AP,
//! training runs, and the AP curve drawn as inline SVG.

use std::fmt::Write as _;

use axum::Router;
use axum::extract::State;
use axum::response::Html;
use axum::routing::get;

use crate::error::ApiError;
use crate::http::AppState;
use crate::http::auth::ReadAccess;
use crate::store::{InteractionFilter, ModelVersion};

/// Routes of this resource.
pub fn router() -> Router<AppState> {
    Router::new().route("/", get(dashboard))
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn metric(v: &ModelVersion, path: &[&str]) -> Option<f64> {
    let mut cur = &v.metrics;
    for p in path {
        cur = cur.get(*p)?;
    }
    cur.as_f64()
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or_else(|| "–".to_string(), |x| format!("{x:.3}"))
}

/// One curve: name, colour, points.
type Curve<'a> = (&'a str, &'a str, Vec<(f64, f64)>);

/// An SVG line chart of (x, y) series with y in [0, 1].
fn svg_chart(series: &[Curve<'_>]) -> String {
    let (w, h, m) = (640.0, 260.0, 40.0);
    let x_max = series
        .iter()
        .flat_map(|s| s.2.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let px = |x: f64| m + (w - 2.0 * m) * x / x_max;
    let py = |y: f64| h - m - (h - 2.0 * m) * y.clamp(0.0, 1.0);
    let mut out = format!(
        r#"<svg id="ap-curve" xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">"#
    );
    let _ = write!(
        out,
        r##"<rect x="{m}" y="{m}" width="{}" height="{}" fill="none" stroke="#999"/>"##,
        w - 2.0 * m,
        h - 2.0 * m
    );
    for t in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let _ = write!(
            out,
            r##"<text x="{}" y="{}" font-size="10" text-anchor="end">{t:.2}</text>"##,
            m - 4.0,
            py(t) + 3.0
        );
    }
    let _ = write!(
        out,
        r##"<text x="{}" y="{}" font-size="11" text-anchor="middle">interactions seen (max {x_max:.0})</text>"##,
        w / 2.0,
        h - 8.0
    );
    for (k, (name, color, pts)) in series.iter().enumerate() {
        if pts.is_empty() {
            continue;
        }
        let path: Vec<String> = pts
            .iter()
            .map(|&(x, y)| format!("{:.1},{:.1}", px(x), py(y)))
            .collect();
        let _ = write!(
            out,
            r#"<polyline fill="none" stroke="{color}" stroke-width="2" points="{}"/>"#,
            path.join(" ")
        );
        for &(x, y) in pts {
            let _ = write!(
                out,
                r#"<circle cx="{:.1}" cy="{:.1}" r="3" fill="{color}"/>"#,
                px(x),
                py(y)
            );
        }
        let _ = write!(
            out,
            r#"<text x="{}" y="{}" font-size="11" fill="{color}">{}</text>"#,
            m + 8.0,
            m + 14.0 + 14.0 * k as f64,
            esc(name)
        );
    }
    out.push_str("</svg>");
    out
}

/// The dashboard page.
#[utoipa::path(get, path = "/", tag = "ops",
    responses((status = 200, content_type = "text/html", body = String)))]
pub async fn dashboard(
    _r: ReadAccess,
    State(state): State<AppState>,
) -> Result<Html<String>, ApiError> {
    let store = &state.store;
    let n = store.count_interactions().await?;
    let (pos, neg) = store.label_outcomes(None).await?;
    let recent = store
        .list_interactions(&InteractionFilter::default(), 12)
        .await?;
    let mut versions = store.list_model_versions().await?;
    let runs = store.list_training_runs(20).await?;
    let active = state.engine.active_version();

    let mut html = String::new();
    let _ = write!(
        html,
        r#"<!doctype html><html lang="en"><head><meta charset="utf-8"><title>commonfate</title>
<style>body{{font-family:sans-serif;margin:1.5em;color:#222}}table{{border-collapse:collapse;margin-bottom:1em}}
td,th{{border:1px solid #ccc;padding:3px 7px;font-size:13px}}img{{width:215px;border:1px solid #ddd}}
.pos{{color:#070}}.neg{{color:#a00}}</style></head><body>
<h1>commonfate</h1>
<p id="summary">{n} interactions · {pos} positive / {neg} negative labels · serving <b id="active-model">{}</b>
· <a href="/openapi.json">API</a> · <a href="/metrics">metrics</a> · <a href="/dataset/coco">dataset</a></p>"#,
        esc(active.as_deref().unwrap_or("no model"))
    );

    html.push_str("<h2>Recent interactions</h2><table id=\"interactions\"><tr><th>id</th><th>robot</th><th>model</th><th>pick</th><th>place</th><th>pick (before, mask)</th><th>place (after, mask)</th></tr>");
    for r in &recent {
        let cam0 = r.labels.iter().find(|l| l.camera == 0).or(r.labels.first());
        let (pick, place, cam) = match cam0 {
            Some(l) => (l.pick.positive, l.place.positive, l.camera),
            None => (false, false, 0),
        };
        let tag = |b: bool| {
            if b {
                "<span class=\"pos\">moved</span>"
            } else {
                "<span class=\"neg\">nothing</span>"
            }
        };
        let _ = write!(
            html,
            r#"<tr class="interaction"><td>{id}</td><td>{robot}</td><td>{model}</td><td>{}</td><td>{}</td>
<td><img loading="lazy" alt="pick overlay" src="/interactions/{id}/cameras/{cam}/pick_overlay"></td>
<td><img loading="lazy" alt="place overlay" src="/interactions/{id}/cameras/{cam}/place_overlay"></td></tr>"#,
            tag(pick),
            tag(place),
            id = r.id,
            robot = esc(&r.meta.robot_id),
            model = esc(r.meta.model_version.as_deref().unwrap_or("explore")),
        );
    }
    html.push_str("</table>");

    html.push_str("<h2>Model versions</h2><table id=\"models\"><tr><th>version</th><th>source</th><th>parent</th><th>interactions seen</th><th>test AP@0.3</th><th>test AP@0.5</th><th>val AP@0.5</th><th>validation AP@0.5</th><th>active</th></tr>");
    for v in &versions {
        let _ = write!(
            html,
            r#"<tr class="model"><td>{}</td><td>{:?}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>"#,
            esc(&v.version),
            v.source,
            esc(v.parent.as_deref().unwrap_or("–")),
            v.interactions_seen.map_or("–".into(), |n| n.to_string()),
            fmt_opt(metric(v, &["test", "ap30"])),
            fmt_opt(metric(v, &["test", "ap50"])),
            fmt_opt(metric(v, &["val", "ap50"])),
            fmt_opt(metric(v, &["validation_ap50"])),
            if v.active { "●" } else { "" }
        );
    }
    html.push_str("</table>");

    html.push_str("<h2>Training runs</h2><table id=\"training\"><tr><th>run</th><th>state</th><th>from</th><th>to</th><th>examples</th><th>steps</th><th>loss</th><th>seconds</th><th>message</th></tr>");
    for r in &runs {
        let _ = write!(
            html,
            r#"<tr class="run"><td>{}</td><td>{:?}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>"#,
            r.id,
            r.state,
            esc(r.parent.as_deref().unwrap_or("–")),
            esc(r.result.as_deref().unwrap_or("–")),
            r.examples,
            r.steps,
            esc(&r.loss),
            fmt_opt(r.metrics.get("train_seconds").and_then(|v| v.as_f64())),
            esc(r.message.as_deref().unwrap_or(""))
        );
    }
    html.push_str("</table>");

    versions.sort_by_key(|v| v.id);
    let curve = |path: &[&str]| -> Vec<(f64, f64)> {
        versions
            .iter()
            .filter_map(|v| Some((v.interactions_seen.unwrap_or(0) as f64, metric(v, path)?)))
            .collect()
    };
    html.push_str("<h2>AP vs interactions</h2>");
    html.push_str(&svg_chart(&[
        ("test AP@0.5", "#c81e1e", curve(&["test", "ap50"])),
        ("test AP@0.3", "#005ac8", curve(&["test", "ap30"])),
        ("validation AP@0.5", "#777", curve(&["validation_ap50"])),
    ]));
    html.push_str("<p>Versions are evaluated by <code>commonfate demo</code> (test/val) or by the scheduler's <code>--validation-coco</code>.</p></body></html>\n");
    Ok(Html(html))
}
