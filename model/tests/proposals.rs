//! The proposal engine end to end on the hand-built "red square detector" (tests/common):
//! the engine must find exactly the squares, with exact masks, at one or several scales.

mod common;

use commonfate_model::proposals::{ProposalEngine, ProposalOptions};
use commonfate_model::runtime::{ModelRuntime, RuntimeOptions};
use commonfate_proto::mask::Mask;

fn engine(scales: Vec<f64>) -> ProposalEngine {
    ProposalEngine::new(
        ModelRuntime::from_parts(
            common::config(scales),
            &common::trunk_onnx(),
            &common::mask_onnx(),
            &RuntimeOptions { threads: 2 },
        )
        .unwrap(),
    )
}

fn square(width: u32, height: u32, cx: u32, cy: u32) -> Mask {
    Mask::from_fn(width, height, |x, y| {
        (cx..cx + 32).contains(&x) && (cy..cy + 32).contains(&y)
    })
}

const SIG3: f32 = 0.952_574_1; // sigmoid(3): the score of a window centred on a square

#[test]
fn finds_the_squares_with_tight_masks() {
    let (w, h) = (256, 192);
    let img = common::squares_image(w, h, &[(64, 64), (160, 96)]);
    let opts = ProposalOptions {
        min_score: 0.5,
        ..ProposalOptions::default()
    };
    let set = engine(vec![1.0]).propose(&img, &opts).unwrap();
    assert_eq!((set.width, set.height), (w, h));
    assert_eq!(
        set.proposals.len(),
        2,
        "{:?}",
        set.proposals.iter().map(|p| p.bbox).collect::<Vec<_>>()
    );
    let mut bboxes: Vec<[f64; 4]> = set.proposals.iter().map(|p| p.bbox).collect();
    bboxes.sort_by(|a, b| a[0].total_cmp(&b[0]));
    assert_eq!(
        bboxes,
        vec![[64.0, 64.0, 32.0, 32.0], [160.0, 96.0, 32.0, 32.0]]
    );
    for p in &set.proposals {
        assert!((p.score - SIG3).abs() < 1e-4, "score {}", p.score);
        // Bilinear upsampling of the blocky M×M logits rounds the square's corners by a
        // few pixels each; the box is still exact.
        assert!(
            p.area <= 32 * 32 && p.area >= 32 * 32 - 40,
            "area {}",
            p.area
        );
        assert_eq!(p.mask.area(), p.area);
        assert_eq!(p.mask.bbox(), Some(p.bbox));
        let gt = square(w, h, p.bbox[0] as u32, p.bbox[1] as u32);
        assert!(p.mask.iou(&gt) >= 0.96, "iou {}", p.mask.iou(&gt));
        // The window is centred on its square.
        let [wx, wy, ww, wh] = p.window.rect;
        assert_eq!(
            (wx + ww / 2.0, wy + wh / 2.0),
            (p.bbox[0] + 16.0, p.bbox[1] + 16.0)
        );
    }
    assert_eq!(set.timings.trunk_ms.len(), 1);
    assert_eq!(set.timings.masks_run, 2);
}

#[test]
fn several_scales_give_the_same_answer_and_reuse_plans() {
    let (w, h) = (256, 192);
    let img = common::squares_image(w, h, &[(64, 64), (160, 96)]);
    let eng = engine(vec![0.5, 1.0, 2.0]);
    // At 0.5 a square fills one cell (score 0 → 0.5), at 2 it fills whole windows (negative).
    let opts = ProposalOptions {
        min_score: 0.6,
        ..ProposalOptions::default()
    };
    eng.warm_up(w, h, &opts).unwrap();
    assert_eq!(eng.runtime().cached_trunk_plans(), 3);
    let a = eng.propose(&img, &opts).unwrap();
    let b = eng.propose(&img, &opts).unwrap();
    assert_eq!(eng.runtime().cached_trunk_plans(), 3);
    assert_eq!(a.proposals.len(), 2);
    for (p, q) in a.proposals.iter().zip(&b.proposals) {
        assert_eq!(p.mask, q.mask);
        assert_eq!(p.window.scale, 1.0);
    }
    assert_eq!(
        a.timings.trunk_ms.iter().map(|t| t.0).collect::<Vec<_>>(),
        vec![0.5, 1.0, 2.0]
    );
}

#[test]
fn scores_are_sorted_and_filters_apply() {
    let (w, h) = (256, 192);
    let img = common::squares_image(w, h, &[(64, 64), (160, 96)]);
    let eng = engine(vec![1.0]);
    // No score floor: the off-centre windows come too, but NMS and the area filter thin them.
    let all = eng.propose(&img, &ProposalOptions::default()).unwrap();
    assert!(all.proposals.len() >= 2);
    assert!(all.proposals.windows(2).all(|p| p[0].score >= p[1].score));
    for (i, p) in all.proposals.iter().enumerate() {
        for q in &all.proposals[i + 1..] {
            assert!(p.mask.iou(&q.mask) <= 0.5);
        }
        assert!(p.area >= 16 && (p.area as f64) <= 0.25 * f64::from(w * h));
    }
    // `max` caps the answer and keeps the best.
    let one = eng
        .propose(
            &img,
            &ProposalOptions {
                max: 1,
                ..ProposalOptions::default()
            },
        )
        .unwrap();
    assert_eq!(one.proposals.len(), 1);
    assert!((one.proposals[0].score - SIG3).abs() < 1e-4);
    // Squares are 2% of the image: a 1% area cap drops them all.
    let capped = ProposalOptions {
        min_score: 0.5,
        max_area_frac: 0.01,
        ..ProposalOptions::default()
    };
    assert!(eng.propose(&img, &capped).unwrap().proposals.is_empty());
    // A blank image has no red anywhere: nothing scores above 0.5.
    let blank = common::squares_image(w, h, &[]);
    let opts = ProposalOptions {
        min_score: 0.5,
        ..ProposalOptions::default()
    };
    assert!(eng.propose(&blank, &opts).unwrap().proposals.is_empty());
}

