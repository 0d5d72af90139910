//! The fixed catalogue of procedural object identities: 36 train / 8 validation / 15
//! test (paper). Each identity has a shape (round, elongated, convex polygon, concave
//! blob, L/T/cross, crescent, star, peanut, stick…), a size (largest dimension 30–110
//! arena px, which is camera-0 px), a height (for its shadow) and a surface pattern
//! (many are multi-coloured: stripes, dots, checks, two-tone halves, rings, patches,
//! labels) so that grouping pixels by colour alone splits them.
//!
//! Identities are rasterised once per process into an anti-aliased sprite in the
//! object's own frame (origin at the centroid), with a blurred copy of the
//! silhouette for the soft shadow and a grid of material points for physics.

use std::f64::consts::{PI, TAU};
use std::sync::OnceLock;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::Split;
use super::rng::{ValueNoise, derive, hsv, lerp3, scale3, smoothstep, to_u8};

/// Seed of the fixed object catalogue (the "physical" objects of the lab).
const CATALOGUE_SEED: u64 = 0x0b1e_c75e_2018;

/// Total number of object identities.
pub const NUM_OBJECTS: u32 = 59;

/// Padding around the silhouette in the sprite, room for the shadow blur.
const PAD: usize = 7;

/// Ids of the object identities of a split.
pub fn object_ids(split: Split) -> std::ops::Range<u32> {
    match split {
        Split::Train => 0..36,
        Split::Val => 36..44,
        Split::Test => 44..59,
    }
}

/// The split an object id belongs to, or `None` if there is no such object.
pub fn object_split(id: u32) -> Option<Split> {
    [Split::Train, Split::Val, Split::Test]
        .into_iter()
        .find(|&s| object_ids(s).contains(&id))
}

/// Shape families.
const KINDS: [&str; 12] = [
    "disc", "ellipse", "box", "polygon", "blob", "l-shape", "t-shape", "cross", "crescent", "star",
    "stick", "peanut",
];

/// Surface patterns.
const PATTERNS: [&str; 10] = [
    "solid", "two-tone", "stripes", "dots", "checks", "rings", "patches", "label", "gradient",
    "stripes",
];

/// One object identity, rasterised.
#[derive(Debug)]
pub struct ObjectModel {
    /// Global id.
    pub id: u32,
    /// Split it belongs to.
    pub split: Split,
    /// Shape family, e.g. "l-shape".
    pub kind: &'static str,
    /// Surface pattern, e.g. "stripes".
    pub pattern: &'static str,
    /// Height above the table in px (scales its shadow).
    pub height: f64,
    /// Largest dimension in arena px.
    pub size: f64,
    /// Distance of the farthest material pixel from the centroid.
    pub radius: f64,
    /// Area in arena px.
    pub area: f64,
    pub(crate) w: usize,
    pub(crate) h: usize,
    /// Centroid in sprite coordinates (pixel centres at i + 0.5).
    pub(crate) cx: f64,
    pub(crate) cy: f64,
    /// Colour and coverage per sprite pixel.
    pub(crate) rgba: Vec<[u8; 4]>,
    /// Blurred coverage, the shadow's shape.
    pub(crate) shadow: Vec<u8>,
    /// Material sample points (object frame, centroid origin) on a 2 px grid.
    pub(crate) points: Vec<[f32; 2]>,
}

impl ObjectModel {
    /// Whether the object-frame point `q` is material (nearest sprite pixel).
    #[inline]
    pub(crate) fn inside(&self, q: [f64; 2]) -> bool {
        let sx = q[0] + self.cx;
        let sy = q[1] + self.cy;
        if sx < 0.0 || sy < 0.0 {
            return false;
        }
        let (ix, iy) = (sx as usize, sy as usize);
        ix < self.w && iy < self.h && self.rgba[iy * self.w + ix][3] >= 128
    }

