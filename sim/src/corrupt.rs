//! Label corruption that imitates the errors of interaction labels (paper §3): partial
//! masks (a nudged object only half moves), two touching or nearby objects merged into one
//! mask (both moved at once), spurious blobs (lighting or shadow changes), and dropped
//! objects (missed grasps). Used to build noisy training sets for the robust-set-loss
//! experiment; rates are per mask (per image for spurious blobs) and every change is
//! recorded.

use std::f64::consts::TAU;

use commonfate_proto::mask::Mask;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::SimError;

/// Rates of each corruption.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CorruptConfig {
    /// Probability that a mask loses a random part (25-60 % of it, cut by a line).
    pub partial_rate: f64,
    /// Probability that a mask is merged with its nearest neighbour within `merge_distance`.
    pub merge_rate: f64,
    /// Largest gap (px) between two masks that can be merged.
    pub merge_distance: f64,
    /// Probability per image of one spurious blob annotation on the background.
    pub spurious_rate: f64,
    /// Probability that a mask is dropped altogether.
    pub drop_rate: f64,
}

impl Default for CorruptConfig {
    fn default() -> Self {
        CorruptConfig {
            partial_rate: 0.2,
            merge_rate: 0.15,
            merge_distance: 12.0,
            spurious_rate: 0.2,
            drop_rate: 0.0,
        }
    }
}

impl CorruptConfig {
    /// Checks the rates are probabilities and the distance is non-negative.
    pub fn validate(&self) -> Result<(), SimError> {
        for (name, v) in [
            ("partial rate", self.partial_rate),
            ("merge rate", self.merge_rate),
            ("spurious rate", self.spurious_rate),
            ("drop rate", self.drop_rate),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(SimError::InvalidConfig(format!(
                    "corruption {name} {v} is not in [0, 1]"
                )));
            }
        }
        if !(self.merge_distance.is_finite() && self.merge_distance >= 0.0) {
            return Err(SimError::InvalidConfig(format!(
                "merge distance {} must be >= 0",
                self.merge_distance
            )));
        }
        Ok(())
    }
}

/// One recorded corruption.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Corruption {
    /// "partial", "merge", "spurious" or "drop".
    pub kind: String,
    /// Objects involved (none for spurious blobs).
    pub object_ids: Vec<u32>,
    /// Area of the resulting mask (0 when dropped).
    pub area: u64,
}

/// A label: the object it is for (None for a spurious blob) and its mask.
pub type Label = (Option<u32>, Mask);

/// Corrupts the clean `labels` of one image.
pub fn corrupt<R: Rng + ?Sized>(
    labels: Vec<Label>,
    cfg: &CorruptConfig,
    rng: &mut R,
) -> (Vec<Label>, Vec<Corruption>) {
    let mut records = Vec::new();
    let mut labels: Vec<Option<Label>> = labels.into_iter().map(Some).collect();
    // Merges first, on clean masks, as the robot would move two whole objects.
    for i in 0..labels.len() {
        if labels[i].is_none() || rng.random::<f64>() >= cfg.merge_rate {
            continue;
        }
        let a = labels[i]
            .as_ref()
            .map(|l| l.1.clone())
            .expect("checked above; this is a bug");
        let mut best: Option<(usize, u32)> = None;
        for (j, l) in labels.iter().enumerate() {
            if j == i {
                continue;
            }
            if let Some((_, b)) = l
                && let Some(d) = gap(&a, b, cfg.merge_distance)
                && best.is_none_or(|(_, bd)| d < bd)
            {
                best = Some((j, d));
            }
        }
        if let Some((j, _)) = best {
            let (bid, b) = labels[j].take().expect("present; this is a bug");
            let l = labels[i].as_mut().expect("present; this is a bug");
            l.1 = l.1.or(&b).expect("same image size; this is a bug");
            records.push(Corruption {
                kind: "merge".into(),
                object_ids: l.0.into_iter().chain(bid).collect(),
                area: l.1.area(),
            });
        }
    }
    let mut out = Vec::new();
    for (id, mask) in labels.into_iter().flatten() {
        if rng.random::<f64>() < cfg.drop_rate {
            records.push(Corruption {
                kind: "drop".into(),
                object_ids: id.into_iter().collect(),
                area: 0,
            });
            continue;
        }
        if rng.random::<f64>() < cfg.partial_rate {
            let cut = partial(&mask, rng);
            if cut.area() > 0 {
                records.push(Corruption {
                    kind: "partial".into(),
                    object_ids: id.into_iter().collect(),
                    area: cut.area(),
                });
                out.push((id, cut));
                continue;
            }
        }
        out.push((id, mask));
    }
    if rng.random::<f64>() < cfg.spurious_rate
        && let Some(first) = out.first().map(|l| (l.1.width(), l.1.height()))
    {
        let blob = spurious_blob(first.0, first.1, rng);
        records.push(Corruption {
            kind: "spurious".into(),
            object_ids: vec![],
            area: blob.area(),
        });
        out.push((None, blob));
    }
    (out, records)
}

