//! Binary image operations on a window bitmap: morphology, connected components and hole
//! filling. Kept separate from the labeling policy (`label/mod.rs`) so each operation can be
//! tested on hand-made bitmaps.
//!
//! A [`Bitmap`] is row-major, one byte per pixel (0 or 1). Pixels outside the bitmap count as
//! background for every operation: an object cut by the window edge erodes from that edge,
//! which is what we want for a window that is only a crop of the scene.

/// A row-major binary image (0/1 bytes).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Bitmap {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `width * height` bytes, 0 or 1.
    pub data: Vec<u8>,
}

impl Bitmap {
    /// An all-background bitmap.
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0; width * height],
        }
    }

    /// Number of foreground pixels.
    pub fn area(&self) -> u64 {
        self.data.iter().map(|&v| u64::from(v)).sum()
    }

    /// Foreground at (x, y).
    pub fn get(&self, x: usize, y: usize) -> bool {
        self.data[y * self.width + x] != 0
    }
}

/// Sliding box filter of radius `r` along rows then columns. `keep(count, full)` decides whether
/// the output pixel is foreground given how many foreground pixels the (2r+1)-long run holds.
/// The square structuring element is separable, so erosion/dilation cost O(pixels) whatever r.
fn box_pass(src: &Bitmap, r: usize, keep: impl Fn(usize, usize) -> bool + Copy) -> Bitmap {
    if r == 0 {
        return src.clone();
    }
    let (w, h) = (src.width, src.height);
    let full = 2 * r + 1;
    let mut rows = Bitmap::new(w, h);
    for y in 0..h {
        let row = &src.data[y * w..(y + 1) * w];
        // count of row[x-r ..= x+r] clipped to the row
        let mut count: usize = row[..r.min(w)].iter().map(|&v| v as usize).sum();
        for x in 0..w {
            if x + r < w {
                count += row[x + r] as usize;
            }
            if x > r {
                count -= row[x - r - 1] as usize;
            }
            rows.data[y * w + x] = u8::from(keep(count, full));
        }
    }
    let mut out = Bitmap::new(w, h);
    for x in 0..w {
        let mut count: usize = (0..r.min(h)).map(|y| rows.data[y * w + x] as usize).sum();
        for y in 0..h {
            if y + r < h {
                count += rows.data[(y + r) * w + x] as usize;
            }
            if y > r {
                count -= rows.data[(y - r - 1) * w + x] as usize;
            }
            out.data[y * w + x] = u8::from(keep(count, full));
        }
    }
    out
}

/// Erosion with a (2r+1)² square.
pub fn erode(src: &Bitmap, r: usize) -> Bitmap {
    box_pass(src, r, |count, full| count == full)
}

/// Dilation with a (2r+1)² square.
pub fn dilate(src: &Bitmap, r: usize) -> Bitmap {
    box_pass(src, r, |count, _| count > 0)
}

/// Opening (erode, dilate): removes specks narrower than 2r+1 (sensor noise).
pub fn open(src: &Bitmap, r: usize) -> Bitmap {
    dilate(&erode(src, r), r)
}

/// Closing (dilate, erode): bridges gaps narrower than 2r+1 (object texture that matches the
/// background for a few pixels).
///
/// The dilation runs on a bitmap padded by r so that closing does not shave foreground at the
/// window edge (which a plain erode after dilate would do).
pub fn close(src: &Bitmap, r: usize) -> Bitmap {
    if r == 0 {
        return src.clone();
    }
    let (w, h) = (src.width, src.height);
    let (pw, ph) = (w + 2 * r, h + 2 * r);
    let mut padded = Bitmap::new(pw, ph);
    for y in 0..h {
        padded.data[(y + r) * pw + r..(y + r) * pw + r + w]
            .copy_from_slice(&src.data[y * w..(y + 1) * w]);
    }
    // Replicate the edge rows/cols so the erosion sees the same foreground outside the window.
    for y in 0..ph {
        let sy = y.saturating_sub(r).min(h - 1);
        for x in 0..pw {
            let sx = x.saturating_sub(r).min(w - 1);
            if y < r || y >= h + r || x < r || x >= w + r {
                padded.data[y * pw + x] = src.data[sy * w + sx];
            }
        }
    }
    let closed = erode(&dilate(&padded, r), r);
    let mut out = Bitmap::new(w, h);
    for y in 0..h {
        out.data[y * w..(y + 1) * w]
            .copy_from_slice(&closed.data[(y + r) * pw + r..(y + r) * pw + r + w]);
    }
    out
}

/// One connected component found by [`components`].
#[derive(Debug, Clone)]
pub struct Component {
    /// Linear indices (y * width + x) of its pixels.
    pub pixels: Vec<u32>,
    /// Smallest squared distance from one of its pixels to the query point.
    pub dist2_to_point: f64,
    /// Whether it contains the query point's pixel.
    pub contains_point: bool,
}

