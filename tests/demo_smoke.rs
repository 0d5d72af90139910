//! The demo end to end on tiny settings through the real binary: passive pretraining, two
//! sim robots in rounds of 4 interactions, retraining, evaluation, report. With so few
//! interactions a round can hold no positive label (the scheduler then has nothing to train
//! on); the demo used to wait for that training forever.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn tiny_demo_finishes_and_writes_its_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let mut child = Command::new(env!("CARGO_BIN_EXE_commonfate"))
        .args(["demo", "--interactions", "8", "--update-interval", "4"])
        // Each robot's objects are swapped at least once.
        .args(["--object-interval", "2"])
        .args([
            "--train-steps",
            "3",
            "--passive",
            "6",
            "--passive-steps",
            "3",
            "--last-steps",
            "5",
        ])
        .args([
            "--preset",
            "tiny",
            "--test-images",
            "2",
            "--val-images",
            "2",
        ])
        .arg("--out")
        .arg(&out)
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn commonfate demo");
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > Duration::from_secs(300) {
            let _ = child.kill();
            panic!("the tiny demo did not finish in 300 s");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(status.success(), "demo exited with {status}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let versions = report["versions"]
        .as_array()
        .expect("versions in report.json");
    assert!(!versions.is_empty(), "{report}");
    // Every version is evaluated, the last retraining's too: the pretrained one and one per
    // training run that registered a model.
    let trained = report["training"]
        .as_array()
        .expect("training runs in report.json")
        .iter()
        .filter(|r| r["result"].is_string())
        .count();
    assert_eq!(versions.len(), 1 + trained, "{report}");
    let mut names: Vec<&str> = versions
        .iter()
        .map(|v| v["version"].as_str().unwrap())
        .collect();
    names.sort_unstable();
    names.dedup();
    assert_eq!(names.len(), versions.len(), "each version once: {names:?}");
    // Every version and the bottom-up baseline carry the first-proposals shares.
    for split in versions
        .iter()
        .map(|v| &v["test"])
        .chain([&report["bottom_up"]["test"]])
    {
        for key in ["first_recall", "first_background"] {
            let share = split[key].as_f64().unwrap_or(-1.0);
            assert!((0.0..=1.0).contains(&share), "{key} {share} in {split}");
        }
    }
    // The last retraining, once the robots are done, trains --last-steps (the demo's
    // 15-minute budget is ample here), not --train-steps; newest run first.
    assert_eq!(report["args"]["last_steps"], 5, "{report}");
    let last = &report["training"][0];
    assert!(last.is_object(), "a last retraining ran: {report}");
    assert_eq!(last["steps"], 5, "{report}");
    assert_eq!(last["metrics"]["steps_trained"], 5, "{report}");
    assert_eq!(last["upto_interaction"], 8, "{report}");
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("first 5 on background"), "{html}");
    // The robots plan their grasps by default.
    assert_eq!(report["args"]["grasp"], "planned", "{report}");
    assert!(html.contains("(planned grasp)"), "{html}");
    for file in ["report.html", "ap.png", "masks.png"] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
}
