//! Subset-scan templates (paper Table III): pieces of real scans (a doorway, a corner, a
//! person, …) found by simple geometric rules, and their injection into other scans.
//!
//! A template is a beam window of a real scan. Injecting it into a target scan replaces
//! the target's readings over the template's bearings by the template's (nearest template
//! beam per target beam, so scanners of other resolutions work), optionally turned by an
//! angle and with Gaussian range noise: the paper's identical and noised variants.

use crate::bitmap::{is_return, RANGE_M};
use crate::graph::SplitMix64;
use crate::scan::{Scan, Window};
use std::f64::consts::FRAC_PI_2;

#[derive(Clone, Debug)]
pub struct Template {
    /// Short name (a column of the table).
    pub name: &'static str,
    /// The paper's column it stands for, if any.
    pub paper: Option<&'static str>,
    /// Where it was cut from (log and scan), for the table.
    pub source: String,
    pub scan: Scan,
    pub window: Window,
}

/// What a finder looks at: one scan's beams.
struct Beams<'a> {
    s: &'a Scan,
}

impl Beams<'_> {
    fn n(&self) -> usize {
        self.s.ranges.len()
    }
    fn bearing(&self, i: usize) -> f64 {
        self.s.angle_min + i as f64 * self.s.angle_increment
    }
    /// Range of a return within 10 m.
    fn r(&self, i: usize) -> Option<f64> {
        let r = self.s.ranges[i] as f64;
        (is_return(r, self.s.range_max) && r < RANGE_M).then_some(r)
    }
    fn p(&self, i: usize) -> Option<(f64, f64)> {
        self.r(i).map(|r| (r * self.bearing(i).cos(), r * self.bearing(i).sin()))
    }
    /// Beam nearest to a bearing, if inside the scan.
    fn at(&self, a: f64) -> Option<usize> {
        let j = ((a - self.s.angle_min) / self.s.angle_increment).round();
        (j >= 0.0 && (j as usize) < self.n()).then_some(j as usize)
    }
    /// Beams with bearing in [a0, a1].
    fn span(&self, a0: f64, a1: f64) -> Option<(usize, usize)> {
        let (i, j) = (self.at(a0)?, self.at(a1)?);
        (i < j).then_some((i, j))
    }
    /// Whether the returns of beams i..=j lie on one line (max distance from the chord
    /// between their ends below `tol`), all present.
    fn straight(&self, i: usize, j: usize, tol: f64) -> bool {
        let (Some(a), Some(b)) = (self.p(i), self.p(j)) else { return false };
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let l = dx.hypot(dy);
        l > 0.0 && (i..=j).all(|k| self.p(k).is_some_and(|p| ((p.0 - a.0) * dy - (p.1 - a.1) * dx).abs() / l < tol))
    }
    fn deg(d: f64) -> f64 {
        d.to_radians()
    }
}

/// The side openings of a corridor (a turn ahead): a wall close on `side` (+1 left, −1
/// right) that ends, with open space (no return within 6 m) over at least 20° ahead of it,
/// and the opposite wall close (the robot is in a corridor). Window: the wall's last 15°
/// and the opening.
fn opening(b: &Beams, side: f64) -> Option<Window> {
    let d = Beams::deg;
    let (o0, o1) = if side > 0.0 { (-85.0, -60.0) } else { (60.0, 85.0) };
    let opposite = b.span(d(o0), d(o1))?;
    if !(opposite.0..=opposite.1).all(|k| b.r(k).is_some_and(|r| r < 2.5)) {
        return None;
    }
    // Walk from the side (90°) towards the front: a close wall, then open space.
    let steps: Vec<usize> = (0..=88).rev().filter_map(|deg| b.at(side * d(deg as f64))).collect();
    for w in 0..steps.len() {
        let wall_end = steps[w];
        if !b.r(wall_end).is_some_and(|r| r < 3.0) {
            continue;
        }
        let open: Vec<usize> = steps[w + 1..].iter().copied().take_while(|&k| b.r(k).is_none_or(|r| r > 6.0)).collect();
        let wall_deg = (b.bearing(wall_end).abs().to_degrees() + 15.0).min(90.0);
        let Some(wall_from) = b.at(side * d(wall_deg)) else { continue };
        let wall_ok = (wall_from.min(wall_end)..=wall_from.max(wall_end)).all(|k| b.r(k).is_some());
        if wall_ok && open.len() >= 20 {
            let last = *open.last()?;
            return Some(Window { first: wall_from.min(last), last: wall_from.max(last) });
        }
    }
    None
}

