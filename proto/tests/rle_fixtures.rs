//! RLE strings, areas, bboxes and IoUs against fixtures generated once with pycocotools
//! (`tests/fixtures/gen_rle.py` -> `tests/fixtures/rle.json`).

use commonfate_proto::mask::{Mask, Rle};
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    pycocotools: String,
    masks: Vec<Case>,
    iou: Vec<IouCase>,
}

#[derive(Deserialize)]
struct Case {
    name: String,
    width: u32,
    height: u32,
    bits: String,
    rle: Rle,
    area: u64,
    bbox: [f64; 4],
}

#[derive(Deserialize)]
struct IouCase {
    a: String,
    b: String,
    iou: f64,
}

fn fixture() -> Fixture {
    let text = include_str!("fixtures/rle.json");
    serde_json::from_str(text).expect("rle.json parses")
}

fn mask_of(case: &Case) -> Mask {
    let data = case.bits.bytes().map(|b| b - b'0').collect();
    Mask::from_vec(case.width, case.height, data).expect("fixture mask is valid")
}

#[test]
fn fixture_covers_the_edge_cases() {
    let f = fixture();
    assert!(f.pycocotools.starts_with("2.0"), "{}", f.pycocotools);
    assert!(f.masks.len() >= 20);
    // Multi-character counts (|delta| >= 16) must be exercised: more chars than counts.
    assert!(f.masks.iter().any(|c| {
        c.rle.counts.len()
            > commonfate_proto::mask::decode_counts(&c.rle.counts)
                .unwrap()
                .len()
    }));
}

#[test]
fn encode_matches_pycocotools_byte_for_byte() {
    for case in fixture().masks {
        let m = mask_of(&case);
        let rle = m.to_rle();
        assert_eq!(rle.size, case.rle.size, "{}", case.name);
        assert_eq!(rle.counts, case.rle.counts, "{}", case.name);
    }
}

#[test]
fn decode_matches_pycocotools() {
    for case in fixture().masks {
        let m = Mask::from_rle(&case.rle).unwrap_or_else(|e| panic!("{}: {e}", case.name));
        assert_eq!(m, mask_of(&case), "{}", case.name);
    }
}

#[test]
fn area_and_bbox_match_pycocotools() {
    for case in fixture().masks {
        let m = mask_of(&case);
        assert_eq!(m.area(), case.area, "{}", case.name);
        assert_eq!(case.rle.area().unwrap(), case.area, "{}", case.name);
        // pycocotools returns [0,0,0,0] for an empty mask; we return None.
        let bbox = m.bbox().unwrap_or([0.0; 4]);
        assert_eq!(bbox, case.bbox, "{}", case.name);
        assert_eq!(
            case.rle.bbox().unwrap().unwrap_or([0.0; 4]),
            case.bbox,
            "{}",
            case.name
        );
    }
}

#[test]
fn iou_matches_pycocotools() {
    let f = fixture();
    let find = |name: &str| f.masks.iter().find(|c| c.name == name).expect("named case");
    assert!(f.iou.len() > f.masks.len());
    for c in &f.iou {
        let (a, b) = (find(&c.a), find(&c.b));
        let got = mask_of(a).iou(&mask_of(b));
        assert!(
            (got - c.iou).abs() < 1e-12,
            "{} vs {}: {got} != {}",
            c.a,
            c.b,
            c.iou
        );
        let runs = a.rle.iou(&b.rle).unwrap();
        assert!((runs - c.iou).abs() < 1e-12, "{} vs {} (runs)", c.a, c.b);
    }
}
