//! A keypoint-descriptor baseline in the spirit of FALKO + nearest-neighbour matching
//! (Kallasi et al. 2016), our own implementation from the published idea:
//!
//! 1. keypoints = corners of the scan's contour: a return whose contiguous neighbours on
//!    both sides (within `radius`) run off in directions forming an angle well below 180°,
//!    kept where that sharpness is a local maximum;
//! 2. descriptor = a polar occupancy histogram of the returns around the keypoint (rings ×
//!    sectors, like FALKO's BSC), oriented by the corner's bisector so it is invariant to
//!    the robot's heading, normalised to unit length;
//! 3. score of a database scan = Σ over query keypoints of max(0, 1 − d/τ), d the distance to
//!    the nearest database descriptor (nearest-neighbour matching; no geometric check).

use crate::eval::{Baseline, Index, Item};
use std::f64::consts::PI;

pub struct Keypoints {
    /// Half-length of the contour each side of a corner (m).
    pub radius: f64,
    /// Largest gap between neighbouring returns of one contour (m).
    pub max_gap: f64,
    /// A corner's two sides meet at at most this angle (radians); 180° is a straight wall.
    pub max_angle: f64,
    /// Descriptor support radius (m), rings and sectors.
    pub support: f64,
    pub rings: usize,
    pub sectors: usize,
    /// Descriptor distance beyond which a nearest neighbour is no match.
    pub tau: f32,
}

impl Default for Keypoints {
    fn default() -> Self {
        Keypoints { radius: 0.4, max_gap: 0.25, max_angle: 150f64.to_radians(), support: 1.5, rings: 3, sectors: 12, tau: 0.8 }
    }
}

/// One scan's keypoints: descriptors, `rings × sectors` values each, row-major.
pub struct Described {
    pub keypoints: Vec<(f64, f64, f64)>,
    pub descriptors: Vec<f32>,
}

impl Keypoints {
    fn dim(&self) -> usize {
        self.rings * self.sectors
    }

    /// Corners of the contour of `pts` (beam order): (x, y, orientation).
    pub fn detect(&self, pts: &[(f64, f64)]) -> Vec<(f64, f64, f64)> {
        let n = pts.len();
        let d = |a: usize, b: usize| (pts[a].0 - pts[b].0).hypot(pts[a].1 - pts[b].1);
        // One side's direction: mean unit vector to the contiguous neighbours within radius,
        // None if the contour there is too short.
        let side = |i: usize, step: isize| -> Option<(f64, f64)> {
            let (mut sx, mut sy, mut far, mut cnt) = (0.0, 0.0, 0.0f64, 0);
            let mut j = i as isize;
            loop {
                let k = j + step;
                if k < 0 || k >= n as isize || d(j as usize, k as usize) > self.max_gap || d(i, k as usize) > self.radius {
                    break;
                }
                let (dx, dy) = (pts[k as usize].0 - pts[i].0, pts[k as usize].1 - pts[i].1);
                let l = dx.hypot(dy).max(1e-9);
                sx += dx / l;
                sy += dy / l;
                far = far.max(l);
                cnt += 1;
                j = k;
            }
            (cnt >= 3 && far >= 0.7 * self.radius).then(|| {
                let l = sx.hypot(sy).max(1e-9);
                (sx / l, sy / l)
            })
        };
        let mut sharp = vec![0.0; n];
        let mut orient = vec![0.0; n];
        for i in 0..n {
            if let (Some(l), Some(r)) = (side(i, -1), side(i, 1)) {
                let angle = (l.0 * r.0 + l.1 * r.1).clamp(-1.0, 1.0).acos();
                if angle <= self.max_angle {
                    sharp[i] = PI - angle;
                    orient[i] = (l.1 + r.1).atan2(l.0 + r.0);
                }
            }
        }
        // Non-maximum suppression along the contour (within radius).
        (0..n)
            .filter(|&i| sharp[i] > 0.0 && (0..n).all(|j| j == i || d(i, j) > self.radius || sharp[j] < sharp[i] || (sharp[j] == sharp[i] && j > i)))
            .map(|i| (pts[i].0, pts[i].1, orient[i]))
            .collect()
    }

