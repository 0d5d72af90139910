//! Bottom-up proposals: the no-learning baseline of the paper's Table 1.
//!
//! 1. SNIC superpixels (Achanta & Süsstrunk 2017, from the `simple_clustering` crate) over
//!    the RGB image: about `superpixels` compact regions of similar colour.
//! 2. Greedy agglomerative merging of adjacent regions, cheapest first, with Ward's cost
//!    `n_a·n_b/(n_a+n_b)·|μ_a − μ_b|²` on mean RGB colour: every region ever formed (the
//!    superpixels and each merge) is a candidate, so a hierarchy of ~2R regions results.
//! 3. A candidate's score is its *persistence*: the colour distance to the neighbour it is
//!    finally merged into (how much it stands out) minus the largest colour distance among
//!    the merges that built it (how uniform it is inside), squashed to (0, 1) by
//!    `p / (p + score_scale)`. A multi-coloured object scores low where its parts differ
//!    more from each other than from the table; the paper's motivation for learning.
//! 4. Candidates outside the area limits or with no persistence are dropped and the rest
//!    de-duplicated with mask-IoU NMS, best first.
//!
//! Deterministic: the same image and options give the same proposals.

use commonfate_proto::mask::Mask;
use image::RgbImage;

/// Knobs of the bottom-up baseline.
#[derive(Debug, Clone, PartialEq)]
pub struct BottomUpOptions {
    /// Superpixels SNIC is asked for (it may return slightly more or fewer).
    pub superpixels: u32,
    /// SNIC compactness, 1..=20 (higher: more regular, less colour-faithful superpixels).
    pub compactness: u8,
    /// At most this many proposals are returned.
    pub max: usize,
    /// Smallest proposal, pixels.
    pub min_area: u64,
    /// Largest proposal as a fraction of the image.
    pub max_area_frac: f64,
    /// A proposal overlapping a better one with mask IoU above this is dropped.
    pub nms_iou: f64,
    /// Persistence (RGB units, 0..441) mapped to score 0.5.
    pub score_scale: f64,
}

impl Default for BottomUpOptions {
    fn default() -> Self {
        Self {
            superpixels: 300,
            compactness: 10,
            max: 100,
            min_area: 200,
            max_area_frac: 0.25,
            nms_iou: 0.5,
            score_scale: 40.0,
        }
    }
}

/// One bottom-up proposal.
#[derive(Debug, Clone, PartialEq)]
pub struct BottomUpProposal {
    /// Full-image mask.
    pub mask: Mask,
    /// Persistence score in (0, 1).
    pub score: f32,
}

/// Errors of the bottom-up baseline.
#[derive(Debug, thiserror::Error)]
pub enum BottomUpError {
    /// The options are out of range or the image is unusable.
    #[error("bottom-up proposals: {0}")]
    Invalid(String),
}

struct Region {
    /// Superpixels in the region (sorted).
    members: Vec<usize>,
    area: u64,
    sum: [f64; 3],
    /// Largest colour distance among the merges that formed it (0 for a superpixel).
    inner: f64,
    /// Set when the region is merged away: the colour distance of that merge.
    outer: Option<f64>,
    alive: bool,
}

