//! Labeling by frame difference (the paper's self-supervision; docs/architecture.md, step 2).
//!
//! For one camera and one interaction there are two examples:
//! - **pick**: `before` vs `lifted` in a window around the pick pixel. What disappeared is the
//!   object the gripper took; the mask is on `before`.
//! - **place**: `lifted` vs `after` in a window around the place pixel. What appeared is the
//!   object put down; the mask is on `after`.
//!
//! The paper says only "difference in a 240×240 window, one connected mask, > 1000 px ⇒
//! object" plus unpublished robustness steps. Ours are explicit, in this order, each a field of
//! [`LabelConfig`]:
//! 1. **window** of `window`×`window` pixels centred on the point, clipped to the image;
//! 2. **illumination compensation**: the per-channel median of the signed difference over the
//!    window is subtracted (a global brightness change moves the median, an object that covers a
//!    minority of the window does not);
//! 3. **noise-adaptive threshold**: per channel the noise of the difference is estimated as
//!    1.4826 × MAD (robust σ); a pixel changed when some channel differs by more than
//!    `max(min_threshold, noise_k × σ)` (capped at `max_threshold`);
//! 4. **shadow suppression** (`suppress_shadows`): a changed pixel whose difference is
//!    parallel to its colour in the first frame, `d ≈ t·a` within `shadow_tolerance`, is a
//!    shadow appearing or vanishing (a multiplicative change of the surface under it), not
//!    material: for a pick (shadow vanishes) `t` in `shadow_gain`, for a place (shadow appears)
//!    `t` in the mirrored darkening range. The lifted object's own shadow would otherwise
//!    add a rim of a few pixels to every mask;
//! 5. **morphology**: opening with radius `open_radius` removes sensor specks, closing with
//!    `close_radius` bridges texture that happens to match the background;
//! 6. **component selection**: the connected component containing the point, else the nearest
//!    within `max_point_distance` pixels, else none;
//! 7. **hole filling** of that component (`fill_holes`);
//! 8. **size test**: area > `min_area` ⇒ positive, and a component above `max_area_fraction` of
//!    the window is treated as a scene-wide change (lighting, camera knock) ⇒ negative;
//! 9. **gripper feedback** (`trust_gripper`, off by default): when the robot reported that the gripper held
//!    nothing after the pick (the `gripper_holding` tag is `false`), a positive pick gets
//!    [`Reason::NotHeld`]. Something moved, so an object is there, but jaws that closed
//!    beside it pushed it: the difference shows the object at two nearby poses (slivers of
//!    it), not its mask. Training takes such a positive's window for the score head only.

pub mod morph;
pub mod negatives;

use image::RgbImage;
use serde::{Deserialize, Serialize};

use commonfate_proto::mask::Mask;
pub use commonfate_proto::wire::GRIPPER_HOLDING_TAG;

/// Parameters of every labeling step; defaults follow the paper where it gives numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LabelConfig {
    /// Side of the square difference window centred on the pick/place pixel (paper: 240).
    pub window: u32,
    /// A mask needs strictly more pixels than this to be positive (paper: 1000).
    pub min_area: u64,
    /// Threshold = `noise_k` × robust σ of the per-channel difference.
    pub noise_k: f32,
    /// Lower bound of the colour-difference threshold (0..255 scale), for noise-free images.
    pub min_threshold: f32,
    /// Upper bound of the threshold, so very noisy frames still detect strong changes.
    pub max_threshold: f32,
    /// Subtract the per-channel median difference (global lighting change).
    pub compensate_illumination: bool,
    /// Remove pixels whose change is a shadow appearing or vanishing (see module doc).
    pub suppress_shadows: bool,
    /// Largest per-channel deviation from `d = t·a` of a shadow pixel: `max(min, k × σ)`.
    pub shadow_tolerance_k: f32,
    /// Lower bound of the shadow tolerance (0..255 scale).
    pub shadow_min_tolerance: f32,
    /// Range of the brightening factor `t = 1/f - 1` of a vanishing shadow of darkness
    /// `1 - f` (pick); an appearing shadow (place) darkens by `t' = -t/(1+t)`.
    pub shadow_gain: [f32; 2],
    /// Radius of the square opening (0 = off).
    pub open_radius: u32,
    /// Radius of the square closing (0 = off).
    pub close_radius: u32,
    /// 8-connected components (else 4-connected).
    pub eight_connected: bool,
    /// Farthest a component may be from the point and still be chosen, in pixels.
    pub max_point_distance: f32,
    /// Fill holes of the chosen component.
    pub fill_holes: bool,
    /// A component covering more than this fraction of the window is a scene-wide change.
    pub max_area_fraction: f32,
    /// Scale `min_area` to each camera by the square of its view's scale against the camera
    /// that was segmented ([`negatives::view_scales`]): an oblique camera that sees the
    /// object at half the size needs a quarter of the pixels. `min_area` holds for the
    /// segmented camera.
    pub scale_min_area: bool,
    /// Take the robot's gripper feedback: a positive pick after which the gripper held
    /// nothing (`gripper_holding` = `false`) is a score positive without a mask target
    /// ([`Reason::NotHeld`]). Off by default: on the sim's demo it did not raise test AP
    /// (docs/results.md, "Pushes as score-only positives"). Robots that do not report the
    /// tag are labelled by the difference alone either way.
    pub trust_gripper: bool,
}