/// Doorways: a 0.7–1.2 m gap in a straight wall, seen from any angle: a straight wall piece
/// of ≥ 0.5 m, then beams that see through the wall's line (no return, or a return ≥ 0.3 m
/// behind it; returns 0.1–0.3 m behind, a door's frame or leaf, may come between), then
/// the wall again on the same line (within 10 cm) for another straight ≥ 0.5 m. Returns (first wall beam, last wall beam) of each, in beam order.
fn doorways(b: &Beams) -> Vec<(usize, usize)> {
    // The beam where the wall from `from` reaches 0.5 m away, stepping by `dir`.
    let reach = |from: usize, dir: isize| -> Option<usize> {
        let p0 = b.p(from)?;
        let mut k = from as isize;
        while k >= 0 && (k as usize) < b.n() {
            let p = b.p(k as usize)?;
            if (p.0 - p0.0).hypot(p.1 - p0.1) >= 0.5 {
                return Some(k as usize);
            }
            k += dir;
        }
        None
    };
    let mut out = Vec::new();
    let mut i = 0;
    while i + 1 < b.n() {
        let found = (|| {
            let a0 = reach(i, -1).filter(|&a0| b.straight(a0, i, 0.05))?;
            let (l0, pa) = (b.p(a0)?, b.p(i)?);
            let (dx, dy) = (pa.0 - l0.0, pa.1 - l0.1);
            let len = dx.hypot(dy);
            // Signed distance from the wall's line, positive on the robot's side.
            let robot = (-l0.0 * dy + l0.1 * dx).signum();
            let side = |p: (f64, f64)| robot * ((p.0 - l0.0) * dy - (p.1 - l0.1) * dx) / len;
            let (mut j, mut through) = (i + 1, false);
            while j < b.n() {
                match b.p(j) {
                    None => through = true,
                    Some(p) if side(p) < -0.3 => through = true,
                    // The door's frame or leaf, set back from the wall.
                    Some(p) if side(p) < -0.1 => {}
                    Some(p) if side(p).abs() <= 0.1 => break,
                    Some(_) => return None, // something in front of the wall
                }
                if b.p(j).is_some_and(|p| (p.0 - pa.0).hypot(p.1 - pa.1) > 1.3) {
                    return None;
                }
                j += 1;
            }
            let pb = (j < b.n()).then(|| b.p(j)).flatten()?;
            let width = (pa.0 - pb.0).hypot(pa.1 - pb.1);
            let b1 = reach(j, 1).filter(|&b1| b.straight(j, b1, 0.05))?;
            ((0.7..=1.2).contains(&width) && through && side(b.p(b1)?).abs() <= 0.1).then_some((a0, b1))
        })();
        match found {
            Some(d) => {
                out.push(d);
                i = d.1;
            }
            None => i += 1,
        }
    }
    out
}

/// Right-angle corners (70°–110°) from the keypoint detector, split by whether the corner
/// points at the robot (convex, a wall's outer edge) or away (concave, a room's corner).
fn corner(b: &Beams, convex: bool) -> Option<Window> {
    let k = crate::eval::baselines::keypoints::Keypoints { max_angle: 110f64.to_radians(), ..Default::default() };
    let pts: Vec<(f64, f64)> = (0..b.n()).filter_map(|i| b.p(i)).collect();
    for (x, y, o) in k.detect(&pts) {
        // A concave corner's bisector points back at the robot, a convex one's away.
        let towards_robot = o.cos() * -x + o.sin() * -y > 0.0;
        if (1.0..6.0).contains(&x.hypot(y)) && towards_robot != convex {
            let a = y.atan2(x);
            let half = (0.8 / x.hypot(y)).atan();
            if let Some((i, j)) = b.span(a - half, a + half) {
                return Some(Window { first: i, last: j });
            }
        }
    }
    None
}

