//! Procedural arena backgrounds: 24 train / 6 validation / 10 test textures (paper),
//! drawn from disjoint texture families so test backgrounds are not recolourings of
//! training ones, plus the fixed arena frame and table seen around the arena.
//!
//! Background ids are global: train 0..24, validation 24..30, test 30..40. Textures
//! are generated lazily once per process, in arena coordinates (430x350).

use std::f64::consts::{PI, TAU};
use std::sync::OnceLock;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::Split;
use super::camera::{ARENA_H, ARENA_W};
use super::rng::{ValueNoise, derive, hash3, hsv, lerp3, scale3, smoothstep, to_u8, unit};

/// Seed of the fixed background catalogue (the "physical" textures of the lab).
const CATALOGUE_SEED: u64 = 0x0bac_c0de_2018;

/// Total number of backgrounds.
pub const NUM_BACKGROUNDS: u32 = 40;

/// Texture families and how many backgrounds each split draws from them.
const FAMILIES: [(Split, &str, u32); 14] = [
    (Split::Train, "wood", 4),
    (Split::Train, "cloth", 4),
    (Split::Train, "stone", 4),
    (Split::Train, "stripes", 4),
    (Split::Train, "plaid", 4),
    (Split::Train, "dots", 4),
    (Split::Val, "granite", 2),
    (Split::Val, "parquet", 2),
    (Split::Val, "lattice", 2),
    (Split::Test, "marble", 2),
    (Split::Test, "terrazzo", 2),
    (Split::Test, "brick", 2),
    (Split::Test, "hextile", 2),
    (Split::Test, "chevron", 2),
];

/// Description of one background.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BackgroundInfo {
    /// Global id.
    pub id: u32,
    /// The split it belongs to.
    pub split: Split,
    /// Texture family (e.g. "wood").
    pub family: &'static str,
    /// Human-readable name such as `bg07-cloth`.
    pub name: String,
}

/// Ids of the backgrounds of a split.
pub fn background_ids(split: Split) -> std::ops::Range<u32> {
    match split {
        Split::Train => 0..24,
        Split::Val => 24..30,
        Split::Test => 30..40,
    }
}

/// Describes background `id`, or `None` if there is no such background.
pub fn background_info(id: u32) -> Option<BackgroundInfo> {
    let mut next = 0;
    for (split, family, n) in FAMILIES {
        if id < next + n {
            return Some(BackgroundInfo {
                id,
                split,
                family,
                name: format!("bg{id:02}-{family}"),
            });
        }
        next += n;
    }
    None
}

/// An RGB texture in arena coordinates.
#[derive(Debug)]
pub(crate) struct Texture {
    pub(crate) pixels: Vec<[u8; 3]>,
}

impl Texture {
    /// Bilinear sample at arena point (x, y); outside the arena the frame/table is seen.
    #[inline]
    pub(crate) fn sample(&self, x: f32, y: f32) -> [f32; 3] {
        let (w, h) = (ARENA_W as f32, ARENA_H as f32);
        if !(0.0..w).contains(&x) || !(0.0..h).contains(&y) {
            return surround(x, y);
        }
        let fx = (x - 0.5).clamp(0.0, w - 1.001);
        let fy = (y - 0.5).clamp(0.0, h - 1.001);
        let (x0, y0) = (fx as usize, fy as usize);
        let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
        let wi = ARENA_W as usize;
        let i = y0 * wi + x0;
        let p = &self.pixels;
        let mut out = [0f32; 3];
        for (c, o) in out.iter_mut().enumerate() {
            let a = f32::from(p[i][c]);
            let b = f32::from(p[i + 1][c]);
            let cc = f32::from(p[i + wi][c]);
            let d = f32::from(p[i + wi + 1][c]);
            let top = a + (b - a) * tx;
            let bot = cc + (d - cc) * tx;
            *o = top + (bot - top) * ty;
        }
        out
    }
}

/// The arena's wooden frame and the grey table around it (0..255 floats).
fn surround(x: f32, y: f32) -> [f32; 3] {
    let (w, h) = (ARENA_W as f32, ARENA_H as f32);
    let dx = if x < 0.0 { -x } else { (x - w).max(0.0) };
    let dy = if y < 0.0 { -y } else { (y - h).max(0.0) };
    let d = dx.max(dy);
    // Cheap deterministic grain from the coordinates.
    let g = (unit(hash3(5, (x * 0.5) as i64 as u64, (y * 0.5) as i64 as u64)) as f32 - 0.5) * 8.0;
    if d < 9.0 {
        // Frame: dark varnished wood with a lighter bevel at its inner edge.
        let bevel = if d < 2.0 { 25.0 } else { 0.0 };
        [
            92.0 + bevel + g,
            62.0 + bevel * 0.8 + g,
            40.0 + bevel * 0.6 + g,
        ]
    } else {
        [74.0 + g, 76.0 + g, 80.0 + g]
    }
}

