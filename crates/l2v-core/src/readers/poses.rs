//! Poses of ROS bags' scans from `/odom` (`nav_msgs/Odometry`) and `/tf`, `/tf_static`
//! (`tf2_msgs/TFMessage`).
//!
//! Every transform a bag holds (an Odometry message counts as one: its `child_frame_id` in
//! its `header.frame_id`) becomes an edge child → parent of a frame tree, with its samples
//! in time (`/tf_static` edges, and every edge of a topic named `…tf_static`, hold for all
//! times). A scan's pose is its frame (`header.frame_id`) walked up the tree to the highest
//! of `map`, `world` or `odom` it reaches (so `map` when the bag has the localisation's
//! `map → odom`, else `odom`), each edge taken at the scan's time: interpolated between the
//! samples either side when they are at most [`MAX_GAP`] apart, else the nearest sample
//! within [`MAX_NEAREST`]; further away the scan gets no pose. A scan whose frame the tree
//! does not hold (a bag with `/odom` but no `/tf`) gets the pose of the robot's frame (the
//! Odometry's child frame, else `base_link` / `base_footprint`).
//!
//! Poses are 2D: each edge's transform is projected on the plane (translation x, y; yaw of
//! its rotation) before composing, exact for a robot that does not tilt.
//!
//! Times: header stamps (a zero stamp: the bag's receive time). Some bags stamp the laser
//! with another clock than the odometry; when header stamps put fewer than half the scans
//! near a pose, receive times are tried too, and the one that poses more scans is used.

use super::rosmsg::{PoseMsgKind, TransformMsg};
use super::LoggedScan;
use crate::scan::Pose;
use std::collections::HashMap;

/// Samples either side of a scan at most this far apart (seconds) are interpolated.
pub const MAX_GAP: f64 = 1.0;
/// Otherwise the nearest sample within this many seconds is taken.
pub const MAX_NEAREST: f64 = 0.25;
/// The frames a pose is expressed in, the preferred last.
const WORLD_FRAMES: [&str; 3] = ["odom", "world", "map"];

#[derive(Clone, Copy, Debug)]
struct Sample {
    stamp: f64,
    recv: f64,
    x: f64,
    y: f64,
    yaw: f64,
}

#[derive(Default)]
struct Edge {
    parent: String,
    fixed: bool,
    samples: Vec<Sample>,
}

/// Collects a bag's transforms while it is read, then poses its scans ([`Self::apply`]).
#[derive(Default)]
pub struct PoseTracker {
    /// child frame → edge to its parent (the first parent seen: a frame has one in tf).
    edges: HashMap<String, Edge>,
    odom_child: Option<String>,
    odom_topics: Vec<String>,
    tf_topics: Vec<String>,
    /// Receive time of each scan, by seq (a scan's own stamp is in the LoggedScan).
    scan_recv: Vec<Option<f64>>,
}

fn frame(s: &str) -> String {
    s.trim_start_matches('/').to_string()
}