/// A wall across the way ahead: the beams within ±30° all returns at 1–3 m on one line.
fn wall_ahead(b: &Beams) -> Option<Window> {
    let (i, j) = b.span(Beams::deg(-30.0), Beams::deg(30.0))?;
    ((i..=j).all(|k| b.r(k).is_some_and(|r| (1.0..3.0).contains(&r))) && b.straight(i, j, 0.04)).then_some(Window { first: i, last: j })
}

/// A hall: open space ahead (no return within 5 m over ±45°) with returns beyond (a far wall).
fn hall(b: &Beams) -> Option<Window> {
    let (i, j) = b.span(Beams::deg(-45.0), Beams::deg(45.0))?;
    let far = (i..=j).filter(|&k| b.r(k).is_some_and(|r| r > 5.0)).count();
    ((i..=j).all(|k| b.r(k).is_none_or(|r| r > 5.0)) && far * 2 > j - i).then_some(Window { first: i, last: j })
}

/// A small isolated object (a pillar, a chair): 0.1–0.5 m of returns at 1–5 m with the
/// beams either side at least 1 m deeper. Window: the object ±5°.
fn small_object(b: &Beams) -> Option<Window> {
    let n = b.n();
    let pad = (Beams::deg(5.0) / b.s.angle_increment).round() as usize;
    let mut i = pad;
    while i + pad < n {
        let Some(r) = b.r(i).filter(|r| (1.0..5.0).contains(r)) else {
            i += 1;
            continue;
        };
        let mut j = i;
        while j + 1 < n && b.r(j + 1).is_some_and(|x| (x - r).abs() < 0.15) {
            j += 1;
        }
        let deeper = |k: usize| b.r(k).is_none_or(|x| x > r + 1.0);
        let (pi, pj) = (b.p(i).unwrap(), b.p(j).unwrap());
        let w = (pi.0 - pj.0).hypot(pi.1 - pj.1);
        if (0.1..0.5).contains(&w) && j + pad < n && (i - pad..i).all(deeper) && (j + 1..=j + pad).all(deeper) {
            return Some(Window { first: i - pad, last: j + pad });
        }
        i = j + 1;
    }
    None
}

/// The templates the finders look for, by name.
pub const KINDS: [&str; 9] = ["left", "right", "door", "two_doors", "convex_corner", "concave_corner", "wall_ahead", "hall", "small_object"];

/// The paper's Table III column a template stands for.
pub fn paper_column(name: &str) -> Option<&'static str> {
    match name {
        "left" => Some("Left"),
        "right" => Some("Right"),
        "person" => Some("Human"),
        "hall" => Some("Hall"),
        "two_doors" => Some("Two Doors"),
        "door" => Some("Fire Door"),
        "convex_corner" => Some("Conv C."),
        "concave_corner" => Some("Conc C."),
        _ => None,
    }
}

/// Finds a template of kind `name` in one scan (bearings within the front 180°, so it
/// fits every target scanner).
pub fn find(name: &str, s: &Scan) -> Option<Window> {
    let b = Beams { s };
    let w = match name {
        "left" => opening(&b, 1.0),
        "right" => opening(&b, -1.0),
        "door" => doorways(&b).first().map(|&(i, j)| Window { first: i, last: j }),
        "two_doors" => {
            let d = doorways(&b);
            // Wall pieces may overlap (doors 0.5–1 m apart share one).
            d.windows(2).find(|p| p[1].0.saturating_sub(p[0].1) < (Beams::deg(40.0) / s.angle_increment) as usize).map(|p| Window { first: p[0].0, last: p[1].1 })
        }
        "convex_corner" => corner(&b, true),
        "concave_corner" => corner(&b, false),
        "wall_ahead" => wall_ahead(&b),
        "hall" => hall(&b),
        "small_object" => small_object(&b),
        _ => None,
    }?;
    let inside = |i: usize| b.bearing(i).abs() <= FRAC_PI_2 + 1e-9;
    (inside(w.first) && inside(w.last) && w.last > w.first).then_some(w)
}

