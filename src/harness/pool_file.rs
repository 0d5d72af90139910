//! The pool on disk, so that a long `bench curve` can stop and go on (`--resume`) with the
//! same examples and the same sampling keys as if it had never stopped.
//!
//! A file is a stream of CBOR items: a header, then every kept positive, then every kept
//! background window, each with its sampling key, in the order of the keys. Items are written
//! and read one at a time, so neither side holds a second copy of the pool. The file is
//! written beside its path and renamed over it once complete: a stop while saving leaves the
//! previous file.

use std::fs::File;
use std::io::{BufReader, BufWriter, Write};
use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use commonfate_model::data::{Instance, TrainImage};
use commonfate_proto::coco::BackgroundWindow;
use commonfate_proto::mask::Mask;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::collect::{Pool, Positive};
use super::sample::Sample;

const FORMAT: &str = "commonfate-pool";
const VERSION: u32 = 1;

#[derive(Debug, Serialize, Deserialize)]
struct Header<M> {
    format: String,
    version: u32,
    positives_cap: usize,
    backgrounds_cap: usize,
    positives_seen: u64,
    backgrounds_seen: u64,
    positives: usize,
    backgrounds: usize,
    /// What the caller saves with the pool (a run's progress).
    meta: M,
}

#[derive(Serialize, Deserialize)]
struct SavedInstance {
    x0: u32,
    y0: u32,
    width: u32,
    height: u32,
    #[serde(with = "serde_bytes")]
    mask: Vec<u8>,
    score_only: bool,
}

#[derive(Serialize, Deserialize)]
struct SavedImage {
    name: String,
    width: u32,
    height: u32,
    #[serde(with = "serde_bytes")]
    rgb: Vec<u8>,
    objects: Vec<SavedInstance>,
    negatives: Vec<BackgroundWindow>,
    mean: [f32; 3],
}

#[derive(Serialize, Deserialize)]
struct SavedPositive {
    key: u64,
    image: SavedImage,
    unlabelled: Vec<SavedInstance>,
}

#[derive(Serialize, Deserialize)]
struct SavedBackground {
    key: u64,
    image: SavedImage,
}

fn save_instance(o: &Instance) -> SavedInstance {
    SavedInstance {
        x0: o.x0,
        y0: o.y0,
        width: o.mask.width(),
        height: o.mask.height(),
        mask: o.mask.data().to_vec(),
        score_only: o.score_only,
    }
}

fn load_instance(o: SavedInstance) -> anyhow::Result<Instance> {
    Ok(Instance {
        x0: o.x0,
        y0: o.y0,
        mask: Mask::from_vec(o.width, o.height, o.mask).map_err(|e| anyhow::anyhow!("{e}"))?,
        score_only: o.score_only,
    })
}

fn save_image(i: &TrainImage) -> SavedImage {
    SavedImage {
        name: i.name.clone(),
        width: i.rgb.width(),
        height: i.rgb.height(),
        rgb: i.rgb.as_raw().clone(),
        objects: i.objects.iter().map(save_instance).collect(),
        negatives: i.negatives.clone(),
        mean: i.mean,
    }
}

fn load_image(i: SavedImage) -> anyhow::Result<TrainImage> {
    let rgb = RgbImage::from_raw(i.width, i.height, i.rgb).with_context(|| {
        format!(
            "image {}: its pixels are not {}×{} RGB",
            i.name, i.width, i.height
        )
    })?;
    Ok(TrainImage {
        objects: i
            .objects
            .into_iter()
            .map(load_instance)
            .collect::<anyhow::Result<_>>()
            .with_context(|| format!("image {}", i.name))?,
        name: i.name,
        rgb,
        negatives: i.negatives,
        mean: i.mean,
    })
}

fn put<T: Serialize>(w: &mut impl Write, item: &T) -> anyhow::Result<()> {
    ciborium::into_writer(item, w).map_err(|e| anyhow::anyhow!("writing the pool: {e}"))
}

