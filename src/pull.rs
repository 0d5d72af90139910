//! `commonfate train --from-server URL`: training on another machine (a GPU box, say). The
//! server's labelled examples are pulled over HTTP into a COCO directory that `train`
//! reads, and with `--push` the trained model goes back to the server (`POST /models`).
//!
//! The pull is resumable and checked: `GET /dataset/coco?background_windows=true` lists every
//! image with its sha256; each image is downloaded into `DIR/images/.part-*`, checked
//! against its sha256 and renamed to `DIR/images/<sha256>.<png|jpg>`. A file under such a
//! name is therefore complete and correct, so a second pull into the same directory (after
//! an interruption, or later when the server holds more) downloads only the images it does
//! not have. `DIR/annotations.json` is written last, naming the local files.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;
use commonfate_proto::coco::CocoDataset;
use commonfate_server::store::sha256_hex;
use indicatif::{ProgressBar, ProgressStyle};

/// Where the training data comes from when it is a server, and where the model goes.
#[derive(Debug, Clone, Args)]
pub struct PullArgs {
    /// Train on the labelled examples of this commonfate server (`http://host:8080`): its
    /// `/dataset/coco` (positives and failed picks' background windows) and the images it
    /// names are pulled into --dataset-dir first, then used like a `--coco` directory
    /// (together with any --coco given).
    #[arg(long, value_name = "URL")]
    pub from_server: Option<String>,
    /// Bearer token for --from-server: a worker or admin token when the server protects
    /// reads (`--protect-reads`); --push needs an admin token.
    #[arg(long, env = "COMMONFATE_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Directory the pulled dataset is kept in (default: `<--out>.dataset`). A later pull into
    /// it downloads only the images it does not hold yet.
    #[arg(long, value_name = "DIR")]
    pub dataset_dir: Option<PathBuf>,
    /// Images downloaded at once.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u16).range(1..=64))]
    pub pull_concurrency: u16,
    /// After training, upload the model directory to the --from-server server
    /// (`POST /models`; needs an admin --token).
    #[arg(long, requires = "from_server")]
    pub push: bool,
    /// With --push: the server serves the uploaded version at once.
    #[arg(long, requires = "push")]
    pub activate: bool,
}

/// What a pull did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pulled {
    /// The COCO directory written.
    pub dir: PathBuf,
    /// Images the dataset lists.
    pub images: usize,
    /// Annotations (positive masks) it holds.
    pub annotations: usize,
    /// Distinct image files downloaded now.
    pub downloaded: usize,
    /// Distinct image files that were already in the directory.
    pub reused: usize,
    /// Bytes downloaded now.
    pub bytes: u64,
}

/// The server's base URL without a trailing `/`, refusing what is not http(s).
pub fn base_url(url: &str) -> anyhow::Result<String> {
    let base = url.trim().trim_end_matches('/');
    let Some((scheme, rest)) = base.split_once("://") else {
        bail!("--from-server {url:?}: give the server's URL, like http://127.0.0.1:8080");
    };
    if !matches!(scheme, "http" | "https") || rest.is_empty() || rest.contains(['?', '#']) {
        bail!("--from-server {url:?}: give the server's URL, like http://127.0.0.1:8080");
    }
    Ok(base.to_string())
}

/// The URL to download an image from: the dataset names it by absolute URL on the server
/// as the server saw its own address, or by path; its path is joined to `base`, the
/// address this client reaches the server at.
fn image_url(base: &str, file_name: &str) -> anyhow::Result<String> {
    let path = match file_name.split_once("://") {
        Some((_, rest)) => rest.find('/').map(|i| &rest[i..]).unwrap_or(""),
        None => file_name,
    };
    if !path.starts_with('/') {
        bail!("the dataset names an image {file_name:?} that is not on the server");
    }
    Ok(format!("{base}{path}"))
}

fn ext_of(bytes: &[u8]) -> &'static str {
    match image::guess_format(bytes) {
        Ok(image::ImageFormat::Jpeg) => "jpg",
        _ => "png",
    }
}

/// The local file of the image with `sha`, if a complete one is there.
fn existing(images: &Path, sha: &str) -> Option<String> {
    ["png", "jpg"]
        .iter()
        .map(|e| format!("{sha}.{e}"))
        .find(|n| images.join(n).is_file())
}