/// Gap in px between two masks (chessboard distance between their nearest pixels,
/// 0 when touching) if it is at most `limit`.
fn gap(a: &Mask, b: &Mask, limit: f64) -> Option<u32> {
    let (ba, bb) = (a.bounds()?, b.bounds()?);
    let lim = limit.floor() as i64;
    let dx = (i64::from(bb[0]) - i64::from(ba[2])).max(i64::from(ba[0]) - i64::from(bb[2]));
    let dy = (i64::from(bb[1]) - i64::from(ba[3])).max(i64::from(ba[1]) - i64::from(bb[3]));
    if dx > lim || dy > lim {
        return None;
    }
    // Chessboard distance transform of `a` over the window spanning both boxes.
    let x0 = ba[0].min(bb[0]) as usize;
    let y0 = ba[1].min(bb[1]) as usize;
    let (x1, y1) = (ba[2].max(bb[2]) as usize, ba[3].max(bb[3]) as usize);
    let (w, h) = (x1 - x0, y1 - y0);
    let big = u32::MAX / 2;
    let mut d = vec![big; w * h];
    for y in 0..h {
        for x in 0..w {
            if a.get((x + x0) as u32, (y + y0) as u32) {
                d[y * w + x] = 0;
            }
        }
    }
    for y in 0..h {
        for x in 0..w {
            let mut v = d[y * w + x];
            if x > 0 {
                v = v.min(d[y * w + x - 1] + 1);
            }
            if y > 0 {
                v = v.min(d[(y - 1) * w + x] + 1);
                if x > 0 {
                    v = v.min(d[(y - 1) * w + x - 1] + 1);
                }
                if x + 1 < w {
                    v = v.min(d[(y - 1) * w + x + 1] + 1);
                }
            }
            d[y * w + x] = v;
        }
    }
    for y in (0..h).rev() {
        for x in (0..w).rev() {
            let mut v = d[y * w + x];
            if x + 1 < w {
                v = v.min(d[y * w + x + 1] + 1);
            }
            if y + 1 < h {
                v = v.min(d[(y + 1) * w + x] + 1);
                if x + 1 < w {
                    v = v.min(d[(y + 1) * w + x + 1] + 1);
                }
                if x > 0 {
                    v = v.min(d[(y + 1) * w + x - 1] + 1);
                }
            }
            d[y * w + x] = v;
        }
    }
    let mut best = big;
    for y in 0..h {
        for x in 0..w {
            if b.get((x + x0) as u32, (y + y0) as u32) {
                best = best.min(d[y * w + x]);
            }
        }
    }
    let g = best.saturating_sub(1);
    (i64::from(g) <= lim).then_some(g)
}

/// Keeps the part of `mask` on one side of a random line, removing 25-60 % of it.
fn partial<R: Rng + ?Sized>(mask: &Mask, rng: &mut R) -> Mask {
    let a = rng.random::<f64>() * TAU;
    let (s, c) = a.sin_cos();
    let (w, h) = (mask.width(), mask.height());
    let mut proj: Vec<f64> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if mask.get(x, y) {
                proj.push(f64::from(x) * c + f64::from(y) * s);
            }
        }
    }
    if proj.is_empty() {
        return mask.clone();
    }
    proj.sort_by(f64::total_cmp);
    let keep = rng.random_range(0.4..0.75);
    let thr = proj[((proj.len() as f64 * keep) as usize).min(proj.len() - 1)];
    Mask::from_fn(w, h, |x, y| {
        mask.get(x, y) && f64::from(x) * c + f64::from(y) * s <= thr
    })
}

