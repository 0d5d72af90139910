//! `commonfate train --from-server`, end to end with the real binaries: a server holds the
//! labels of a sim worker's interactions; `train` pulls its dataset over HTTP (every image
//! checked against the sha256 the dataset lists), trains, and with `--push --activate`
//! the server serves the result. A second pull into the same directory downloads only
//! what is missing, and leaves no partial file.

mod common;

use std::path::Path;
use std::process::{Command, Output, Stdio};

use common::{get_json, spawn_server};

fn train(url: &str, out: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_commonfate"))
        .args(["train", "--from-server", url, "--out"])
        .arg(out)
        .args([
            "--preset",
            "tiny",
            "--steps",
            "2",
            "--batch",
            "4",
            "--threads",
            "1",
        ])
        .args(extra)
        .env_remove("COMMONFATE_TOKEN")
        .env("RUST_LOG", "warn")
        .env("RUST_BACKTRACE", "0")
        .stdin(Stdio::null())
        .output()
        .expect("run commonfate train")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn sha256_hex(bytes: &[u8]) -> String {
    commonfate_server::store::sha256_hex(bytes)
}

#[test]
fn train_pulls_a_servers_dataset_resumes_and_pushes_the_model_back() {
    let dir = tempfile::tempdir().unwrap();
    let (mut server, addr) = spawn_server(
        Command::new(env!("CARGO_BIN_EXE_commonfate"))
            .args(["serve", "--data"])
            .arg(dir.path().join("data"))
            .args(["--addr", "127.0.0.1:0", "--admin-tokens", "adm"]),
    );
    let port: u16 = addr.rsplit(':').next().unwrap().parse().unwrap();
    let url = format!("http://{addr}");
    let worker = Command::new(env!("CARGO_BIN_EXE_commonfate"))
        .args(["work", "--server", &url, "--robot", "sim", "--seed", "3"])
        .args([
            "--interactions",
            "30",
            "--cameras",
            "2",
            "--quiet",
            "--token",
            "adm",
        ])
        .arg("--spool")
        .arg(dir.path().join("spool"))
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(worker.status.success(), "worker: {}", stderr(&worker));

    let listed = get_json(port, "/dataset/coco?background_windows=true");
    let n_images = listed["images"].as_array().unwrap().len();
    let n_masks = listed["annotations"].as_array().unwrap().len();
    assert!(
        n_masks > 0 && n_images > n_masks,
        "{n_images} images, {n_masks} masks"
    );

    let out = dir.path().join("model");
    let data = dir.path().join("pulled");
    let first = train(&url, &out, &["--dataset-dir", data.to_str().unwrap()]);
    assert!(first.status.success(), "{}", stderr(&first));
    assert!(out.join("trunk.onnx").is_file() && out.join("weights.bpk").is_file());
    let ds = commonfate_proto::coco::CocoDataset::load(&data).unwrap();
    assert_eq!((ds.images.len(), ds.annotations.len()), (n_images, n_masks));
    for (img, served) in ds.images.iter().zip(listed["images"].as_array().unwrap()) {
        assert_eq!(img.id, served["id"].as_u64().unwrap());
        let sha = img.sha256.as_deref().unwrap();
        assert_eq!(Some(sha), served["sha256"].as_str());
        let bytes = std::fs::read(data.join("images").join(&img.file_name)).unwrap();
        assert_eq!(sha256_hex(&bytes), sha, "{}", img.file_name);
        assert!(img.file_name.starts_with(sha), "{}", img.file_name);
    }
    let annotations = std::fs::read(data.join("annotations.json")).unwrap();

    // An interrupted pull: two images gone, a partial file left. The next pull fetches the
    // two and nothing else.
    let mut names: Vec<_> = std::fs::read_dir(data.join("images"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    names.sort();
    for p in &names[..2] {
        std::fs::remove_file(p).unwrap();
    }
    std::fs::write(data.join("images/.part-deadbeef-1"), b"half").unwrap();
    let second = train(
        &url,
        &out,
        &["--dataset-dir", data.to_str().unwrap(), "--force"],
    );
    assert!(second.status.success(), "{}", stderr(&second));
    let said = stderr(&second);
    assert!(
        said.contains(": 2 downloaded")
            && said.contains(&format!("), {} already there", names.len() - 2)),
        "{said}"
    );
    assert_eq!(
        std::fs::read(data.join("annotations.json")).unwrap(),
        annotations
    );
    assert!(!data.join("images/.part-deadbeef-1").exists());
    for p in &names {
        assert!(p.is_file(), "{} was not fetched again", p.display());
    }

    // Pushing needs the admin token: without it, nothing is pulled, trained or stored.
    std::fs::remove_dir_all(&out).unwrap();
    let refused = train(&url, &out, &["--force", "--push", "--activate"]);
    assert!(!refused.status.success());
    assert!(
        stderr(&refused).contains("401") && stderr(&refused).contains("--token"),
        "{}",
        stderr(&refused)
    );
    assert_eq!(
        get_json(port, "/models")["models"]
            .as_array()
            .unwrap()
            .len(),
        0
    );
    assert!(!out.exists() && !dir.path().join("model.dataset").exists());

    let pushed = train(
        &url,
        &out,
        &["--force", "--push", "--activate", "--token", "adm"],
    );
    assert!(pushed.status.success(), "{}", stderr(&pushed));
    let models = get_json(port, "/models");
    let models = models["models"].as_array().unwrap();
    assert_eq!(models.len(), 1);
    assert_eq!(
        (models[0]["source"].as_str(), models[0]["active"].as_bool()),
        (Some("upload"), Some(true))
    );
    let trunk = std::fs::read(out.join("trunk.onnx")).unwrap();
    assert_eq!(
        models[0]["files"]["trunk.onnx"].as_str(),
        Some(sha256_hex(&trunk).as_str())
    );
    assert!(
        stderr(&pushed).contains("now serving"),
        "{}",
        stderr(&pushed)
    );
    // The default dataset directory sits next to --out.
    assert!(dir.path().join("model.dataset/annotations.json").is_file());

    // A URL that is not one is refused before anything is written.
    let bad = train(&addr, &dir.path().join("other"), &[]);
    assert!(!bad.status.success());
    assert!(
        stderr(&bad).contains("give the server's URL"),
        "{}",
        stderr(&bad)
    );
    assert!(!dir.path().join("other.dataset").exists());
    server.kill().unwrap();
    let _ = server.wait();
}