impl Default for LabelConfig {
    fn default() -> Self {
        Self {
            window: 240,
            min_area: 1000,
            noise_k: 4.0,
            min_threshold: 12.0,
            max_threshold: 90.0,
            compensate_illumination: true,
            suppress_shadows: true,
            shadow_tolerance_k: 3.0,
            shadow_min_tolerance: 6.0,
            shadow_gain: [0.08, 1.6],
            open_radius: 1,
            close_radius: 2,
            eight_connected: true,
            max_point_distance: 25.0,
            fill_holes: true,
            max_area_fraction: 0.6,
            scale_min_area: true,
            trust_gripper: false,
        }
    }
}

impl LabelConfig {
    /// A stable identifier of the labeler and its parameters, stored with every label so a
    /// dataset can be relabelled (or filtered) when the parameters change.
    pub fn fingerprint(&self) -> String {
        use sha2::Digest;
        let json = serde_json::to_vec(self).expect("LabelConfig serialises; this is a bug");
        let digest = sha2::Sha256::digest(json);
        format!("framediff-v1-{}", hex(&digest[..6]))
    }

    /// The parameters for a camera whose view has `scale` (linear, against the segmented
    /// camera): `min_area` × scale² when `scale_min_area` is set.
    pub fn for_view(&self, scale: f64) -> LabelConfig {
        let mut c = self.clone();
        if self.scale_min_area && scale.is_finite() && scale > 0.0 {
            c.min_area = ((self.min_area as f64) * scale * scale).round().max(1.0) as u64;
        }
        c
    }

    /// Reads a JSON file of parameters (missing fields take their defaults) and validates it.
    pub fn from_file(path: &std::path::Path) -> Result<LabelConfig, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("reading label config {}: {e}", path.display()))?;
        let cfg: LabelConfig = serde_json::from_str(&text)
            .map_err(|e| format!("parsing label config {}: {e}", path.display()))?;
        cfg.validate()
            .map_err(|e| format!("invalid label config {}: {e}", path.display()))?;
        Ok(cfg)
    }

    /// Reject parameters that cannot label anything.
    pub fn validate(&self) -> Result<(), String> {
        if self.window < 16 {
            return Err(format!("window {} < 16", self.window));
        }
        if !(self.noise_k > 0.0
            && self.min_threshold >= 0.0
            && self.max_threshold >= self.min_threshold)
        {
            return Err("thresholds must satisfy noise_k > 0, 0 <= min <= max".into());
        }
        if !(self.max_area_fraction > 0.0 && self.max_area_fraction <= 1.0) {
            return Err("max_area_fraction must be in (0, 1]".into());
        }
        Ok(())
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Which of the two examples of a camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ExampleKind {
    /// `before` vs `lifted` at the pick pixel; mask on `before`.
    Pick,
    /// `lifted` vs `after` at the place pixel; mask on `after`.
    Place,
}

impl ExampleKind {
    /// Lowercase name used in the store and the API.
    pub fn as_str(self) -> &'static str {
        match self {
            ExampleKind::Pick => "pick",
            ExampleKind::Place => "place",
        }
    }

    /// The stage of the image its mask is on: `before` for a pick, `after` for a place.
    pub fn image_stage(self) -> &'static str {
        match self {
            ExampleKind::Pick => "before",
            ExampleKind::Place => "after",
        }
    }
}

/// The label of one example.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    /// Something of more than `min_area` pixels moved: the hypothesis was an object.
    Positive,
    /// Nothing (big enough) moved: the hypothesis was background.
    Negative,
}