/// A commonfate server as this client reaches it. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Remote {
    client: reqwest::Client,
    /// The base URL, without a trailing `/`.
    base: String,
    token: Option<String>,
}

impl Remote {
    /// The server at `url` (checked by [`base_url`]), with a bearer token when given.
    pub fn new(url: &str, token: Option<String>) -> anyhow::Result<Remote> {
        let client = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(10))
            .timeout(Duration::from_secs(600))
            .build()
            .context("building the HTTP client")?;
        Ok(Remote {
            client,
            base: base_url(url)?,
            token,
        })
    }

    /// The base URL.
    pub fn base(&self) -> &str {
        &self.base
    }

    fn authorized(&self, req: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match &self.token {
            Some(t) => req.bearer_auth(t),
            None => req,
        }
    }

    fn get(&self, url: &str) -> reqwest::RequestBuilder {
        self.authorized(self.client.get(url))
    }

    fn post(&self, url: &str) -> reqwest::RequestBuilder {
        self.authorized(self.client.post(url))
    }
}

/// Why a response is an error, in words a user can act on.
async fn refusal(what: &str, resp: reqwest::Response) -> anyhow::Error {
    let status = resp.status();
    let body = resp.text().await.unwrap_or_default();
    let hint = match status.as_u16() {
        401 => " (the server wants a token: --token or COMMONFATE_TOKEN)",
        403 => " (the token may not do this; --push needs an admin token)",
        _ => "",
    };
    anyhow::anyhow!("{what}: {status}{hint}: {}", body.trim())
}

/// Attempts per image before the pull gives up (network errors, 5xx, 429, a wrong sha256).
const ATTEMPTS: u32 = 4;

async fn download(remote: &Remote, url: &str, sha: &str) -> anyhow::Result<Vec<u8>> {
    let mut last = None;
    for attempt in 0..ATTEMPTS {
        if attempt > 0 {
            tokio::time::sleep(Duration::from_millis(250 << attempt)).await;
        }
        let resp = match remote.get(url).send().await {
            Ok(r) => r,
            Err(e) => {
                last = Some(anyhow::Error::new(e).context(format!("GET {url}")));
                continue;
            }
        };
        let status = resp.status();
        if status.is_server_error() || status == reqwest::StatusCode::TOO_MANY_REQUESTS {
            last = Some(refusal(&format!("GET {url}"), resp).await);
            continue;
        }
        if !status.is_success() {
            return Err(refusal(&format!("GET {url}"), resp).await);
        }
        match resp.bytes().await {
            Ok(b) if sha256_hex(&b) == sha => return Ok(b.to_vec()),
            Ok(b) => {
                last = Some(anyhow::anyhow!(
                    "GET {url}: {} bytes whose sha256 is not the dataset's {sha}",
                    b.len()
                ))
            }
            Err(e) => last = Some(anyhow::Error::new(e).context(format!("reading {url}"))),
        }
    }
    Err(last.unwrap_or_else(|| anyhow::anyhow!("GET {url}: no attempt made")))
}

fn write_image(images: &Path, sha: &str, bytes: &[u8]) -> anyhow::Result<String> {
    use std::io::Write;
    let name = format!("{sha}.{}", ext_of(bytes));
    let part = images.join(format!(".part-{sha}-{}", std::process::id()));
    let written = (|| {
        let mut f = std::fs::File::create(&part)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&part, images.join(&name))
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&part);
        return Err(e).with_context(|| format!("writing {}", images.join(&name).display()));
    }
    Ok(name)
}