/// A random smooth blob of 300-3000 px somewhere in the image.
fn spurious_blob<R: Rng + ?Sized>(w: u32, h: u32, rng: &mut R) -> Mask {
    let r = rng.random_range(10.0..31.0f64);
    let (cx, cy) = (
        rng.random_range(r..f64::from(w) - r),
        rng.random_range(r..f64::from(h) - r),
    );
    let squash = rng.random_range(0.4..1.0);
    let rot = rng.random::<f64>() * TAU;
    let amps: Vec<(f64, f64)> = (2..5)
        .map(|_| (rng.random_range(0.0..0.25), rng.random::<f64>() * TAU))
        .collect();
    let (s, c) = rot.sin_cos();
    Mask::from_fn(w, h, |x, y| {
        let (dx, dy) = (f64::from(x) + 0.5 - cx, f64::from(y) + 0.5 - cy);
        let (u, v) = (c * dx + s * dy, (-s * dx + c * dy) / squash);
        let ang = v.atan2(u);
        let mut rr = r;
        for (k, &(amp, ph)) in amps.iter().enumerate() {
            rr *= 1.0 + amp * ((k as f64 + 2.0) * ang + ph).cos();
        }
        u * u + v * v <= rr * rr
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn square(x0: u32, y0: u32, s: u32) -> Mask {
        Mask::from_fn(100, 80, |x, y| {
            x >= x0 && x < x0 + s && y >= y0 && y < y0 + s
        })
    }

    #[test]
    fn merge_joins_near_masks_only() {
        let labels = vec![
            (Some(1), square(10, 10, 20)),
            (Some(2), square(34, 10, 20)),
            (Some(3), square(75, 55, 10)),
        ];
        let cfg = CorruptConfig {
            merge_rate: 1.0,
            partial_rate: 0.0,
            spurious_rate: 0.0,
            ..CorruptConfig::default()
        };
        let (out, rec) = corrupt(labels, &cfg, &mut ChaCha8Rng::seed_from_u64(1));
        assert_eq!(out.len(), 2);
        assert_eq!(rec.len(), 1);
        assert_eq!(rec[0].object_ids, vec![1, 2]);
        assert_eq!(out[0].1.area(), 800);
    }

    #[test]
    fn partial_and_spurious_change_masks() {
        let labels = vec![(Some(1), square(10, 10, 30))];
        let cfg = CorruptConfig {
            merge_rate: 0.0,
            partial_rate: 1.0,
            spurious_rate: 1.0,
            ..CorruptConfig::default()
        };
        let (out, rec) = corrupt(labels, &cfg, &mut ChaCha8Rng::seed_from_u64(2));
        assert_eq!(out.len(), 2);
        let a = out[0].1.area();
        assert!(a > 900 * 35 / 100 && a < 900 * 80 / 100, "partial area {a}");
        assert_eq!(out[1].0, None);
        assert!(out[1].1.area() > 100);
        assert_eq!(
            rec.iter().map(|r| r.kind.as_str()).collect::<Vec<_>>(),
            vec!["partial", "spurious"]
        );
    }

    #[test]
    fn zero_rates_change_nothing() {
        let labels = vec![(Some(1), square(10, 10, 30)), (Some(2), square(42, 10, 20))];
        let cfg = CorruptConfig {
            merge_rate: 0.0,
            partial_rate: 0.0,
            spurious_rate: 0.0,
            drop_rate: 0.0,
            merge_distance: 5.0,
        };
        let (out, rec) = corrupt(labels.clone(), &cfg, &mut ChaCha8Rng::seed_from_u64(3));
        assert_eq!(out, labels);
        assert!(rec.is_empty());
        assert!(
            CorruptConfig {
                drop_rate: 2.0,
                ..cfg
            }
            .validate()
            .is_err()
        );
    }
}