    /// Bilinear colour (0..255) and coverage (0..1) at object-frame point `q`.
    #[inline]
    pub(crate) fn sample(&self, qx: f32, qy: f32) -> ([f32; 3], f32) {
        let fx = qx + self.cx as f32 - 0.5;
        let fy = qy + self.cy as f32 - 0.5;
        if fx < 0.0 || fy < 0.0 {
            return ([0.0; 3], 0.0);
        }
        let (x0, y0) = (fx as usize, fy as usize);
        if x0 + 1 >= self.w || y0 + 1 >= self.h {
            return ([0.0; 3], 0.0);
        }
        let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
        let i = y0 * self.w + x0;
        let p = [
            self.rgba[i],
            self.rgba[i + 1],
            self.rgba[i + self.w],
            self.rgba[i + self.w + 1],
        ];
        let wts = [
            (1.0 - tx) * (1.0 - ty),
            tx * (1.0 - ty),
            (1.0 - tx) * ty,
            tx * ty,
        ];
        let mut c = [0f32; 3];
        let mut a = 0f32;
        let mut wa = 0f32;
        for k in 0..4 {
            let al = f32::from(p[k][3]) / 255.0;
            a += wts[k] * al;
            // Weight colours by coverage so the silhouette edge does not bleed dark.
            let w = wts[k] * al;
            wa += w;
            for ch in 0..3 {
                c[ch] += w * f32::from(p[k][ch]);
            }
        }
        if wa > 0.0 {
            for v in &mut c {
                *v /= wa;
            }
        }
        (c, a)
    }

    /// Bilinear shadow density (0..1) at object-frame point `q`.
    #[inline]
    pub(crate) fn shadow_at(&self, qx: f32, qy: f32) -> f32 {
        let fx = qx + self.cx as f32 - 0.5;
        let fy = qy + self.cy as f32 - 0.5;
        if fx < 0.0 || fy < 0.0 {
            return 0.0;
        }
        let (x0, y0) = (fx as usize, fy as usize);
        if x0 + 1 >= self.w || y0 + 1 >= self.h {
            return 0.0;
        }
        let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
        let i = y0 * self.w + x0;
        let s = &self.shadow;
        let top = f32::from(s[i]) + (f32::from(s[i + 1]) - f32::from(s[i])) * tx;
        let bot = f32::from(s[i + self.w])
            + (f32::from(s[i + self.w + 1]) - f32::from(s[i + self.w])) * tx;
        (top + (bot - top) * ty) / 255.0
    }
}

/// The model of object `id` (rasterised on first use).
///
/// # Panics
/// Panics if `id >= NUM_OBJECTS` (callers validate ids first).
pub fn object(id: u32) -> &'static ObjectModel {
    static CACHE: OnceLock<Vec<OnceLock<ObjectModel>>> = OnceLock::new();
    let cache = CACHE.get_or_init(|| (0..NUM_OBJECTS).map(|_| OnceLock::new()).collect());
    cache[id as usize].get_or_init(|| build(id))
}

/// Shape kind of each identity: every split gets a spread of kinds.
fn kind_of(id: u32) -> &'static str {
    static ASSIGN: OnceLock<Vec<&'static str>> = OnceLock::new();
    let a = ASSIGN.get_or_init(|| {
        let mut rng = ChaCha8Rng::seed_from_u64(derive(CATALOGUE_SEED, "kinds", 0));
        let mut out = Vec::new();
        for split in [Split::Train, Split::Val, Split::Test] {
            let n = object_ids(split).len();
            let mut ks: Vec<&str> = (0..n).map(|i| KINDS[i % KINDS.len()]).collect();
            ks.shuffle(&mut rng);
            out.extend(ks);
        }
        out
    });
    a[id as usize]
}

/// A shape in its canonical frame: inside test and a bounding radius.
struct Shape {
    inside: Box<dyn Fn(f64, f64) -> bool>,
    bound: f64,
}

fn rect(x: f64, y: f64, x0: f64, y0: f64, x1: f64, y1: f64) -> bool {
    x >= x0 && x <= x1 && y >= y0 && y <= y1
}