/// Pulls the labelled dataset of `remote` into `dir` (see the module docs).
pub async fn pull(
    remote: &Remote,
    dir: &Path,
    concurrency: usize,
    bar: &ProgressBar,
) -> anyhow::Result<Pulled> {
    let base = remote.base();
    let list = format!("{base}/dataset/coco?background_windows=true");
    let resp = remote
        .get(&list)
        .send()
        .await
        .with_context(|| format!("GET {list}"))?;
    if !resp.status().is_success() {
        return Err(refusal(&format!("GET {list}"), resp).await);
    }
    let mut ds: CocoDataset = resp
        .json()
        .await
        .with_context(|| format!("GET {list}: not a COCO dataset"))?;
    ds.validate()
        .with_context(|| format!("GET {list}: the dataset does not validate"))?;
    // sha256 → the URL of one image with it (identical images are fetched once).
    let mut wanted: BTreeMap<String, String> = BTreeMap::new();
    for img in &ds.images {
        let Some(sha) = &img.sha256 else {
            bail!(
                "GET {list}: image {} has no sha256 (the server is older than this client; \
                 update it, or use `commonfate export` there and --coco here)",
                img.id
            );
        };
        wanted
            .entry(sha.clone())
            .or_insert(image_url(base, &img.file_name)?);
    }
    let images = dir.join(commonfate_proto::coco::IMAGES_DIR);
    std::fs::create_dir_all(&images).with_context(|| format!("creating {}", images.display()))?;
    // Partial files of an interrupted pull.
    for e in std::fs::read_dir(&images)?.flatten() {
        if e.file_name().to_string_lossy().starts_with(".part-") {
            let _ = std::fs::remove_file(e.path());
        }
    }
    let mut local: BTreeMap<String, String> = BTreeMap::new();
    let mut todo = Vec::new();
    for (sha, url) in &wanted {
        match existing(&images, sha) {
            Some(name) => {
                local.insert(sha.clone(), name);
            }
            None => todo.push((sha.clone(), url.clone())),
        }
    }
    let reused = local.len();
    bar.set_length(todo.len() as u64);
    bar.set_position(0);
    bar.set_message(format!("{reused} images already here"));
    let semaphore = Arc::new(tokio::sync::Semaphore::new(concurrency.max(1)));
    let mut tasks = tokio::task::JoinSet::new();
    for (sha, url) in todo {
        let (remote, images) = (remote.clone(), images.clone());
        let semaphore = semaphore.clone();
        tasks.spawn(async move {
            let _permit = semaphore.acquire_owned().await?;
            let bytes = download(&remote, &url, &sha).await?;
            let n = bytes.len() as u64;
            let name = tokio::task::spawn_blocking({
                let sha = sha.clone();
                move || write_image(&images, &sha, &bytes)
            })
            .await??;
            anyhow::Ok((sha, name, n))
        });
    }
    let (mut bytes, mut failed, mut first_error) = (0u64, 0usize, None);
    while let Some(done) = tasks.join_next().await {
        match done.context("a download task")? {
            Ok((sha, name, n)) => {
                bytes += n;
                local.insert(sha, name);
                bar.inc(1);
                bar.set_message(format!("{:.1} MB", bytes as f64 / 1e6));
            }
            Err(e) => {
                failed += 1;
                first_error.get_or_insert(e);
            }
        }
    }
    if let Some(e) = first_error {
        return Err(e.context(format!(
            "{failed} of {} images could not be pulled ({} are in {}; the same command \
             downloads the rest)",
            wanted.len(),
            local.len(),
            images.display()
        )));
    }
    for img in &mut ds.images {
        let sha = img.sha256.as_deref().unwrap_or_default();
        img.file_name = local[sha].clone();
    }
    let info = ds.info.get_or_insert_with(|| serde_json::json!({}));
    if let Some(m) = info.as_object_mut() {
        m.insert("pulled_from".into(), serde_json::json!(base));
    }
    ds.save(dir)
        .with_context(|| format!("writing {}", dir.display()))?;
    Ok(Pulled {
        dir: dir.to_path_buf(),
        images: ds.images.len(),
        annotations: ds.annotations.len(),
        downloaded: wanted.len() - reused,
        reused,
        bytes,
    })
}

/// Checks, before any work, that the server will take a model upload with `token`: a
/// `POST /models` without a body is refused for its missing form (400) when the token may
/// upload, and with 401 or 403 when it may not. (A server refusing the real upload for its
/// token closes the connection while the files are still being sent, which a client sees
/// as a broken pipe rather than as the answer.)
pub async fn check_push(remote: &Remote) -> anyhow::Result<()> {
    let url = format!("{}/models", remote.base());
    let resp = remote
        .post(&url)
        .send()
        .await
        .with_context(|| format!("POST {url}"))?;
    match resp.status().as_u16() {
        401 | 403 | 404 => Err(refusal(&format!("--push: POST {url}"), resp).await),
        _ => Ok(()),
    }
}

