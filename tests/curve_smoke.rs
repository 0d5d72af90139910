//! `bench curve` end to end on tiny settings through the real binary: passive pretraining,
//! two stages of the active loop through the fast collection path, the strong chain, CE vs
//! RSL at the last budget (RSL at the chain's seed being its last stage), passive pairs,
//! bottom-up, and the report files.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn tiny_curve_finishes_and_writes_its_tables() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("curve");
    let mut child = Command::new(env!("CARGO_BIN_EXE_commonfate"))
        .args(["bench", "curve", "--budgets", "12,24", "--preset", "tiny"])
        .args(["--passive", "6", "--passive-steps", "2", "--min-steps", "2"])
        .args(["--steps-per-interaction", "0.1", "--loss-seeds", "1"])
        .args([
            "--passive-budget",
            "12",
            "--test-images",
            "2",
            "--val-images",
            "2",
        ])
        .args(["--max-images", "20", "--max-backgrounds", "20"])
        .arg("--out")
        .arg(&out)
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn commonfate bench curve");
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > Duration::from_secs(400) {
            let _ = child.kill();
            panic!("the tiny curve did not finish in 400 s");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        use std::io::Read;
        let _ = e.read_to_string(&mut err);
    }
    assert!(status.success(), "curve exited with {status}: {err}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("curve.json")).unwrap()).unwrap();
    let points = report["points"].as_array().expect("points");
    let chains = |c: &str| points.iter().filter(|p| p["chain"] == c).count();
    // v0 + two stages; the strong chain beside it; one seed × two losses; passive pairs.
    assert_eq!(chains("active"), 3, "{report}");
    assert_eq!(chains("strong"), 3, "{report}");
    assert_eq!(chains("bottom-up"), 1);
    assert_eq!(chains("loss-ce"), 1);
    assert_eq!(chains("loss-rsl"), 1);
    assert_eq!(chains("passive-pairs"), 1);
    // RSL at seed 1 is the chain's own last stage (the default loss and seed): taken over,
    // training seconds and all, not trained again.
    let last = |c: &str| {
        points
            .iter()
            .rfind(|p| p["chain"] == c)
            .unwrap_or_else(|| panic!("no {c} point"))
    };
    let (chain, rsl) = (last("active"), last("loss-rsl"));
    assert_eq!(rsl["budget"], 24);
    for key in ["test", "val", "train_seconds", "steps"] {
        assert_eq!(rsl[key], chain[key], "{key}: {report}");
    }
    let stages = report["stages"].as_array().expect("stages");
    assert_eq!(stages.len(), 2);
    assert_eq!(stages[0]["stats"]["interactions"], 12);
    assert_eq!(stages[1]["stats"]["interactions"], 12);
    assert_eq!(
        stages[1]["acted_on"], "v1-12",
        "stage 2 acts on stage 1's version"
    );
    for file in ["curve.md", "curve-ap30.png", "curve-ap50.png"] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
}