impl Outcome {
    /// Lowercase name used in the store and the API.
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Positive => "positive",
            Outcome::Negative => "negative",
        }
    }
}

/// A name that is not one of an enum's lowercase names (`kind`, `label`, `reason`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field} must be {expected}, not {got:?}")]
pub struct UnknownName {
    /// What was being parsed.
    pub field: &'static str,
    /// The accepted names.
    pub expected: &'static str,
    /// What was given.
    pub got: String,
}

impl std::str::FromStr for ExampleKind {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        match s {
            "pick" => Ok(ExampleKind::Pick),
            "place" => Ok(ExampleKind::Place),
            o => Err(UnknownName {
                field: "kind",
                expected: "pick or place",
                got: o.into(),
            }),
        }
    }
}

impl std::str::FromStr for Outcome {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        match s {
            "positive" => Ok(Outcome::Positive),
            "negative" => Ok(Outcome::Negative),
            o => Err(UnknownName {
                field: "label",
                expected: "positive or negative",
                got: o.into(),
            }),
        }
    }
}

impl std::str::FromStr for Reason {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, UnknownName> {
        match s {
            "moved" => Ok(Reason::Moved),
            "no_change" => Ok(Reason::NoChange),
            "too_small" => Ok(Reason::TooSmall),
            "scene_change" => Ok(Reason::SceneChange),
            "not_held" => Ok(Reason::NotHeld),
            o => Err(UnknownName {
                field: "reason",
                expected: "moved, no_change, too_small, scene_change or not_held",
                got: o.into(),
            }),
        }
    }
}

impl Reason {
    /// snake_case name used in the store and the API.
    pub fn as_str(self) -> &'static str {
        match self {
            Reason::Moved => "moved",
            Reason::NoChange => "no_change",
            Reason::TooSmall => "too_small",
            Reason::SceneChange => "scene_change",
            Reason::NotHeld => "not_held",
        }
    }
}

/// Why an example got its outcome (diagnostics, stored with the label).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    /// A component of more than `min_area` pixels at the point.
    Moved,
    /// No changed component at or near the point.
    NoChange,
    /// The component had at most `min_area` pixels.
    TooSmall,
    /// The component covered more than `max_area_fraction` of the window.
    SceneChange,
    /// A positive pick after which the robot reported an empty gripper: the object was
    /// pushed, not lifted, and the mask is slivers of it (see `trust_gripper`). Its window
    /// is a score positive; its mask is no training target.
    NotHeld,
}

/// The result of labeling one example.
#[derive(Debug, Clone)]
pub struct Example {
    /// Pick or place.
    pub kind: ExampleKind,
    /// Positive or negative.
    pub outcome: Outcome,
    /// Why.
    pub reason: Reason,
    /// The chosen component (after hole filling) as a full-image mask; empty when no
    /// component was chosen. Kept for negatives too: a small blob is useful when auditing
    /// the labeler.
    pub mask: Mask,
    /// Foreground pixels of `mask`.
    pub area: u64,
    /// The colour-difference threshold used (0..255 scale).
    pub threshold: f32,
    /// The robust noise σ estimated for the difference (largest channel).
    pub noise_sigma: f32,
    /// The window actually used: [x, y, w, h] in image pixels.
    pub window: [u32; 4],
}

