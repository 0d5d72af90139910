//! `commonfate bench grasps`: the paper's centroid grasp against the planned grasp
//! (`--grasp planned` of the worker and of `bench curve`) on the same picks.
//!
//! Each world (a sim arena of 4–8 objects) is segmented once, by the sim's true masks or by
//! a model through the proposal engine behind `POST /segment`; then every hypothesis is
//! picked once per grasp mode, each pick in a fresh copy of the same world, through the sim
//! robot the worker drives. What the sim did is counted as `bench curve` counts it: the
//! pick modes and, for the misses, their causes.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use commonfate_model::proposals::{ProposalEngine, ProposalOptions};
use commonfate_model::runtime::RuntimeOptions;
use commonfate_proto::wire::Hypothesis;
use commonfate_sim::{Split, WorldConfig};
use commonfate_worker::grasp::{GraspMode, Gripper};
use commonfate_worker::policy::{Grasp, PolicyConfig, fold_half_turn, grasp_on};
use commonfate_worker::robot::{Robot, SimRobot};
use serde::Serialize;

use crate::harness::collect::PickModes;

/// `bench grasps`.
#[derive(Debug, Clone, Args)]
pub struct BenchGraspsArgs {
    /// Worlds to pick in; every hypothesis of each is picked once per grasp mode.
    #[arg(long, default_value_t = 200)]
    pub worlds: u64,
    /// Objects and backgrounds of the worlds.
    #[arg(long, value_enum, default_value_t = Split::Test)]
    pub split: Split,
    /// Hypotheses from this model directory (as the robots' `POST /segment` gives them)
    /// instead of the sim's true masks.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// With --model: hypotheses per image (the worker asks for 10).
    #[arg(long, default_value_t = 10)]
    pub max_hypotheses: usize,
    /// With --model: windows sent to the mask head (as `bench curve`'s robots).
    #[arg(long, default_value_t = 40)]
    pub windows: usize,
    /// With --model: scales scanned, comma separated (as `bench curve`'s robots).
    #[arg(long, value_delimiter = ',', default_value = "1.19")]
    pub scales: Vec<f64>,
    /// Seed of the worlds.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Also write the counts as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// What one grasp mode did.
#[derive(Debug, Clone, Serialize)]
pub struct ModeResult {
    /// `centroid` or `planned`.
    pub grasp: String,
    /// The sim's pick modes and miss causes.
    pub picks: PickModes,
    /// Picks whose planned grasp differs from the paper's (0 for `centroid`).
    pub moved: u64,
}

/// Whether two grasps put the jaws at the same point and angle (a half turn apart is the
/// same grasp).
fn same_grasp(a: &Grasp, b: &Grasp) -> bool {
    let turn = fold_half_turn(a.angle_arena - b.angle_arena).abs();
    (a.arena[0] - b.arena[0]).hypot(a.arena[1] - b.arena[1]) < 1e-6 && turn < 1e-6
}

/// The true masks of camera 0 as hypotheses (at least 100 px, as the rearrangement oracle).
fn truth_hypotheses(robot: &SimRobot) -> Vec<Hypothesis> {
    robot
        .world()
        .ground_truth(0)
        .into_iter()
        .filter(|(_, m)| m.area() >= 100)
        .filter_map(|(_, m)| {
            Some(Hypothesis {
                id: 0,
                score: 1.0,
                bbox: m.bbox()?,
                centroid: m.centroid()?,
                angle_rad: m.principal_angle().unwrap_or(0.0),
                area: m.area(),
                mask: m.to_rle(),
                embedding: None,
            })
        })
        .enumerate()
        .map(|(i, h)| Hypothesis { id: i as u32, ..h })
        .collect()
}

/// Picks every hypothesis of `a.worlds` worlds once per grasp mode (centroid, planned).
fn measure(
    a: &BenchGraspsArgs,
    engine: Option<&ProposalEngine>,
) -> anyhow::Result<Vec<ModeResult>> {
    let seg = ProposalOptions {
        max: a.max_hypotheses,
        scales: Some(a.scales.clone()),
        windows: a.windows,
        ..ProposalOptions::default()
    };
    let world = WorldConfig {
        objects: a.split,
        backgrounds: a.split,
        ..WorldConfig::default()
    };
    let phys = &world.physics;
    let modes = [
        ("centroid", GraspMode::Centroid),
        (
            "planned",
            GraspMode::Planned(Gripper {
                opening: phys.gripper_opening,
                finger_width: phys.finger_width,
                jaw_thickness: phys.jaw_thickness,
                ..Gripper::default()
            }),
        ),
    ];
    let mut results: Vec<ModeResult> = modes
        .iter()
        .map(|(name, _)| ModeResult {
            grasp: name.to_string(),
            picks: PickModes::default(),
            moved: 0,
        })
        .collect();
    let bar = indicatif::ProgressBar::new(a.worlds);
    let fresh = |w: u64| {
        SimRobot::new(
            format!("grasps-{w}"),
            world.clone(),
            a.seed.wrapping_mul(1_000_003).wrapping_add(w),
            1,
        )
    };
    for w in 0..a.worlds {
        let mut robot = fresh(w)?;
        let hs = match engine {
            None => truth_hypotheses(&robot),
            Some(e) => {
                let img = robot.capture_rgb(0)?;
                commonfate_server::http::segment::hypotheses(&e.propose(&img, &seg)?)
            }
        };
        let cal = robot.calibration().clone();
        let paper = PolicyConfig::default();
        for i in 0..hs.len() {
            if !hs[i].centroid.iter().all(|v| v.is_finite()) {
                continue;
            }
            let base = grasp_on(&paper, &cal, &hs, i)?;
            for ((_, mode), out) in modes.iter().zip(results.iter_mut()) {
                let cfg = PolicyConfig {
                    grasp: *mode,
                    ..PolicyConfig::default()
                };
                let g = grasp_on(&cfg, &cal, &hs, i)?;
                out.moved += u64::from(!same_grasp(&g, &base));
                let mut r = fresh(w)?;
                let fb = r.pick(g.arena, g.angle_arena)?;
                out.picks.count(&fb.tags);
            }
        }
        bar.inc(1);
        crate::progress::say(&bar, format!("grasps: world {}/{}", w + 1, a.worlds));
    }
    bar.finish_and_clear();
    Ok(results)
}

/// Runs `bench grasps`.
pub fn run(a: BenchGraspsArgs) -> anyhow::Result<()> {
    if a.worlds == 0 {
        anyhow::bail!("--worlds must be positive");
    }
    if a.model.is_some() && (a.max_hypotheses == 0 || a.windows == 0) {
        anyhow::bail!("--max-hypotheses and --windows must be positive");
    }
    if a.scales.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        anyhow::bail!("every --scales value must be positive");
    }
    let engine = a
        .model
        .as_ref()
        .map(|m| {
            ProposalEngine::load(m, &RuntimeOptions { threads: 2 })
                .with_context(|| format!("loading {}", m.display()))
        })
        .transpose()?;
    let results = measure(&a, engine.as_ref())?;

