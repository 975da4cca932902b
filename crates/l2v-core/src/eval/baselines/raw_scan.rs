//! Raw Scan (paper): Euclidean distance between range vectors. A partial query compares
//! only its own beams, at their bearings, with the database scan's beam nearest to each
//! bearing ("comparing only the depth readings for which the subset existed"). No return
//! and anything beyond the bitmap's 10 m count as 10 m, as in training/l2v_training.

use crate::bitmap::{is_return, RANGE_M};
use crate::eval::{Baseline, Index, Item};

pub struct RawScan;

/// A reading as the baseline compares it: clipped to 10 m, no return = 10 m.
pub fn clipped(r: f32, range_max: f64) -> f64 {
    let r = r as f64;
    if is_return(r, range_max) {
        r.min(RANGE_M)
    } else {
        RANGE_M
    }
}

struct RawIndex<'a> {
    db: &'a [Item],
}

impl Baseline for RawScan {
    fn name(&self) -> &'static str {
        "raw_scan"
    }
    fn paper_row(&self) -> Option<&'static str> {
        Some("Raw Scan")
    }
    fn index<'a>(&'a self, db: &'a [Item]) -> Box<dyn Index + 'a> {
        Box::new(RawIndex { db })
    }
}

impl Index for RawIndex<'_> {
    fn scores(&self, q: &Item) -> Vec<f32> {
        let beams: Vec<(f64, f64)> = q.beams().map(|i| (q.bearing(i), clipped(q.scan.ranges[i], q.scan.range_max))).collect();
        self.db
            .iter()
            .map(|d| {
                let s = &d.scan;
                let n = s.ranges.len() as i64;
                let same = s.ranges.len() == q.scan.ranges.len() && s.angle_min == q.scan.angle_min && s.angle_increment == q.scan.angle_increment;
                let mut sum = 0.0;
                for (k, &(a, r)) in beams.iter().enumerate() {
                    let j = if same { *q.beams().start() as i64 + k as i64 } else { ((a - s.angle_min) / s.angle_increment).round() as i64 };
                    let rd = if (0..n).contains(&j) { clipped(s.ranges[j as usize], s.range_max) } else { RANGE_M };
                    sum += (r - rd) * (r - rd);
                }
                -(sum.sqrt() as f32)
            })
            .collect()
    }
    fn bytes(&self, i: usize) -> usize {
        self.db[i].scan.ranges.len() * 4
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::test_util::{item, room};
    use crate::scan::Window;

    #[test]
    fn identical_scores_zero_and_window_compares_its_beams() {
        let a = item(room(2.0, 5.0));
        let b = item(room(2.0, 6.0));
        let db = vec![a.clone(), b.clone()];
        let idx = RawScan.index(&db);
        let s = idx.scores(&a);
        assert_eq!(s[0], 0.0);
        assert!(s[1] < 0.0);
        // Beams 0..=10 (the right wall, −90°..−80°) are the same in both rooms.
        let mut q = b.clone();
        q.window = Some(Window { first: 0, last: 10 });
        let s = idx.scores(&q);
        assert_eq!(s, vec![0.0, 0.0]);
        assert_eq!(idx.bytes(0), 181 * 4);
    }

    #[test]
    fn other_beam_geometry_is_compared_by_bearing() {
        let a = item(room(2.0, 5.0));
        // The same room at twice the resolution.
        let inc = std::f64::consts::PI / 360.0;
        let r2: Vec<f32> = (0..361).map(|i| a.scan.ranges[i / 2]).collect();
        let fine = crate::scan::Scan::new(r2, a.scan.angle_min, inc, 30.0).unwrap();
        let db = vec![item(fine)];
        let s = RawScan.index(&db).scores(&a);
        assert_eq!(s[0], 0.0);
        assert_eq!(clipped(f32::NAN, 30.0), 10.0);
        assert_eq!(clipped(25.0, 30.0), 10.0);
        assert_eq!(clipped(3.5, 30.0), 3.5);
    }
}
