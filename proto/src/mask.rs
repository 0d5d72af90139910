//! Binary instance masks and their COCO run-length encoding.
//!
//! [`Mask`] is an owned, row-major `width x height` grid of 0/1 bytes with the geometry the
//! rest of the system needs (area, COCO bbox, IoU, centroid, principal axis, connected
//! components, crop/resize/paste, hole filling). [`Rle`] is the compressed COCO RLE exactly as
//! pycocotools writes it (`{"size":[h,w],"counts":"..."}`, column-major runs starting with a
//! run of zeros), so every COCO tool can read what we write. [`Runs`] is the decoded run list,
//! on which area, bbox and IoU are computed without rasterising (what evaluation needs).
//!
//! Coordinates: pixel `(x, y)` covers the square `[x, x+1) x [y, y+1)` with y pointing down,
//! as in COCO, so a bbox `[x, y, w, h]` covers whole pixels and the centroid of a single
//! pixel `(x, y)` is `(x + 0.5, y + 0.5)`.

use std::collections::VecDeque;
use std::fmt;

use serde::{Deserialize, Serialize};

/// Errors from building masks or decoding RLE.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MaskError {
    /// The data length does not equal `width * height`.
    #[error("mask data has {got} bytes, expected {expected} ({width}x{height})")]
    DataLength {
        /// Width given.
        width: u32,
        /// Height given.
        height: u32,
        /// `width * height`.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// A byte other than 0 or 1 in mask data.
    #[error("mask data must be 0/1, found {value} at index {index}")]
    NotBinary {
        /// Offending value.
        value: u8,
        /// Its index in the row-major data.
        index: usize,
    },
    /// The RLE `counts` string is not valid pycocotools compressed RLE.
    #[error("invalid RLE counts string: {0}")]
    BadCounts(String),
    /// The runs do not add up to `h * w`.
    #[error("RLE runs cover {got} pixels but size {height}x{width} has {expected}")]
    RunTotal {
        /// Height from `size`.
        height: u32,
        /// Width from `size`.
        width: u32,
        /// `h * w`.
        expected: u64,
        /// Sum of the runs.
        got: u64,
    },
    /// Two masks or RLEs that must have the same size do not.
    #[error("size mismatch: {a:?} vs {b:?} ([h, w])")]
    SizeMismatch {
        /// First size `[h, w]`.
        a: [u32; 2],
        /// Second size `[h, w]`.
        b: [u32; 2],
    },
}

/// A binary mask: row-major `Vec<u8>` of 0/1, `width` columns by `height` rows.
#[derive(Clone, PartialEq, Eq, Hash)]
pub struct Mask {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl fmt::Debug for Mask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // The raw data is usually tens of thousands of bytes; print a summary instead.
        f.debug_struct("Mask")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("area", &self.area())
            .field("bbox", &self.bbox())
            .finish()
    }
}

impl Mask {
    /// An all-zero mask of the given size.
    pub fn new(width: u32, height: u32) -> Mask {
        Mask {
            width,
            height,
            data: vec![0; width as usize * height as usize],
        }
    }

    /// A mask from row-major 0/1 bytes; errors if the length or a value is wrong.
    pub fn from_vec(width: u32, height: u32, data: Vec<u8>) -> Result<Mask, MaskError> {
        let expected = width as usize * height as usize;
        if data.len() != expected {
            return Err(MaskError::DataLength {
                width,
                height,
                expected,
                got: data.len(),
            });
        }
        if let Some(index) = data.iter().position(|&v| v > 1) {
            return Err(MaskError::NotBinary {
                value: data[index],
                index,
            });
        }
        Ok(Mask {
            width,
            height,
            data,
        })
    }

    /// A mask from row-major bytes where any non-zero value counts as set.
    pub fn from_nonzero(width: u32, height: u32, data: &[u8]) -> Result<Mask, MaskError> {
        let expected = width as usize * height as usize;
        if data.len() != expected {
            return Err(MaskError::DataLength {
                width,
                height,
                expected,
                got: data.len(),
            });
        }
        Ok(Mask {
            width,
            height,
            data: data.iter().map(|&v| u8::from(v != 0)).collect(),
        })
    }

    /// A mask whose pixel `(x, y)` is `f(x, y)`.
    pub fn from_fn(width: u32, height: u32, mut f: impl FnMut(u32, u32) -> bool) -> Mask {
        let mut data = Vec::with_capacity(width as usize * height as usize);
        for y in 0..height {
            for x in 0..width {
                data.push(u8::from(f(x, y)));
            }
        }
        Mask {
            width,
            height,
            data,
        }
    }

    /// Number of columns.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Number of rows.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Row-major 0/1 bytes, `width * height` of them.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// Consumes the mask, returning its row-major 0/1 bytes.
    pub fn into_vec(self) -> Vec<u8> {
        self.data
    }

    fn index(&self, x: u32, y: u32) -> Option<usize> {
        (x < self.width && y < self.height).then(|| y as usize * self.width as usize + x as usize)
    }

    /// Whether pixel `(x, y)` is set; `false` outside the mask.
    pub fn get(&self, x: u32, y: u32) -> bool {
        self.index(x, y).is_some_and(|i| self.data[i] != 0)
    }

    /// Sets pixel `(x, y)`; writes outside the mask are ignored (clipping, not an error,
    /// because callers paint shapes that may overhang the border).
    pub fn set(&mut self, x: u32, y: u32, value: bool) {
        if let Some(i) = self.index(x, y) {
            self.data[i] = u8::from(value);
        }
    }

