//! Background windows from failed picks (the paper's negatives, §3.2).
//!
//! When the robot acted on a hypothesis and nothing moved, the hypothesis was background:
//! its window becomes a score-head negative. One window per camera, on the pick example's
//! image (`before`), never the whole image:
//! - the camera that was segmented (`hypothesis.camera`, else the first camera) gets the
//!   hypothesis' own box: centre and extent (max of width and height);
//! - every other camera sees the same spot through its own homography. The server has no
//!   calibration, but it has the pick and place pixels of every camera: the ratio of the
//!   pick→place distance in that camera to the one in the segmented camera is the local
//!   scale between the two views, which maps the box's extent and its offset from the pick
//!   point. When pick and place are too close to tell (under [`MIN_BASELINE`] pixels), the
//!   extent is kept and the window is centred on that camera's pick pixel;
//! - a random exploratory pick (no hypothesis) gives a window at the pick pixel of every
//!   camera with no extent: training uses the data's typical object size.
//!
//! An interaction gives negatives only when *none* of its examples is positive — a pick that
//! moved something on one camera but fell under the area rule on another says the object was
//! there, and a negative at it would contradict the positive — and no camera saw a change at
//! the pick too small to be an object ([`Reason::TooSmall`]): the jaws touched something
//! there. On the sim that second rule drops a third of the windows and most of the wrong
//! ones (a missed grasp on a real object nudges it a little).

use std::collections::BTreeMap;

use commonfate_proto::coco::BackgroundWindow;
use commonfate_proto::wire::{CameraMeta, InteractionMeta};

use super::{ExampleKind, Outcome, Reason};

/// Pick→place distance (pixels) below which the scale between two views is not estimated.
pub const MIN_BASELINE: f64 = 20.0;

/// The camera whose image was segmented: `hypothesis.camera`, else the first camera.
fn reference_camera(meta: &InteractionMeta) -> &CameraMeta {
    meta.hypothesis
        .as_ref()
        .and_then(|h| h.camera)
        .and_then(|c| meta.camera(c))
        .unwrap_or(&meta.cameras[0])
}

/// Each camera's view scale against the segmented camera: the ratio of its pick→place
/// distance to the segmented camera's (`None` when either is under [`MIN_BASELINE`] pixels;
/// 1 for the segmented camera itself). Empty for a meta without cameras.
pub fn view_scales(meta: &InteractionMeta) -> BTreeMap<u32, Option<f64>> {
    let mut out = BTreeMap::new();
    if meta.cameras.is_empty() {
        return out;
    }
    let dist = |c: &CameraMeta| (c.place_px[0] - c.pick_px[0]).hypot(c.place_px[1] - c.pick_px[1]);
    let seg = reference_camera(meta);
    let base = dist(seg);
    for c in &meta.cameras {
        let d = dist(c);
        let s = if c.camera == seg.camera {
            Some(1.0)
        } else if base >= MIN_BASELINE && d >= MIN_BASELINE {
            Some(d / base)
        } else {
            None
        };
        out.insert(c.camera, s);
    }
    out
}

/// Whether an interaction whose examples (every camera, pick and place) are `examples` says
/// that the place it acted on is background: none positive, no pick that touched something.
pub fn is_background(examples: &[(ExampleKind, Outcome, Reason)]) -> bool {
    !examples.is_empty()
        && examples.iter().all(|&(kind, outcome, reason)| {
            outcome == Outcome::Negative
                && !(kind == ExampleKind::Pick && reason == Reason::TooSmall)
        })
}

