//! Label quality on the simulated tabletop (issue 3 "done when"): for picks where exactly
//! one object was lifted, the positive pick mask's IoU with that object's true (visible) mask in
//! camera 0 averages >= 0.85; picks where nothing moved are labelled negative >= 98 % of the
//! time under the default lighting noise. Prints the confusion table (sim outcome x label).
//!
//! `COMMONFATE_LABEL_N` sets the number of interactions (default 240; the bench uses more).

use commonfate_proto::mask::Mask;
use commonfate_server::label::{LabelConfig, Outcome, label_camera};
use commonfate_sim::{PickOutcome, World, WorldConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Default)]
struct Row {
    positive: u32,
    negative: u32,
    iou_sum: f64,
    iou_n: u32,
}

fn name(o: &PickOutcome) -> &'static str {
    match o {
        PickOutcome::Nothing => "nothing",
        PickOutcome::Missed { nudged: false } => "missed",
        PickOutcome::Missed { nudged: true } => "missed+nudged",
        PickOutcome::Grasped => "grasped (one object)",
        PickOutcome::GraspedWithNeighbour => "grasped with neighbour",
    }
}

fn to_mask(ex: &commonfate_server::label::Example) -> Mask {
    ex.mask.clone()
}

#[test]
fn frame_difference_labels_match_the_simulator() {
    let n: usize = std::env::var("COMMONFATE_LABEL_N")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(240);
    let cfg = LabelConfig::default();
    let mut world = World::new(WorldConfig::default(), 7);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let order = [
        "nothing",
        "missed",
        "missed+nudged",
        "grasped (one object)",
        "grasped with neighbour",
    ];
    let mut table: std::collections::BTreeMap<&str, Row> = Default::default();
    let mut place_iou = (0.0, 0u32);
    let mut place_pos = 0u32;
    let mut light_changes = 0u32;
    for _ in 0..n {
        world.maintain();
        let gt = world.ground_truth(0);
        let before = world.capture(0);
        // Like the policy: mostly an object's centroid with the jaws across its minor
        // axis, sometimes a random point (background hypotheses).
        let (pick_px, angle) = if !gt.is_empty() && rng.random::<f64>() < 0.7 {
            let (_, m) = &gt[rng.random_range(0..gt.len())];
            let c = m.centroid().unwrap();
            (
                c,
                m.principal_angle().unwrap_or(0.0) + std::f64::consts::FRAC_PI_2,
            )
        } else {
            (
                [rng.random_range(20.0..410.0), rng.random_range(20.0..330.0)],
                rng.random_range(0.0..std::f64::consts::PI),
            )
        };
        let a = world.camera_to_arena(0, pick_px);
        let report = world.pick(a[0], a[1], angle);
        let lifted = world.capture(0);
        let place_arena = [rng.random_range(60.0..370.0), rng.random_range(60.0..290.0)];
        let place = world.place(place_arena[0], place_arena[1]);
        light_changes += u32::from(report.lighting_changed || place.lighting_changed);
        let after = world.capture(0);
        let place_px = world.arena_to_camera(0, place_arena);
        let w = f64::from(before.width());
        let h = f64::from(before.height());
        if !(pick_px[0] >= 0.0 && pick_px[1] >= 0.0 && pick_px[0] < w && pick_px[1] < h) {
            continue;
        }
        let place_px = [
            place_px[0].clamp(0.0, w - 1.0),
            place_px[1].clamp(0.0, h - 1.0),
        ];
        let [pick_ex, place_ex] =
            label_camera(&before, &lifted, &after, pick_px, place_px, None, &cfg);
        let row = table.entry(name(&report.outcome)).or_default();
        match pick_ex.outcome {
            Outcome::Positive => row.positive += 1,
            Outcome::Negative => row.negative += 1,
        }
        if report.outcome == PickOutcome::Grasped
            && let Some(id) = report.object
            && let Some((_, truth)) = gt.iter().find(|(i, _)| *i == id)
        {
            // IoU of the positive masks (objects under 1000 px are negative by the paper's
            // rule; the table shows how many).
            if pick_ex.outcome == Outcome::Positive {
                row.iou_sum += to_mask(&pick_ex).iou(truth);
                row.iou_n += 1;
            }
            if std::env::var("COMMONFATE_LABEL_DEBUG").is_ok() {
                let m = to_mask(&pick_ex);
                let inter = m.intersection(truth);
                println!(
                    "grasp obj {id}: {:?} area {} truth {} precision {:.2} recall {:.2} thr {:.1} sigma {:.1} light {} pick {:?}",
                    pick_ex.outcome,
                    m.area(),
                    truth.area(),
                    inter as f64 / m.area().max(1) as f64,
                    inter as f64 / truth.area().max(1) as f64,
                    pick_ex.threshold,
                    pick_ex.noise_sigma,
                    report.lighting_changed,
                    pick_px
                );
            }
            if place.placed.is_some() && place.passenger.is_none() {
                let gt_after = world.ground_truth(0);
                if let Some((_, t)) = gt_after.iter().find(|(i, _)| *i == id) {
                    if place_ex.outcome == Outcome::Positive {
                        place_pos += 1;
                        place_iou.0 += to_mask(&place_ex).iou(t);
                    }
                    place_iou.1 += 1;
                }
            }
        }
    }
    println!(
        "\nlabel quality, camera 0, {n} simulated interactions ({light_changes} with a lighting change)"
    );
    println!(
        "| sim outcome | n | labelled positive | labelled negative | mean IoU of positives (pick mask vs truth) |"
    );
    println!("|---|---|---|---|---|");
    for k in order {
        if let Some(r) = table.get(k) {
            let iou = if r.iou_n > 0 {
                format!("{:.3}", r.iou_sum / f64::from(r.iou_n))
            } else {
                "-".into()
            };
            println!(
                "| {k} | {} | {} | {} | {iou} |",
                r.positive + r.negative,
                r.positive,
                r.negative
            );
        }
    }
    println!(
        "place examples of single-object lifts: {place_pos}/{} positive, mean IoU {:.3}",
        place_iou.1,
        place_iou.0 / f64::from(place_iou.1.max(1))
    );
    let grasped = table
        .get("grasped (one object)")
        .expect("some single-object grasps");
    let mean_iou = grasped.iou_sum / f64::from(grasped.iou_n);
    assert!(
        grasped.iou_n >= 20,
        "too few grasps to judge ({})",
        grasped.iou_n
    );
    assert!(mean_iou >= 0.85, "mean IoU {mean_iou:.3} < 0.85");
    let nothing = table.get("nothing").expect("some empty picks");
    let neg_rate = f64::from(nothing.negative) / f64::from(nothing.positive + nothing.negative);
    assert!(
        neg_rate >= 0.98,
        "only {:.1} % of empty picks negative",
        neg_rate * 100.0
    );
}