    /// Whether no pixel is set.
    pub fn is_empty(&self) -> bool {
        self.data.iter().all(|&v| v == 0)
    }

    /// Number of set pixels.
    pub fn area(&self) -> u64 {
        self.data.iter().map(|&v| u64::from(v)).sum()
    }

    /// Tight COCO bbox `[x, y, w, h]` of the set pixels, `None` when empty.
    pub fn bbox(&self) -> Option<[f64; 4]> {
        self.bounds()
            .map(|[x0, y0, x1, y1]| [x0 as f64, y0 as f64, (x1 - x0) as f64, (y1 - y0) as f64])
    }

    /// Tight integer bounds `[x0, y0, x1, y1]` (exclusive end) of the set pixels.
    pub fn bounds(&self) -> Option<[u32; 4]> {
        let w = self.width as usize;
        let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0u32, 0u32);
        for (y, row) in self.rows().enumerate() {
            let Some(first) = row.iter().position(|&v| v != 0) else {
                continue;
            };
            let last = w - 1 - row.iter().rev().position(|&v| v != 0).unwrap_or(0);
            let y = y as u32;
            x0 = x0.min(first as u32);
            x1 = x1.max(last as u32 + 1);
            y0 = y0.min(y);
            y1 = y + 1;
        }
        (x0 != u32::MAX).then_some([x0, y0, x1, y1])
    }

    fn rows(&self) -> impl Iterator<Item = &[u8]> {
        // chunks_exact(0) panics; a zero-width mask has no data, so any chunk size works.
        self.data.chunks_exact((self.width as usize).max(1))
    }

    /// Number of pixels set in both masks. Masks of different sizes are compared over
    /// their common top-left region.
    pub fn intersection(&self, other: &Mask) -> u64 {
        if self.width == other.width && self.height == other.height {
            return self
                .data
                .iter()
                .zip(&other.data)
                .map(|(&a, &b)| u64::from(a & b))
                .sum();
        }
        let w = self.width.min(other.width) as usize;
        let h = self.height.min(other.height) as usize;
        let mut n = 0;
        for y in 0..h {
            let a = &self.data[y * self.width as usize..][..w];
            let b = &other.data[y * other.width as usize..][..w];
            n += a
                .iter()
                .zip(b)
                .map(|(&a, &b)| u64::from(a & b))
                .sum::<u64>();
        }
        n
    }

    /// Number of pixels set in either mask.
    pub fn union(&self, other: &Mask) -> u64 {
        self.area() + other.area() - self.intersection(other)
    }

    /// Intersection over union; 0 when both masks are empty (as pycocotools).
    pub fn iou(&self, other: &Mask) -> f64 {
        let i = self.intersection(other);
        let u = self.area() + other.area() - i;
        if u == 0 { 0.0 } else { i as f64 / u as f64 }
    }

    /// Mean position of the set pixels `[x, y]` in continuous image coordinates (pixel
    /// centres at `+0.5`), `None` when empty.
    pub fn centroid(&self) -> Option<[f64; 2]> {
        let m = Moments::of(self)?;
        Some([m.mx + 0.5, m.my + 0.5])
    }

    /// Angle in radians of the major principal axis of the set pixels' coordinates, measured
    /// from +x towards +y (image coordinates, y down), in `(-pi/2, pi/2]`. `None` when empty;
    /// 0 for shapes without a preferred direction (a single pixel, a square, a disc).
    pub fn principal_angle(&self) -> Option<f64> {
        let m = Moments::of(self)?;
        // Eigenvector of the 2x2 covariance with the larger eigenvalue.
        let angle = 0.5 * (2.0 * m.cxy).atan2(m.cxx - m.cyy);
        // atan2 is in (-pi, pi], so half of it is already in (-pi/2, pi/2]; the guard keeps
        // a rounding -pi/2 on the documented side.
        Some(if angle <= -std::f64::consts::FRAC_PI_2 {
            angle + std::f64::consts::PI
        } else {
            angle
        })
    }

    /// Lengths of the principal semi-axes as standard deviations `[major, minor]` in pixels,
    /// `None` when empty.
    pub fn principal_axes(&self) -> Option<[f64; 2]> {
        let m = Moments::of(self)?;
        let tr = m.cxx + m.cyy;
        let det = m.cxx * m.cyy - m.cxy * m.cxy;
        let disc = (tr * tr / 4.0 - det).max(0.0).sqrt();
        let l1 = (tr / 2.0 + disc).max(0.0);
        let l2 = (tr / 2.0 - disc).max(0.0);
        Some([l1.sqrt(), l2.sqrt()])
    }

    /// Connected components of the set pixels, 8-connected if `eight` else 4-connected, each
    /// as a full-size mask, ordered by their first pixel in row-major order.
    pub fn components(&self, eight: bool) -> Vec<Mask> {
        let labels = self.label_components(eight);
        let mut out: Vec<Mask> = Vec::new();
        for (i, &l) in labels.iter().enumerate() {
            if l > 0 {
                let l = l as usize - 1;
                if l == out.len() {
                    out.push(Mask::new(self.width, self.height));
                }
                out[l].data[i] = 1;
            }
        }
        out
    }

    /// The component containing pixel `(x, y)`, `None` if that pixel is not set.
    pub fn component_at(&self, x: u32, y: u32, eight: bool) -> Option<Mask> {
        let start = self.index(x, y)?;
        if self.data[start] == 0 {
            return None;
        }
        let mut out = Mask::new(self.width, self.height);
        self.flood(start, eight, |i| self.data[i] != 0, &mut out.data);
        Some(out)
    }

    /// Label image: 0 for unset pixels, `1..=n` per component in row-major order of first pixel.
    pub fn label_components(&self, eight: bool) -> Vec<u32> {
        let mut labels = vec![0u32; self.data.len()];
        let mut next = 0u32;
        let mut queue = VecDeque::new();
        for start in 0..self.data.len() {
            if self.data[start] == 0 || labels[start] != 0 {
                continue;
            }
            next += 1;
            labels[start] = next;
            queue.push_back(start);
            while let Some(i) = queue.pop_front() {
                self.for_neighbours(i, eight, |j| {
                    if self.data[j] != 0 && labels[j] == 0 {
                        labels[j] = next;
                        queue.push_back(j);
                    }
                });
            }
        }
        labels
    }

    fn for_neighbours(&self, i: usize, eight: bool, mut f: impl FnMut(usize)) {
        let w = self.width as usize;
        let h = self.height as usize;
        let (x, y) = (i % w, i / w);
        let x_lo = x.saturating_sub(1);
        let x_hi = (x + 1).min(w - 1);
        let y_lo = y.saturating_sub(1);
        let y_hi = (y + 1).min(h - 1);
        for ny in y_lo..=y_hi {
            for nx in x_lo..=x_hi {
                if (nx == x && ny == y) || (!eight && nx != x && ny != y) {
                    continue;
                }
                f(ny * w + nx);
            }
        }
    }

    /// Marks in `out` every pixel reachable from `start` through pixels where `inside` holds.
    fn flood(&self, start: usize, eight: bool, inside: impl Fn(usize) -> bool, out: &mut [u8]) {
        let mut queue = VecDeque::from([start]);
        out[start] = 1;
        while let Some(i) = queue.pop_front() {
            self.for_neighbours(i, eight, |j| {
                if out[j] == 0 && inside(j) {
                    out[j] = 1;
                    queue.push_back(j);
                }
            });
        }
    }

    /// The largest connected component (ties: the first in row-major order), `None` if empty.
    pub fn largest_component(&self, eight: bool) -> Option<Mask> {
        let mut best: Option<Mask> = None;
        let mut best_area = 0;
        for c in self.components(eight) {
            let a = c.area();
            if a > best_area {
                best_area = a;
                best = Some(c);
            }
        }
        best
    }

    /// The `w x h` window whose top-left corner is `(x, y)` in this mask; the window may
    /// extend past the border (or start at negative coordinates), where it reads 0.
    pub fn crop(&self, x: i64, y: i64, w: u32, h: u32) -> Mask {
        let mut out = Mask::new(w, h);
        for oy in 0..h as i64 {
            let sy = y + oy;
            if sy < 0 || sy >= self.height as i64 {
                continue;
            }
            let x_lo = (-x).clamp(0, w as i64);
            let x_hi = (self.width as i64 - x).clamp(0, w as i64);
            if x_lo >= x_hi {
                continue;
            }
            let src = sy as usize * self.width as usize + (x + x_lo) as usize;
            let dst = oy as usize * w as usize + x_lo as usize;
            let n = (x_hi - x_lo) as usize;
            out.data[dst..dst + n].copy_from_slice(&self.data[src..src + n]);
        }
        out
    }

    /// Nearest-neighbour resize to `w x h`: output pixel `(x, y)` takes source pixel
    /// `floor((x + 0.5) * W / w)`, `floor((y + 0.5) * H / h)` (pixel-centre sampling, so
    /// an integer upscale then the inverse downscale gives back the original).
    pub fn resize(&self, w: u32, h: u32) -> Mask {
        if self.width == 0 || self.height == 0 {
            return Mask::new(w, h);
        }
        let xs: Vec<usize> = (0..w as u64)
            .map(|x| ((2 * x + 1) * self.width as u64 / (2 * w as u64)) as usize)
            .collect();
        let mut data = Vec::with_capacity(w as usize * h as usize);
        for y in 0..h as u64 {
            let sy = ((2 * y + 1) * self.height as u64 / (2 * h as u64)) as usize;
            let row = &self.data[sy * self.width as usize..][..self.width as usize];
            data.extend(xs.iter().map(|&sx| row[sx]));
        }
        Mask {
            width: w,
            height: h,
            data,
        }
    }

    /// ORs `other` into this mask with its top-left corner at `(x, y)`; the parts that fall
    /// outside this mask are clipped.
    pub fn paste(&mut self, other: &Mask, x: i64, y: i64) {
        for oy in 0..other.height as i64 {
            let dy = y + oy;
            if dy < 0 || dy >= self.height as i64 {
                continue;
            }
            let x_lo = (-x).clamp(0, other.width as i64);
            let x_hi = (self.width as i64 - x).clamp(0, other.width as i64);
            if x_lo >= x_hi {
                continue;
            }
            let src = oy as usize * other.width as usize + x_lo as usize;
            let dst = dy as usize * self.width as usize + (x + x_lo) as usize;
            let n = (x_hi - x_lo) as usize;
            for (d, s) in self.data[dst..dst + n]
                .iter_mut()
                .zip(&other.data[src..src + n])
            {
                *d |= *s;
            }
        }
    }

    /// Sets every unset pixel that is not 4-connected (through unset pixels) to the border,
    /// i.e. fills the holes of 8-connected foreground.
    pub fn fill_holes(&self) -> Mask {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut outside = vec![0u8; self.data.len()];
        let border = (0..w)
            .flat_map(|x| [x, (h.saturating_sub(1)) * w + x])
            .chain((0..h).flat_map(|y| [y * w, y * w + w.saturating_sub(1)]));
        if w > 0 && h > 0 {
            for i in border.collect::<Vec<_>>() {
                if self.data[i] == 0 && outside[i] == 0 {
                    self.flood(i, false, |j| self.data[j] == 0, &mut outside);
                }
            }
        }
        Mask {
            width: self.width,
            height: self.height,
            data: outside.iter().map(|&o| 1 - o).collect(),
        }
    }

    /// Pixel-wise OR with a mask of the same size.
    pub fn or(&self, other: &Mask) -> Result<Mask, MaskError> {
        self.zip_with(other, |a, b| a | b)
    }

    /// Pixel-wise AND with a mask of the same size.
    pub fn and(&self, other: &Mask) -> Result<Mask, MaskError> {
        self.zip_with(other, |a, b| a & b)
    }

    /// Pixels set here but not in `other` (same size).
    pub fn and_not(&self, other: &Mask) -> Result<Mask, MaskError> {
        self.zip_with(other, |a, b| a & (1 - b))
    }

    fn zip_with(&self, other: &Mask, f: impl Fn(u8, u8) -> u8) -> Result<Mask, MaskError> {
        if self.width != other.width || self.height != other.height {
            return Err(MaskError::SizeMismatch {
                a: [self.height, self.width],
                b: [other.height, other.width],
            });
        }
        Ok(Mask {
            width: self.width,
            height: self.height,
            data: self
                .data
                .iter()
                .zip(&other.data)
                .map(|(&a, &b)| f(a, b))
                .collect(),
        })
    }

    /// Column-major run lengths, starting with the (possibly empty) run of zeros, as
    /// pycocotools' `rleEncode`.
    pub fn to_runs(&self) -> Runs {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut counts = Vec::new();
        let mut prev = 0u8;
        let mut run = 0u32;
        for x in 0..w {
            for y in 0..h {
                let v = self.data[y * w + x];
                if v != prev {
                    counts.push(run);
                    run = 0;
                    prev = v;
                }
                run += 1;
            }
        }
        counts.push(run);
        Runs {
            height: self.height,
            width: self.width,
            counts,
        }
    }

    /// The compressed COCO RLE of this mask, byte-identical to pycocotools' `encode`.
    pub fn to_rle(&self) -> Rle {
        self.to_runs().to_rle()
    }

    /// Decodes a compressed COCO RLE.
    pub fn from_rle(rle: &Rle) -> Result<Mask, MaskError> {
        rle.to_runs()?.to_mask()
    }
}