    /// Keypoints and their oriented polar histograms.
    pub fn describe(&self, item: &Item) -> Described {
        let pts = item.points();
        let keypoints = self.detect(&pts);
        let mut descriptors = vec![0f32; keypoints.len() * self.dim()];
        for (k, &(x, y, o)) in keypoints.iter().enumerate() {
            let h = &mut descriptors[k * self.dim()..(k + 1) * self.dim()];
            for &(px, py) in &pts {
                let (dx, dy) = (px - x, py - y);
                let r = dx.hypot(dy);
                if r >= self.support || r < 1e-9 {
                    continue;
                }
                let a = (dy.atan2(dx) - o).rem_euclid(2.0 * PI);
                let ring = ((r / self.support) * self.rings as f64) as usize;
                let sector = ((a / (2.0 * PI)) * self.sectors as f64) as usize % self.sectors;
                h[ring.min(self.rings - 1) * self.sectors + sector] += 1.0;
            }
            let norm = h.iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm > 0.0 {
                h.iter_mut().for_each(|v| *v /= norm);
            }
        }
        Described { keypoints, descriptors }
    }

    /// Nearest-neighbour matching score of query descriptors against one scan's.
    pub fn match_score(&self, q: &Described, d: &Described) -> f32 {
        let dim = self.dim();
        let mut s = 0.0;
        for qd in q.descriptors.chunks_exact(dim) {
            let best = d
                .descriptors
                .chunks_exact(dim)
                .map(|dd| qd.iter().zip(dd).map(|(a, b)| (a - b) * (a - b)).sum::<f32>())
                .fold(f32::INFINITY, f32::min)
                .sqrt();
            s += (1.0 - best / self.tau).max(0.0);
        }
        s
    }
}

struct KeypointIndex<'a> {
    method: &'a Keypoints,
    db: Vec<Described>,
}

impl Baseline for Keypoints {
    fn name(&self) -> &'static str {
        "keypoints"
    }
    fn paper_row(&self) -> Option<&'static str> {
        Some("FALKO+NN")
    }
    fn index<'a>(&'a self, db: &'a [Item]) -> Box<dyn Index + 'a> {
        Box::new(KeypointIndex { method: self, db: crate::eval::par_map(db, |i| self.describe(i)) })
    }
}

impl Index for KeypointIndex<'_> {
    fn scores(&self, q: &Item) -> Vec<f32> {
        let qd = self.method.describe(q);
        self.db.iter().map(|d| self.method.match_score(&qd, d)).collect()
    }
    /// Per keypoint: x, y, orientation (3 × f32) and the descriptor (f32 each).
    fn bytes(&self, i: usize) -> usize {
        self.db[i].keypoints.len() * (3 + self.method.dim()) * 4
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::test_util::{item, room};

    #[test]
    fn a_room_has_its_two_far_corners() {
        // Half-width 2 m, depth 4 m: far corners at (4, ±2), concave, bisector pointing back.
        let k = Keypoints::default();
        let it = item(room(2.0, 4.0));
        let kp = k.detect(&it.points());
        assert_eq!(kp.len(), 2, "{kp:?}");
        for &(x, y, o) in &kp {
            assert!((x - 4.0).abs() < 0.1 && (y.abs() - 2.0).abs() < 0.1, "{kp:?}");
            // The bisector of the walls' directions (back along x and across to the centre).
            assert!(o.cos() < -0.5, "orientation {o}");
        }
    }

    #[test]
    fn straight_wall_has_no_keypoints_and_matching_prefers_the_same_room() {
        let k = Keypoints::default();
        let wall = item(crate::eval::test_util::scan(|a| (3.0 / a.cos().max(0.2)) as f32));
        assert!(k.detect(&wall.points()).is_empty());
        let db = vec![item(room(2.0, 4.0)), wall.clone(), item(room(1.0, 8.0))];
        let s = k.index(&db).scores(&db[0]);
        assert!((s[0] - 2.0).abs() < 1e-5, "two exact matches: {s:?}");
        assert_eq!(s[1], 0.0, "nothing to match");
        assert!(s[2] < s[0]);
    }
}
