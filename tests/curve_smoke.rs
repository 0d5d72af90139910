//! `bench curve` end to end on tiny settings through the real binary: passive pretraining,
//! two stages of the active loop through the fast collection path, the strong chain, CE vs
//! RSL at the last budget (RSL at the chain's seed being its last stage), passive pairs,
//! bottom-up, and the report files; and a stopped run going on with `--resume`.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The settings both tests share: two tiny stages, a few passive pairs, two evaluation
/// images per split, small pools.
const TINY: &[&str] = &[
    "--budgets",
    "12,24",
    "--preset",
    "tiny",
    "--passive",
    "6",
    "--passive-steps",
    "2",
    "--steps-per-interaction",
    "0.1",
    "--test-images",
    "2",
    "--val-images",
    "2",
    "--max-images",
    "20",
    "--max-backgrounds",
    "20",
];

#[test]
fn tiny_curve_finishes_and_writes_its_tables() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("curve");
    let args: Vec<&str> = TINY
        .iter()
        .copied()
        .chain([
            "--min-steps",
            "2",
            "--loss-seeds",
            "1",
            "--passive-budget",
            "12",
            // Every failed pick on a hypothesis is confident enough to give no window.
            "--negative-max-score",
            "0",
            // The robots grasp with the planner (the other curve tests: the paper's grasp).
            "--grasp",
            "planned",
        ])
        .collect();
    let (status, err) = curve(&args, &out);
    assert!(status.success(), "curve exited with {status}: {err}");
    let report = json(&out.join("curve.json"));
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
    // --negative-max-score 0 drops the window of every failed pick on a hypothesis: on the
    // segmented camera (0) exactly the windows the labeler gave by score, none of them kept
    // unless an exploratory pick gave it.
    let n = |v: &serde_json::Value| v.as_u64().expect("a count");
    // The sum of `key` over the objects of the array `v`.
    let sum = |v: &serde_json::Value, key: &str| -> u64 {
        v.as_array()
            .expect("an array")
            .iter()
            .map(|x| n(&x[key]))
            .sum()
    };
    let (mut dropped, mut by_score, mut kept, mut offered) = (0, 0, 0, 0);
    for st in stages {
        let s = &st["stats"];
        let cam0 = &s["cameras"][0];
        dropped += n(&cam0["confident_dropped"]);
        kept += n(&cam0["backgrounds"]);
        offered += sum(&s["cameras"], "backgrounds");
        by_score += sum(&s["failed_by_score"], "windows");
        let h = &s["hypothesis_picks"];
        let modes: u64 = ["nothing", "no_hold", "slipped", "nudged", "grasped"]
            .iter()
            .map(|k| n(&h[*k]))
            .sum();
        assert_eq!(modes, n(&s["on_hypothesis"]), "every pick's mode: {s}");
        // The sim says why each missed pick missed.
        for picks in [h, &s["explore_picks"]] {
            let misses: u64 = ["no_hold", "slipped", "nudged"]
                .iter()
                .map(|k| n(&picks[*k]))
                .sum();
            let causes: u64 = picks["causes"]
                .as_object()
                .expect("the misses' causes")
                .values()
                .map(n)
                .sum();
            assert_eq!(causes, misses, "every miss's cause: {s}");
        }
    }
    assert!(dropped > 0, "failed picks on hypotheses: {report}");
    assert_eq!(dropped, by_score, "{report}");
    // What reached the pool is what the stages kept: the dropped windows were not offered.
    let last_offered = n(&stages.last().expect("a stage")["offered"][1]);
    assert_eq!(last_offered, offered, "{report}");
    let on_hypothesis: u64 = stages
        .iter()
        .map(|st| n(&st["stats"]["on_hypothesis"]))
        .sum();
    let interactions: u64 = stages
        .iter()
        .map(|st| n(&st["stats"]["interactions"]))
        .sum();
    // An exploratory pick gives at most one window per camera; a pick on a hypothesis none.
    assert!(
        kept <= interactions - on_hypothesis,
        "only exploratory windows kept: {report}"
    );
    let md = std::fs::read_to_string(out.join("curve.md")).unwrap();
    assert!(
        md.contains("What the sim did in the picks per stage"),
        "{md}"
    );
    assert!(md.contains("by the acted-on hypothesis' score"), "{md}");
    assert!(md.contains("Why the missed picks lifted nothing"), "{md}");
    assert_eq!(report["args"]["grasp"], "planned", "{report}");
    for file in ["curve.md", "curve-ap30.png", "curve-ap50.png"] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
}