/// First and second moments of a mask's pixel coordinates (pixel indices, not centres).
struct Moments {
    mx: f64,
    my: f64,
    cxx: f64,
    cyy: f64,
    cxy: f64,
}

impl Moments {
    fn of(mask: &Mask) -> Option<Moments> {
        // Integer sums are exact (a 65k x 65k mask still fits u128), so the covariance
        // does not suffer from cancellation for far-off-origin masks.
        let (mut n, mut sx, mut sy, mut sxx, mut syy, mut sxy) =
            (0u128, 0u128, 0u128, 0u128, 0u128, 0u128);
        for (y, row) in mask.rows().enumerate() {
            let y = y as u128;
            let (mut rn, mut rsx, mut rsxx) = (0u128, 0u128, 0u128);
            for (x, &v) in row.iter().enumerate() {
                if v != 0 {
                    let x = x as u128;
                    rn += 1;
                    rsx += x;
                    rsxx += x * x;
                }
            }
            n += rn;
            sx += rsx;
            sxx += rsxx;
            sy += rn * y;
            syy += rn * y * y;
            sxy += rsx * y;
        }
        if n == 0 {
            return None;
        }
        let nf = n as f64;
        let mx = sx as f64 / nf;
        let my = sy as f64 / nf;
        // Central moments from exact integers: n*sxx - sx^2 etc. are exact in i128 (or u128).
        let cxx = (n * sxx - sx * sx) as f64 / (nf * nf);
        let cyy = (n * syy - sy * sy) as f64 / (nf * nf);
        let cxy = ((n * sxy) as i128 - (sx * sy) as i128) as f64 / (nf * nf);
        Some(Moments {
            mx,
            my,
            cxx,
            cyy,
            cxy,
        })
    }
}