/// A person from a scan with hand-labelled leg positions (the leg_tracker bags'
/// `/leg_cluster_positions`, in the laser frame): two labelled legs 0.1–0.8 m apart, their
/// midpoint 1–5 m away in the front ±60°, each leg seen by at least 3 beams (a return within
/// 0.15 m of it: not occluded). Window: the beams on either leg and between them, ±3°.
pub fn person_from_legs(s: &Scan, legs: &[[f64; 3]]) -> Option<Window> {
    let b = Beams { s };
    let on = |l: &[f64; 3]| -> Vec<usize> { (0..b.n()).filter(|&i| b.p(i).is_some_and(|p| (p.0 - l[0]).hypot(p.1 - l[1]) < 0.15)).collect() };
    let pad = (Beams::deg(3.0) / s.angle_increment).round() as usize;
    for (x, l1) in legs.iter().enumerate() {
        for l2 in &legs[x + 1..] {
            let (mx, my) = (0.5 * (l1[0] + l2[0]), 0.5 * (l1[1] + l2[1]));
            let apart = (l1[0] - l2[0]).hypot(l1[1] - l2[1]);
            if !(0.1..0.8).contains(&apart) || !(1.0..5.0).contains(&mx.hypot(my)) || my.atan2(mx).abs() >= Beams::deg(60.0) {
                continue;
            }
            let (b1, b2) = (on(l1), on(l2));
            if b1.len() < 3 || b2.len() < 3 {
                continue;
            }
            let (i, j) = (*b1.iter().chain(&b2).min()?, *b1.iter().chain(&b2).max()?);
            if i >= pad && j + pad < b.n() {
                let w = Window { first: i - pad, last: j + pad };
                if b.bearing(w.first).abs() <= FRAC_PI_2 && b.bearing(w.last).abs() <= FRAC_PI_2 {
                    return Some(w);
                }
            }
        }
    }
    None
}