/// The texture of background `id` (generated on first use).
///
/// # Panics
/// Panics if `id >= NUM_BACKGROUNDS` (callers validate ids first).
pub(crate) fn texture(id: u32) -> &'static Texture {
    static CACHE: OnceLock<Vec<OnceLock<Texture>>> = OnceLock::new();
    let cache = CACHE.get_or_init(|| (0..NUM_BACKGROUNDS).map(|_| OnceLock::new()).collect());
    cache[id as usize].get_or_init(|| generate(id))
}

fn generate(id: u32) -> Texture {
    let info = background_info(id).expect("background id validated by caller; this is a bug");
    let seed = derive(CATALOGUE_SEED, "background", u64::from(id));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let f: Box<dyn Fn(f64, f64) -> [f64; 3]> = match info.family {
        "wood" => wood(&mut rng, seed),
        "cloth" => cloth(&mut rng, seed),
        "stone" => stone(&mut rng, seed),
        "stripes" => stripes(&mut rng, seed),
        "plaid" => plaid(&mut rng, seed),
        "dots" => dots(&mut rng, seed),
        "granite" => granite(&mut rng, seed),
        "parquet" => parquet(&mut rng, seed),
        "lattice" => lattice(&mut rng, seed),
        "marble" => marble(&mut rng, seed),
        "terrazzo" => terrazzo(&mut rng, seed, id % 2 == 1),
        "brick" => brick(&mut rng, seed),
        "hextile" => hextile(&mut rng, seed),
        _ => chevron(&mut rng, seed),
    };
    let fine = ValueNoise::new(seed ^ 0xf1);
    let mut pixels = Vec::with_capacity((ARENA_W * ARENA_H) as usize);
    for y in 0..ARENA_H {
        for x in 0..ARENA_W {
            let (xf, yf) = (f64::from(x) + 0.5, f64::from(y) + 0.5);
            let c = f(xf, yf);
            // A little printing/material grain on every surface.
            let g = 1.0 + (fine.at(xf * 0.9, yf * 0.9) - 0.5) * 0.06;
            pixels.push(to_u8(scale3(c, g)));
        }
    }
    Texture { pixels }
}

type TexFn = Box<dyn Fn(f64, f64) -> [f64; 3]>;

fn rand_colour(rng: &mut ChaCha8Rng, h: (f64, f64), s: (f64, f64), v: (f64, f64)) -> [f64; 3] {
    hsv(
        rng.random_range(h.0..h.1),
        rng.random_range(s.0..s.1),
        rng.random_range(v.0..v.1),
    )
}

fn rotate(x: f64, y: f64, a: f64) -> (f64, f64) {
    let (s, c) = a.sin_cos();
    (x * c + y * s, -x * s + y * c)
}

/// A repeating band sequence (colour index per band, widths in px).
fn bands(
    rng: &mut ChaCha8Rng,
    ncol: usize,
    nbands: usize,
    wmin: f64,
    wmax: f64,
) -> Vec<(f64, usize)> {
    let mut out = Vec::new();
    let mut acc = 0.0;
    for i in 0..nbands {
        acc += rng.random_range(wmin..wmax);
        out.push((
            acc,
            if i < ncol {
                i
            } else {
                rng.random_range(0..ncol)
            },
        ));
    }
    out
}

fn band_at(b: &[(f64, usize)], t: f64) -> (usize, f64) {
    let period = b.last().map_or(1.0, |l| l.0);
    let u = t.rem_euclid(period);
    let mut start = 0.0;
    for &(end, c) in b {
        if u < end {
            let edge = (u - start).min(end - u);
            return (c, edge);
        }
        start = end;
    }
    (b[0].1, 0.0)
}