/// Compressed COCO RLE, `{"size": [h, w], "counts": "..."}` with the exact string
/// pycocotools writes. Deserialisation also accepts uncompressed `counts` (a list of run
/// lengths, as COCO uses for crowd regions) and compresses it.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "RleRepr")]
pub struct Rle {
    /// `[height, width]`.
    pub size: [u32; 2],
    /// pycocotools' compressed counts string.
    pub counts: String,
}

#[derive(Deserialize)]
struct RleRepr {
    size: [u32; 2],
    counts: CountsRepr,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum CountsRepr {
    Compressed(String),
    Runs(Vec<u32>),
}

impl TryFrom<RleRepr> for Rle {
    type Error = MaskError;

    fn try_from(r: RleRepr) -> Result<Rle, MaskError> {
        match r.counts {
            CountsRepr::Compressed(counts) => Ok(Rle {
                size: r.size,
                counts,
            }),
            CountsRepr::Runs(counts) => {
                let runs = Runs::new(r.size[0], r.size[1], counts)?;
                Ok(runs.to_rle())
            }
        }
    }
}

impl Rle {
    /// The RLE of an all-zero `h x w` mask, without building the mask.
    pub fn empty(height: u32, width: u32) -> Rle {
        Runs {
            height,
            width,
            counts: vec![height * width],
        }
        .to_rle()
    }