#[test]
fn objects_at_the_border_are_found_thanks_to_padding() {
    // A square in the top-left corner: only a window reaching into the padding centres on it.
    let img = common::squares_image(128, 96, &[(0, 0)]);
    let opts = ProposalOptions {
        min_score: 0.5,
        ..ProposalOptions::default()
    };
    let set = engine(vec![1.0]).propose(&img, &opts).unwrap();
    assert_eq!(set.proposals.len(), 1);
    assert_eq!(set.proposals[0].bbox, [0.0, 0.0, 32.0, 32.0]);
    assert!(set.proposals[0].window.rect[0] < 0.0);
}

#[test]
fn odd_image_sizes_and_bad_options() {
    let eng = engine(vec![0.7, 1.3]);
    let img = common::squares_image(101, 77, &[(30, 20)]);
    let set = eng.propose(&img, &ProposalOptions::default()).unwrap();
    for p in &set.proposals {
        assert_eq!((p.mask.width(), p.mask.height()), (101, 77));
    }
    let bad = ProposalOptions {
        nms_iou: 2.0,
        ..ProposalOptions::default()
    };
    assert!(eng.propose(&img, &bad).is_err());
    assert!(
        eng.propose(&image::RgbImage::new(0, 0), &ProposalOptions::default())
            .is_err()
    );
}

#[test]
fn embeddings_are_unit_vectors_pooled_inside_the_mask() {
    let (w, h) = (256, 192);
    let img = common::squares_image(w, h, &[(64, 64), (160, 96)]);
    let opts = ProposalOptions {
        min_score: 0.5,
        ..ProposalOptions::default()
    };
    let eng = engine(vec![1.0]);
    let plain = eng.propose(&img, &opts).unwrap();
    assert!(plain.proposals.iter().all(|p| p.embedding.is_none()));
    let embedded = eng
        .propose(
            &img,
            &ProposalOptions {
                embed: true,
                ..opts.clone()
            },
        )
        .unwrap();
    // Embedding changes nothing else.
    assert_eq!(plain.proposals.len(), embedded.proposals.len());
    for (a, b) in plain.proposals.iter().zip(&embedded.proposals) {
        assert_eq!(a.mask, b.mask);
        assert_eq!(a.score, b.score);
    }
    let channels = eng.runtime().geometry().channels;
    let e: Vec<&Vec<f32>> = embedded
        .proposals
        .iter()
        .map(|p| p.embedding.as_ref().unwrap())
        .collect();
    for v in &e {
        assert_eq!(v.len(), channels);
        let norm: f32 = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "norm {norm}");
    }
    // Two identical red squares look alike to the trunk.
    let dot: f32 = e[0].iter().zip(e[1]).map(|(a, b)| a * b).sum();
    assert!(dot > 0.99, "dot {dot}");
}

#[test]
fn scores_are_the_window_probability_times_the_mask_stability() {
    let (w, h) = (256, 192);
    let img = common::squares_image(w, h, &[(64, 64), (160, 96)]);
    let eng = engine(vec![0.7, 1.0]);
    let plain = ProposalOptions {
        stability_weight: 0.0,
        ..ProposalOptions::default()
    };
    let by_window = eng.propose(&img, &plain).unwrap();
    for weight in [0.5, 2.0] {
        let ranked = eng
            .propose(
                &img,
                &ProposalOptions {
                    stability_weight: weight,
                    ..plain.clone()
                },
            )
            .unwrap();
        assert!(!ranked.proposals.is_empty());
        assert!(
            ranked
                .proposals
                .windows(2)
                .all(|p| p[0].score >= p[1].score),
            "best first"
        );
        let mut matched = 0;
        for p in &ranked.proposals {
            assert!((0.0..=1.0).contains(&p.stability), "{}", p.stability);
            // The same window ranked by its score alone: same mask and stability, and its
            // score is the window probability.
            if let Some(q) = by_window
                .proposals
                .iter()
                .find(|q| q.window == p.window && q.mask == p.mask)
            {
                assert_eq!(q.stability, p.stability);
                let expect = q.score * p.stability.powf(weight as f32);
                assert!((p.score - expect).abs() < 1e-5, "{} vs {expect}", p.score);
                matched += 1;
            }
        }
        assert!(
            matched >= 2,
            "only {matched} proposals found in both rankings"
        );
        // The hand-built mask head is crisp on a square: stability 1, score unchanged, and
        // both squares still come first.
        let squares: Vec<_> = ranked.proposals.iter().take(2).collect();
        for p in squares {
            assert_eq!(p.stability, 1.0);
            assert!((p.score - SIG3).abs() < 1e-4, "score {}", p.score);
        }
    }
}