fn get<T: for<'de> Deserialize<'de>>(r: &mut BufReader<File>, what: &str) -> anyhow::Result<T> {
    ciborium::from_reader(r).map_err(|e| anyhow::anyhow!("reading the pool's {what}: {e}"))
}

/// Writes `pool` with `meta` to `path` (see the module documentation); returns the bytes
/// written.
pub fn save<M: Serialize>(pool: &Pool, meta: &M, path: &Path) -> anyhow::Result<u64> {
    let tmp = path.with_extension("partial");
    let file = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let mut w = BufWriter::with_capacity(1 << 20, file);
    pool.with_samples(|positives, backgrounds| -> anyhow::Result<()> {
        let (p, b) = (positives.keyed(), backgrounds.keyed());
        put(
            &mut w,
            &Header {
                format: FORMAT.into(),
                version: VERSION,
                positives_cap: positives.cap(),
                backgrounds_cap: backgrounds.cap(),
                positives_seen: positives.seen(),
                backgrounds_seen: backgrounds.seen(),
                positives: p.len(),
                backgrounds: b.len(),
                meta,
            },
        )?;
        for (key, x) in p {
            put(
                &mut w,
                &SavedPositive {
                    key,
                    image: save_image(&x.image),
                    unlabelled: x.unlabelled.iter().map(save_instance).collect(),
                },
            )?;
        }
        for (key, x) in b {
            put(
                &mut w,
                &SavedBackground {
                    key,
                    image: save_image(x),
                },
            )?;
        }
        Ok(())
    })?;
    let file = w
        .into_inner()
        .map_err(|e| anyhow::anyhow!("writing {}: {}", tmp.display(), e.error()))?;
    file.sync_all()
        .with_context(|| format!("syncing {}", tmp.display()))?;
    let bytes = file.metadata()?.len();
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(bytes)
}