    /// Mask height (`size[0]`).
    pub fn height(&self) -> u32 {
        self.size[0]
    }

    /// Mask width (`size[1]`).
    pub fn width(&self) -> u32 {
        self.size[1]
    }

    /// Decoded run lengths, checked against `size`.
    pub fn to_runs(&self) -> Result<Runs, MaskError> {
        let counts = decode_counts(&self.counts)?;
        Runs::new(self.size[0], self.size[1], counts)
    }

    /// Number of set pixels; errors if the counts string is invalid.
    pub fn area(&self) -> Result<u64, MaskError> {
        Ok(self.to_runs()?.area())
    }

    /// COCO bbox `[x, y, w, h]`, `None` when empty.
    pub fn bbox(&self) -> Result<Option<[f64; 4]>, MaskError> {
        Ok(self.to_runs()?.bbox())
    }

    /// Mask IoU computed on the runs (no rasterisation); sizes must match.
    pub fn iou(&self, other: &Rle) -> Result<f64, MaskError> {
        self.to_runs()?.iou(&other.to_runs()?)
    }
}

/// Decoded column-major run lengths `counts` of an `h x w` mask; `counts[0]` is the run of
/// zeros (possibly 0), then alternating ones and zeros, summing to `h * w`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Runs {
    /// Mask height.
    pub height: u32,
    /// Mask width.
    pub width: u32,
    /// Run lengths.
    pub counts: Vec<u32>,
}

impl Runs {
    /// Checked constructor: the runs must sum to `height * width`.
    pub fn new(height: u32, width: u32, counts: Vec<u32>) -> Result<Runs, MaskError> {
        let got: u64 = counts.iter().map(|&c| u64::from(c)).sum();
        let expected = u64::from(height) * u64::from(width);
        if got != expected {
            return Err(MaskError::RunTotal {
                height,
                width,
                expected,
                got,
            });
        }
        Ok(Runs {
            height,
            width,
            counts,
        })
    }

    /// Number of set pixels (sum of the odd-indexed runs).
    pub fn area(&self) -> u64 {
        self.counts
            .iter()
            .skip(1)
            .step_by(2)
            .map(|&c| u64::from(c))
            .sum()
    }

    /// COCO bbox `[x, y, w, h]` of the set pixels, `None` when empty.
    pub fn bbox(&self) -> Option<[f64; 4]> {
        let h = u64::from(self.height);
        if h == 0 {
            return None;
        }
        let (mut x0, mut y0, mut x1, mut y1) = (u64::MAX, u64::MAX, 0u64, 0u64);
        let mut pos = 0u64;
        for (i, &c) in self.counts.iter().enumerate() {
            let c = u64::from(c);
            if i % 2 == 1 && c > 0 {
                let (start, end) = (pos, pos + c - 1);
                let (xs, ys) = (start / h, start % h);
                let (xe, ye) = (end / h, end % h);
                x0 = x0.min(xs);
                x1 = x1.max(xe + 1);
                if xs == xe {
                    y0 = y0.min(ys);
                    y1 = y1.max(ye + 1);
                } else {
                    // The run wraps over a column boundary, so it covers the full height.
                    y0 = 0;
                    y1 = h;
                }
            }
            pos += c;
        }
        (x0 != u64::MAX).then(|| [x0 as f64, y0 as f64, (x1 - x0) as f64, (y1 - y0) as f64])
    }

    /// Number of pixels set in both; sizes must match.
    pub fn intersection(&self, other: &Runs) -> Result<u64, MaskError> {
        if self.height != other.height || self.width != other.width {
            return Err(MaskError::SizeMismatch {
                a: [self.height, self.width],
                b: [other.height, other.width],
            });
        }
        // Walk both run lists together, as pycocotools' rleIou does.
        let (a, b) = (&self.counts, &other.counts);
        let (mut i, mut j) = (0usize, 0usize);
        let (mut ra, mut rb) = (0u64, 0u64); // remaining length of the current runs
        let mut inter = 0u64;
        if let (Some(&ca), Some(&cb)) = (a.first(), b.first()) {
            ra = u64::from(ca);
            rb = u64::from(cb);
        }
        while i < a.len() && j < b.len() {
            let step = ra.min(rb);
            if i % 2 == 1 && j % 2 == 1 {
                inter += step;
            }
            ra -= step;
            rb -= step;
            if ra == 0 {
                i += 1;
                ra = a.get(i).map_or(0, |&c| u64::from(c));
            }
            if rb == 0 {
                j += 1;
                rb = b.get(j).map_or(0, |&c| u64::from(c));
            }
        }
        Ok(inter)
    }

    /// Intersection over union (0 when both are empty); sizes must match.
    pub fn iou(&self, other: &Runs) -> Result<f64, MaskError> {
        let i = self.intersection(other)?;
        let u = self.area() + other.area() - i;
        Ok(if u == 0 { 0.0 } else { i as f64 / u as f64 })
    }