fn wood(rng: &mut ChaCha8Rng, seed: u64) -> TexFn {
    let light = rand_colour(rng, (0.06, 0.11), (0.35, 0.6), (0.65, 0.9));
    let dark = scale3(
        lerp3(light, [0.25, 0.12, 0.05], 0.45),
        rng.random_range(0.55..0.75),
    );
    let plank = rng.random_range(48.0..90.0);
    let angle = if rng.random_bool(0.5) { 0.0 } else { PI / 2.0 } + rng.random_range(-0.08..0.08);
    let freq = rng.random_range(0.18..0.4);
    let n = ValueNoise::new(seed);
    Box::new(move |x, y| {
        let (u, v) = rotate(x, y, angle);
        let k = (v / plank).floor();
        let pv = v - k * plank;
        let kk = k as i64 as u64;
        let off = unit(hash3(seed, kk, 1)) * 500.0;
        let tint = 0.88 + 0.22 * unit(hash3(seed, kk, 2));
        let warp = n.fbm(u * 0.2 + off, v, 30.0, 4) * 14.0;
        let ring = ((pv + warp + (u + off) * 0.02).abs() * freq * TAU).sin() * 0.5 + 0.5;
        let streak = n.fbm(u * 0.05 + off, v * 2.0, 6.0, 2);
        let t = (ring.powf(2.5) * 0.7 + streak * 0.3).clamp(0.0, 1.0);
        let mut c = scale3(lerp3(light, dark, t), tint);
        // Seams between planks.
        let seam = pv.min(plank - pv);
        if seam < 1.3 {
            c = scale3(c, 0.55);
        }
        c
    })
}

fn cloth(rng: &mut ChaCha8Rng, seed: u64) -> TexFn {
    let warp = rand_colour(rng, (0.0, 1.0), (0.2, 0.7), (0.3, 0.8));
    let weft = if rng.random_bool(0.5) {
        rand_colour(rng, (0.0, 1.0), (0.05, 0.6), (0.5, 0.95))
    } else {
        scale3(warp, rng.random_range(0.7..1.2))
    };
    let p = rng.random_range(3.0..5.5);
    let twill = rng.random_bool(0.5);
    let n = ValueNoise::new(seed);
    Box::new(move |x, y| {
        let (i, j) = ((x / p).floor(), (y / p).floor());
        let (fx, fy) = (x / p - i, y / p - j);
        let (ii, jj) = (i as i64, j as i64);
        let over = if twill {
            (ii + jj).rem_euclid(4) < 2
        } else {
            (ii + jj).rem_euclid(2) == 0
        };
        let (col, frac) = if over { (warp, fx) } else { (weft, fy) };
        let shade = 0.72 + 0.28 * (PI * frac).sin();
        let fibre = 0.93 + 0.14 * unit(hash3(seed, ii as u64, jj as u64));
        let fold = 0.9 + 0.2 * n.fbm(x, y, 110.0, 3);
        scale3(col, shade * fibre * fold)
    })
}

fn stone(rng: &mut ChaCha8Rng, seed: u64) -> TexFn {
    let a = rand_colour(rng, (0.05, 0.6), (0.02, 0.25), (0.35, 0.6));
    let b = rand_colour(rng, (0.05, 0.6), (0.02, 0.25), (0.6, 0.9));
    let scale = rng.random_range(35.0..90.0);
    let n = ValueNoise::new(seed);
    let m = ValueNoise::new(seed ^ 77);
    Box::new(move |x, y| {
        let t = n.fbm(x, y, scale, 5);
        let speck = m.fbm(x, y, 2.5, 2);
        let mut c = lerp3(a, b, smoothstep(0.3, 0.7, t));
        c = scale3(c, 0.85 + 0.3 * speck);
        let crack = (m.fbm(x + 300.0, y, scale * 1.5, 4) - 0.5).abs();
        if crack < 0.006 {
            c = scale3(c, 0.7);
        }
        c
    })
}

fn palette(rng: &mut ChaCha8Rng, n: usize, sat: (f64, f64), val: (f64, f64)) -> Vec<[f64; 3]> {
    let h0 = rng.random::<f64>();
    (0..n)
        .map(|i| {
            let h = h0 + i as f64 * rng.random_range(0.12..0.45);
            hsv(
                h,
                rng.random_range(sat.0..sat.1),
                rng.random_range(val.0..val.1),
            )
        })
        .collect()
}

fn stripes(rng: &mut ChaCha8Rng, seed: u64) -> TexFn {
    let ncol = rng.random_range(2..=4);
    let cols = palette(rng, ncol, (0.15, 0.75), (0.35, 0.95));
    let nbands = ncol + rng.random_range(0..3);
    let b = bands(rng, ncol, nbands, 5.0, 32.0);
    let angle = [0.0, PI / 2.0, PI / 4.0, rng.random_range(0.0..PI)][rng.random_range(0..4)];
    let n = ValueNoise::new(seed);
    Box::new(move |x, y| {
        let (u, _) = rotate(x, y, angle);
        let wob = n.fbm(x, y, 60.0, 2) * 3.0;
        let (c, edge) = band_at(&b, u + wob);
        let soft = 0.85 + 0.15 * smoothstep(0.0, 1.5, edge);
        scale3(cols[c], soft)
    })
}