impl Region {
    fn mean(&self) -> [f64; 3] {
        let n = self.area.max(1) as f64;
        [self.sum[0] / n, self.sum[1] / n, self.sum[2] / n]
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn ward(a: &Region, b: &Region) -> f64 {
    let (na, nb) = (a.area as f64, b.area as f64);
    na * nb / (na + nb) * dist(a.mean(), b.mean()).powi(2)
}

/// Bottom-up proposals for `rgb`, best score first.
pub fn propose(
    rgb: &RgbImage,
    opts: &BottomUpOptions,
) -> Result<Vec<BottomUpProposal>, BottomUpError> {
    let (w, h) = rgb.dimensions();
    let pixels = u64::from(w) * u64::from(h);
    if pixels < 4 || u64::from(opts.superpixels) >= pixels {
        return Err(BottomUpError::Invalid(format!(
            "a {w}×{h} image cannot hold {} superpixels",
            opts.superpixels
        )));
    }
    if opts.superpixels == 0 || !(0.0..=1.0).contains(&opts.max_area_frac) {
        return Err(BottomUpError::Invalid(
            "superpixels must be positive and max_area_frac in 0..=1".into(),
        ));
    }
    let labels =
        simple_clustering::snic_from_bytes(opts.superpixels, opts.compactness, w, h, rgb.as_raw())
            .map_err(|e| BottomUpError::Invalid(format!("SNIC failed: {e}")))?;
    let r = labels.iter().copied().max().map_or(0, |m| m + 1);

    // Superpixel statistics and adjacency (4-neighbourhood).
    let mut regions: Vec<Region> = (0..r)
        .map(|i| Region {
            members: vec![i],
            area: 0,
            sum: [0.0; 3],
            inner: 0.0,
            outer: None,
            alive: true,
        })
        .collect();
    let mut adjacent = std::collections::BTreeSet::new();
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            let l = labels[i];
            let p = rgb.get_pixel(x, y).0;
            let reg = &mut regions[l];
            reg.area += 1;
            for (s, v) in reg.sum.iter_mut().zip(p) {
                *s += f64::from(v);
            }
            if x + 1 < w && labels[i + 1] != l {
                adjacent.insert((l.min(labels[i + 1]), l.max(labels[i + 1])));
            }
            if y + 1 < h && labels[i + w as usize] != l {
                let o = labels[i + w as usize];
                adjacent.insert((l.min(o), l.max(o)));
            }
        }
    }
    // Neighbour lists of live regions, by region index.
    let mut neighbours: Vec<std::collections::BTreeSet<usize>> = vec![Default::default(); r];
    for &(a, b) in &adjacent {
        neighbours[a].insert(b);
        neighbours[b].insert(a);
    }

    // Greedy merging, cheapest adjacent pair first, until one region is left per
    // connected piece of the adjacency graph.
    loop {
        let mut best: Option<(f64, usize, usize)> = None;
        for (a, ns) in neighbours.iter().enumerate() {
            if !regions[a].alive {
                continue;
            }
            for &b in ns.range(a + 1..) {
                let c = ward(&regions[a], &regions[b]);
                if best.is_none_or(|(bc, _, _)| c < bc) {
                    best = Some((c, a, b));
                }
            }
        }
        let Some((_, a, b)) = best else { break };
        let d = dist(regions[a].mean(), regions[b].mean());
        let mut members = regions[a].members.clone();
        members.extend_from_slice(&regions[b].members);
        members.sort_unstable();
        let merged = Region {
            members,
            area: regions[a].area + regions[b].area,
            sum: [
                regions[a].sum[0] + regions[b].sum[0],
                regions[a].sum[1] + regions[b].sum[1],
                regions[a].sum[2] + regions[b].sum[2],
            ],
            inner: regions[a].inner.max(regions[b].inner).max(d),
            outer: None,
            alive: true,
        };
        let id = regions.len();
        let mut ns: std::collections::BTreeSet<usize> = neighbours[a]
            .union(&neighbours[b])
            .copied()
            .filter(|&n| n != a && n != b)
            .collect();
        for &n in &ns {
            neighbours[n].remove(&a);
            neighbours[n].remove(&b);
            neighbours[n].insert(id);
        }
        for old in [a, b] {
            regions[old].alive = false;
            regions[old].outer = Some(d);
            neighbours[old].clear();
        }
        regions.push(merged);
        neighbours.push(std::mem::take(&mut ns));
    }