/// Label one example: the difference of `a` and `b` around `point` (image pixels, x right,
/// y down). `a` and `b` must have the same size and `point` must lie inside (the ingest layer
/// validates both before calling).
pub fn label_pair(
    a: &RgbImage,
    b: &RgbImage,
    point: [f64; 2],
    kind: ExampleKind,
    cfg: &LabelConfig,
) -> Example {
    debug_assert_eq!(a.dimensions(), b.dimensions());
    let (iw, ih) = a.dimensions();
    let half = f64::from(cfg.window) / 2.0;
    let x0 = (point[0] - half).round().clamp(0.0, f64::from(iw)) as u32;
    let y0 = (point[1] - half).round().clamp(0.0, f64::from(ih)) as u32;
    let x1 = ((point[0] + half).round() as i64).clamp(i64::from(x0), i64::from(iw)) as u32;
    let y1 = ((point[1] + half).round() as i64).clamp(i64::from(y0), i64::from(ih)) as u32;
    let (ww, wh) = ((x1 - x0) as usize, (y1 - y0) as usize);
    let window = [x0, y0, x1 - x0, y1 - y0];
    let empty = |threshold, noise_sigma, reason| Example {
        kind,
        outcome: Outcome::Negative,
        reason,
        mask: Mask::new(iw, ih),
        area: 0,
        threshold,
        noise_sigma,
        window,
    };
    if ww == 0 || wh == 0 {
        return empty(cfg.min_threshold, 0.0, Reason::NoChange);
    }

    // Signed per-channel differences over the window, and their histograms (values -255..=255
    // shifted to 0..=510) for an exact O(n) median and MAD.
    let (ra, rb) = (a.as_raw(), b.as_raw());
    let n = ww * wh;
    let mut diff = vec![0i16; n * 3];
    let mut hist = [[0u32; 511]; 3];
    for y in 0..wh {
        let row = ((y0 as usize + y) * iw as usize + x0 as usize) * 3;
        for x in 0..ww {
            let i = row + x * 3;
            for c in 0..3 {
                let d = i16::from(rb[i + c]) - i16::from(ra[i + c]);
                diff[(y * ww + x) * 3 + c] = d;
                hist[c][(d + 255) as usize] += 1;
            }
        }
    }
    let mut offset = [0i16; 3];
    let mut sigma = [0f32; 3];
    for c in 0..3 {
        let med = histogram_median(&hist[c], n) as i16 - 255;
        offset[c] = if cfg.compensate_illumination { med } else { 0 };
        // Histogram of |d - med| folded from the histogram of d (no second pass over pixels).
        let m = (med + 255) as usize;
        let mut dev = [0u32; 511];
        for (k, slot) in dev.iter_mut().enumerate() {
            let hi = hist[c].get(m + k).copied().unwrap_or(0);
            let lo = if k > 0 && k <= m { hist[c][m - k] } else { 0 };
            *slot = hi + lo;
        }
        sigma[c] = 1.4826 * histogram_median(&dev, n) as f32;
    }
    let noise_sigma = sigma.iter().copied().fold(0.0, f32::max);
    let threshold = (cfg.noise_k * noise_sigma).clamp(cfg.min_threshold, cfg.max_threshold);

    // A vanishing shadow brightens (pick), an appearing one darkens (place).
    let [g0, g1] = cfg.shadow_gain;
    let t_range = match kind {
        ExampleKind::Pick => (g0, g1),
        ExampleKind::Place => (-g1 / (1.0 + g1), -g0 / (1.0 + g0)),
    };
    let shadow_tol = (cfg.shadow_tolerance_k * noise_sigma).max(cfg.shadow_min_tolerance);
    let mut changed = vec![0u8; ww * wh];
    for y in 0..wh {
        let row = ((y0 as usize + y) * iw as usize + x0 as usize) * 3;
        for x in 0..ww {
            let p = y * ww + x;
            let mut m = 0i16;
            let mut d = [0f32; 3];
            for c in 0..3 {
                let v = diff[p * 3 + c] - offset[c];
                m = m.max(v.abs());
                d[c] = f32::from(v);
            }
            if f32::from(m) <= threshold {
                continue;
            }
            if cfg.suppress_shadows {
                let i = row + x * 3;
                let av = [f32::from(ra[i]), f32::from(ra[i + 1]), f32::from(ra[i + 2])];
                let aa = av[0] * av[0] + av[1] * av[1] + av[2] * av[2];
                if aa > 0.0 {
                    let t = (d[0] * av[0] + d[1] * av[1] + d[2] * av[2]) / aa;
                    let resid = (0..3).map(|c| (d[c] - t * av[c]).abs()).fold(0.0, f32::max);
                    if resid <= shadow_tol && t >= t_range.0 && t <= t_range.1 {
                        continue;
                    }
                }
            }
            changed[p] = 1;
        }
    }
    // Everything after thresholding runs on the bounding box of the changed pixels plus a
    // margin that the morphology cannot cross (opening never grows the set), which gives the
    // same result as on the whole window at a fraction of the cost.
    let Some([cx0, cy0, cx1, cy1]) = bounds(&changed, ww) else {
        return empty(threshold, noise_sigma, Reason::NoChange);
    };
    let margin = (cfg.open_radius + cfg.close_radius + 2) as usize;
    let (bx0, by0) = (cx0.saturating_sub(margin), cy0.saturating_sub(margin));
    let (bx1, by1) = ((cx1 + margin + 1).min(ww), (cy1 + margin + 1).min(wh));
    let (bw, bh) = (bx1 - bx0, by1 - by0);
    let mut crop = Vec::with_capacity(bw * bh);
    for y in 0..bh {
        let src = (by0 + y) * ww + bx0;
        crop.extend_from_slice(&changed[src..src + bw]);
    }
    let crop = Mask::from_vec(bw as u32, bh as u32, crop)
        .expect("0/1 bytes of the crop's size: this is a bug");
    let cleaned = morph::close(
        &morph::open(&crop, cfg.open_radius as usize),
        cfg.close_radius as usize,
    );

    let local = [
        point[0] - f64::from(x0) - bx0 as f64,
        point[1] - f64::from(y0) - by0 as f64,
    ];
    let comps = morph::components(&cleaned, cfg.eight_connected, local);
    let max_d2 = f64::from(cfg.max_point_distance).powi(2);
    let chosen = comps.iter().find(|c| c.contains_point).or_else(|| {
        comps
            .iter()
            .filter(|c| c.dist2_to_point <= max_d2)
            .min_by(|a, b| a.dist2_to_point.total_cmp(&b.dist2_to_point))
    });
    let Some(chosen) = chosen else {
        return empty(threshold, noise_sigma, Reason::NoChange);
    };
    let mut comp = Mask::new(bw as u32, bh as u32);
    for &i in &chosen.pixels {
        comp.set(i % bw as u32, i / bw as u32, true);
    }
    if cfg.fill_holes {
        comp = comp.fill_holes();
    }
    let area = comp.area();
    let (outcome, reason) = if area as f64 > f64::from(cfg.max_area_fraction) * n as f64 {
        (Outcome::Negative, Reason::SceneChange)
    } else if area > cfg.min_area {
        (Outcome::Positive, Reason::Moved)
    } else {
        (Outcome::Negative, Reason::TooSmall)
    };
    let mut mask = Mask::new(iw, ih);
    mask.paste(
        &comp,
        i64::from(x0) + bx0 as i64,
        i64::from(y0) + by0 as i64,
    );
    Example {
        kind,
        outcome,
        reason,
        mask,
        area,
        threshold,
        noise_sigma,
        window,
    }
}