fn yaw(q: &[f64; 4]) -> f64 {
    let [x, y, z, w] = *q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

fn wrap(a: f64) -> f64 {
    let t = (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI);
    t - std::f64::consts::PI
}

impl PoseTracker {
    /// A message of a pose topic, with the bag's receive time.
    pub fn add(&mut self, topic: &str, kind: PoseMsgKind, msgs: Vec<TransformMsg>, recv: Option<f64>) {
        let fixed = topic.trim_end_matches('/').ends_with("tf_static");
        let list = if kind == PoseMsgKind::Odometry { &mut self.odom_topics } else { &mut self.tf_topics };
        if !list.iter().any(|t| t == topic) {
            list.push(topic.to_string());
        }
        for m in msgs {
            let mut child = frame(&m.child);
            if kind == PoseMsgKind::Odometry {
                if child.is_empty() {
                    child = "base_link".into();
                }
                self.odom_child.get_or_insert_with(|| child.clone());
            }
            let parent = frame(&m.parent);
            if child.is_empty() || parent.is_empty() || child == parent {
                continue;
            }
            let stamp = m.stamp().or(recv);
            let Some(stamp) = stamp else { continue };
            let s = Sample { stamp, recv: recv.unwrap_or(stamp), x: m.translation[0], y: m.translation[1], yaw: yaw(&m.rotation) };
            if !(s.x.is_finite() && s.y.is_finite() && s.yaw.is_finite()) {
                continue;
            }
            let e = self.edges.entry(child).or_insert_with(|| Edge { parent: parent.clone(), fixed, samples: Vec::new() });
            if e.parent == parent {
                e.fixed |= fixed;
                e.samples.push(s);
            }
        }
    }

    /// Records a scan's receive time (call once per scan, in seq order).
    pub fn scan(&mut self, recv: Option<f64>) {
        self.scan_recv.push(recv);
    }

    pub fn is_empty(&self) -> bool {
        self.edges.is_empty()
    }

    /// The edge's transform at time `t` (by header stamp, or by receive time).
    fn edge_at(e: &Edge, t: f64, by_recv: bool) -> Option<(f64, f64, f64)> {
        let key = |s: &Sample| if by_recv { s.recv } else { s.stamp };
        if e.fixed {
            return e.samples.last().map(|s| (s.x, s.y, s.yaw));
        }
        let i = e.samples.partition_point(|s| key(s) <= t);
        let before = i.checked_sub(1).map(|j| e.samples[j]);
        let after = e.samples.get(i).copied();
        if let (Some(a), Some(b)) = (before, after) {
            let (ta, tb) = (key(&a), key(&b));
            if tb - ta <= MAX_GAP {
                let f = if tb > ta { (t - ta) / (tb - ta) } else { 0.0 };
                return Some((a.x + f * (b.x - a.x), a.y + f * (b.y - a.y), wrap(a.yaw + f * wrap(b.yaw - a.yaw))));
            }
        }
        let near = [before, after].into_iter().flatten().min_by(|a, b| (key(a) - t).abs().total_cmp(&(key(b) - t).abs()))?;
        ((key(&near) - t).abs() <= MAX_NEAREST).then_some((near.x, near.y, near.yaw))
    }

    /// The frames from `f` up to the highest world frame: the chain of child frames to
    /// compose, and that world frame. None when `f` reaches no world frame.
    fn chain(&self, f: &str) -> Option<(Vec<String>, String)> {
        let mut chain = Vec::new();
        let mut cur = f.to_string();
        let mut best: Option<(usize, String)> = None;
        while let Some(e) = self.edges.get(&cur) {
            if chain.len() > 64 || chain.contains(&cur) {
                break; // a loop in a corrupt tree
            }
            chain.push(cur.clone());
            cur = e.parent.clone();
            if let Some(rank) = WORLD_FRAMES.iter().position(|w| *w == cur) {
                if best.as_ref().is_none_or(|(r, _)| rank >= *r) {
                    best = Some((chain.len(), cur.clone()));
                }
            }
        }
        let (n, world) = best?;
        chain.truncate(n);
        Some((chain, world))
    }

    fn pose_at(&self, chain: &[String], t: f64, by_recv: bool) -> Option<Pose> {
        // Compose from the world frame down: T = T_world_a * T_a_b * … * T_y_frame.
        let (mut x, mut y, mut th) = (0.0f64, 0.0f64, 0.0f64);
        for c in chain.iter().rev() {
            let (ex, ey, eth) = Self::edge_at(&self.edges[c], t, by_recv)?;
            let (s, co) = th.sin_cos();
            x += co * ex - s * ey;
            y += s * ex + co * ey;
            th = wrap(th + eth);
        }
        Some(Pose { x, y, theta: th })
    }

    /// Fills in the pose of every scan that has none; returns a line saying where the poses
    /// came from (None when the bag has no pose messages).
    pub fn apply(self, scans: &mut [LoggedScan]) -> Option<String> {
        let frames: Vec<(Option<String>, Option<f64>)> = scans.iter().map(|s| (s.frame.clone(), if s.pose.is_none() { s.stamp } else { None })).collect();
        let (poses, source) = self.solve(&frames);
        for (s, p) in scans.iter_mut().zip(poses) {
            if p.is_some() {
                s.pose = p;
            }
        }
        source
    }

    /// The pose of each scan, by seq, from its frame and header stamp (None: leave it
    /// unposed), with the line saying where the poses came from.
    pub fn solve(mut self, scans: &[(Option<String>, Option<f64>)]) -> (Vec<Option<Pose>>, Option<String>) {
        if self.edges.is_empty() {
            return (Vec::new(), None);
        }
        for e in self.edges.values_mut() {
            e.samples.sort_by(|a, b| a.stamp.total_cmp(&b.stamp));
        }
        let fallback: Vec<String> =
            self.odom_child.iter().cloned().chain(["base_link".to_string(), "base_footprint".to_string()]).collect();
        let mut chains: HashMap<Option<String>, Option<(Vec<String>, String, String)>> = HashMap::new();
        let mut resolve = |f: &Option<String>| -> Option<(Vec<String>, String, String)> {
            chains
                .entry(f.clone())
                .or_insert_with(|| {
                    let own = f.as_deref().map(frame).filter(|f| !f.is_empty());
                    own.iter().chain(fallback.iter()).find_map(|c| self.chain(c).map(|(ch, w)| (ch, w, c.clone())))
                })
                .clone()
        };
        let plans: Vec<Option<(Vec<String>, String, String)>> = scans.iter().map(|(f, _)| resolve(f)).collect();
        let run = |by_recv: bool| -> Vec<Option<Pose>> {
            let mut out = Vec::with_capacity(scans.len());
            for (k, ((_, stamp), plan)) in scans.iter().zip(&plans).enumerate() {
                let t = if by_recv { self.scan_recv.get(k).copied().flatten().or(*stamp) } else { *stamp };
                out.push(match (plan, t) {
                    (Some((chain, _, _)), Some(t)) => self.pose_at(chain, t, by_recv),
                    _ => None,
                });
            }
            out
        };
        let count = |v: &[Option<Pose>]| v.iter().filter(|p| p.is_some()).count();
        let mut poses = run(false);
        let mut clock = "header stamps";
        if count(&poses) * 2 < scans.len() {
            let by_recv = run(true);
            if count(&by_recv) > count(&poses) {
                poses = by_recv;
                clock = "bag receive times";
            }
        }
        let n = count(&poses);
        let mut frames: Vec<String> = Vec::new();
        for (ch, w, f) in plans.iter().flatten().map(|(c, w, f)| (c.len(), w, f)) {
            let d = format!("{f} in {w} ({ch} transform{})", if ch == 1 { "" } else { "s" });
            if !frames.contains(&d) {
                frames.push(d);
            }
        }
        let topics: Vec<&str> = self.odom_topics.iter().chain(&self.tf_topics).map(String::as_str).collect();
        let line = format!(
            "{}: {n} of {} scans posed{}, by {clock}",
            topics.join(", "),
            scans.len(),
            if frames.is_empty() { " (no scan frame reaches map, world or odom)".to_string() } else { format!(" as {}", frames.join("; ")) },
        );
        (poses, Some(line))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::readers::rosmsg::tests::transform as tf;
    use crate::scan::Scan;

    fn scan(seq: usize, t: f64, frame: &str) -> LoggedScan {
        let mut s = LoggedScan::new(seq, Scan::new(vec![1.0; 3], -1.0, 1.0, 10.0).unwrap());
        s.stamp = Some(t);
        s.frame = Some(frame.into());
        s
    }

    #[test]
    fn chain_to_map_interpolated_and_composed() {
        let mut p = PoseTracker::default();
        // laser 0.2 m ahead of base_link, turned 90°; base moves along x in odom; map→odom
        // a fixed offset of (10, 0) turned 90°.
        p.add("/tf_static", PoseMsgKind::Tf, vec![tf(1.0, "base_link", "laser", 0.2, 0.0, std::f64::consts::FRAC_PI_2)], Some(1.0));
        for k in 0..=10 {
            let t = 100.0 + k as f64 * 0.1;
            p.add("/odom", PoseMsgKind::Odometry, vec![tf(t, "odom", "base_link", k as f64 * 0.1, 0.0, 0.0)], Some(t));
        }
        p.add("/tf", PoseMsgKind::Tf, vec![tf(100.0, "/map", "/odom", 10.0, 0.0, std::f64::consts::FRAC_PI_2)], Some(100.0));
        p.add("/tf", PoseMsgKind::Tf, vec![tf(101.0, "map", "odom", 10.0, 0.0, std::f64::consts::FRAC_PI_2)], Some(101.0));
        let mut scans = vec![scan(0, 100.55, "laser"), scan(1, 105.0, "laser"), scan(2, 100.5, "other_frame")];
        let line = p.apply(&mut scans).unwrap();
        let a = scans[0].pose.as_ref().unwrap();
        // base at x=0.55 in odom, laser at 0.75; in map: (10, 0.75), heading 180°.
        assert!((a.x - 10.0).abs() < 1e-9 && (a.y - 0.75).abs() < 1e-9, "{a:?}");
        assert!((a.theta.abs() - std::f64::consts::PI).abs() < 1e-9, "{a:?}");
        assert!(scans[1].pose.is_none(), "4 s after the last odometry: no pose");
        // an unknown frame falls back to the robot's (base_link): (10, 0.5), heading 90°
        let c = scans[2].pose.as_ref().unwrap();
        assert!((c.x - 10.0).abs() < 1e-9 && (c.y - 0.5).abs() < 1e-9 && (c.theta - std::f64::consts::FRAC_PI_2).abs() < 1e-9, "{c:?}");
        assert!(line.contains("2 of 3 scans posed") && line.contains("laser in map (3 transforms)"), "{line}");
    }

    #[test]
    fn odom_only_and_angle_wrap() {
        let mut p = PoseTracker::default();
        p.add("/odom", PoseMsgKind::Odometry, vec![tf(10.0, "odom", "base_footprint", 1.0, 2.0, 3.0)], None);
        p.add("/odom", PoseMsgKind::Odometry, vec![tf(10.2, "odom", "base_footprint", 1.0, 4.0, -3.0)], None);
        let mut scans = vec![scan(0, 10.1, "laser"), scan(1, 10.3, "laser")];
        let line = p.apply(&mut scans).unwrap();
        let a = scans[0].pose.as_ref().unwrap();
        assert!((a.y - 3.0).abs() < 1e-9);
        // 3 and -3 rad are 0.28 rad apart across ±π: the midpoint is π, not 0
        assert!((a.theta.abs() - std::f64::consts::PI).abs() < 1e-9, "{a:?}");
        let b = scans[1].pose.as_ref().unwrap();
        assert_eq!((b.x, b.y), (1.0, 4.0), "nearest within {MAX_NEAREST} s");
        assert!(line.starts_with("/odom: 2 of 2 scans posed as base_footprint in odom"), "{line}");
    }

    #[test]
    fn receive_times_when_the_clocks_disagree() {
        let mut p = PoseTracker::default();
        for k in 0..5 {
            let t = 5000.0 + k as f64;
            p.add("/odom", PoseMsgKind::Odometry, vec![tf(t, "odom", "base_link", k as f64, 0.0, 0.0)], Some(t));
        }
        // scans stamped by a sensor clock a year earlier, received at 5001.5 and 5002
        let mut scans = vec![scan(0, 1000.0, "laser"), scan(1, 1000.5, "laser")];
        p.scan(Some(5001.5));
        p.scan(Some(5002.0));
        let line = p.apply(&mut scans).unwrap();
        assert_eq!(scans[0].pose.as_ref().unwrap().x, 1.5);
        assert!(line.contains("by bag receive times"), "{line}");
    }
}