/// Reads the pool and the meta that [`save`] wrote to `path`; the pool's capacities must be
/// `(positives_cap, backgrounds_cap)`.
pub fn load<M: for<'de> Deserialize<'de>>(
    path: &Path,
    positives_cap: usize,
    backgrounds_cap: usize,
) -> anyhow::Result<(Pool, M)> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut r = BufReader::with_capacity(1 << 20, file);
    let what = || format!("reading the pool {}", path.display());
    let h: Header<M> = get(&mut r, "header").with_context(what)?;
    if h.format != FORMAT || h.version != VERSION {
        anyhow::bail!(
            "{} is not a pool of this build (format {:?} version {}, expected {FORMAT:?} version {VERSION})",
            path.display(),
            h.format,
            h.version
        );
    }
    if (h.positives_cap, h.backgrounds_cap) != (positives_cap, backgrounds_cap) {
        anyhow::bail!(
            "{} keeps {} positives and {} background windows, this run {positives_cap} and {backgrounds_cap}",
            path.display(),
            h.positives_cap,
            h.backgrounds_cap
        );
    }
    let mut positives = Vec::with_capacity(h.positives.min(positives_cap));
    for _ in 0..h.positives {
        let p: SavedPositive = get(&mut r, "positive").with_context(what)?;
        let unlabelled = p
            .unlabelled
            .into_iter()
            .map(load_instance)
            .collect::<anyhow::Result<_>>()?;
        let image = load_image(p.image)?;
        positives.push((p.key, Arc::new(Positive { image, unlabelled })));
    }
    let mut backgrounds = Vec::with_capacity(h.backgrounds.min(backgrounds_cap));
    for _ in 0..h.backgrounds {
        let b: SavedBackground = get(&mut r, "background window").with_context(what)?;
        backgrounds.push((b.key, Arc::new(load_image(b.image)?)));
    }
    let p = Sample::restore(positives_cap, h.positives_seen, positives)
        .map_err(|e| anyhow::anyhow!("{}: positives: {e}", path.display()))?;
    let b = Sample::restore(backgrounds_cap, h.backgrounds_seen, backgrounds)
        .map_err(|e| anyhow::anyhow!("{}: background windows: {e}", path.display()))?;
    Ok((Pool::from_samples(p, b), h.meta))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(name: &str, seed: u8, objects: usize) -> TrainImage {
        let rgb = RgbImage::from_fn(9, 7, |x, y| {
            image::Rgb([seed, x as u8, (x * y) as u8 ^ seed])
        });
        let masks: Vec<Mask> = (0..objects)
            .map(|k| Mask::from_fn(9, 7, |x, y| x > k as u32 && y < 4 + k as u32))
            .collect();
        let mut i = TrainImage::new(name, rgb, &masks);
        i.negatives.push(BackgroundWindow {
            center: [1.5, f64::from(seed)],
            size: seed.is_multiple_of(2).then_some(3.0),
        });
        i
    }

    fn same_image(a: &TrainImage, b: &TrainImage) {
        assert_eq!(a.name, b.name);
        assert_eq!(a.rgb, b.rgb);
        assert_eq!(a.mean, b.mean);
        assert_eq!(a.negatives, b.negatives);
        assert_eq!(a.objects.len(), b.objects.len());
        for (x, y) in a.objects.iter().zip(&b.objects) {
            assert_eq!((x.x0, x.y0, x.score_only), (y.x0, y.y0, y.score_only));
            assert_eq!(x.mask, y.mask);
        }
    }

    /// A saved pool loads with the same items in the same order, the same counts seen, and
    /// the same sampling keys (an offer after the load is kept or refused as before it).
    #[test]
    fn a_pool_round_trips_through_its_file() {
        let mut p = Sample::new(3);
        let mut b = Sample::new(2);
        for (k, key) in [40u64, 10, 30, 20].into_iter().enumerate() {
            p.offer(key, || {
                Arc::new(Positive {
                    image: image(&format!("p{k}"), k as u8, k % 3),
                    unlabelled: image("u", 9, 2).objects,
                })
            });
        }
        for (k, key) in [7u64, 5, 6].into_iter().enumerate() {
            b.offer(key, || Arc::new(image(&format!("b{k}"), 50 + k as u8, 0)));
        }
        let pool = Pool::from_samples(p, b);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pool.cbor");
        assert!(save(&pool, &"stage 2", &path).unwrap() > 0);
        assert!(!path.with_extension("partial").exists());
        let (back, meta): (Pool, String) = load(&path, 3, 2).unwrap();
        assert_eq!(meta, "stage 2");
        assert_eq!(back.seen(), (4, 3));
        assert_eq!(back.sizes(), (3, 2));
        let (a, z) = (pool.positives(), back.positives());
        for (x, y) in a.iter().zip(&z) {
            same_image(&x.image, &y.image);
            assert_eq!(x.unlabelled.len(), y.unlabelled.len());
        }
        assert_eq!(z[0].image.name, "p1", "in the order of the keys");
        for (x, y) in pool.backgrounds().iter().zip(&back.backgrounds()) {
            same_image(x, y);
        }
        back.with_samples(|p, b| {
            assert!(p.wants(29) && !p.wants(31), "the keys 10, 20, 30 are kept");
            assert!(b.wants(5) && !b.wants(7));
        });
        let err = load::<String>(&path, 4, 2).err().unwrap().to_string();
        assert!(err.contains("keeps 3 positives"), "{err}");
        std::fs::write(&path, b"not a pool").unwrap();
        assert!(load::<String>(&path, 3, 2).is_err());
        let half = dir.path().join("half.cbor");
        save(&pool, &"", &half).unwrap();
        let bytes = std::fs::read(&half).unwrap();
        std::fs::write(&half, &bytes[..bytes.len() / 2]).unwrap();
        let err = format!("{:#}", load::<String>(&half, 3, 2).err().unwrap());
        assert!(err.contains("reading the pool"), "{err}");
    }
}