    let source = match &a.model {
        None => "the sim's true masks".to_string(),
        Some(m) => format!("the hypotheses of {}", m.display()),
    };
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "Picks on {source}, {} worlds of the {} split, each hypothesis once per grasp:\n",
        a.worlds,
        a.split.as_str()
    )?;
    writeln!(
        out,
        "| grasp | picks | moved from the paper's | lifted | nothing | no hold | slipped | nudged | misses: too wide / jaw on neighbour / jaw beside / too thin / no grip / slipped |\n|---|---|---|---|---|---|---|---|---|"
    )?;
    for r in &results {
        let m = &r.picks;
        let n = m.total().max(1) as f64;
        let pct = |k: u64| format!("{:.1} %", 100.0 * k as f64 / n);
        let misses = m.causes.total().max(1) as f64;
        writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.grasp,
            m.total(),
            r.moved,
            pct(m.grasped),
            pct(m.nothing),
            pct(m.no_hold),
            pct(m.slipped),
            pct(m.nudged),
            m.causes
                .counts()
                .iter()
                .map(|k| format!("{:.1}", 100.0 * *k as f64 / misses))
                .collect::<Vec<_>>()
                .join(" / ")
                + " %"
        )?;
    }
    if let Some(p) = &a.json {
        let doc = serde_json::json!({
            "worlds": a.worlds, "split": a.split.as_str(), "seed": a.seed,
            "model": a.model, "results": results,
        });
        std::fs::write(p, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planned_grasps_on_true_masks_put_fewer_jaws_on_material() {
        let a = BenchGraspsArgs {
            worlds: 24,
            split: Split::Train,
            model: None,
            max_hypotheses: 10,
            windows: 40,
            scales: vec![1.19],
            seed: 3,
            json: None,
        };
        let r = measure(&a, None).unwrap();
        let (paper, planned) = (&r[0].picks, &r[1].picks);
        assert_eq!(paper.total(), planned.total(), "the same picks");
        assert!(paper.total() >= 24 * 3, "{paper:?}");
        assert!(r[1].moved > 0, "{:?}", r[1]);
        // Every miss says why.
        for m in [paper, planned] {
            assert_eq!(m.causes.total(), m.no_hold + m.slipped + m.nudged, "{m:?}");
        }
        let jaws =
            |m: &PickModes| m.causes.too_wide + m.causes.jaw_on_neighbour + m.causes.jaw_beside;
        assert!(
            jaws(planned) < jaws(paper),
            "jaws on material: planned {planned:?}, paper {paper:?}"
        );
    }
}
