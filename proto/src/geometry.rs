//! Plane-to-plane geometry shared by the robot side and the simulator: the homography
//! between an arena plane and a camera image (the real robot's calibration and the sim's
//! camera rig use the same type).

/// A 3x3 homography (row-major), mapping `[x, y, 1]` to homogeneous image points.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Homography {
    /// Row-major matrix entries.
    pub m: [f64; 9],
}

impl Homography {
    /// The homography taking each `src[i]` to `dst[i]` (direct linear transform with
    /// h33 = 1). Returns `None` for degenerate point sets.
    #[allow(clippy::needless_range_loop)] // index form mirrors the elimination maths
    pub fn from_points(src: [[f64; 2]; 4], dst: [[f64; 2]; 4]) -> Option<Homography> {
        let mut a = [[0f64; 9]; 8];
        for i in 0..4 {
            let [x, y] = src[i];
            let [u, v] = dst[i];
            a[2 * i] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, u];
            a[2 * i + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, v];
        }
        // Gaussian elimination with partial pivoting on the 8x8 system.
        for col in 0..8 {
            let piv = (col..8).max_by(|&p, &q| a[p][col].abs().total_cmp(&a[q][col].abs()))?;
            if a[piv][col].abs() < 1e-12 {
                return None;
            }
            a.swap(col, piv);
            for row in 0..8 {
                if row != col {
                    let f = a[row][col] / a[col][col];
                    for k in col..9 {
                        a[row][k] -= f * a[col][k];
                    }
                }
            }
        }
        let mut m = [0f64; 9];
        for i in 0..8 {
            m[i] = a[i][8] / a[i][i];
        }
        m[8] = 1.0;
        Some(Homography { m })
    }

    /// Applies the homography to a point.
    pub fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        let m = &self.m;
        let w = m[6] * p[0] + m[7] * p[1] + m[8];
        [
            (m[0] * p[0] + m[1] * p[1] + m[2]) / w,
            (m[3] * p[0] + m[4] * p[1] + m[5]) / w,
        ]
    }

    /// The inverse homography (adjugate / determinant).
    pub fn inverse(&self) -> Option<Homography> {
        let m = &self.m;
        let c = [
            m[4] * m[8] - m[5] * m[7],
            m[2] * m[7] - m[1] * m[8],
            m[1] * m[5] - m[2] * m[4],
            m[5] * m[6] - m[3] * m[8],
            m[0] * m[8] - m[2] * m[6],
            m[2] * m[3] - m[0] * m[5],
            m[3] * m[7] - m[4] * m[6],
            m[1] * m[6] - m[0] * m[7],
            m[0] * m[4] - m[1] * m[3],
        ];
        let det = m[0] * c[0] + m[1] * c[3] + m[2] * c[6];
        if det.abs() < 1e-12 {
            return None;
        }
        let s = c[8];
        let scale = if s.abs() > 1e-12 { s } else { det };
        Some(Homography {
            m: c.map(|v| v / scale),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::Homography;

    #[test]
    fn maps_the_four_points_and_inverts() {
        let src = [[0.0, 0.0], [430.0, 0.0], [430.0, 350.0], [0.0, 350.0]];
        let dst = [[12.0, 30.0], [400.0, 10.0], [420.0, 340.0], [5.0, 300.0]];
        let h = Homography::from_points(src, dst).expect("four points in general position");
        let inv = h.inverse().expect("invertible");
        for (s, d) in src.iter().zip(&dst) {
            let p = h.apply(*s);
            assert!(
                (p[0] - d[0]).abs() < 1e-6 && (p[1] - d[1]).abs() < 1e-6,
                "{p:?} vs {d:?}"
            );
            let q = inv.apply(p);
            assert!(
                (q[0] - s[0]).abs() < 1e-6 && (q[1] - s[1]).abs() < 1e-6,
                "{q:?} vs {s:?}"
            );
        }
        let collinear = [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]];
        assert!(Homography::from_points(collinear, dst).is_none());
    }
}