/// Inclusive bounds [x0, y0, x1, y1] of the set pixels of the row-major 0/1 bytes `b`
/// (`width` per row), `None` if none is set.
fn bounds(b: &[u8], width: usize) -> Option<[usize; 4]> {
    let mut out: Option<[usize; 4]> = None;
    for (y, row) in b.chunks_exact(width).enumerate() {
        let Some(first) = row.iter().position(|&v| v != 0) else {
            continue;
        };
        let last = row
            .iter()
            .rposition(|&v| v != 0)
            .expect("row has a foreground pixel");
        out = Some(match out {
            None => [first, y, last, y],
            Some([x0, y0, x1, _]) => [x0.min(first), y0, x1.max(last), y],
        });
    }
    out
}

/// Index of the median of a histogram holding `n` samples (the lower median).
fn histogram_median(hist: &[u32], n: usize) -> usize {
    let target = n.div_ceil(2);
    let mut acc = 0usize;
    for (i, &h) in hist.iter().enumerate() {
        acc += h as usize;
        if acc >= target {
            return i;
        }
    }
    hist.len() - 1
}

/// The gripper feedback of an interaction's tags: `Some(true)` / `Some(false)` for the tag's
/// `true` / `false`, `None` when it is absent or anything else (a robot without the sensor).
pub fn gripper_holding(tags: &std::collections::BTreeMap<String, String>) -> Option<bool> {
    match tags.get(GRIPPER_HOLDING_TAG).map(String::as_str) {
        Some("true") => Some(true),
        Some("false") => Some(false),
        _ => None,
    }
}

