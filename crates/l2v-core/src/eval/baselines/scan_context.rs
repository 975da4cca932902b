//! A ring/sector occupancy descriptor in the spirit of Scan Context (Kim & Kim, IROS 2018),
//! our own implementation from the published description, for 2D scans:
//!
//! - the plane around the robot (up to 10 m) is cut into `rings × sectors` polar bins; a bin
//!   is 1 when a return falls in it (the 2D stand-in for the original's maximum height);
//! - the distance of two descriptors is the mean over sectors (columns) of 1 − cosine of the
//!   two columns, over the columns where both have a return, minimised over the column
//!   shift (the robot's heading); as in the paper, the shift is found fast with the sector
//!   key (returns per sector) and refined ±1 column on the full descriptor;
//! - score = 1 − distance; scans sharing no occupied column score −1.

use crate::bitmap::RANGE_M;
use crate::eval::{Baseline, Index, Item};
use std::f64::consts::PI;

pub struct ScanContext {
    pub rings: usize,
    pub sectors: usize,
}

impl Default for ScanContext {
    fn default() -> Self {
        ScanContext { rings: 20, sectors: 60 }
    }
}

/// A descriptor: column-major (`sectors` columns of `rings` values), the sector key, and
/// each column's norm.
pub struct Descriptor {
    cols: Vec<f32>,
    key: Vec<f32>,
    norms: Vec<f32>,
}

impl ScanContext {
    pub fn describe(&self, item: &Item) -> Descriptor {
        let mut cols = vec![0f32; self.rings * self.sectors];
        for (x, y) in item.points() {
            let r = x.hypot(y);
            let ring = ((r / RANGE_M) * self.rings as f64) as usize;
            let sector = ((y.atan2(x).rem_euclid(2.0 * PI) / (2.0 * PI)) * self.sectors as f64) as usize % self.sectors;
            cols[sector * self.rings + ring.min(self.rings - 1)] = 1.0;
        }
        let key: Vec<f32> = cols.chunks(self.rings).map(|c| c.iter().sum()).collect();
        let norms = key.iter().map(|k| k.sqrt()).collect();
        Descriptor { cols, key, norms }
    }

    /// Mean column cosine distance at shift `n` (query column j against database column
    /// j + n), over columns occupied in both; None when there are none.
    fn distance_at(&self, q: &Descriptor, d: &Descriptor, n: usize) -> Option<f32> {
        let (mut sum, mut cnt) = (0.0f32, 0usize);
        for j in 0..self.sectors {
            let jd = (j + n) % self.sectors;
            if q.norms[j] == 0.0 || d.norms[jd] == 0.0 {
                continue;
            }
            let a = &q.cols[j * self.rings..(j + 1) * self.rings];
            let b = &d.cols[jd * self.rings..(jd + 1) * self.rings];
            let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            sum += 1.0 - dot / (q.norms[j] * d.norms[jd]);
            cnt += 1;
        }
        (cnt > 0).then(|| sum / cnt as f32)
    }

    pub fn similarity(&self, q: &Descriptor, d: &Descriptor) -> f32 {
        let s = self.sectors;
        // Sector-key alignment: the shift minimising the L1 difference of the keys.
        let best = (0..s)
            .min_by(|&a, &b| {
                let l1 = |n: usize| (0..s).map(|j| (q.key[j] - d.key[(j + n) % s]).abs()).sum::<f32>();
                l1(a).total_cmp(&l1(b))
            })
            .unwrap_or(0);
        [s - 1, 0, 1]
            .iter()
            .filter_map(|&o| self.distance_at(q, d, (best + o) % s))
            .fold(None, |m: Option<f32>, x| Some(m.map_or(x, |m| m.min(x))))
            .map_or(-1.0, |dist| 1.0 - dist)
    }
}

struct ContextIndex<'a> {
    method: &'a ScanContext,
    db: Vec<Descriptor>,
}

impl Baseline for ScanContext {
    fn name(&self) -> &'static str {
        "scan_context"
    }
    fn paper_row(&self) -> Option<&'static str> {
        None
    }
    fn index<'a>(&'a self, db: &'a [Item]) -> Box<dyn Index + 'a> {
        Box::new(ContextIndex { method: self, db: crate::eval::par_map(db, |i| self.describe(i)) })
    }
}

impl Index for ContextIndex<'_> {
    fn scores(&self, q: &Item) -> Vec<f32> {
        let qd = self.method.describe(q);
        self.db.iter().map(|d| self.method.similarity(&qd, d)).collect()
    }
    /// One bit per bin (the sector key and norms follow from it).
    fn bytes(&self, _: usize) -> usize {
        (self.method.rings * self.method.sectors).div_ceil(8)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::test_util::{item, room, scan};

    #[test]
    fn heading_invariant_and_discriminative() {
        let sc = ScanContext::default();
        // Bearings half a degree off the sector edges, so binning has no rounding ties.
        let mut a = item(room(2.0, 4.0));
        a.scan.angle_min += 0.5f64.to_radians();
        // The same room seen after turning by 3 sectors (18°): bearings shift.
        let mut turned = a.clone();
        turned.scan.angle_min += 18f64.to_radians();
        let other = item(scan(|_| 1.0));
        let db = vec![a.clone(), turned, other];
        let s = sc.index(&db).scores(&a);
        assert!((s[0] - 1.0).abs() < 1e-6);
        assert!((s[1] - 1.0).abs() < 1e-6, "a turn in place is found by the column shift: {s:?}");
        assert!(s[2] < 0.5, "{s:?}");
        assert_eq!(sc.index(&db).bytes(0), 150);
    }
}