/// Uploads the model directory `model` to the server (`POST /models`); returns the
/// version it registered.
pub async fn push(
    remote: &Remote,
    model: &Path,
    activate: bool,
) -> anyhow::Result<serde_json::Value> {
    use commonfate_server::models::{OPTIONAL_FILES, REQUIRED_FILES};
    let mut form = reqwest::multipart::Form::new();
    for f in REQUIRED_FILES.iter().chain(OPTIONAL_FILES.iter()) {
        let path = model.join(f);
        if !path.is_file() {
            continue;
        }
        let bytes = tokio::fs::read(&path)
            .await
            .with_context(|| format!("reading {}", path.display()))?;
        form = form.part(
            f.to_string(),
            reqwest::multipart::Part::bytes(bytes).file_name(f.to_string()),
        );
    }
    let url = format!("{}/models?activate={activate}", remote.base());
    let resp = remote
        .post(&url)
        .multipart(form)
        .send()
        .await
        .with_context(|| format!("POST {url}"))?;
    if !resp.status().is_success() {
        return Err(refusal(&format!("POST {url}"), resp).await);
    }
    resp.json()
        .await
        .with_context(|| format!("POST {url}: reading the answer"))
}

/// `commonfate train`, with the pull before and the push after when --from-server is given.
pub fn train(
    pull_args: PullArgs,
    mut args: commonfate_model::train_cli::TrainArgs,
) -> anyhow::Result<()> {
    let Some(server) = pull_args.from_server.as_deref() else {
        return commonfate_model::train_cli::run(args);
    };
    let remote = Remote::new(server, pull_args.token.clone())?;
    let base = remote.base().to_string();
    let dir = pull_args.dataset_dir.clone().unwrap_or_else(|| {
        let mut name = args.out.as_os_str().to_os_string();
        name.push(".dataset");
        PathBuf::from(name)
    });
    if args.out.exists() && !args.force {
        // Found before the download, not after it.
        bail!("{} exists (--force replaces it)", args.out.display());
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the HTTP runtime")?;
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "pulling {bar:30} {pos}/{len} images [{elapsed_precise}] {msg}",
        )
        .context("progress bar template")?,
    );
    if pull_args.push {
        rt.block_on(check_push(&remote))?;
    }
    let pulled = rt.block_on(pull(
        &remote,
        &dir,
        usize::from(pull_args.pull_concurrency),
        &bar,
    ))?;
    bar.finish_and_clear();
    eprintln!(
        "pulled {} images ({} with a mask) from {base} into {}: {} downloaded ({:.1} MB), {} already there",
        pulled.images,
        pulled.annotations,
        pulled.dir.display(),
        pulled.downloaded,
        pulled.bytes as f64 / 1e6,
        pulled.reused
    );
    if pulled.annotations == 0 {
        bail!("{base} holds no positive example yet: nothing to train on");
    }
    args.coco.push(pulled.dir);
    let out = args.out.clone();
    commonfate_model::train_cli::run(args)?;
    if pull_args.push {
        let v = rt
            .block_on(push(&remote, &out, pull_args.activate))
            .with_context(|| {
                format!(
                    "the model is in {}, not on the server (upload it with POST /models, see docs/server.md)",
                    out.display()
                )
            })?;
        eprintln!(
            "uploaded {} to {base} as {}{}",
            out.display(),
            v["version"].as_str().unwrap_or("?"),
            if v["active"] == true {
                ", now serving"
            } else {
                ""
            }
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls() {
        assert_eq!(base_url("http://h:8080/").unwrap(), "http://h:8080");
        assert!(base_url("h:8080").is_err());
        assert!(base_url("ftp://h").is_err());
        assert!(base_url("http://h/?x").is_err());
        assert_eq!(
            image_url(
                "https://proxy/cf",
                "http://10.0.0.1:8080/interactions/1/cameras/0/before"
            )
            .unwrap(),
            "https://proxy/cf/interactions/1/cameras/0/before"
        );
        assert_eq!(
            image_url("http://h", "/interactions/2/cameras/1/after").unwrap(),
            "http://h/interactions/2/cameras/1/after"
        );
        assert!(image_url("http://h", "000001_c0_before.png").is_err());
    }
}