/// The background window of every camera of an interaction that [`is_background`] by its
/// `examples`; empty otherwise.
pub fn background_windows(
    meta: &InteractionMeta,
    examples: &[(ExampleKind, Outcome, Reason)],
) -> BTreeMap<u32, BackgroundWindow> {
    let mut out = BTreeMap::new();
    if !is_background(examples) {
        return out;
    }
    if meta.cameras.is_empty() {
        return out;
    }
    let Some(h) = &meta.hypothesis else {
        for c in &meta.cameras {
            out.insert(
                c.camera,
                BackgroundWindow {
                    center: c.pick_px,
                    size: None,
                },
            );
        }
        return out;
    };
    let scales = view_scales(meta);
    let seg = reference_camera(meta);
    let centre = [h.bbox[0] + h.bbox[2] / 2.0, h.bbox[1] + h.bbox[3] / 2.0];
    let extent = h.bbox[2].max(h.bbox[3]).max(1.0);
    for c in &meta.cameras {
        let w = if c.camera == seg.camera {
            BackgroundWindow {
                center: centre,
                size: Some(extent),
            }
        } else {
            let s = scales.get(&c.camera).copied().flatten();
            let off = match s {
                Some(s) => [
                    (centre[0] - seg.pick_px[0]) * s,
                    (centre[1] - seg.pick_px[1]) * s,
                ],
                None => [0.0, 0.0],
            };
            BackgroundWindow {
                center: [c.pick_px[0] + off[0], c.pick_px[1] + off[1]],
                size: Some(extent * s.unwrap_or(1.0)),
            }
        };
        if w.is_valid() {
            out.insert(c.camera, w);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use commonfate_proto::wire::ChosenHypothesis;

    const NOTHING: (ExampleKind, Outcome, Reason) =
        (ExampleKind::Pick, Outcome::Negative, Reason::NoChange);
    const PLACE_NOTHING: (ExampleKind, Outcome, Reason) =
        (ExampleKind::Place, Outcome::Negative, Reason::NoChange);

    fn meta(hypothesis: Option<ChosenHypothesis>) -> InteractionMeta {
        InteractionMeta {
            idempotency_key: "r-1".into(),
            robot_id: "r".into(),
            model_version: hypothesis.as_ref().map(|_| "v1".into()),
            hypothesis,
            cameras: vec![
                CameraMeta {
                    camera: 0,
                    pick_px: [100.0, 100.0],
                    place_px: [200.0, 100.0],
                },
                CameraMeta {
                    camera: 1,
                    pick_px: [50.0, 60.0],
                    place_px: [100.0, 60.0],
                },
            ],
            gripper_angle_rad: 0.0,
            started_at_ms: 1,
            finished_at_ms: 2,
            tags: Default::default(),
        }
    }

    fn hyp() -> ChosenHypothesis {
        ChosenHypothesis {
            id: 0,
            score: 0.9,
            bbox: [90.0, 80.0, 30.0, 40.0],
            centroid: [100.0, 100.0],
            angle_rad: 0.0,
            area: 900,
            camera: Some(0),
        }
    }

    #[test]
    fn a_failed_pick_gives_the_hypothesis_window_on_its_camera() {
        let w = background_windows(
            &meta(Some(hyp())),
            &[NOTHING, PLACE_NOTHING, NOTHING, PLACE_NOTHING],
        );
        assert_eq!(
            w[&0],
            BackgroundWindow {
                center: [105.0, 100.0],
                size: Some(40.0)
            }
        );
        // Camera 1 sees the arena at half the scale: half the extent and offset.
        assert_eq!(
            w[&1],
            BackgroundWindow {
                center: [52.5, 60.0],
                size: Some(20.0)
            }
        );
    }

    #[test]
    fn any_positive_example_means_no_negative() {
        let w = background_windows(
            &meta(Some(hyp())),
            &[
                NOTHING,
                PLACE_NOTHING,
                (ExampleKind::Pick, Outcome::Positive, Reason::Moved),
                PLACE_NOTHING,
            ],
        );
        assert!(w.is_empty());
        assert!(background_windows(&meta(Some(hyp())), &[]).is_empty());
        // A pick that touched something (a change too small to be an object) is no negative.
        let touched = (ExampleKind::Pick, Outcome::Negative, Reason::TooSmall);
        assert!(background_windows(&meta(Some(hyp())), &[NOTHING, touched]).is_empty());
        // Nor is a pick that pushed something with an empty gripper (a score positive).
        let pushed = (ExampleKind::Pick, Outcome::Positive, Reason::NotHeld);
        assert!(background_windows(&meta(Some(hyp())), &[pushed, PLACE_NOTHING]).is_empty());
        // A small change at the place says nothing about the pick.
        let place_small = (ExampleKind::Place, Outcome::Negative, Reason::TooSmall);
        assert_eq!(
            background_windows(&meta(Some(hyp())), &[NOTHING, place_small]).len(),
            2
        );
    }

    #[test]
    fn an_exploratory_pick_gives_canonical_windows_at_the_pick() {
        let w = background_windows(
            &meta(None),
            &[NOTHING, PLACE_NOTHING, NOTHING, PLACE_NOTHING],
        );
        assert_eq!(w.len(), 2);
        assert_eq!(w[&1].center, [50.0, 60.0]);
        assert_eq!(w[&1].size, None);
    }

    #[test]
    fn too_short_a_baseline_keeps_the_extent_at_the_pick() {
        let mut m = meta(Some(hyp()));
        m.cameras[1].place_px = [52.0, 60.0];
        let w = background_windows(&m, &[NOTHING, PLACE_NOTHING, NOTHING, PLACE_NOTHING]);
        assert_eq!(w[&1].center, [50.0, 60.0]);
        assert_eq!(w[&1].size, Some(40.0));
    }

    #[test]
    fn view_scales_and_the_per_camera_area_rule() {
        let m = meta(Some(hyp()));
        let s = view_scales(&m);
        assert_eq!(s[&0], Some(1.0));
        assert_eq!(s[&1], Some(0.5));
        let cfg = crate::label::LabelConfig::default();
        assert_eq!(cfg.for_view(0.5).min_area, 250);
        assert_eq!(cfg.for_view(1.0).min_area, 1000);
        let off = crate::label::LabelConfig {
            scale_min_area: false,
            ..cfg
        };
        assert_eq!(off.for_view(0.5).min_area, 1000);
        // The segmented camera is the reference even when it is not listed first.
        let mut m2 = m.clone();
        m2.hypothesis.as_mut().unwrap().camera = Some(1);
        assert_eq!(view_scales(&m2)[&0], Some(2.0));
    }
}
