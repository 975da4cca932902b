//! BreezySLAM's `.dat` logs (Mines ParisTech, Hokuyo URG-04LX on a wheeled robot): one scan
//! a line of 707 numbers — timestamp (µs), one unnamed token, left and right wheel
//! odometry, 20 auxiliary values, then 682 ranges in millimetres, 0 meaning no return.
//!
//! The 682 beams are the URG-04LX's measurement steps 44..=725 of 1024 per turn, step 384
//! straight ahead, counter-clockwise (Hokuyo's SCIP protocol): beam i is at
//! `(44 + i − 384)·2π/1024` — about ±120°, the "240°" BreezySLAM rounds it to. The sensor
//! measures 20 mm to 5.6 m: readings under 20 mm are its error codes.

use super::{open_maybe_gz, read_error, Log, LogFormat, LoggedScan, TopicCounter};
use crate::error::Result;
use crate::scan::Scan;
use std::io::BufRead;
use std::path::Path;

/// Tokens on a line: 24 leading values and 682 ranges.
pub const TOKENS: usize = HEAD + BEAMS;
const HEAD: usize = 25;
pub const BEAMS: usize = 682;
const STEP: f64 = 2.0 * std::f64::consts::PI / 1024.0;
pub const ANGLE_MIN: f64 = (44.0 - 384.0) * STEP;
pub const RANGE_MIN_M: f64 = 0.02;
pub const RANGE_MAX_M: f64 = 5.6;
/// The one "topic" of a BreezySLAM log.
pub const TOPIC: &str = "laser";

pub fn read(path: &Path) -> Result<Log> {
    let mut scans = Vec::new();
    let mut topics = TopicCounter::default();
    for (lineno, line) in open_maybe_gz(path)?.lines().enumerate() {
        let at = |msg: String| read_error(path, format!("line {}: {msg}", lineno + 1));
        let line = line.map_err(|e| at(e.to_string()))?;
        if line.trim().is_empty() {
            continue;
        }
        let toks: Vec<&str> = line.split_ascii_whitespace().collect();
        if toks.len() != TOKENS {
            return Err(at(format!("{} values, but a BreezySLAM line has {TOKENS} (25 + {BEAMS} ranges)", toks.len())));
        }
        let num = |i: usize| toks[i].parse::<f64>().map_err(|_| at(format!("value {} \"{}\" is not a number", i + 1, toks[i])));
        let stamp_us = num(0)?;
        let ranges = (HEAD..TOKENS).map(|i| num(i).map(|mm| (mm / 1000.0) as f32)).collect::<Result<Vec<f32>>>()?;
        let scan = Scan::new(ranges, ANGLE_MIN, STEP, RANGE_MAX_M).map_err(|e| at(e.to_string()))?;
        let mut s = LoggedScan::new(scans.len(), scan);
        s.stamp = Some(stamp_us * 1e-6);
        s.range_min = Some(RANGE_MIN_M);
        s.topic = Some(TOPIC.into());
        topics.add(TOPIC, "URG-04LX", true);
        scans.push(s);
    }
    Ok(Log { format: LogFormat::Breezy, scans, topics: topics.into_vec(), host: None, pose_source: None, stopped: None })
}