/// Both examples of one camera: pick (`before` vs `lifted` at `pick`) and place (`lifted` vs
/// `after` at `place`). `holding` is the gripper feedback ([`gripper_holding`]); with
/// `trust_gripper`, a positive pick after which the gripper held nothing becomes
/// [`Reason::NotHeld`].
pub fn label_camera(
    before: &RgbImage,
    lifted: &RgbImage,
    after: &RgbImage,
    pick: [f64; 2],
    place: [f64; 2],
    holding: Option<bool>,
    cfg: &LabelConfig,
) -> [Example; 2] {
    let mut pick = label_pair(before, lifted, pick, ExampleKind::Pick, cfg);
    if cfg.trust_gripper && holding == Some(false) && pick.outcome == Outcome::Positive {
        pick.reason = Reason::NotHeld;
    }
    [
        pick,
        label_pair(lifted, after, place, ExampleKind::Place, cfg),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::BTreeMap;

    fn noisy_scene(w: u32, h: u32, sigma: f64, rng: &mut ChaCha8Rng) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let base = [90.0 + (x % 17) as f64, 110.0 + (y % 13) as f64, 100.0];
            let mut px = [0u8; 3];
            for c in 0..3 {
                let n: f64 = rng.random_range(-1.0..1.0) * sigma * 1.732;
                px[c] = (base[c] + n).clamp(0.0, 255.0) as u8;
            }
            Rgb(px)
        })
    }

    fn renoise(img: &RgbImage, sigma: f64, rng: &mut ChaCha8Rng) -> RgbImage {
        let mut out = img.clone();
        for p in out.pixels_mut() {
            for c in 0..3 {
                let n: f64 = rng.random_range(-1.0..1.0) * sigma * 1.732;
                p.0[c] = (f64::from(p.0[c]) + n).clamp(0.0, 255.0) as u8;
            }
        }
        out
    }

    fn draw_disc(img: &mut RgbImage, cx: f64, cy: f64, r: f64, colour: [u8; 3]) -> u64 {
        let mut n = 0;
        for y in 0..img.height() {
            for x in 0..img.width() {
                let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
                if dx * dx + dy * dy <= r * r {
                    img.put_pixel(x, y, Rgb(colour));
                    n += 1;
                }
            }
        }
        n
    }

    #[test]
    fn lifted_object_is_positive_with_its_footprint() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let bg = noisy_scene(320, 240, 2.0, &mut rng);
        let mut before = bg.clone();
        let area = draw_disc(&mut before, 160.0, 120.0, 25.0, [200, 40, 40]);
        let before = renoise(&before, 2.0, &mut rng);
        let lifted = renoise(&bg, 2.0, &mut rng);
        let ex = label_pair(
            &before,
            &lifted,
            [160.0, 120.0],
            ExampleKind::Pick,
            &LabelConfig::default(),
        );
        assert_eq!(ex.outcome, Outcome::Positive);
        assert_eq!(ex.reason, Reason::Moved);
        let rel = (ex.area as f64 - area as f64).abs() / area as f64;
        assert!(rel < 0.05, "area {} vs {}", ex.area, area);
    }

    #[test]
    fn nothing_moved_is_negative_even_with_lighting_change() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let before = noisy_scene(320, 240, 3.0, &mut rng);
        let mut lifted = renoise(&before, 3.0, &mut rng);
        for p in lifted.pixels_mut() {
            for c in 0..3 {
                p.0[c] = p.0[c].saturating_add(25);
            }
        }
        let ex = label_pair(
            &before,
            &lifted,
            [100.0, 100.0],
            ExampleKind::Pick,
            &LabelConfig::default(),
        );
        assert_eq!(ex.outcome, Outcome::Negative);
        assert_eq!(
            ex.area, 0,
            "threshold {} sigma {}",
            ex.threshold, ex.noise_sigma
        );
        // without compensation (and without the shadow test, which also explains a uniform
        // brightening) the change is scene-wide: still negative
        let cfg = LabelConfig {
            compensate_illumination: false,
            suppress_shadows: false,
            ..LabelConfig::default()
        };
        let ex = label_pair(&before, &lifted, [100.0, 100.0], ExampleKind::Pick, &cfg);
        assert_eq!(
            (ex.outcome, ex.reason),
            (Outcome::Negative, Reason::SceneChange)
        );
    }

    #[test]
    fn small_change_is_negative_and_far_change_is_ignored() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let bg = noisy_scene(320, 240, 1.0, &mut rng);
        let mut before = bg.clone();
        draw_disc(&mut before, 100.0, 100.0, 10.0, [250, 250, 0]); // ~314 px
        draw_disc(&mut before, 200.0, 100.0, 30.0, [0, 0, 250]); // far from the point
        let ex = label_pair(
            &before,
            &bg,
            [100.0, 100.0],
            ExampleKind::Pick,
            &LabelConfig::default(),
        );
        assert_eq!(
            (ex.outcome, ex.reason),
            (Outcome::Negative, Reason::TooSmall)
        );
        let ex = label_pair(
            &before,
            &bg,
            [100.0, 40.0],
            ExampleKind::Pick,
            &LabelConfig::default(),
        );
        assert_eq!(
            (ex.outcome, ex.reason),
            (Outcome::Negative, Reason::NoChange)
        );
    }

    #[test]
    fn nearest_component_within_reach_and_holes_filled() {
        let bg = RgbImage::from_pixel(300, 300, Rgb([100, 100, 100]));
        let mut before = bg.clone();
        draw_disc(&mut before, 150.0, 150.0, 30.0, [10, 200, 10]);
        // a hole of background colour inside the object
        let hole = draw_disc(&mut before, 150.0, 150.0, 8.0, [100, 100, 100]);
        assert!(hole > 150);
        let cfg = LabelConfig::default();
        // point inside the hole: the nearest component is at distance ~8 < 25
        let ex = label_pair(&before, &bg, [150.0, 150.0], ExampleKind::Pick, &cfg);
        assert_eq!(ex.outcome, Outcome::Positive);
        assert!(ex.mask.get(150, 150), "hole filled");
        let no_fill = LabelConfig {
            fill_holes: false,
            ..cfg.clone()
        };
        let ex2 = label_pair(&before, &bg, [150.0, 150.0], ExampleKind::Pick, &no_fill);
        assert!(!ex2.mask.get(150, 150));
        assert!(ex.area > ex2.area + 150);
    }

    #[test]
    fn window_clips_at_the_border_and_limits_the_mask() {
        let bg = RgbImage::from_pixel(400, 300, Rgb([50, 60, 70]));
        let mut before = bg.clone();
        // a long bar crossing the whole image
        for y in 0..300 {
            for x in 0..40 {
                before.put_pixel(x, y, Rgb([200, 200, 200]));
            }
        }
        let ex = label_pair(
            &before,
            &bg,
            [10.0, 10.0],
            ExampleKind::Pick,
            &LabelConfig::default(),
        );
        assert_eq!(ex.window, [0, 0, 130, 130]);
        assert_eq!(ex.area, 40 * 130);
        assert!(!ex.mask.get(10, 200));
    }

    #[test]
    fn place_example_finds_the_appearing_object() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let bg = noisy_scene(430, 350, 2.0, &mut rng);
        let mut before = bg.clone();
        draw_disc(&mut before, 100.0, 100.0, 22.0, [30, 30, 220]);
        let lifted = renoise(&bg, 2.0, &mut rng);
        let mut after = renoise(&bg, 2.0, &mut rng);
        let placed = draw_disc(&mut after, 300.0, 250.0, 22.0, [30, 30, 220]);
        let [pick, place] = label_camera(
            &before,
            &lifted,
            &after,
            [100.0, 100.0],
            [300.0, 250.0],
            Some(true),
            &LabelConfig::default(),
        );
        assert_eq!(pick.outcome, Outcome::Positive);
        assert_eq!(place.outcome, Outcome::Positive);
        assert_eq!(place.kind, ExampleKind::Place);
        assert!((place.area as f64 - placed as f64).abs() / (placed as f64) < 0.05);
        assert!(place.mask.get(300, 250) && !place.mask.get(100, 100));
    }

    #[test]
    fn a_push_reported_by_an_empty_gripper_is_a_positive_without_a_mask() {
        // The jaws closed beside the disc and pushed it 12 px: the difference is two slivers
        // of the disc, big enough to pass the area rule.
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let bg = noisy_scene(430, 350, 2.0, &mut rng);
        let mut before = bg.clone();
        draw_disc(&mut before, 100.0, 100.0, 30.0, [30, 30, 220]);
        let mut lifted = renoise(&bg, 2.0, &mut rng);
        draw_disc(&mut lifted, 112.0, 100.0, 30.0, [30, 30, 220]);
        let after = renoise(&lifted, 2.0, &mut rng);
        let label = |holding, trust_gripper| {
            let cfg = LabelConfig {
                min_area: 300,
                trust_gripper,
                ..LabelConfig::default()
            };
            label_camera(
                &before,
                &lifted,
                &after,
                [100.0, 100.0],
                [300.0, 250.0],
                holding,
                &cfg,
            )
        };
        let [by_difference, place] = label(None, true);
        assert_eq!(
            (by_difference.outcome, by_difference.reason),
            (Outcome::Positive, Reason::Moved),
            "without feedback the push passes as an object"
        );
        assert_eq!(place.outcome, Outcome::Negative);
        let [pushed, place] = label(Some(false), true);
        assert_eq!(
            (pushed.outcome, pushed.reason),
            (Outcome::Positive, Reason::NotHeld)
        );
        assert_eq!(
            pushed.area, by_difference.area,
            "the window keeps the difference's box"
        );
        assert_eq!(place.reason, Reason::NoChange);
        // A held object, or a labeler told not to trust the gripper, keeps the mask.
        assert_eq!(label(Some(true), true)[0].reason, Reason::Moved);
        assert_eq!(label(Some(false), false)[0].reason, Reason::Moved);
    }

    #[test]
    fn the_gripper_tag_is_read_strictly() {
        let tags = |v: &str| BTreeMap::from([(GRIPPER_HOLDING_TAG.to_string(), v.to_string())]);
        assert_eq!(gripper_holding(&tags("true")), Some(true));
        assert_eq!(gripper_holding(&tags("false")), Some(false));
        assert_eq!(gripper_holding(&tags("maybe")), None);
        assert_eq!(gripper_holding(&BTreeMap::new()), None);
        for r in [
            Reason::Moved,
            Reason::NoChange,
            Reason::TooSmall,
            Reason::SceneChange,
            Reason::NotHeld,
        ] {
            assert_eq!(serde_json::to_value(r).unwrap(), r.as_str());
            assert_eq!(r.as_str().parse::<Reason>(), Ok(r));
        }
    }

    #[test]
    fn vanishing_shadow_is_not_part_of_the_mask() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let bg = noisy_scene(320, 240, 2.0, &mut rng);
        let mut before = bg.clone();
        // shadow: the surface darkened to 55 %, offset from the object
        for y in 0..240u32 {
            for x in 0..320u32 {
                let (dx, dy) = (x as f64 + 0.5 - 168.0, y as f64 + 0.5 - 128.0);
                if dx * dx + dy * dy <= 25.0 * 25.0 {
                    let p = before.get_pixel_mut(x, y);
                    for c in 0..3 {
                        p.0[c] = (f64::from(p.0[c]) * 0.55) as u8;
                    }
                }
            }
        }
        let area = draw_disc(&mut before, 160.0, 120.0, 25.0, [200, 40, 40]);
        let before = renoise(&before, 2.0, &mut rng);
        let lifted = renoise(&bg, 2.0, &mut rng);
        let ex = label_pair(
            &before,
            &lifted,
            [160.0, 120.0],
            ExampleKind::Pick,
            &LabelConfig::default(),
        );
        assert_eq!(ex.outcome, Outcome::Positive);
        let rel = (ex.area as f64 - area as f64).abs() / area as f64;
        assert!(rel < 0.05, "area {} vs object {}", ex.area, area);
        let off = LabelConfig {
            suppress_shadows: false,
            ..LabelConfig::default()
        };
        let ex = label_pair(&before, &lifted, [160.0, 120.0], ExampleKind::Pick, &off);
        assert!(
            ex.area as f64 > area as f64 * 1.1,
            "the shadow rim is included without the test"
        );
    }

    #[test]
    fn fingerprint_changes_with_parameters() {
        let a = LabelConfig::default();
        let b = LabelConfig {
            min_area: 500,
            ..a.clone()
        };
        assert_ne!(a.fingerprint(), b.fingerprint());
        assert_eq!(a.fingerprint(), LabelConfig::default().fingerprint());
        assert!(a.validate().is_ok());
        assert!(LabelConfig { window: 4, ..a }.validate().is_err());
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        /// Fuzz: any pair of small images (random pixels, sparse edits or none) and any
        /// point inside gives a labelled example, never a panic, with a full-image mask whose
        /// area is counted right and a window inside the image.
        #[test]
        fn any_images_and_point_label_without_panicking(
            w in 1u32..72, h in 1u32..72, seed in proptest::num::u64::ANY,
            edits in 0usize..400, fx in 0.0f64..1.0, fy in 0.0f64..1.0,
            window in 16u32..128,
        ) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let a = RgbImage::from_fn(w, h, |_, _| Rgb([rng.random(), rng.random(), rng.random()]));
            let mut b = a.clone();
            for _ in 0..edits {
                let (x, y) = (rng.random_range(0..w), rng.random_range(0..h));
                b.put_pixel(x, y, Rgb([rng.random(), rng.random(), rng.random()]));
            }
            let cfg = LabelConfig { window, ..LabelConfig::default() };
            let point = [fx * f64::from(w), fy * f64::from(h)];
            let e = label_pair(&a, &b, point, ExampleKind::Pick, &cfg);
            proptest::prop_assert_eq!((e.mask.width(), e.mask.height()), (w, h));
            proptest::prop_assert_eq!(e.area, e.mask.area());
            let [x, y, ww, wh] = e.window;
            proptest::prop_assert!(x + ww <= w && y + wh <= h, "{:?}", e.window);
            if e.outcome == Outcome::Positive {
                proptest::prop_assert!(e.area > 0);
            }
        }
    }
}