/// `target` with the template's readings over the template's bearings, turned by
/// `rotation` (radians, positive = left) and with N(0, `sigma`²) noise on its returns.
/// Template "no return" readings become the target's no return.
pub fn inject(target: &Scan, t: &Template, rotation: f64, sigma: f64, rng: &mut SplitMix64) -> Scan {
    let mut out = target.clone();
    let tb = Beams { s: &t.scan };
    let (a0, a1) = (tb.bearing(t.window.first) + rotation, tb.bearing(t.window.last) + rotation);
    let half = 0.5 * t.scan.angle_increment.max(target.angle_increment);
    for j in 0..out.ranges.len() {
        let a = target.angle_min + j as f64 * target.angle_increment;
        if a < a0 - half || a > a1 + half {
            continue;
        }
        let Some(i) = tb.at(a - rotation).filter(|i| (t.window.first..=t.window.last).contains(i)) else { continue };
        let r = t.scan.ranges[i] as f64;
        out.ranges[j] = if is_return(r, t.scan.range_max) {
            let noisy = (r + sigma * rng.normal()).max(0.01);
            if noisy < target.range_max {
                noisy as f32
            } else {
                f32::INFINITY
            }
        } else {
            f32::INFINITY
        };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::test_util::scan;

    fn template(s: Scan, w: Window) -> Template {
        Template { name: "t", paper: None, source: "test".into(), scan: s, window: w }
    }

    #[test]
    fn identical_injection_copies_the_window() {
        let target = scan(|_| 2.0);
        let src = scan(|a| if a > 0.0 { 5.0 } else { 1.0 });
        let t = template(src.clone(), Window { first: 80, last: 120 });
        let got = inject(&target, &t, 0.0, 0.0, &mut SplitMix64(1));
        for j in 0..181 {
            let want = if (80..=120).contains(&j) { src.ranges[j] } else { 2.0 };
            assert_eq!(got.ranges[j], want, "beam {j}");
        }
    }

    #[test]
    fn rotation_moves_it_and_no_return_stays_no_return() {
        let target = scan(|_| 2.0);
        let src = scan(|a| if a > 0.0 { f32::INFINITY } else { 1.0 });
        let t = template(src, Window { first: 80, last: 100 });
        // 10° left: template beam i lands on target beam i + 10.
        let got = inject(&target, &t, 10f64.to_radians(), 0.0, &mut SplitMix64(1));
        assert_eq!(got.ranges[89], 2.0);
        assert_eq!(got.ranges[90], 1.0, "template beam 80");
        assert_eq!(got.ranges[100], 1.0, "template beam 90");
        assert!(got.ranges[101].is_infinite(), "template beam 91 is no return");
        assert_eq!(got.ranges[111], 2.0);
        let noisy = inject(&target, &t, 0.0, 0.05, &mut SplitMix64(1));
        assert!((80..=90).all(|j| (noisy.ranges[j] - 1.0).abs() < 0.3) && (80..=90).any(|j| noisy.ranges[j] != 1.0));
    }

    #[test]
    fn finders_find_what_they_say() {
        // A wall across 2 m ahead.
        let wall = scan(|a| (2.0 / a.cos().max(0.05)).min(50.0) as f32);
        assert!(find("wall_ahead", &wall).is_some());
        assert!(find("hall", &wall).is_none());
        // A corridor 2 m wide (walls at y = ±1) whose left wall ends at x = 2 (a left turn).
        let turn = scan(|a| {
            let (c, s) = (a.cos(), a.sin());
            if s > 0.0 {
                let x = c / s; // where the ray meets y = 1
                if x <= 2.0 { (1.0 / s) as f32 } else { f32::INFINITY }
            } else if s < 0.0 {
                (-1.0 / s).min(40.0) as f32
            } else {
                f32::INFINITY
            }
        });
        let w = find("left", &turn).expect("a left opening");
        assert!(w.first <= 91 && w.last >= 125, "{w:?}");
        assert!(find("right", &turn).is_none());
        // A wall 3 m ahead with a 1 m doorway centred ahead.
        let door = scan(|a| {
            let y = 3.0 * a.tan();
            if a.cos() > 0.05 && !(y.abs() < 0.5) { (3.0 / a.cos()) as f32 } else { 30.0 }
        });
        let d = doorways(&Beams { s: &door });
        assert_eq!(d.len(), 1, "{d:?}");
        assert!(find("two_doors", &door).is_none());
        // The same wall with two 1 m doorways 0.8 m apart (y in ±[0.4, 1.4]).
        let two = scan(|a| {
            let y = (3.0 * a.tan()).abs();
            if a.cos() > 0.05 && y < 3.0 && !(0.4..1.4).contains(&y) { (3.0 / a.cos()) as f32 } else { 30.0 }
        });
        assert_eq!(doorways(&Beams { s: &two }).len(), 2);
        let w = find("two_doors", &two).expect("two doors");
        let at = |deg: f64| (deg + 90.0) as usize;
        assert!(w.first <= at(-25.0) && w.last >= at(25.0), "{w:?}");
        // A pillar: a 0.3 m object 2 m ahead in front of a far wall.
        let pillar = scan(|a| if (2.0 * a.tan()).abs() < 0.15 { 2.0 } else { 8.0 });
        assert!(find("small_object", &pillar).is_some());
    }

    #[test]
    fn a_person_is_two_labelled_legs_in_view() {
        // Two 0.12 m legs 2 m ahead, 0.3 m apart, in front of a wall at 6 m.
        let leg = |a: f64, y0: f64| ((2.0 * a.tan()) - y0).abs() < 0.06;
        let s = scan(|a| if leg(a, -0.15) || leg(a, 0.15) { 2.0 } else { (6.0 / a.cos().max(0.1)).min(20.0) as f32 });
        let legs = [[2.0, -0.15, 0.0], [2.0, 0.15, 0.0]];
        let w = person_from_legs(&s, &legs).expect("found");
        // Legs span about ±6° (beams 84..=96), plus 3° either side.
        assert!(w.first <= 82 && w.first >= 78 && w.last >= 98 && w.last <= 102, "{w:?}");
        // A label whose legs the scan does not see (occluded) is no person.
        assert!(person_from_legs(&s, &[[4.0, -0.15, 0.0], [4.0, 0.15, 0.0]]).is_none());
        // One leg alone, or legs 1.5 m apart, are not a person either.
        assert!(person_from_legs(&s, &legs[..1]).is_none());
        assert!(person_from_legs(&s, &[[2.0, -0.75, 0.0], [2.0, 0.75, 0.0]]).is_none());
    }
}

