//! Deterministic randomness helpers: seed derivation, counter-based hashing,
//! value noise / fbm for procedural textures, and a Gaussian sampler.
//!
//! Everything in the sim is a pure function of a seed, so the generators here are
//! counter based (hash of seed and coordinates) rather than stateful where possible:
//! that keeps textures and sensor noise independent of call order.

use rand::Rng;

/// SplitMix64 finaliser: a fast, well-mixed 64-bit hash.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of a seed and two integer coordinates.
pub(crate) fn hash3(seed: u64, a: u64, b: u64) -> u64 {
    mix64(mix64(seed ^ mix64(a)) ^ b.wrapping_mul(0xD6E8_FEB8_6659_FD93))
}

/// Derives an independent seed for a named sub-stream.
pub(crate) fn derive(seed: u64, tag: &str, index: u64) -> u64 {
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    for b in tag.bytes() {
        h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01B3);
    }
    hash3(seed, h, index)
}

/// Maps a hash to a float in [0, 1).
pub(crate) fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A standard normal sample (Box-Muller; one of the pair is discarded for simplicity).
pub(crate) fn gauss<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-12);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Lattice value noise in [0, 1] with smooth (quintic) interpolation.
#[derive(Clone, Copy, Debug)]
pub(crate) struct ValueNoise {
    seed: u64,
}

impl ValueNoise {
    pub(crate) fn new(seed: u64) -> Self {
        Self { seed }
    }

    fn lattice(&self, x: i64, y: i64) -> f64 {
        unit(hash3(self.seed, x as u64, y as u64))
    }

    /// Noise at (x, y), lattice spacing 1.
    pub(crate) fn at(&self, x: f64, y: f64) -> f64 {
        let x0 = x.floor();
        let y0 = y.floor();
        let fx = x - x0;
        let fy = y - y0;
        let sx = fx * fx * fx * (fx * (fx * 6.0 - 15.0) + 10.0);
        let sy = fy * fy * fy * (fy * (fy * 6.0 - 15.0) + 10.0);
        let (ix, iy) = (x0 as i64, y0 as i64);
        let a = self.lattice(ix, iy);
        let b = self.lattice(ix + 1, iy);
        let c = self.lattice(ix, iy + 1);
        let d = self.lattice(ix + 1, iy + 1);
        let top = a + (b - a) * sx;
        let bot = c + (d - c) * sx;
        top + (bot - top) * sy
    }

    /// Fractal sum of `octaves` octaves, normalised to [0, 1]; `scale` is the
    /// feature size of the first octave in pixels.
    pub(crate) fn fbm(&self, x: f64, y: f64, scale: f64, octaves: u32) -> f64 {
        let mut sum = 0.0;
        let mut amp = 1.0;
        let mut norm = 0.0;
        let mut f = 1.0 / scale;
        for o in 0..octaves {
            // Offset each octave so lattice points do not line up.
            let off = f64::from(o) * 17.31;
            sum += amp * self.at(x * f + off, y * f - off);
            norm += amp;
            amp *= 0.5;
            f *= 2.03;
        }
        sum / norm
    }
}

/// Sensor-noise table: quantiles of a standard normal, indexed by 12 random bits.
pub(crate) fn normal_table() -> &'static [f32; 4096] {
    static TABLE: std::sync::OnceLock<[f32; 4096]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = [0f32; 4096];
        for (i, v) in t.iter_mut().enumerate() {
            let p = (i as f64 + 0.5) / 4096.0;
            *v = inverse_normal_cdf(p) as f32;
        }
        t
    })
}

/// Acklam's rational approximation of the inverse normal CDF (|error| < 1.2e-9).
fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    let plow = 0.02425;
    if p < plow {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - plow {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        -inverse_normal_cdf(1.0 - p)
    }
}

/// HSV (h in [0,1), s, v in [0,1]) to linear RGB in [0,1].
pub(crate) fn hsv(h: f64, s: f64, v: f64) -> [f64; 3] {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let p = v * (1.0 - s);
    let q = v * (1.0 - s * f);
    let t = v * (1.0 - s * (1.0 - f));
    match i as i32 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

/// Linear interpolation of colours.
pub(crate) fn lerp3(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Scales a colour.
pub(crate) fn scale3(a: [f64; 3], k: f64) -> [f64; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}

/// Converts a [0,1] colour to bytes.
pub(crate) fn to_u8(c: [f64; 3]) -> [u8; 3] {
    [
        (c[0].clamp(0.0, 1.0) * 255.0 + 0.5) as u8,
        (c[1].clamp(0.0, 1.0) * 255.0 + 0.5) as u8,
        (c[2].clamp(0.0, 1.0) * 255.0 + 0.5) as u8,
    ]
}

/// Smoothstep between `e0` and `e1`.
pub(crate) fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_table_is_standard() {
        let t = normal_table();
        let mean: f64 = t.iter().map(|&v| f64::from(v)).sum::<f64>() / 4096.0;
        let var: f64 = t.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>() / 4096.0;
        assert!(mean.abs() < 1e-6);
        assert!((var - 1.0).abs() < 0.02, "var {var}");
    }

    #[test]
    fn value_noise_in_range_and_deterministic() {
        let n = ValueNoise::new(7);
        for i in 0..100 {
            let v = n.fbm(f64::from(i) * 3.7, f64::from(i) * 1.3, 20.0, 4);
            assert!((0.0..=1.0).contains(&v));
            assert_eq!(
                v,
                ValueNoise::new(7).fbm(f64::from(i) * 3.7, f64::from(i) * 1.3, 20.0, 4)
            );
        }
        assert_ne!(n.at(0.5, 0.5), ValueNoise::new(8).at(0.5, 0.5));
    }
}
