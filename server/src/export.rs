//! `commonfate export`: the self-labelled examples as a COCO directory like the sim's
//! (`OUT/annotations.json`, images in `OUT/images/`).

use std::path::Path;

use anyhow::Context;
use commonfate_proto::coco::CocoDataset;

use crate::http::dataset::{CocoSelection, build_dataset};
use crate::store::{ExampleRow, Store};

/// File name of an example's image inside `OUT/images/`.
pub fn export_file_name(r: &ExampleRow) -> String {
    let stage = r.label.kind.image_stage();
    let ext = if r.media_type == "image/jpeg" {
        "jpg"
    } else {
        "png"
    };
    format!(
        "{:06}_c{}_{}.{}",
        r.label.interaction_id, r.label.camera, stage, ext
    )
}

/// Writes the selected examples of `store` to `out`; returns the dataset written.
pub async fn export_coco(
    store: &Store,
    out: &Path,
    sel: &CocoSelection,
) -> anyhow::Result<CocoDataset> {
    let rows = sel.rows(store).await?;
    let ds = build_dataset(&rows, export_file_name);
    let images = out.join("images");
    std::fs::create_dir_all(&images).with_context(|| format!("creating {}", images.display()))?;
    // Blob reads block (a bucket's requests wait on the runtime): off the async workers.
    let blobs = store.blobs().clone();
    let files: Vec<(String, String, u64)> = rows
        .iter()
        .map(|r| (r.image_sha256.clone(), export_file_name(r), r.label.id))
        .collect();
    tokio::task::spawn_blocking(move || -> anyhow::Result<()> {
        for (sha, name, label) in files {
            let bytes = blobs
                .get(&sha)?
                .with_context(|| format!("blob {sha} of label {label} is missing"))?;
            let path = images.join(name);
            std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(())
    })
    .await
    .context("the export thread")??;
    ds.validate()
        .context("exported dataset does not validate (a bug)")?;
    ds.save(out)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(ds)
}