fn rounded_rect(x: f64, y: f64, hw: f64, hh: f64, r: f64) -> bool {
    let qx = (x.abs() - (hw - r)).max(0.0);
    let qy = (y.abs() - (hh - r)).max(0.0);
    x.abs() <= hw && y.abs() <= hh && qx * qx + qy * qy <= r * r
}

fn convex_hull(mut pts: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut lower: Vec<[f64; 2]> = Vec::new();
    for &p in &pts {
        while lower.len() >= 2 && cross(lower[lower.len() - 2], lower[lower.len() - 1], p) <= 0.0 {
            lower.pop();
        }
        lower.push(p);
    }
    let mut upper: Vec<[f64; 2]> = Vec::new();
    for &p in pts.iter().rev() {
        while upper.len() >= 2 && cross(upper[upper.len() - 2], upper[upper.len() - 1], p) <= 0.0 {
            upper.pop();
        }
        upper.push(p);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

fn make_shape(kind: &str, size: f64, rng: &mut ChaCha8Rng) -> Shape {
    // Keep the narrow side within the gripper opening so a PCA-aligned grasp can work.
    let max_minor = 62.0f64;
    match kind {
        "disc" => {
            let r = (size / 2.0).min(max_minor / 2.0 + 3.0);
            Shape {
                inside: Box::new(move |x, y| x * x + y * y <= r * r),
                bound: r,
            }
        }
        "ellipse" => {
            let a = size / 2.0;
            let b = (a * rng.random_range(0.4..0.8)).min(max_minor / 2.0);
            Shape {
                inside: Box::new(move |x, y| (x / a).powi(2) + (y / b).powi(2) <= 1.0),
                bound: a,
            }
        }
        "box" => {
            let hw = size / 2.0;
            let hh = (hw * rng.random_range(0.3..0.85)).min(max_minor / 2.0);
            let r = rng.random_range(1.5..(hh * 0.6).max(2.0));
            Shape {
                inside: Box::new(move |x, y| rounded_rect(x, y, hw, hh, r)),
                bound: (hw * hw + hh * hh).sqrt(),
            }
        }
        "polygon" => {
            let n = rng.random_range(3..=7);
            let rad = size / 2.0;
            let squash = rng.random_range(0.55..1.0);
            let mut pts = Vec::new();
            let a0 = rng.random::<f64>() * TAU;
            for i in 0..n {
                let a = a0 + TAU * (i as f64 + rng.random_range(-0.25..0.25)) / n as f64;
                let r = rad * rng.random_range(0.8..1.0);
                pts.push([r * a.cos(), r * a.sin() * squash]);
            }
            let hull = convex_hull(pts);
            Shape {
                inside: Box::new(move |x, y| {
                    let m = hull.len();
                    (0..m).all(|i| {
                        let (a, b) = (hull[i], hull[(i + 1) % m]);
                        (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= 0.0
                    })
                }),
                bound: rad,
            }
        }
        "blob" => {
            let rad = size / 2.0 / 1.35;
            let terms: Vec<(f64, f64, f64)> = (2..=5)
                .map(|k| {
                    (
                        f64::from(k),
                        rng.random_range(0.05..0.5) / f64::from(k - 1).sqrt(),
                        rng.random::<f64>() * TAU,
                    )
                })
                .collect();
            let squash = rng.random_range(0.65..1.0);
            let r_of = move |a: f64| {
                let mut r = 1.0;
                for &(k, amp, ph) in &terms {
                    r += amp * 0.5 * (k * a + ph).cos();
                }
                rad * r.max(0.35)
            };
            Shape {
                inside: Box::new(move |x, y| {
                    let (x, y) = (x, y / squash);
                    let d = (x * x + y * y).sqrt();
                    d <= r_of(y.atan2(x))
                }),
                bound: rad * 1.9,
            }
        }
        "l-shape" | "t-shape" | "cross" => {
            let a = size;
            let t = rng.random_range(14.0..28.0f64).min(a * 0.4);
            let b = (a * rng.random_range(0.45..0.9)).min(max_minor + 4.0);
            let kind = kind.to_string();
            let bound = (a * a + b * b).sqrt();
            Shape {
                inside: Box::new(move |x, y| match kind.as_str() {
                    // Arms meet at a corner; coordinates centred on the bounding box.
                    "l-shape" => {
                        let (x, y) = (x + a / 2.0, y + b / 2.0);
                        rect(x, y, 0.0, 0.0, a, t) || rect(x, y, 0.0, 0.0, t, b)
                    }
                    "t-shape" => {
                        let y = y + b / 2.0;
                        rect(x, y, -a / 2.0, 0.0, a / 2.0, t)
                            || rect(x, y, -t / 2.0, 0.0, t / 2.0, b)
                    }
                    _ => {
                        rect(x, y, -a / 2.0, -t / 2.0, a / 2.0, t / 2.0)
                            || rect(x, y, -t / 2.0, -b / 2.0, t / 2.0, b / 2.0)
                    }
                }),
                bound,
            }
        }
        "crescent" => {
            let r = size / 2.0;
            let off = r * rng.random_range(0.45..0.7);
            let r2 = r * rng.random_range(0.75..0.9);
            Shape {
                inside: Box::new(move |x, y| {
                    x * x + y * y <= r * r && (x - off).powi(2) + y * y > r2 * r2
                }),
                bound: r,
            }
        }
        "star" => {
            let r = (size / 2.0).min(max_minor / 2.0 + 12.0);
            let n = rng.random_range(4..=6) as f64;
            let inner = rng.random_range(0.45..0.65);
            Shape {
                inside: Box::new(move |x, y| {
                    let a = y.atan2(x).rem_euclid(TAU / n) / (TAU / n);
                    let t = (a - 0.5).abs() * 2.0; // 1 at the tips, 0 between
                    let rr = r * (inner + (1.0 - inner) * t);
                    x * x + y * y <= rr * rr
                }),
                bound: r,
            }
        }
        "stick" => {
            let hl = size / 2.0;
            let hr = rng.random_range(5.0..10.0);
            Shape {
                inside: Box::new(move |x, y| {
                    let cx = x.clamp(-hl + hr, hl - hr);
                    (x - cx).powi(2) + y * y <= hr * hr
                }),
                bound: hl,
            }
        }
        _ => {
            // Peanut: two overlapping discs of different size.
            let r1 = (size * rng.random_range(0.22..0.3)).min(max_minor / 2.0);
            let r2 = r1 * rng.random_range(0.6..0.95);
            // Lobes always overlap so the object is one piece.
            let d = (size - r1 - r2).min((r1 + r2) * 0.8);
            let c1 = -size / 2.0 + r1;
            let c2 = c1 + d;
            Shape {
                inside: Box::new(move |x, y| {
                    (x - c1).powi(2) + y * y <= r1 * r1 || (x - c2).powi(2) + y * y <= r2 * r2
                }),
                bound: size / 2.0 + 2.0,
            }
        }
    }
}

/// A surface pattern in the object's frame: colour (0..1) at a point.
fn make_pattern(
    pattern: &str,
    rng: &mut ChaCha8Rng,
    seed: u64,
) -> Box<dyn Fn(f64, f64) -> [f64; 3]> {
    let h0 = rng.random::<f64>();
    let mut colours: Vec<[f64; 3]> = (0..3)
        .map(|i| {
            let h = h0 + f64::from(i) * rng.random_range(0.15..0.5);
            hsv(h, rng.random_range(0.3..0.95), rng.random_range(0.3..0.97))
        })
        .collect();
    // Sometimes one of the colours is near white or black, like printed toys.
    if rng.random_bool(0.3) {
        colours[1] = if rng.random_bool(0.5) {
            [0.93, 0.92, 0.9]
        } else {
            [0.1, 0.1, 0.12]
        };
    }
    let angle = rng.random::<f64>() * PI;
    let (s, c) = angle.sin_cos();
    let period = rng.random_range(5.0..16.0);
    let three = rng.random_bool(0.35);
    let noise = ValueNoise::new(seed);
    let [c0, c1, c2] = [colours[0], colours[1], colours[2]];
    match pattern {
        "solid" => Box::new(move |_, _| c0),
        "two-tone" => Box::new(move |x, y| if x * c + y * s >= 0.0 { c0 } else { c1 }),
        "stripes" => Box::new(move |x, y| {
            let u = x * c + y * s;
            let k = (u / period).floor() as i64;
            match k.rem_euclid(if three { 3 } else { 2 }) {
                0 => c0,
                1 => c1,
                _ => c2,
            }
        }),
        "dots" => {
            let sp = period.max(7.0);
            let r = sp * rng.random_range(0.18..0.32);
            Box::new(move |x, y| {
                let u = x * c + y * s;
                let v = -x * s + y * c;
                let du = u - ((u / sp).round()) * sp;
                let dv = v - ((v / sp).round()) * sp;
                if du * du + dv * dv <= r * r { c1 } else { c0 }
            })
        }
        "checks" => Box::new(move |x, y| {
            let u = x * c + y * s;
            let v = -x * s + y * c;
            if ((u / period).floor() as i64 + (v / period).floor() as i64).rem_euclid(2) == 0 {
                c0
            } else {
                c1
            }
        }),
        "rings" => Box::new(move |x, y| {
            let d = (x * x + y * y).sqrt();
            match ((d / period).floor() as i64).rem_euclid(if three { 3 } else { 2 }) {
                0 => c0,
                1 => c1,
                _ => c2,
            }
        }),
        "patches" => {
            let sc = rng.random_range(8.0..18.0);
            Box::new(move |x, y| {
                let v = noise.fbm(x + 100.0, y + 100.0, sc, 3);
                if v < 0.42 {
                    c0
                } else if v < 0.58 || !three {
                    c1
                } else {
                    c2
                }
            })
        }
        "label" => {
            let lw = rng.random_range(6.0..14.0);
            Box::new(move |x, y| {
                let u = x * c + y * s;
                let v = -x * s + y * c;
                if u.abs() < lw && v.abs() < lw * 1.8 {
                    if (v / 3.0).floor() as i64 % 2 == 0 {
                        c1
                    } else {
                        c2
                    }
                } else {
                    c0
                }
            })
        }
        _ => Box::new(move |x, y| {
            let u = (x * c + y * s) / 40.0;
            lerp3(c0, c1, smoothstep(-1.0, 1.0, u))
        }),
    }
}

fn build(id: u32) -> ObjectModel {
    let split = object_split(id).expect("object id validated by caller; this is a bug");
    let seed = derive(CATALOGUE_SEED, "object", u64::from(id));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let kind = kind_of(id);
    let size = match kind {
        "stick" => rng.random_range(60.0..110.0),
        "disc" | "star" => rng.random_range(30.0..72.0),
        _ => rng.random_range(34.0..108.0),
    };
    let pattern = if rng.random_bool(0.22) {
        "solid"
    } else {
        PATTERNS[1 + rng.random_range(0..PATTERNS.len() - 1)]
    };
    let height = rng.random_range(8.0..32.0);
    let raw = make_shape(kind, size, &mut rng);
    // Rescale so the largest dimension is exactly `size`, unless that would make the
    // narrow side wider than the gripper can take.
    let (feret, minor) = extents(&raw);
    let k = (size / feret).min(64.0 / minor);
    let shape = Shape {
        bound: raw.bound * k,
        inside: Box::new(move |x, y| (raw.inside)(x / k, y / k)),
    };
    let size = feret * k;
    let paint = make_pattern(pattern, &mut rng, seed);

    let half = shape.bound.ceil() as usize + PAD;
    let (w, h) = (2 * half, 2 * half);
    let origin = half as f64;
    // Coverage by 4x4 supersampling.
    let mut cov = vec![0f64; w * h];
    for j in 0..h {
        for i in 0..w {
            let (x, y) = (i as f64 - origin, j as f64 - origin);
            let mut n = 0;
            for sj in 0..4 {
                for si in 0..4 {
                    if (shape.inside)(
                        x + (f64::from(si) + 0.5) / 4.0,
                        y + (f64::from(sj) + 0.5) / 4.0,
                    ) {
                        n += 1;
                    }
                }
            }
            cov[j * w + i] = f64::from(n) / 16.0;
        }
    }
    let solid: Vec<bool> = cov.iter().map(|&c| c >= 0.5).collect();
    let dist = chamfer(&solid, w, h);
    let (mut sx, mut sy, mut sa) = (0.0, 0.0, 0.0);
    for j in 0..h {
        for i in 0..w {
            let a = cov[j * w + i];
            sx += a * (i as f64 + 0.5);
            sy += a * (j as f64 + 0.5);
            sa += a;
        }
    }
    let (cx, cy) = (sx / sa, sy / sa);
    let mut rgba = Vec::with_capacity(w * h);
    for j in 0..h {
        for i in 0..w {
            let (x, y) = (i as f64 + 0.5 - origin, j as f64 + 0.5 - origin);
            let base = paint(x, y);
            // Rim darkening and a soft highlight give the flat sprite some volume.
            let d = dist[j * w + i];
            let rim = 0.68 + 0.32 * smoothstep(0.0, 5.0, d);
            let lit = 1.0 + 0.08 * (-(x + y) / shape.bound.max(1.0)).clamp(-1.0, 1.0);
            let col = to_u8(scale3(base, rim * lit));
            rgba.push([col[0], col[1], col[2], (cov[j * w + i] * 255.0 + 0.5) as u8]);
        }
    }
    let alpha: Vec<f64> = cov.clone();
    let shadow = box_blur(&box_blur(&alpha, w, h, 3), w, h, 3)
        .iter()
        .map(|&v| (v * 255.0 + 0.5) as u8)
        .collect();
    let mut points = Vec::new();
    let mut radius: f64 = 0.0;
    for j in (0..h).step_by(2) {
        for i in (0..w).step_by(2) {
            if solid[j * w + i] {
                let q = [i as f64 + 0.5 - cx, j as f64 + 0.5 - cy];
                radius = radius.max((q[0] * q[0] + q[1] * q[1]).sqrt());
                points.push([q[0] as f32, q[1] as f32]);
            }
        }
    }
    ObjectModel {
        id,
        split,
        kind,
        pattern,
        height,
        size,
        radius: radius + 1.5,
        area: sa,
        w,
        h,
        cx,
        cy,
        rgba,
        shadow,
        points,
    }
}

/// Largest and smallest extent of a shape over 36 directions (sampled on a 1 px grid).
fn extents(shape: &Shape) -> (f64, f64) {
    let b = shape.bound.ceil() as i64 + 2;
    let mut pts = Vec::new();
    for j in -b..=b {
        for i in -b..=b {
            let (x, y) = (i as f64 + 0.5, j as f64 + 0.5);
            if (shape.inside)(x, y) {
                pts.push([x, y]);
            }
        }
    }
    let mut largest: f64 = 1.0;
    let mut smallest = f64::MAX;
    for step in 0..36 {
        let a = f64::from(step) * PI / 36.0;
        let (s, c) = a.sin_cos();
        let (lo, hi) = pts
            .iter()
            .map(|p| p[0] * c + p[1] * s)
            .fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
        largest = largest.max(hi - lo + 1.0);
        smallest = smallest.min(hi - lo + 1.0);
    }
    (largest, smallest.max(1.0))
}

/// 3-4 chamfer distance (px) from each solid pixel to the nearest non-solid one.
fn chamfer(solid: &[bool], w: usize, h: usize) -> Vec<f64> {
    let big = 1e9;
    let mut d: Vec<f64> = solid.iter().map(|&s| if s { big } else { 0.0 }).collect();
    for j in 0..h {
        for i in 0..w {
            let k = j * w + i;
            if d[k] == 0.0 {
                continue;
            }
            let mut v = d[k];
            if i > 0 {
                v = v.min(d[k - 1] + 1.0);
            }
            if j > 0 {
                v = v.min(d[k - w] + 1.0);
                if i > 0 {
                    v = v.min(d[k - w - 1] + 1.4);
                }
                if i + 1 < w {
                    v = v.min(d[k - w + 1] + 1.4);
                }
            }
            d[k] = v;
        }
    }
    for j in (0..h).rev() {
        for i in (0..w).rev() {
            let k = j * w + i;
            let mut v = d[k];
            if i + 1 < w {
                v = v.min(d[k + 1] + 1.0);
            }
            if j + 1 < h {
                v = v.min(d[k + w] + 1.0);
                if i + 1 < w {
                    v = v.min(d[k + w + 1] + 1.4);
                }
                if i > 0 {
                    v = v.min(d[k + w - 1] + 1.4);
                }
            }
            d[k] = v;
        }
    }
    d
}

/// Separable box blur with radius `r` (clamped edges).
fn box_blur(src: &[f64], w: usize, h: usize, r: usize) -> Vec<f64> {
    let n = (2 * r + 1) as f64;
    let mut tmp = vec![0f64; w * h];
    for j in 0..h {
        for i in 0..w {
            let mut s = 0.0;
            for k in i.saturating_sub(r)..(i + r + 1).min(w) {
                s += src[j * w + k];
            }
            tmp[j * w + i] = s / n;
        }
    }
    let mut out = vec![0f64; w * h];
    for j in 0..h {
        for i in 0..w {
            let mut s = 0.0;
            for k in j.saturating_sub(r)..(j + r + 1).min(h) {
                s += tmp[k * w + i];
            }
            out[j * w + i] = s / n;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_partition_ids() {
        let all: Vec<u32> = [Split::Train, Split::Val, Split::Test]
            .into_iter()
            .flat_map(object_ids)
            .collect();
        assert_eq!(all, (0..NUM_OBJECTS).collect::<Vec<_>>());
        assert_eq!(object_ids(Split::Train).len(), 36);
        assert_eq!(object_ids(Split::Val).len(), 8);
        assert_eq!(object_ids(Split::Test).len(), 15);
        assert_eq!(object_split(NUM_OBJECTS), None);
    }

    #[test]
    fn objects_have_paper_sizes_and_variety() {
        let mut kinds = std::collections::BTreeSet::new();
        let mut multi = 0;
        for id in 0..NUM_OBJECTS {
            let o = object(id);
            kinds.insert(o.kind);
            if o.pattern != "solid" {
                multi += 1;
            }
            // Largest extent over orientations, from the material points.
            let mut largest: f64 = 0.0;
            for step in 0..18 {
                let a = f64::from(step) * PI / 18.0;
                let (s, c) = a.sin_cos();
                let proj = o
                    .points
                    .iter()
                    .map(|p| f64::from(p[0]) * c + f64::from(p[1]) * s);
                let (lo, hi) =
                    proj.fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
                largest = largest.max(hi - lo + 2.0);
            }
            assert!(
                (28.0..=114.0).contains(&largest),
                "object {id} ({}) largest dimension {largest}",
                o.kind
            );
            assert!(o.area > 150.0);
            let solid: Vec<u8> = o.rgba.iter().map(|p| u8::from(p[3] >= 128)).collect();
            let mask =
                commonfate_proto::mask::Mask::from_vec(o.w as u32, o.h as u32, solid).unwrap();
            assert_eq!(
                mask.components(true).len(),
                1,
                "object {id} ({}) is not one piece",
                o.kind
            );
            assert!(
                o.inside([0.0, 0.0])
                    || matches!(
                        o.kind,
                        "crescent" | "l-shape" | "peanut" | "t-shape" | "blob"
                    )
            );
        }
        assert!(kinds.len() >= 10, "{kinds:?}");
        assert!(
            multi > NUM_OBJECTS / 2,
            "only {multi} multi-coloured objects"
        );
    }
}