fn plaid(rng: &mut ChaCha8Rng, _seed: u64) -> TexFn {
    let ncol = rng.random_range(2..=4);
    let cols = palette(rng, ncol, (0.3, 0.85), (0.25, 0.85));
    let b = bands(rng, ncol, ncol + 3, 4.0, 26.0);
    let angle = rng.random_range(-0.1..0.1);
    Box::new(move |x, y| {
        let (u, v) = rotate(x, y, angle);
        let (cu, _) = band_at(&b, u);
        let (cv, _) = band_at(&b, v);
        // Twill: alternate which thread set shows.
        let diag = ((u + v) / 2.0).floor() as i64;
        let c = if diag.rem_euclid(2) == 0 {
            cols[cu]
        } else {
            cols[cv]
        };
        lerp3(c, lerp3(cols[cu], cols[cv], 0.5), 0.35)
    })
}

fn dots(rng: &mut ChaCha8Rng, seed: u64) -> TexFn {
    let cols = palette(rng, 3, (0.2, 0.8), (0.3, 0.95));
    let ground = cols[0];
    let spacing = rng.random_range(13.0..30.0);
    let r = spacing * rng.random_range(0.15..0.32);
    let angle = rng.random_range(0.0..PI);
    let two = rng.random_bool(0.5);
    Box::new(move |x, y| {
        let (u, v) = rotate(x, y, angle);
        let row = (v / spacing).floor();
        let shift = if (row as i64).rem_euclid(2) == 1 {
            0.5
        } else {
            0.0
        };
        let col = (u / spacing - shift).floor();
        let cx = (col + 0.5 + shift) * spacing;
        let cy = (row + 0.5) * spacing;
        let d = ((u - cx).powi(2) + (v - cy).powi(2)).sqrt();
        let which = if two && unit(hash3(seed, col as i64 as u64, row as i64 as u64)) < 0.4 {
            2
        } else {
            1
        };
        let rr = if which == 2 { r * 0.6 } else { r };
        let t = smoothstep(rr + 0.8, rr - 0.8, d);
        lerp3(ground, cols[which], t)
    })
}

fn granite(rng: &mut ChaCha8Rng, seed: u64) -> TexFn {
    let base = rand_colour(rng, (0.0, 1.0), (0.0, 0.2), (0.4, 0.7));
    let specks = [
        [0.08, 0.08, 0.08],
        [0.92, 0.9, 0.88],
        rand_colour(rng, (0.9, 1.05), (0.3, 0.5), (0.6, 0.85)),
    ];
    let sc = rng.random_range(1.6..3.2);
    let layers = [
        ValueNoise::new(seed),
        ValueNoise::new(seed ^ 1),
        ValueNoise::new(seed ^ 2),
    ];
    let cloud = ValueNoise::new(seed ^ 3);
    Box::new(move |x, y| {
        let mut c = scale3(base, 0.85 + 0.3 * cloud.fbm(x, y, 70.0, 3));
        for (k, l) in layers.iter().enumerate() {
            let v = l.at(x / sc + k as f64 * 31.0, y / sc);
            if v > 0.8 {
                c = lerp3(c, specks[k], smoothstep(0.8, 0.86, v));
            }
        }
        c
    })
}

fn parquet(rng: &mut ChaCha8Rng, seed: u64) -> TexFn {
    let light = rand_colour(rng, (0.05, 0.12), (0.3, 0.6), (0.55, 0.85));
    let dark = scale3(light, 0.6);
    let w = rng.random_range(10.0..16.0);
    let nplank = 3.0;
    let s = w * nplank;
    let n = ValueNoise::new(seed);
    Box::new(move |x, y| {
        let (i, j) = ((x / s).floor(), (y / s).floor());
        let (lx, ly) = (x - i * s, y - j * s);
        let vertical = (i as i64 + j as i64).rem_euclid(2) == 0;
        let (along, across) = if vertical { (ly, lx) } else { (lx, ly) };
        let k = (across / w).floor();
        let id = hash3(seed, (i as i64 * 7 + k as i64) as u64, j as i64 as u64);
        let tint = 0.8 + 0.35 * unit(id);
        let grain = n.fbm(along * 0.15 + unit(id) * 100.0, across * 1.5, 4.0, 3);
        let mut c = scale3(lerp3(light, dark, grain), tint);
        let edge = (across - k * w)
            .min((k + 1.0) * w - across)
            .min(along)
            .min(s - along);
        if edge < 0.8 {
            c = scale3(c, 0.5);
        }
        c
    })
}

