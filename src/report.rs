//! The demo's report: `report.json`, PNG plots drawn with plotters, and `report.html` that
//! shows them with the numbers.
//!
//! Text in the plots needs a TrueType font; the common system locations are tried (DejaVu,
//! Liberation). Without one the plots are drawn without labels and the HTML says so.

use std::path::Path;

use anyhow::Context;
use commonfate_proto::coco::CocoDataset;
use commonfate_proto::mask::Mask;
use image::RgbImage;
use plotters::prelude::*;

use crate::demo::{DemoReport, Evaluated};

const FONT_PATHS: [&str; 5] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
];

/// Registers the first font found as plotters' `sans-serif`; whether one was found.
fn register_font() -> bool {
    static FOUND: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FOUND.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

pub(crate) type Series<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);

pub(crate) fn line_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    x_max: f64,
    series: &[Series<'_>],
) -> anyhow::Result<()> {
    let text = register_font();
    let (w, h) = (720u32, 420u32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    draw_lines(
        &mut buf,
        (w, h),
        text,
        title,
        x_label,
        y_label,
        x_max,
        series,
    )?;
    RgbImage::from_raw(w, h, buf)
        .context("plot buffer size")?
        .save(path)
        .with_context(|| format!("writing {}", path.display()))
}

#[allow(clippy::too_many_arguments)]
fn draw_lines(
    buf: &mut [u8],
    size: (u32, u32),
    text: bool,
    title: &str,
    x_label: &str,
    y_label: &str,
    x_max: f64,
    series: &[Series<'_>],
) -> anyhow::Result<()> {
    // Drawn into an RGB buffer and encoded by the image crate (no plotters encoder).
    let root = BitMapBackend::with_buffer(buf, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut b = ChartBuilder::on(&root);
    b.margin(16).x_label_area_size(40).y_label_area_size(50);
    if text {
        b.caption(title, ("sans-serif", 20));
    }
    // AP values early in training are small: scale y to the data (at least 0.1, at most 1).
    let y_max = series
        .iter()
        .flat_map(|s| s.2.iter().map(|p| p.1))
        .fold(0.0f64, f64::max);
    let y_max = (y_max * 1.25).clamp(0.1, 1.0);
    let mut chart = b
        .build_cartesian_2d(0.0..x_max.max(1.0), 0.0..y_max)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc(x_label).y_desc(y_label);
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(|e| anyhow::anyhow!("{e}"))?;
    // A series without points (a chain that was skipped) is neither drawn nor listed.
    for (name, color, pts) in series.iter().filter(|s| !s.2.is_empty()) {
        let c = *color;
        let s = chart
            .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if text {
            s.label(*name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
            });
        }
        chart
            .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    if text {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::LowerRight)
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}

const PALETTE: [[u8; 3]; 8] = [
    [230, 25, 75],
    [60, 180, 75],
    [255, 225, 25],
    [0, 130, 200],
    [245, 130, 48],
    [145, 30, 180],
    [70, 240, 240],
    [240, 50, 230],
];

/// The image with `masks` blended over it in distinct colours, outlines drawn solid.
pub fn overlay(img: &RgbImage, masks: &[Mask]) -> RgbImage {
    let mut out = img.clone();
    for (k, m) in masks.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        for y in 0..m.height() {
            for x in 0..m.width() {
                if !m.get(x, y) {
                    continue;
                }
                let edge = x == 0
                    || y == 0
                    || x + 1 == m.width()
                    || y + 1 == m.height()
                    || !m.get(x - 1, y)
                    || !m.get(x + 1, y)
                    || !m.get(x, y - 1)
                    || !m.get(x, y + 1);
                let p = out.get_pixel_mut(x, y);
                for (v, &ci) in p.0.iter_mut().zip(&c) {
                    *v = if edge {
                        ci
                    } else {
                        ((u16::from(*v) + u16::from(ci)) / 2) as u8
                    };
                }
            }
        }
    }
    out
}

/// A grid of the first `n` test images with the model's masks scoring ≥ 0.5 (at most 8).
/// Hypotheses drawn per test image in `masks.png`.
const MASKS_PER_IMAGE: usize = 5;

fn mask_grid(
    ev: &Evaluated,
    test_dir: &Path,
    gt: &CocoDataset,
    n: usize,
) -> anyhow::Result<RgbImage> {
    let cols = 3u32;
    let imgs: Vec<_> = gt.images.iter().take(n).collect();
    let (tw, th) = imgs
        .first()
        .map(|i| (i.width, i.height))
        .context("the test split has no images")?;
    let rows = (imgs.len() as u32).div_ceil(cols);
    let mut grid = RgbImage::from_pixel(cols * tw, rows * th, image::Rgb([255, 255, 255]));
    for (k, info) in imgs.iter().enumerate() {
        let path = CocoDataset::image_path(test_dir, info);
        let img = image::open(&path)
            .with_context(|| format!("reading {}", path.display()))?
            .to_rgb8();
        // The best hypotheses whatever their score: a fixed score threshold shows nothing
        // for a model whose scores are low but whose ranking is useful.
        let mut mine: Vec<_> = ev
            .test_detections
            .iter()
            .filter(|d| d.image_id == info.id)
            .collect();
        mine.sort_by(|a, b| b.score.total_cmp(&a.score));
        let masks: Vec<Mask> = mine
            .into_iter()
            .take(MASKS_PER_IMAGE)
            .filter_map(|d| Mask::from_rle(&d.segmentation).ok())
            .collect();
        let tile = overlay(&img, &masks);
        let (x, y) = ((k as u32 % cols) * tw, (k as u32 / cols) * th);
        image::imageops::replace(&mut grid, &tile, i64::from(x), i64::from(y));
    }
    Ok(grid)
}

fn pr_plot(path: &Path, curves: &[(&str, RGBColor, &Evaluated)]) -> anyhow::Result<()> {
    let series: Vec<Series<'_>> = curves
        .iter()
        .map(|(name, c, ev)| {
            let pts = ev
                .test_report
                .thresholds
                .iter()
                .find(|t| (t.iou_thr - 0.5).abs() < 1e-9)
                .map(|t| {
                    // Interpolated (monotone) precision, as AP integrates it.
                    let mut p = t.pr.precision.clone();
                    for i in (0..p.len().saturating_sub(1)).rev() {
                        p[i] = p[i].max(p[i + 1]);
                    }
                    t.pr.recall.iter().copied().zip(p).collect()
                })
                .unwrap_or_default();
            (*name, *c, pts)
        })
        .collect();
    line_plot(
        path,
        "Precision-recall on the test split (IoU 0.5)",
        "recall",
        "precision",
        1.0,
        &series,
    )
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// Writes `report.json`, the plots and `report.html` into `out`.
pub fn write(
    out: &Path,
    report: &DemoReport,
    evaluated: &[(String, Evaluated)],
    test_dir: &Path,
    test: &CocoDataset,
) -> anyhow::Result<()> {
    let json = serde_json::to_string_pretty(report)?;
    std::fs::write(out.join("report.json"), json + "\n").context("writing report.json")?;
    let x_max = report
        .versions
        .iter()
        .map(|v| v.interactions as f64)
        .fold(1.0, f64::max);
    let pts = |f: &dyn Fn(&crate::demo::VersionPoint) -> f64| -> Vec<(f64, f64)> {
        report
            .versions
            .iter()
            .map(|v| (v.interactions as f64, f(v)))
            .collect()
    };
    line_plot(
        &out.join("ap.png"),
        "AP vs interactions (test: unseen objects on unseen backgrounds)",
        "interactions",
        "AP",
        x_max,
        &[
            ("test AP@0.3", RGBColor(0, 90, 200), pts(&|v| v.test.ap30)),
            ("test AP@0.5", RGBColor(200, 30, 30), pts(&|v| v.test.ap50)),
            ("val AP@0.5", RGBColor(120, 120, 120), pts(&|v| v.val.ap50)),
            (
                "bottom-up test AP@0.3",
                RGBColor(120, 170, 230),
                vec![
                    (0.0, report.bottom_up.test.ap30),
                    (x_max, report.bottom_up.test.ap30),
                ],
            ),
            (
                "bottom-up test AP@0.5",
                RGBColor(230, 140, 140),
                vec![
                    (0.0, report.bottom_up.test.ap50),
                    (x_max, report.bottom_up.test.ap50),
                ],
            ),
        ],
    )?;
    // Pick success of the interactions acted on each version, placed at the interactions
    // that version had seen.
    let pick: Vec<(f64, f64)> = report
        .pick_rates
        .iter()
        .filter_map(|r| {
            let v = r.version.as_ref()?;
            let p = report.versions.iter().find(|p| &p.version == v)?;
            Some((
                p.interactions as f64,
                r.positive as f64 / r.interactions.max(1) as f64,
            ))
        })
        .collect();
    line_plot(
        &out.join("recall.png"),
        "The robot's own hypotheses vs interactions",
        "interactions",
        "fraction",
        x_max,
        &[
            (
                "test recall at precision >= 0.5",
                RGBColor(0, 140, 70),
                pts(&|v| v.test.recall_at_p50),
            ),
            ("pick success (camera 0)", RGBColor(160, 60, 160), pick),
        ],
    )?;
    let mut curves = Vec::new();
    if let Some((name, ev)) = evaluated.first() {
        curves.push((name.as_str(), RGBColor(120, 120, 120), ev));
    }
    if let Some((name, ev)) = evaluated.last().filter(|_| evaluated.len() > 1) {
        curves.push((name.as_str(), RGBColor(200, 30, 30), ev));
    }
    pr_plot(&out.join("pr.png"), &curves)?;
    if let Some((_, ev)) = evaluated.last() {
        mask_grid(ev, test_dir, test, 6)?
            .save(out.join("masks.png"))
            .context("writing masks.png")?;
    }

    let mut rows = String::new();
    for v in &report.versions {
        rows.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td><td>{:.0} %</td><td>{:.0} %</td><td>{:.3}</td><td>{:.0}</td></tr>\n",
            html_escape(&v.version),
            v.interactions,
            v.test.ap30,
            v.test.ap50,
            v.test.recall_at_p50,
            100.0 * v.test.first_recall,
            100.0 * v.test.first_background,
            v.val.ap50,
            v.at_s
        ));
    }
    let b = &report.bottom_up;
    rows.push_str(&format!(
        "<tr><td>bottom-up (no learning)</td><td>–</td><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td><td>{:.0} %</td><td>{:.0} %</td><td>{:.3}</td><td>–</td></tr>\n",
        b.test.ap30,
        b.test.ap50,
        b.test.recall_at_p50,
        100.0 * b.test.first_recall,
        100.0 * b.test.first_background,
        b.val.ap50
    ));
    let fonts = if register_font() {
        ""
    } else {
        "<p><em>No TrueType font was found, so the plots have no axis labels: x is interactions (or recall), y is in [0, 1].</em></p>"
    };
    let html = format!(
        r#"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>commonfate demo report</title>
<style>body{{font-family:sans-serif;max-width:980px;margin:2em auto;color:#222}}
table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:4px 8px;text-align:right}}
img{{max-width:100%;border:1px solid #ddd;margin:6px 0}}</style></head><body>
<h1>commonfate demo</h1>
<p>{interactions} interactions by {workers} simulated robots ({grasp} grasp) in {secs:.0} s on {machine},
training on {backend};
{pos} positive and {neg} negative labels. Every model version is evaluated on the sim
<b>test</b> split (objects and backgrounds never seen in training) and the validation split.</p>
{fonts}
<h2>Model versions</h2>
<table><tr><th>version</th><th>interactions seen</th><th>test AP@0.3</th><th>test AP@0.5</th>
<th>test recall @ P≥0.5</th><th>test objects found by the first {first}</th>
<th>test first {first} on background</th><th>val AP@0.5</th><th>at s</th></tr>
{rows}</table>
<p>The first {first}: each test image's {first} best-scored proposals, as many as a robot
weighs; an object is found at IoU ≥ 0.3, a proposal is on background with under 0.2 of its
pixels on objects.</p>
<h2>AP vs interactions</h2><img src="ap.png" alt="AP vs interactions">
<h2>The robot performs better experiments with time</h2><img src="recall.png" alt="recall and pick success">
<h2>Precision–recall</h2><img src="pr.png" alt="precision-recall curves">
<h2>Test images with the last model's {MASKS_PER_IMAGE} best-scored masks each</h2><img src="masks.png" alt="masks">
<p>Numbers: <a href="report.json">report.json</a>.</p>
</body></html>
"#,
        interactions = report.interactions,
        first = crate::demo::RANKED_FIRST,
        workers = report.args["workers"],
        grasp = report.args["grasp"].as_str().unwrap_or("centroid"),
        secs = report.seconds,
        machine = html_escape(&report.machine),
        backend = html_escape(&report.training_backend),
        pos = report.positive_labels,
        neg = report.negative_labels,
    );
    std::fs::write(out.join("report.html"), html).context("writing report.html")?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pixels_of(buf: &[u8], c: RGBColor) -> usize {
        buf.chunks_exact(3)
            .filter(|p| p[0] == c.0 && p[1] == c.1 && p[2] == c.2)
            .count()
    }

    #[test]
    fn a_series_without_points_is_neither_drawn_nor_in_the_legend() {
        let (drawn, skipped) = (RGBColor(230, 25, 75), RGBColor(0, 130, 200));
        let series = vec![
            ("drawn", drawn, vec![(0.0, 0.1), (1.0, 0.3)]),
            ("skipped", skipped, Vec::new()),
        ];
        let (w, h) = (360u32, 240u32);
        let mut buf = vec![0u8; (w * h * 3) as usize];
        // With a font the legend is drawn too, and an empty series must not be listed.
        let text = register_font();
        draw_lines(&mut buf, (w, h), text, "t", "x", "y", 1.0, &series).unwrap();
        assert!(
            pixels_of(&buf, drawn) > 0,
            "the series with points is drawn"
        );
        assert_eq!(pixels_of(&buf, skipped), 0, "nothing of the empty series");
    }
}
