//! Episodes (paper Table I): maximal intervals of a log in which the robot is at one kind
//! of place, either within r of a place (from the corrected poses) or inside a labelled
//! area (the simulator's `FILE.places.csv`); and the "taken far apart in time" rule of
//! revisits.

use crate::scan::Pose;

/// Maximal runs of `true`, as inclusive index ranges.
pub fn runs(mask: &[bool]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, &m) in mask.iter().enumerate() {
        match (m, start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                out.push((s, i - 1));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, mask.len() - 1));
    }
    out
}

/// Episodes of the robot within `r` metres of `at`: maximal runs of consecutive scans
/// (log order = time order) whose pose is that close.
pub fn within(poses: &[Pose], at: &Pose, r: f64) -> Vec<(usize, usize)> {
    let mask: Vec<bool> = poses.iter().map(|p| (p.x - at.x).hypot(p.y - at.y) < r).collect();
    runs(&mask)
}

/// Episodes of a labelled kind of place: maximal runs of consecutive scans in the same
/// place (`places[i]`) whose kind is `kind`. Two T-junctions passed back to back are two
/// episodes.
pub fn labelled(places: &[String], kinds: &[String], kind: &str) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    for (i, k) in kinds.iter().enumerate() {
        if k != kind {
            continue;
        }
        match out.last_mut() {
            Some((_, e)) if *e + 1 == i && places[*e] == places[i] => *e = i,
            _ => out.push((i, i)),
        }
    }
    out
}

/// When two scans of a log count as "taken far apart": more than `seconds` between their
/// stamps, or, for logs without a usable clock, more than `index_gap` scans apart (the
/// rule of training/l2v_training/data.py, so the numbers compare with models/README.md).
#[derive(Clone, Debug)]
pub struct Clock {
    times: Option<Vec<f64>>,
    seconds: f64,
    index_gap: usize,
}

impl Clock {
    /// A clock from the log's stamps; unusable (index gaps instead) when any is missing or
    /// not finite, they run backwards, or they do not advance at all.
    pub fn new(stamps: &[Option<f64>], seconds: f64, index_gap: usize) -> Clock {
        let t: Option<Vec<f64>> = stamps.iter().map(|s| s.filter(|x| x.is_finite())).collect();
        let ok = t.as_ref().is_some_and(|t| t.windows(2).all(|w| w[1] >= w[0]) && t.last() > t.first());
        Clock { times: if ok { t } else { None }, seconds, index_gap }
    }

    pub fn has_times(&self) -> bool {
        self.times.is_some()
    }

    pub fn separated(&self, i: usize, j: usize) -> bool {
        match &self.times {
            Some(t) => (t[i] - t[j]).abs() > self.seconds,
            None => i.abs_diff(j) > self.index_gap,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_are_maximal() {
        let m = [false, true, true, false, true, false, false, true];
        assert_eq!(runs(&m), vec![(1, 2), (4, 4), (7, 7)]);
        assert_eq!(runs(&[true, true]), vec![(0, 1)]);
        assert!(runs(&[false, false]).is_empty());
        assert!(runs(&[]).is_empty());
    }

    #[test]
    fn within_radius() {
        let p = |x: f64| Pose { x, y: 0.0, theta: 0.0 };
        // Walk out along x and back: positions 0,1,2,3,2,1,0.
        let poses: Vec<Pose> = [0.0, 1.0, 2.0, 3.0, 2.0, 1.0, 0.0].into_iter().map(p).collect();
        assert_eq!(within(&poses, &p(0.0), 1.5), vec![(0, 1), (5, 6)]);
        assert_eq!(within(&poses, &p(3.0), 0.5), vec![(3, 3)]);
        assert_eq!(within(&poses, &p(1.0), 10.0), vec![(0, 6)]);
    }

    #[test]
    fn labelled_splits_by_place() {
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        let places = s(&["c1", "j1", "j1", "c2", "j1", "j2", "j2", "c3"]);
        let kinds = s(&["corridor", "t", "t", "corridor", "t", "t", "t", "corridor"]);
        // j1 (1-2), j1 again after the corridor (4), then j2 straight after j1 (5-6).
        assert_eq!(labelled(&places, &kinds, "t"), vec![(1, 2), (4, 4), (5, 6)]);
        assert_eq!(labelled(&places, &kinds, "corridor"), vec![(0, 0), (3, 3), (7, 7)]);
        assert!(labelled(&places, &kinds, "lobby").is_empty());
    }

    #[test]
    fn clock_rules() {
        let c = Clock::new(&[Some(0.0), Some(10.0), Some(35.0)], 30.0, 150);
        assert!(c.has_times());
        assert!(c.separated(0, 2) && !c.separated(0, 1) && !c.separated(1, 2));
        let no = Clock::new(&[Some(0.0), None, Some(1.0)], 30.0, 1);
        assert!(!no.has_times());
        assert!(no.separated(0, 2) && !no.separated(0, 1));
        assert!(!Clock::new(&[Some(5.0), Some(5.0)], 30.0, 1).has_times(), "a clock that never advances");
        assert!(!Clock::new(&[Some(5.0), Some(4.0)], 30.0, 1).has_times(), "runs backwards");
    }
}