fn lattice(rng: &mut ChaCha8Rng, _seed: u64) -> TexFn {
    let cols = palette(rng, 3, (0.3, 0.8), (0.3, 0.95));
    let cell = rng.random_range(18.0..34.0);
    let lw = rng.random_range(1.5..3.5);
    Box::new(move |x, y| {
        let (u, v) = rotate(x, y, PI / 4.0);
        let (fu, fv) = (
            (u / cell).rem_euclid(1.0) * cell,
            (v / cell).rem_euclid(1.0) * cell,
        );
        let line = fu.min(cell - fu).min(fv.min(cell - fv));
        let d = ((fu - cell / 2.0).powi(2) + (fv - cell / 2.0).powi(2)).sqrt();
        if line < lw {
            cols[1]
        } else if d < cell * 0.14 {
            cols[2]
        } else {
            cols[0]
        }
    })
}

fn marble(rng: &mut ChaCha8Rng, seed: u64) -> TexFn {
    let base = rand_colour(rng, (0.0, 1.0), (0.0, 0.25), (0.2, 0.95));
    let vein = if base[0] + base[1] + base[2] > 1.5 {
        rand_colour(rng, (0.0, 1.0), (0.0, 0.4), (0.15, 0.45))
    } else {
        rand_colour(rng, (0.0, 1.0), (0.0, 0.3), (0.75, 0.95))
    };
    let a = rng.random_range(0.0..PI);
    let f = rng.random_range(0.015..0.035);
    let sharp = rng.random_range(6.0..16.0);
    let n = ValueNoise::new(seed);
    Box::new(move |x, y| {
        let (u, _) = rotate(x, y, a);
        let t = (u * f * TAU + 9.0 * n.fbm(x, y, 80.0, 5)).sin().abs();
        let v = (1.0 - t).powf(sharp);
        let cloud = 0.92 + 0.12 * n.fbm(x + 500.0, y, 40.0, 3);
        scale3(lerp3(base, vein, v), cloud)
    })
}

fn terrazzo(rng: &mut ChaCha8Rng, seed: u64, cobble: bool) -> TexFn {
    let matrix = rand_colour(rng, (0.0, 1.0), (0.0, 0.2), (0.55, 0.9));
    let chips = palette(rng, 4, (0.2, 0.8), (0.25, 0.95));
    let cell = rng.random_range(9.0..20.0) * if cobble { 2.2 } else { 1.0 };
    Box::new(move |x, y| {
        let (ci, cj) = ((x / cell).floor() as i64, (y / cell).floor() as i64);
        let mut best = (f64::INFINITY, f64::INFINITY, 0u64);
        for dj in -1..=1 {
            for di in -1..=1 {
                let (i, j) = (ci + di, cj + dj);
                let h = hash3(seed, i as u64, j as u64);
                let px = (i as f64 + 0.15 + 0.7 * unit(h)) * cell;
                let py = (j as f64 + 0.15 + 0.7 * unit(h >> 7)) * cell;
                let d = ((x - px).powi(2) + (y - py).powi(2)).sqrt();
                if d < best.0 {
                    best = (d, best.0, h);
                } else if d < best.1 {
                    best.1 = d;
                }
            }
        }
        let col = chips[(best.2 % 4) as usize];
        if cobble {
            // Cobbles: stones separated by grout along Voronoi edges.
            let edge = best.1 - best.0;
            let shade = 0.8 + 0.2 * smoothstep(0.0, cell * 0.5, edge);
            if edge < 2.2 {
                scale3(matrix, 0.6)
            } else {
                scale3(lerp3(col, matrix, 0.4), shade)
            }
        } else {
            let r = cell * (0.2 + 0.25 * unit(best.2 >> 13));
            if best.0 < r { col } else { matrix }
        }
    })
}