    // Score, filter, NMS.
    let max_area = (opts.max_area_frac * pixels as f64) as u64;
    let mut candidates: Vec<(f64, usize)> = regions
        .iter()
        .enumerate()
        .filter(|(_, reg)| reg.area >= opts.min_area && reg.area <= max_area)
        .filter_map(|(i, reg)| {
            // A root (never merged away) stands out from nothing: it is the background
            // or the whole image and is not proposed.
            // One that does not stand out from its neighbour at all is no hypothesis.
            let outer = reg.outer?;
            let p = outer - reg.inner;
            (p > 0.0).then(|| (p / (p + opts.score_scale), i))
        })
        .collect();
    candidates.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));

    let sp_area: Vec<u64> = regions[..r].iter().map(|reg| reg.area).collect();
    let overlap = |a: &[usize], b: &[usize]| -> u64 {
        let (mut i, mut j, mut s) = (0, 0, 0);
        while i < a.len() && j < b.len() {
            match a[i].cmp(&b[j]) {
                std::cmp::Ordering::Less => i += 1,
                std::cmp::Ordering::Greater => j += 1,
                std::cmp::Ordering::Equal => {
                    s += sp_area[a[i]];
                    i += 1;
                    j += 1;
                }
            }
        }
        s
    };
    let mut kept: Vec<(f64, usize)> = Vec::new();
    for &(score, i) in &candidates {
        if kept.len() >= opts.max {
            break;
        }
        let dup = kept.iter().any(|&(_, k)| {
            let inter = overlap(&regions[i].members, &regions[k].members);
            let union = regions[i].area + regions[k].area - inter;
            union > 0 && inter as f64 / union as f64 > opts.nms_iou
        });
        if !dup {
            kept.push((score, i));
        }
    }
    let mut out = Vec::with_capacity(kept.len());
    let mut in_region = vec![false; r];
    for &(score, i) in &kept {
        in_region.iter_mut().for_each(|v| *v = false);
        for &m in &regions[i].members {
            in_region[m] = true;
        }
        let data: Vec<u8> = labels.iter().map(|&l| u8::from(in_region[l])).collect();
        let mask =
            Mask::from_vec(w, h, data).map_err(|e| BottomUpError::Invalid(format!("mask: {e}")))?;
        out.push(BottomUpProposal {
            mask,
            score: score as f32,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grey table with a red square and a blue disc.
    fn scene() -> RgbImage {
        RgbImage::from_fn(160, 120, |x, y| {
            let (dx, dy) = (x as f64 - 115.0, y as f64 - 60.0);
            if (20..60).contains(&x) && (30..70).contains(&y) {
                image::Rgb([200, 30, 30])
            } else if dx * dx + dy * dy < 20.0 * 20.0 {
                image::Rgb([30, 40, 210])
            } else {
                image::Rgb([120, 120, 115])
            }
        })
    }

    #[test]
    fn finds_the_two_objects_on_a_plain_table() {
        let img = scene();
        let square = Mask::from_fn(160, 120, |x, y| {
            (20..60).contains(&x) && (30..70).contains(&y)
        });
        let disc = Mask::from_fn(160, 120, |x, y| {
            let (dx, dy) = (x as f64 - 115.0, y as f64 - 60.0);
            dx * dx + dy * dy < 20.0 * 20.0
        });
        let opts = BottomUpOptions {
            superpixels: 120,
            max_area_frac: 0.5,
            ..BottomUpOptions::default()
        };
        let props = propose(&img, &opts).unwrap();
        assert!(!props.is_empty());
        for gt in [&square, &disc] {
            let best = props.iter().map(|p| p.mask.iou(gt)).fold(0.0, f64::max);
            assert!(best > 0.8, "best IoU {best}");
        }
        // Scores are sorted and in (0, 1).
        assert!(props.windows(2).all(|w| w[0].score >= w[1].score));
        assert!(props.iter().all(|p| p.score > 0.0 && p.score < 1.0));
        // The two objects are the two best proposals: they stand out most.
        for p in &props[..2] {
            assert!(p.mask.iou(&square) > 0.8 || p.mask.iou(&disc) > 0.8);
        }
        // Deterministic.
        assert_eq!(props, propose(&img, &opts).unwrap());
    }

    #[test]
    fn limits_are_respected() {
        let img = scene();
        let opts = BottomUpOptions {
            superpixels: 120,
            max: 3,
            min_area: 500,
            max_area_frac: 0.2,
            ..BottomUpOptions::default()
        };
        let props = propose(&img, &opts).unwrap();
        assert!(props.len() <= 3);
        for p in &props {
            assert!(p.mask.area() >= 500 && p.mask.area() as f64 <= 0.2 * 160.0 * 120.0);
        }
        for (i, a) in props.iter().enumerate() {
            for b in &props[i + 1..] {
                assert!(a.mask.iou(&b.mask) <= 0.5);
            }
        }
    }

    #[test]
    fn bad_options_are_errors() {
        let img = RgbImage::new(4, 4);
        assert!(propose(&img, &BottomUpOptions::default()).is_err());
        let img = scene();
        let opts = BottomUpOptions {
            superpixels: 0,
            ..BottomUpOptions::default()
        };
        assert!(propose(&img, &opts).is_err());
    }
}
