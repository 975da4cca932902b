//! DP-SLAM logs (Duke): `Odometry x y theta` and `Laser n r_0 … r_{n-1}` lines, ranges in
//! metres. The scans are a SICK LMS's, n = 181 beams at 1° over 180° from −90° (step
//! π/(n−1), as the CARMEN logs); each takes the pose of the last `Odometry` line before it.
//!
//! SICK LMS in millimetre mode reports "no return" and dazzle as the codes 8183, 8187 and
//! 8191 mm, so a log whose largest reading is among them has `range_max` 8.183 m; other
//! logs use their largest reading, as docs/model-bundle.md §3 does for CARMEN.

use super::{open_maybe_gz, read_error, Log, LogFormat, LoggedScan, TopicCounter};
use crate::error::Result;
use crate::scan::{Pose, Scan, MAX_BEAMS};
use std::io::BufRead;
use std::path::Path;

const SICK_NO_RETURN_M: f64 = 8.183;

pub fn read(path: &Path) -> Result<Log> {
    let mut raws: Vec<(Vec<f64>, Option<Pose>)> = Vec::new();
    let mut topics = TopicCounter::default();
    let mut pose = None;
    for (lineno, line) in open_maybe_gz(path)?.lines().enumerate() {
        let at = |msg: String| read_error(path, format!("line {}: {msg}", lineno + 1));
        let line = line.map_err(|e| at(e.to_string()))?;
        let mut it = line.split_ascii_whitespace();
        let keyword = it.next();
        let mut num = |what: &str| -> Result<f64> {
            let t = it.next().ok_or_else(|| at(format!("missing {what}")))?;
            t.parse::<f64>().map_err(|_| at(format!("{what} \"{t}\" is not a number")))
        };
        match keyword {
            Some("Odometry") => {
                pose = Some(Pose { x: num("x")?, y: num("y")?, theta: num("theta")? });
                topics.add("Odometry", "Odometry", false);
            }
            Some("Laser") => {
                let n = num("beam count")?;
                if !(n >= 1.0 && n <= MAX_BEAMS as f64 && n.fract() == 0.0) {
                    return Err(at(format!("beam count {n} is not a positive integer up to {MAX_BEAMS}")));
                }
                let ranges = (0..n as usize).map(|i| num(&format!("range {i}"))).collect::<Result<Vec<f64>>>()?;
                raws.push((ranges, pose.clone()));
                topics.add("Laser", "Laser", true);
            }
            None => {}
            Some(other) => return Err(at(format!("unknown line kind \"{other}\" (a DP-SLAM log has Odometry and Laser lines)"))),
        }
    }
    let max = raws.iter().flat_map(|(r, _)| r.iter()).copied().filter(|x| x.is_finite()).fold(0.0f64, f64::max);
    let range_max = if (SICK_NO_RETURN_M..8.192).contains(&max) {
        SICK_NO_RETURN_M
    } else if max > 0.0 {
        max
    } else {
        f64::INFINITY
    };
    let scans = raws
        .into_iter()
        .enumerate()
        .map(|(seq, (ranges, pose))| {
            let n = ranges.len();
            let inc = if n > 1 { std::f64::consts::PI / (n - 1) as f64 } else { std::f64::consts::PI };
            let scan = Scan::new(ranges.iter().map(|&x| x as f32).collect(), -std::f64::consts::FRAC_PI_2, inc, range_max)
                .map_err(|e| read_error(path, format!("scan {seq}: {e}")))?;
            let mut s = LoggedScan::new(seq, scan);
            s.pose = pose;
            s.topic = Some("Laser".into());
            Ok(s)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Log { format: LogFormat::DpSlam, scans, topics: topics.into_vec(), host: None, pose_source: None, stopped: None })
}
