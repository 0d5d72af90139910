//! Binary image operations of the labeler on a window mask (proto's [`Mask`], the one
//! binary-mask type of the project): morphology, and connected components with their
//! distance to the pick or place point. Hole filling and component labelling are `Mask`'s
//! own. Kept separate from the labeling policy (`label/mod.rs`) so each operation can be
//! tested on hand-made masks.
//!
//! Pixels outside the mask count as background for every operation: an object cut by the
//! window edge erodes from that edge, which is what we want for a window that is only a crop
//! of the scene.

use commonfate_proto::mask::Mask;

/// `data` (row-major 0/1 bytes of a `width`×`height` image) as a mask.
fn mask(width: usize, height: usize, data: Vec<u8>) -> Mask {
    Mask::from_vec(width as u32, height as u32, data)
        .expect("0/1 bytes of the mask's own size: this is a bug")
}

/// Sliding box filter of radius `r` along rows then columns. `keep(count, full)` decides whether
/// the output pixel is foreground given how many foreground pixels the (2r+1)-long run holds.
/// The square structuring element is separable, so erosion/dilation cost O(pixels) whatever r.
fn box_pass(src: &Mask, r: usize, keep: impl Fn(usize, usize) -> bool + Copy) -> Mask {
    if r == 0 {
        return src.clone();
    }
    let (w, h) = (src.width() as usize, src.height() as usize);
    let full = 2 * r + 1;
    let src = src.data();
    let mut rows = vec![0u8; w * h];
    for y in 0..h {
        let row = &src[y * w..(y + 1) * w];
        // count of row[x-r ..= x+r] clipped to the row
        let mut count: usize = row[..r.min(w)].iter().map(|&v| v as usize).sum();
        for x in 0..w {
            if x + r < w {
                count += row[x + r] as usize;
            }
            if x > r {
                count -= row[x - r - 1] as usize;
            }
            rows[y * w + x] = u8::from(keep(count, full));
        }
    }
    let mut out = vec![0u8; w * h];
    for x in 0..w {
        let mut count: usize = (0..r.min(h)).map(|y| rows[y * w + x] as usize).sum();
        for y in 0..h {
            if y + r < h {
                count += rows[(y + r) * w + x] as usize;
            }
            if y > r {
                count -= rows[(y - r - 1) * w + x] as usize;
            }
            out[y * w + x] = u8::from(keep(count, full));
        }
    }
    mask(w, h, out)
}

/// Erosion with a (2r+1)² square.
pub fn erode(src: &Mask, r: usize) -> Mask {
    box_pass(src, r, |count, full| count == full)
}

/// Dilation with a (2r+1)² square.
pub fn dilate(src: &Mask, r: usize) -> Mask {
    box_pass(src, r, |count, _| count > 0)
}

/// Opening (erode, dilate): removes specks narrower than 2r+1 (sensor noise).
pub fn open(src: &Mask, r: usize) -> Mask {
    dilate(&erode(src, r), r)
}

/// Closing (dilate, erode): bridges gaps narrower than 2r+1 (object texture that matches the
/// background for a few pixels).
///
/// The dilation runs on a bitmap padded by r so that closing does not shave foreground at the
/// window edge (which a plain erode after dilate would do).
pub fn close(src: &Mask, r: usize) -> Mask {
    if r == 0 {
        return src.clone();
    }
    let (w, h) = (src.width() as usize, src.height() as usize);
    let data = src.data();
    let (pw, ph) = (w + 2 * r, h + 2 * r);
    let mut padded = vec![0u8; pw * ph];
    for y in 0..h {
        padded[(y + r) * pw + r..(y + r) * pw + r + w].copy_from_slice(&data[y * w..(y + 1) * w]);
    }
    // Replicate the edge rows/cols so the erosion sees the same foreground outside the window.
    for y in 0..ph {
        let sy = y.saturating_sub(r).min(h - 1);
        for x in 0..pw {
            let sx = x.saturating_sub(r).min(w - 1);
            if y < r || y >= h + r || x < r || x >= w + r {
                padded[y * pw + x] = data[sy * w + sx];
            }
        }
    }
    let closed = erode(&dilate(&mask(pw, ph, padded), r), r);
    let closed = closed.data();
    let mut out = vec![0u8; w * h];
    for y in 0..h {
        out[y * w..(y + 1) * w].copy_from_slice(&closed[(y + r) * pw + r..(y + r) * pw + r + w]);
    }
    mask(w, h, out)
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

/// Connected components of the foreground (8- or 4-connected; [`Mask::label_components`],
/// in row-major order of their first pixel), each with its distance to `point` (window
/// coordinates, pixel centres at +0.5).
pub fn components(src: &Mask, eight: bool, point: [f64; 2]) -> Vec<Component> {
    let w = src.width() as usize;
    let (px, py) = (point[0].floor(), point[1].floor());
    let mut out: Vec<Component> = Vec::new();
    for (i, &label) in src.label_components(eight).iter().enumerate() {
        if label == 0 {
            continue;
        }
        let k = label as usize - 1;
        if k == out.len() {
            out.push(Component {
                pixels: Vec::new(),
                dist2_to_point: f64::INFINITY,
                contains_point: false,
            });
        }
        let comp = &mut out[k];
        let (x, y) = (i % w, i / w);
        comp.pixels.push(i as u32);
        let dx = x as f64 + 0.5 - point[0];
        let dy = y as f64 + 0.5 - point[1];
        comp.dist2_to_point = comp.dist2_to_point.min(dx * dx + dy * dy);
        if x as f64 == px && y as f64 == py {
            comp.contains_point = true;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rect(w: u32, h: u32, x0: u32, y0: u32, x1: u32, y1: u32) -> Mask {
        Mask::from_fn(w, h, |x, y| (x0..x1).contains(&x) && (y0..y1).contains(&y))
    }

    #[test]
    fn open_removes_specks_and_keeps_blocks() {
        let mut b = rect(20, 20, 5, 5, 15, 15);
        b.set(2, 2, true); // isolated speck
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
        let b = rect(20, 10, 0, 2, 8, 8)
            .or(&rect(20, 10, 10, 2, 18, 8))
            .unwrap();
        let closed = close(&b, 1);
        assert!(closed.get(8, 5) && closed.get(9, 5));
        assert!(closed.get(0, 2), "closing must not shave the window edge");
        assert_eq!(components(&closed, true, [0.0, 0.0]).len(), 1);
    }

    #[test]
    fn components_distance_and_containment() {
        let b = rect(30, 30, 2, 2, 6, 6)
            .or(&rect(30, 30, 20, 20, 25, 25))
            .unwrap();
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
        let mut b = Mask::new(4, 4);
        b.set(0, 0, true);
        b.set(1, 1, true);
        assert_eq!(components(&b, true, [0.0, 0.0]).len(), 1);
        assert_eq!(components(&b, false, [0.0, 0.0]).len(), 2);
    }
}