fn brick(rng: &mut ChaCha8Rng, seed: u64) -> TexFn {
    let base = rand_colour(rng, (0.0, 0.1), (0.45, 0.8), (0.4, 0.75));
    let mortar = rand_colour(rng, (0.0, 1.0), (0.0, 0.1), (0.6, 0.85));
    let bh = rng.random_range(16.0..28.0);
    let bw = bh * rng.random_range(1.8..2.8);
    let m = rng.random_range(1.5..3.0);
    let n = ValueNoise::new(seed);
    Box::new(move |x, y| {
        let row = (y / bh).floor();
        let off = if (row as i64).rem_euclid(2) == 1 {
            bw / 2.0
        } else {
            0.0
        };
        let col = ((x + off) / bw).floor();
        let (lx, ly) = (x + off - col * bw, y - row * bh);
        if lx < m || ly < m {
            return scale3(mortar, 0.9 + 0.15 * n.at(x * 0.5, y * 0.5));
        }
        let t = 0.8 + 0.35 * unit(hash3(seed, col as i64 as u64, row as i64 as u64));
        scale3(base, t * (0.88 + 0.2 * n.fbm(x, y, 6.0, 2)))
    })
}

fn hextile(rng: &mut ChaCha8Rng, seed: u64) -> TexFn {
    let cols = palette(rng, 3, (0.1, 0.7), (0.4, 0.95));
    let grout = rand_colour(rng, (0.0, 1.0), (0.0, 0.1), (0.2, 0.9));
    let size = rng.random_range(10.0..22.0);
    Box::new(move |x, y| {
        // Axial hex coordinates (pointy-top) with cube rounding.
        let q = (3f64.sqrt() / 3.0 * x - y / 3.0) / size;
        let r = (2.0 / 3.0 * y) / size;
        let (cx, cy, cz) = (q, -q - r, r);
        let (mut rx, mut ry, mut rz) = (cx.round(), cy.round(), cz.round());
        let (dx, dy, dz) = ((rx - cx).abs(), (ry - cy).abs(), (rz - cz).abs());
        if dx > dy && dx > dz {
            rx = -ry - rz;
        } else if dy > dz {
            ry = -rx - rz;
        } else {
            rz = -rx - ry;
        }
        let _ = ry;
        let d = (dx.max(dy).max(dz)) * 2.0; // 0 at centre, ~1 at the edge
        let h = hash3(seed, rx as i64 as u64, rz as i64 as u64);
        let col = cols[(h % 3) as usize];
        if d > 0.86 {
            grout
        } else {
            scale3(col, 0.92 + 0.1 * unit(h >> 9))
        }
    })
}

fn chevron(rng: &mut ChaCha8Rng, _seed: u64) -> TexFn {
    let ncol = rng.random_range(2..=4);
    let cols = palette(rng, ncol, (0.2, 0.85), (0.3, 0.95));
    let period = rng.random_range(24.0..60.0);
    let amp = period * rng.random_range(0.25..0.6);
    let bw = rng.random_range(7.0..18.0);
    let angle = [0.0, PI / 2.0][rng.random_range(0..2)];
    Box::new(move |x, y| {
        let (u, v) = rotate(x, y, angle);
        let tri = ((u / period).rem_euclid(1.0) - 0.5).abs() * 2.0;
        let w = v + amp * tri;
        let k = (w / bw).floor() as i64;
        cols[k.rem_euclid(ncol as i64) as usize]
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_partition_ids_and_families_are_disjoint() {
        let all: Vec<u32> = [Split::Train, Split::Val, Split::Test]
            .into_iter()
            .flat_map(background_ids)
            .collect();
        assert_eq!(all, (0..NUM_BACKGROUNDS).collect::<Vec<_>>());
        for s in [Split::Train, Split::Val, Split::Test] {
            for id in background_ids(s) {
                assert_eq!(background_info(id).unwrap().split, s);
            }
        }
        let fam = |s| -> Vec<&str> {
            background_ids(s)
                .map(|i| background_info(i).unwrap().family)
                .collect()
        };
        for f in fam(Split::Test) {
            assert!(!fam(Split::Train).contains(&f) && !fam(Split::Val).contains(&f));
        }
        assert!(background_info(NUM_BACKGROUNDS).is_none());
    }

    #[test]
    fn textures_are_not_flat() {
        for id in [0, 25, 35] {
            let t = texture(id);
            let mean: f64 =
                t.pixels.iter().map(|p| f64::from(p[1])).sum::<f64>() / t.pixels.len() as f64;
            let var: f64 = t
                .pixels
                .iter()
                .map(|p| (f64::from(p[1]) - mean).powi(2))
                .sum::<f64>()
                / t.pixels.len() as f64;
            assert!(var > 4.0, "background {id} is flat: var {var}");
        }
    }
}