/// Runs `commonfate bench curve ARGS --out OUT` to its end (at most 400 s): its status and
/// standard error.
fn curve(args: &[&str], out: &std::path::Path) -> (std::process::ExitStatus, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_commonfate"))
        .args(["bench", "curve"])
        .args(args)
        .arg("--out")
        .arg(out)
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn commonfate bench curve");
    let reader = {
        let mut e = child.stderr.take().expect("piped");
        std::thread::spawn(move || {
            use std::io::Read;
            let mut s = String::new();
            let _ = e.read_to_string(&mut s);
            s
        })
    };
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > Duration::from_secs(400) {
            let _ = child.kill();
            panic!("the tiny curve did not finish in 400 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    (status, reader.join().unwrap())
}

fn json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn copy_tree(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// A run stopped after its second stage's collection (the pool saved, the stage not trained)
/// goes on with `--resume` without collecting again and trains the same network an
/// uninterrupted run trains; one stopped while it recorded its passive pairs renders them
/// again over what it left; a finished run takes more --loss-seeds; other arguments are
/// refused with nothing changed.
#[test]
fn a_stopped_curve_resumes_where_it_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let args = ["--min-steps", "3", "--no-strong", "--passive-budget", "0"];
    let with = |extra: &[&'static str]| -> Vec<&str> {
        TINY.iter().chain(&args).chain(extra).copied().collect()
    };
    let (status, err) = curve(&with(&["--loss-seeds"]), &a);
    assert!(status.success(), "{err}");
    let full = json(&a.join("curve.json"));
    assert_eq!(full["invocations"], 1);
    assert!(a.join("checkpoint/pool.cbor").is_file());

    // The same run as it stands when stopped during stage 2's training: curve.json holds
    // stage 1, the pool file both stages' interactions.
    copy_tree(&a, &b);
    let mut cut = full.clone();
    cut["stages"].as_array_mut().unwrap().truncate(1);
    cut["points"]
        .as_array_mut()
        .unwrap()
        .retain(|p| p["budget"].as_u64().unwrap() <= 12);
    std::fs::write(b.join("curve.json"), cut.to_string()).unwrap();
    std::fs::remove_dir_all(b.join("models/v2-24")).unwrap();

    let (status, err) = curve(&with(&["--loss-seeds", "--resume"]), &b);
    assert!(status.success(), "{err}");
    assert!(err.contains("1 of 2 stages finished"), "{err}");
    let resumed = json(&b.join("curve.json"));
    assert_eq!(resumed["invocations"], 2);
    assert_eq!(
        resumed["stages"][1]["stats"], full["stages"][1]["stats"],
        "stage 2's collection is the saved one, not a new one"
    );
    for f in ["trunk.onnx", "mask.onnx"] {
        assert!(
            std::fs::read(a.join("models/v2-24").join(f)).unwrap()
                == std::fs::read(b.join("models/v2-24").join(f)).unwrap(),
            "v2-24/{f} differs from the uninterrupted run's"
        );
    }
    let key = |r: &serde_json::Value| -> Vec<String> {
        let mut v: Vec<String> = r["points"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| format!("{} {} {} {}", p["chain"], p["budget"], p["seed"], p["test"]))
            .collect();
        v.sort();
        v
    };
    assert_eq!(key(&resumed), key(&full));

    // The same run stopped while it recorded its passive pairs: nothing but the bottom-up
    // point scored, the pairs' folder half-written and a render's hidden folder left behind.
    let c = dir.path().join("c");
    copy_tree(&a, &c);
    let mut cut = full.clone();
    cut["stages"].as_array_mut().unwrap().clear();
    cut["points"]
        .as_array_mut()
        .unwrap()
        .retain(|p| p["chain"] == "bottom-up");
    std::fs::write(c.join("curve.json"), cut.to_string()).unwrap();
    std::fs::remove_dir_all(c.join("models")).unwrap();
    std::fs::remove_dir_all(c.join("checkpoint")).unwrap();
    std::fs::write(c.join("sets/passive-pretrain/half-written.png"), b"").unwrap();
    std::fs::create_dir_all(c.join("sets/.strong.partial-4000000")).unwrap();
    let (status, err) = curve(&with(&["--loss-seeds", "--resume"]), &c);
    assert!(status.success(), "{err}");
    assert!(err.contains("0 of 2 stages finished"), "{err}");
    assert_eq!(key(&json(&c.join("curve.json"))), key(&full));
    assert!(!c.join("sets/passive-pretrain/half-written.png").exists());
    assert!(!c.join("sets/.strong.partial-4000000").exists());

    // A finished run takes a CE vs RSL seed more, and only that runs.
    let (status, err) = curve(&with(&["--loss-seeds", "2", "--resume"]), &b);
    assert!(status.success(), "{err}");
    let more = json(&b.join("curve.json"));
    let points = more["points"].as_array().unwrap();
    for chain in ["loss-ce", "loss-rsl"] {
        let p: Vec<_> = points.iter().filter(|p| p["chain"] == chain).collect();
        assert_eq!(p.len(), 1, "{chain}: {more}");
        assert_eq!(p[0]["seed"], 2);
        assert_eq!(p[0]["budget"], 24);
    }
    assert_eq!(more["stages"], resumed["stages"]);
    assert_eq!(
        points.len(),
        resumed["points"].as_array().unwrap().len() + 2
    );

    // Other arguments: refused, nothing written.
    let before = std::fs::read(b.join("curve.json")).unwrap();
    let mut changed = with(&["--loss-seeds", "--resume"]);
    let i = changed.iter().position(|a| *a == "--min-steps").unwrap();
    changed[i + 1] = "4";
    let (status, err) = curve(&changed, &b);
    assert!(!status.success());
    assert!(err.contains("min_steps: 3 before, 4 now"), "{err}");
    assert_eq!(std::fs::read(b.join("curve.json")).unwrap(), before);
    let (status, err) = curve(&with(&["--resume"]), &dir.path().join("none"));
    assert!(!status.success());
    assert!(err.contains("a curve run?"), "{err}");
}