    /// Rasterises the runs.
    pub fn to_mask(&self) -> Result<Mask, MaskError> {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut mask = Mask::new(self.width, self.height);
        let mut pos = 0usize;
        for (i, &c) in self.counts.iter().enumerate() {
            let c = c as usize;
            if i % 2 == 1 {
                for p in pos..pos + c {
                    // Column-major position p is pixel (p / h, p % h).
                    mask.data[(p % h) * w + p / h] = 1;
                }
            }
            pos += c;
        }
        if pos != w * h {
            return Err(MaskError::RunTotal {
                height: self.height,
                width: self.width,
                expected: (w * h) as u64,
                got: pos as u64,
            });
        }
        Ok(mask)
    }

    /// Compresses to the pycocotools counts string.
    pub fn to_rle(&self) -> Rle {
        Rle {
            size: [self.height, self.width],
            counts: encode_counts(&self.counts),
        }
    }
}

/// pycocotools' `rleToString`: each count (minus the count two before it, from the fourth
/// on) as little-endian 5-bit groups with a continuation bit 0x20, offset by 48 ('0').
pub fn encode_counts(counts: &[u32]) -> String {
    let mut s = String::with_capacity(counts.len() * 2);
    for (i, &c) in counts.iter().enumerate() {
        let mut x = i64::from(c);
        if i > 2 {
            x -= i64::from(counts[i - 2]);
        }
        loop {
            let mut ch = (x & 0x1f) as u8;
            x >>= 5; // arithmetic shift, as in C for negative deltas
            let more = if ch & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                ch |= 0x20;
            }
            s.push(char::from(ch + 48));
            if !more {
                break;
            }
        }
    }
    s
}