/// Connected components of the foreground (8- or 4-connected), each with its distance to
/// `point` (window coordinates, pixel centres at +0.5).
pub fn components(src: &Bitmap, eight: bool, point: [f64; 2]) -> Vec<Component> {
    let (w, h) = (src.width, src.height);
    let mut seen = vec![false; w * h];
    let mut out = Vec::new();
    let mut stack: Vec<u32> = Vec::new();
    let px = point[0].floor();
    let py = point[1].floor();
    for start in 0..w * h {
        if src.data[start] == 0 || seen[start] {
            continue;
        }
        let mut comp = Component {
            pixels: Vec::new(),
            dist2_to_point: f64::INFINITY,
            contains_point: false,
        };
        seen[start] = true;
        stack.push(start as u32);
        while let Some(i) = stack.pop() {
            let i = i as usize;
            let (x, y) = (i % w, i / w);
            comp.pixels.push(i as u32);
            let dx = x as f64 + 0.5 - point[0];
            let dy = y as f64 + 0.5 - point[1];
            comp.dist2_to_point = comp.dist2_to_point.min(dx * dx + dy * dy);
            if x as f64 == px && y as f64 == py {
                comp.contains_point = true;
            }
            let x0 = x.saturating_sub(1);
            let y0 = y.saturating_sub(1);
            let x1 = (x + 1).min(w - 1);
            let y1 = (y + 1).min(h - 1);
            for ny in y0..=y1 {
                for nx in x0..=x1 {
                    if !eight && nx != x && ny != y {
                        continue;
                    }
                    let j = ny * w + nx;
                    if src.data[j] != 0 && !seen[j] {
                        seen[j] = true;
                        stack.push(j as u32);
                    }
                }
            }
        }
        out.push(comp);
    }
    out
}

/// Fill the holes of `src`: background regions not 4-connected to the bitmap border become
/// foreground. (Background is 4-connected so that an 8-connected outline encloses its hole.)
pub fn fill_holes(src: &Bitmap) -> Bitmap {
    let (w, h) = (src.width, src.height);
    let mut outside = vec![false; w * h];
    let mut stack: Vec<usize> = Vec::new();
    let seed = |i: usize, outside: &mut [bool], stack: &mut Vec<usize>| {
        if src.data[i] == 0 && !outside[i] {
            outside[i] = true;
            stack.push(i);
        }
    };
    for x in 0..w {
        seed(x, &mut outside, &mut stack);
        seed((h - 1) * w + x, &mut outside, &mut stack);
    }
    for y in 0..h {
        seed(y * w, &mut outside, &mut stack);
        seed(y * w + w - 1, &mut outside, &mut stack);
    }
    while let Some(i) = stack.pop() {
        let (x, y) = (i % w, i / w);
        if x > 0 {
            seed(i - 1, &mut outside, &mut stack);
        }
        if x + 1 < w {
            seed(i + 1, &mut outside, &mut stack);
        }
        if y > 0 {
            seed(i - w, &mut outside, &mut stack);
        }
        if y + 1 < h {
            seed(i + w, &mut outside, &mut stack);
        }
    }
    Bitmap {
        width: w,
        height: h,
        data: outside.iter().map(|&o| u8::from(!o)).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rect(w: usize, h: usize, x0: usize, y0: usize, x1: usize, y1: usize) -> Bitmap {
        let mut b = Bitmap::new(w, h);
        for y in y0..y1 {
            for x in x0..x1 {
                b.data[y * w + x] = 1;
            }
        }
        b
    }

    #[test]
    fn open_removes_specks_and_keeps_blocks() {
        let mut b = rect(20, 20, 5, 5, 15, 15);
        b.data[2 * 20 + 2] = 1; // isolated speck
        let o = open(&b, 1);
        assert!(!o.get(2, 2));
        assert_eq!(o.area(), 100);
    }

    #[test]
    fn erode_dilate_are_square() {
        let b = rect(9, 9, 4, 4, 5, 5);
        assert_eq!(dilate(&b, 2).area(), 25);
        assert_eq!(erode(&dilate(&b, 2), 2).area(), 1);
    }

    #[test]
    fn close_bridges_gap_and_keeps_edge() {
        // two blocks separated by a 2-pixel gap, the left one touching the window edge
        let mut b = rect(20, 10, 0, 2, 8, 8);
        let c = rect(20, 10, 10, 2, 18, 8);
        for (d, s) in b.data.iter_mut().zip(c.data) {
            *d |= s;
        }
        let closed = close(&b, 1);
        assert!(closed.get(8, 5) && closed.get(9, 5));
        assert!(closed.get(0, 2), "closing must not shave the window edge");
        assert_eq!(components(&closed, true, [0.0, 0.0]).len(), 1);
    }

    #[test]
    fn components_distance_and_containment() {
        let mut b = rect(30, 30, 2, 2, 6, 6);
        let other = rect(30, 30, 20, 20, 25, 25);
        for (d, s) in b.data.iter_mut().zip(other.data) {
            *d |= s;
        }
        let comps = components(&b, true, [22.5, 22.5]);
        assert_eq!(comps.len(), 2);
        let inside: Vec<_> = comps.iter().filter(|c| c.contains_point).collect();
        assert_eq!(inside.len(), 1);
        assert_eq!(inside[0].pixels.len(), 25);
        assert_eq!(inside[0].dist2_to_point, 0.0);
        let far = comps.iter().find(|c| !c.contains_point).unwrap();
        // nearest pixel (5,5) centre (5.5,5.5) to (22.5,22.5): 17² * 2
        assert!((far.dist2_to_point - 578.0).abs() < 1e-9);
    }

    #[test]
    fn diagonal_neighbours_only_join_when_eight_connected() {
        let mut b = Bitmap::new(4, 4);
        b.data[0] = 1;
        b.data[5] = 1;
        assert_eq!(components(&b, true, [0.0, 0.0]).len(), 1);
        assert_eq!(components(&b, false, [0.0, 0.0]).len(), 2);
    }

    #[test]
    fn fill_holes_fills_enclosed_not_open_regions() {
        let mut ring = rect(12, 12, 2, 2, 10, 10);
        for y in 4..8 {
            for x in 4..8 {
                ring.data[y * 12 + x] = 0;
            }
        }
        assert_eq!(fill_holes(&ring).area(), 64);
        // a "U" open to the border is not a hole
        let mut u = rect(12, 12, 2, 0, 10, 10);
        for y in 0..8 {
            for x in 4..8 {
                u.data[y * 12 + x] = 0;
            }
        }
        assert_eq!(fill_holes(&u).area(), u.area());
    }
}