/// pycocotools' `rleFrString`, with validation (characters in `'0'..='o'`, no dangling
/// continuation, no negative or overflowing counts).
pub fn decode_counts(s: &str) -> Result<Vec<u32>, MaskError> {
    let bytes = s.as_bytes();
    let mut counts: Vec<u32> = Vec::with_capacity(bytes.len());
    let mut p = 0;
    while p < bytes.len() {
        let mut x: i64 = 0;
        let mut k = 0u32;
        loop {
            let Some(&b) = bytes.get(p) else {
                return Err(MaskError::BadCounts(format!(
                    "string ends inside a count at byte {p}"
                )));
            };
            if !(48..48 + 64).contains(&b) {
                return Err(MaskError::BadCounts(format!(
                    "byte {b:#04x} at {p} is outside '0'..='o'"
                )));
            }
            if k >= 12 {
                return Err(MaskError::BadCounts(format!("count too long at byte {p}")));
            }
            let c = i64::from(b - 48);
            x |= (c & 0x1f) << (5 * k);
            p += 1;
            k += 1;
            if c & 0x20 == 0 {
                if c & 0x10 != 0 {
                    x |= -1i64 << (5 * k);
                }
                break;
            }
        }
        let m = counts.len();
        if m > 2 {
            x += i64::from(counts[m - 2]);
        }
        let c = u32::try_from(x).map_err(|_| {
            MaskError::BadCounts(format!("count {m} decodes to {x}, outside 0..2^32"))
        })?;
        counts.push(c);
    }
    Ok(counts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn mask_from_rows(rows: &[&str]) -> Mask {
        let h = rows.len() as u32;
        let w = rows.first().map_or(0, |r| r.len()) as u32;
        let data = rows
            .iter()
            .flat_map(|r| r.bytes().map(|b| u8::from(b == b'#')))
            .collect();
        Mask::from_vec(w, h, data).unwrap()
    }

    #[test]
    fn from_vec_checks_length_and_values() {
        assert!(matches!(
            Mask::from_vec(2, 2, vec![0; 3]),
            Err(MaskError::DataLength { .. })
        ));
        assert!(matches!(
            Mask::from_vec(2, 1, vec![0, 2]),
            Err(MaskError::NotBinary { value: 2, index: 1 })
        ));
        assert!(Mask::from_vec(0, 0, vec![]).is_ok());
    }

    #[test]
    fn get_set_and_out_of_bounds() {
        let mut m = Mask::new(3, 2);
        m.set(2, 1, true);
        m.set(5, 5, true); // ignored
        assert!(m.get(2, 1));
        assert!(!m.get(1, 1));
        assert!(!m.get(9, 0));
        assert_eq!(m.data(), &[0, 0, 0, 0, 0, 1]);
        assert_eq!(m.area(), 1);
    }

    #[test]
    fn bbox_and_centroid() {
        let m = mask_from_rows(&["....", ".##.", ".#..", "...."]);
        assert_eq!(m.bbox(), Some([1.0, 1.0, 2.0, 2.0]));
        let c = m.centroid().unwrap();
        assert!((c[0] - (1.0 + 2.0 + 1.0) / 3.0 - 0.5).abs() < 1e-12);
        assert!((c[1] - (1.0 + 1.0 + 2.0) / 3.0 - 0.5).abs() < 1e-12);
        assert_eq!(Mask::new(4, 4).bbox(), None);
        assert_eq!(Mask::new(4, 4).centroid(), None);
        assert_eq!(m.to_runs().bbox(), m.bbox());
    }

    #[test]
    fn principal_angle_of_lines() {
        let horizontal = Mask::from_fn(20, 20, |_, y| y == 5);
        assert!(horizontal.principal_angle().unwrap().abs() < 1e-12);
        let vertical = Mask::from_fn(20, 20, |x, _| x == 5);
        let a = vertical.principal_angle().unwrap();
        assert!((a - std::f64::consts::FRAC_PI_2).abs() < 1e-12, "{a}");
        // y down: the diagonal x == y goes towards +x and +y, i.e. +45 degrees.
        let diag = Mask::from_fn(20, 20, |x, y| x == y);
        let a = diag.principal_angle().unwrap();
        assert!((a - std::f64::consts::FRAC_PI_4).abs() < 1e-12, "{a}");
        let anti = Mask::from_fn(20, 20, |x, y| x + y == 19);
        let a = anti.principal_angle().unwrap();
        assert!((a + std::f64::consts::FRAC_PI_4).abs() < 1e-12, "{a}");
        let square = Mask::from_fn(20, 20, |x, y| (5..10).contains(&x) && (5..10).contains(&y));
        assert_eq!(square.principal_angle(), Some(0.0));
        let axes = Mask::from_fn(40, 40, |x, y| (5..35).contains(&x) && (18..22).contains(&y))
            .principal_axes()
            .unwrap();
        assert!(axes[0] > axes[1] * 5.0);
    }

    #[test]
    fn components_four_and_eight() {
        let m = mask_from_rows(&["#..#", ".#..", "...#", "##.#"]);
        let four = m.components(false);
        assert_eq!(four.len(), 5);
        assert_eq!(four.iter().map(Mask::area).sum::<u64>(), m.area());
        assert!(four[0].get(0, 0));
        let eight = m.components(true);
        // {(0,0),(1,1)}, {(3,0)}, {(3,2),(3,3)}, {(0,3),(1,3)}
        assert_eq!(eight.len(), 4);
        assert_eq!(eight[0].area(), 2);
        assert_eq!(m.largest_component(true).unwrap().area(), 2);
        assert_eq!(m.component_at(3, 3, false).unwrap().area(), 2);
        assert!(m.component_at(2, 2, false).is_none());
        assert!(Mask::new(3, 3).components(true).is_empty());
    }

    #[test]
    fn fill_holes_fills_only_enclosed() {
        let m = mask_from_rows(&["#####.", "#..#..", "#####.", "......"]);
        let f = m.fill_holes();
        assert_eq!(f.area(), m.area() + 2);
        assert!(f.get(1, 1) && f.get(2, 1));
        assert!(!f.get(4, 1));
        // A hole touching the border through a diagonal gap is still enclosed for 4-connected
        // background.
        let d = mask_from_rows(&[".#.", "#.#", ".#."]);
        assert!(d.fill_holes().get(1, 1));
        assert_eq!(Mask::new(0, 0).fill_holes(), Mask::new(0, 0));
    }

    #[test]
    fn crop_paste_resize() {
        let m = mask_from_rows(&["##..", "##..", "....", "...#"]);
        let c = m.crop(-1, -1, 3, 3);
        assert_eq!(c, mask_from_rows(&["...", ".##", ".##"]));
        let c = m.crop(3, 3, 2, 2);
        assert_eq!(c, mask_from_rows(&["#.", ".."]));
        assert_eq!(m.crop(10, 10, 2, 2).area(), 0);
        let mut big = Mask::new(4, 4);
        big.paste(&mask_from_rows(&["##", "##"]), 3, -1);
        assert_eq!(big, mask_from_rows(&["...#", "....", "....", "...."]));
        let up = m.resize(8, 8);
        assert_eq!(up.area(), m.area() * 4);
        assert_eq!(up.resize(4, 4), m);
        assert_eq!(Mask::new(0, 3).resize(2, 2), Mask::new(2, 2));
    }

    #[test]
    fn iou_counts() {
        let a = mask_from_rows(&["##..", "##.."]);
        let b = mask_from_rows(&[".##.", ".##."]);
        assert_eq!(a.intersection(&b), 2);
        assert_eq!(a.union(&b), 6);
        assert!((a.iou(&b) - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(Mask::new(3, 3).iou(&Mask::new(3, 3)), 0.0);
        let (ra, rb) = (a.to_runs(), b.to_runs());
        assert_eq!(ra.intersection(&rb).unwrap(), 2);
        assert!(ra.intersection(&Mask::new(3, 2).to_runs()).is_err());
    }

    #[test]
    fn rle_known_strings() {
        // Computed by hand with the pycocotools algorithm; the pycocotools fixtures in
        // tests/rle_fixtures.rs cover many more.
        assert_eq!(Rle::empty(0, 0).counts, "0");
        assert_eq!(Mask::new(2, 2).to_rle().counts, "4");
        let full = Mask::from_vec(2, 2, vec![1; 4]).unwrap();
        assert_eq!(full.to_rle().counts, "04");
        assert_eq!(full.to_rle().size, [2, 2]);
    }

    #[test]
    fn rle_rejects_garbage() {
        assert!(decode_counts("0p").is_err()); // 'p' is past 'o'
        assert!(decode_counts("P").is_err()); // dangling continuation bit
        assert!(decode_counts("0 ").is_err());
        let bad = Rle {
            size: [2, 2],
            counts: "5".into(),
        };
        assert!(matches!(
            Mask::from_rle(&bad),
            Err(MaskError::RunTotal { .. })
        ));
        // "115M": the fourth count is the delta -3 against counts[1] = 1, i.e. negative.
        assert!(matches!(
            decode_counts("115M"),
            Err(MaskError::BadCounts(_))
        ));
        assert_eq!(decode_counts("115").unwrap(), vec![1, 1, 5]);
    }

    #[test]
    fn rle_serde_accepts_uncompressed() {
        let r: Rle = serde_json::from_str(r#"{"size":[2,2],"counts":[1,2,1]}"#).unwrap();
        let m = Mask::from_rle(&r).unwrap();
        // column-major: (0,0)=0, (0,1)=1, (1,0)=1, (1,1)=0
        assert_eq!(m.data(), &[0, 1, 1, 0]);
        let s = serde_json::to_string(&r).unwrap();
        assert_eq!(s, format!(r#"{{"size":[2,2],"counts":"{}"}}"#, r.counts));
        assert!(serde_json::from_str::<Rle>(r#"{"size":[2,2],"counts":[1,2]}"#).is_err());
    }

    fn arb_mask() -> impl Strategy<Value = Mask> {
        (0u32..12, 0u32..12, any::<u64>(), 0u8..4).prop_map(|(w, h, seed, density)| {
            // Small deterministic generator so shrinking stays meaningful; density picks
            // sparse, half, dense or long-run patterns.
            let mut s = seed | 1;
            Mask::from_fn(w, h, |x, y| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                match density {
                    0 => s.is_multiple_of(7),
                    1 => s.is_multiple_of(2),
                    2 => !s.is_multiple_of(7),
                    _ => (x / 3 + y / 5) % 2 == 0,
                }
            })
        })
    }

    proptest! {
        #[test]
        fn prop_rle_round_trip(m in arb_mask()) {
            let rle = m.to_rle();
            prop_assert_eq!(rle.size, [m.height(), m.width()]);
            let back = Mask::from_rle(&rle).unwrap();
            prop_assert_eq!(&back, &m);
            prop_assert_eq!(rle.area().unwrap(), m.area());
            prop_assert_eq!(rle.bbox().unwrap(), m.bbox());
            let json = serde_json::to_string(&rle).unwrap();
            let rle2: Rle = serde_json::from_str(&json).unwrap();
            prop_assert_eq!(rle2, rle);
        }

        #[test]
        fn prop_counts_round_trip(counts in proptest::collection::vec(0u32..100_000, 0..40)) {
            prop_assert_eq!(decode_counts(&encode_counts(&counts)).unwrap(), counts);
        }

        #[test]
        fn prop_iou_symmetric_bounded(a in arb_mask(), seed in any::<u64>()) {
            let b = arb_mask_like(&a, seed);
            let iou = a.iou(&b);
            prop_assert!((0.0..=1.0).contains(&iou));
            prop_assert_eq!(iou, b.iou(&a));
            let runs = a.to_runs().iou(&b.to_runs()).unwrap();
            prop_assert!((runs - iou).abs() < 1e-12);
            if !a.is_empty() {
                prop_assert_eq!(a.iou(&a), 1.0);
            }
        }

        #[test]
        fn prop_crop_resize_shapes(m in arb_mask(), x in -15i64..15, y in -15i64..15,
                                   w in 0u32..20, h in 0u32..20) {
            let c = m.crop(x, y, w, h);
            prop_assert_eq!((c.width(), c.height()), (w, h));
            prop_assert!(c.area() <= m.area());
            let r = m.resize(w, h);
            prop_assert_eq!((r.width(), r.height()), (w, h));
            // Cropping then pasting back restores the covered part.
            let mut back = Mask::new(m.width(), m.height());
            back.paste(&c, x, y);
            prop_assert_eq!(back.intersection(&m), c.area());
            // Integer upscale is exact and reversible.
            let up = m.resize(m.width() * 2, m.height() * 3);
            prop_assert_eq!(up.area(), m.area() * 6);
            prop_assert_eq!(up.resize(m.width(), m.height()), m.clone());
        }

        #[test]
        fn prop_components_partition(m in arb_mask(), eight in any::<bool>()) {
            let comps = m.components(eight);
            let mut acc = Mask::new(m.width(), m.height());
            for c in &comps {
                prop_assert_eq!(acc.intersection(c), 0);
                acc.paste(c, 0, 0);
            }
            prop_assert_eq!(acc, m.clone());
            let filled = m.fill_holes();
            prop_assert_eq!(filled.intersection(&m), m.area());
            prop_assert_eq!(filled.fill_holes(), filled);
        }
    }

    fn arb_mask_like(a: &Mask, seed: u64) -> Mask {
        let mut s = seed | 1;
        Mask::from_fn(a.width(), a.height(), |_, _| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33).is_multiple_of(3)
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]
        /// Fuzz of RLE decoding (hostile COCO files, stored rows): any counts string, in
        /// or out of the alphabet, with any small size decodes to a mask of that size or
        /// fails with an error; never a panic.
        #[test]
        fn prop_any_rle_decodes_or_errs(counts in "[0-o]{0,40}|.{0,40}", h in 0u32..48, w in 0u32..48) {
            let rle = Rle { size: [h, w], counts };
            if let Ok(m) = Mask::from_rle(&rle) {
                prop_assert_eq!((m.width(), m.height()), (w, h));
                prop_assert_eq!(rle.area().unwrap(), m.area());
            }
            let _ = rle.bbox();
            let _ = serde_json::from_str::<Rle>(&serde_json::to_string(&rle).unwrap());
        }
    }
}
