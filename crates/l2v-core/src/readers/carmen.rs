//! CARMEN logs and the full-rate text logs of the shared data.
//!
//! CARMEN laser lines (carmen/src/logger/writelog.c):
//!
//! ```text
//! FLASER n r… x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp
//! RLASER n r… x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp
//! RAWLASERk laser_type start_angle fov angular_res max_range accuracy remission_mode
//!           n r… m remission… ipc_timestamp ipc_hostname logger_timestamp        (k = 1..4)
//! ROBOTLASERk laser_type start_angle fov angular_res max_range accuracy remission_mode
//!           n r… m remission… laser_x laser_y laser_theta robot_x robot_y robot_theta
//!           tv rv forward_safety side_safety turn_axis ipc_timestamp ipc_hostname logger_timestamp
//! ```
//!
//! `FLASER`/`RLASER` (and the full-rate `index n r… x y theta` lines) carry no angles: they
//! hold 180° scans starting at −90° with CARMEN's step (π/(n−1) for the full-rate logs),
//! and `range_max` follows from the log's largest reading of that message kind
//! (docs/model-bundle.md §3). Numbers are parsed as float64 and ranges rounded to float32,
//! as training does. `RAWLASER`/`ROBOTLASER` carry their own start angle,
//! resolution and maximum range; beam i is at `start_angle + i·angular_res`, as CARMEN
//! draws them.
//!
//! Poses: `FLASER`/`RLASER` x y theta and `ROBOTLASER` laser_x/y/theta (the laser's pose,
//! corrected where the log was); `RAWLASER` has none, so it takes the last `ODOM` pose.

use super::{open_maybe_gz, read_error, Log, LogFormat, LoggedScan, PassEnd, Sink, TopicCounter, TopicInfo};
use crate::error::Result;
use crate::scan::{Pose, Scan};
use std::io::BufRead;
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// The laser lines of a CARMEN log.
    Carmen,
    /// One scan a line: `index n r_0 … r_{n-1} x y theta`.
    FullRate,
}

/// The laser message kinds, and the laser each belongs to (1 front, 2 rear, 3, 4).
const LASER_KINDS: [(&str, u8); 10] = [
    ("FLASER", 1),
    ("RLASER", 2),
    ("ROBOTLASER1", 1),
    ("ROBOTLASER2", 2),
    ("RAWLASER1", 1),
    ("RAWLASER2", 2),
    ("RAWLASER3", 3),
    ("RAWLASER4", 4),
    ("LASER3", 3),
    ("LASER4", 4),
];

/// Other message kinds CARMEN logs hold (skipped, but they identify a CARMEN log).
const OTHER_KINDS: [&str; 14] =
    ["ODOM", "PARAM", "NEFF", "SYNC", "TRUEPOS", "GPSNMEA", "GPSGGA", "GPSRMC", "SONAR", "BUMPER", "IMU", "VECTORMOVE", "ROBOTVELOCITY", "FOLLOW-TRAJECTORY"];

/// Whether a line's first token is a CARMEN message kind.
pub fn is_keyword(tok: &str) -> bool {
    LASER_KINDS.iter().any(|(k, _)| *k == tok) || OTHER_KINDS.contains(&tok)
}

/// The default choice of a CARMEN log's laser kinds: one per laser, because loggers write
/// one laser as several kinds (`ROBOTLASER1` and `RAWLASER1`, converted logs also
/// `FLASER`). `ROBOTLASER` is preferred (its own angles and a pose), then `FLASER`/`RLASER`,
/// then `RAWLASER`.
pub fn default_kinds(lasers: &[&TopicInfo]) -> Vec<String> {
    let mut out = Vec::new();
    for laser in 1..=4u8 {
        let pref: [String; 4] = [
            format!("ROBOTLASER{laser}"),
            match laser {
                1 => "FLASER".into(),
                2 => "RLASER".into(),
                n => format!("LASER{n}"),
            },
            format!("RAWLASER{laser}"),
            String::new(),
        ];
        if let Some(k) = pref.iter().find(|k| lasers.iter().any(|t| &t.name == *k)) {
            out.push(k.clone());
        }
    }
    out
}

/// The parts of a laser line; the angles and range_max where the line has them.
struct Raw {
    kind: &'static str,
    ranges: Vec<f64>,
    /// (start angle, increment, max range) of RAWLASER/ROBOTLASER lines.
    geometry: Option<(f64, f64, f64)>,
    pose: Option<Pose>,
    stamp: Option<f64>,
    host: Option<String>,
}

struct Tokens<'a>(std::str::SplitAsciiWhitespace<'a>);

impl<'a> Tokens<'a> {
    fn next(&mut self) -> Option<&'a str> {
        self.0.next()
    }
    fn f64(&mut self, what: &str) -> std::result::Result<f64, String> {
        let t = self.0.next().ok_or_else(|| format!("missing {what}"))?;
        t.parse::<f64>().map_err(|_| format!("{what} \"{t}\" is not a number"))
    }
    fn count(&mut self, what: &str) -> std::result::Result<usize, String> {
        let n = self.f64(what)?;
        if !(n >= 0.0 && n <= crate::scan::MAX_BEAMS as f64 && n.fract() == 0.0) {
            return Err(format!("{what} {n} is not an integer from 0 to {}", crate::scan::MAX_BEAMS));
        }
        Ok(n as usize)
    }
    fn ranges(&mut self, n: usize) -> std::result::Result<Vec<f64>, String> {
        (0..n).map(|i| self.f64(&format!("range {i}"))).collect()
    }
    fn pose(&mut self) -> std::result::Result<Pose, String> {
        Ok(Pose { x: self.f64("x")?, y: self.f64("y")?, theta: self.f64("theta")? })
    }
    /// A pose when all three numbers are there (hand-made logs leave it out).
    fn opt_pose(&mut self) -> std::result::Result<Option<Pose>, String> {
        let num = |t: &str, what: &str| t.parse::<f64>().map_err(|_| format!("{what} \"{t}\" is not a number"));
        match (self.next(), self.next(), self.next()) {
            (Some(x), Some(y), Some(th)) => Ok(Some(Pose { x: num(x, "x")?, y: num(y, "y")?, theta: num(th, "theta")? })),
            _ => Ok(None),
        }
    }
    /// `ipc_timestamp ipc_hostname logger_timestamp`, which some converted logs lack.
    fn trailer(&mut self) -> (Option<f64>, Option<String>) {
        let stamp = self.next().and_then(|t| t.parse::<f64>().ok());
        let host = self.next().map(str::to_string);
        (stamp, host)
    }
}

fn beam_count(t: &mut Tokens) -> std::result::Result<usize, String> {
    let n = t.count("beam count")?;
    if n == 0 {
        return Err("beam count 0: a scan needs at least one beam".into());
    }
    Ok(n)
}

/// `ODOM x y theta …`: the pose RAWLASER lines inherit.
fn parse_odom(line: &str) -> std::result::Result<Option<Pose>, String> {
    let mut t = Tokens(line.split_ascii_whitespace());
    if t.next() != Some("ODOM") {
        return Ok(None);
    }
    t.pose().map(Some)
}

fn parse_line(format: Format, line: &str, odom: &Option<Pose>) -> std::result::Result<Option<Raw>, String> {
    let mut t = Tokens(line.split_ascii_whitespace());
    if format == Format::FullRate {
        if line.starts_with('#') || line.trim().is_empty() {
            return Ok(None);
        }
        t.f64("scan index")?;
        let n = beam_count(&mut t)?;
        let ranges = t.ranges(n)?;
        let pose = t.opt_pose()?;
        return Ok(Some(Raw { kind: "", ranges, geometry: None, pose, stamp: None, host: None }));
    }
    let Some(first) = t.next() else { return Ok(None) };
    let Some(&(kind, _)) = LASER_KINDS.iter().find(|(k, _)| *k == first) else { return Ok(None) };
    if kind.ends_with("LASER") || kind.starts_with("LASER") {
        // FLASER, RLASER, LASER3/4: n r… x y theta odom… trailer.
        let n = beam_count(&mut t)?;
        let ranges = t.ranges(n)?;
        let pose = t.opt_pose()?;
        let _odom = (t.next(), t.next(), t.next());
        let (stamp, host) = t.trailer();
        return Ok(Some(Raw { kind, ranges, geometry: None, pose, stamp, host }));
    }
    // RAWLASERk / ROBOTLASERk
    let _laser_type = t.f64("laser_type")?;
    let start = t.f64("start_angle")?;
    let _fov = t.f64("field_of_view")?;
    let res = t.f64("angular_resolution")?;
    let max = t.f64("maximum_range")?;
    let _accuracy = t.f64("accuracy")?;
    let _remission_mode = t.f64("remission_mode")?;
    let n = beam_count(&mut t)?;
    let ranges = t.ranges(n)?;
    let m = t.count("remission count")?;
    for i in 0..m {
        t.f64(&format!("remission {i}"))?;
    }
    let pose = if kind.starts_with("ROBOTLASER") {
        let laser = t.pose()?;
        let _robot = t.pose()?;
        for what in ["tv", "rv", "forward_safety_dist", "side_safety_dist", "turn_axis"] {
            t.f64(what)?;
        }
        Some(laser)
    } else {
        odom.clone()
    };
    let (stamp, host) = t.trailer();
    Ok(Some(Raw { kind, ranges, geometry: Some((start, res, max)), pose, stamp, host }))
}

/// Beam step of a CARMEN `FLASER` line of `n` beams over 180° (CARMEN's
/// `carmen_laser_get_angle_increment`): 1° for 180/181 beams, 0.5° for 360/361, 0.25° for
/// 400/401, else π/(n−1). docs/model-bundle.md §3; training/l2v_training/data.py agrees.
pub fn carmen_angle_increment(n: usize) -> f64 {
    use std::f64::consts::PI;
    match n {
        180 | 181 => PI / 180.0,
        360 | 361 => PI / 360.0,
        400 | 401 => PI / 720.0,
        _ => full_rate_angle_increment(n),
    }
}

/// Beam step of the full-rate logs: n beams spanning 180° (their README).
pub fn full_rate_angle_increment(n: usize) -> f64 {
    if n > 1 {
        std::f64::consts::PI / (n - 1) as f64
    } else {
        std::f64::consts::PI
    }
}

/// The "no return" threshold of a log whose largest reading is `m`: logs saturate at the
/// sensor maximum written with small jitter (81.83, 81.91, 50.0 …), so everything within
/// 10 cm of it is no return; a log that never reaches 20 m never saturated, keep it all.
/// Rounded to millimetres, as the training reader does.
pub fn detect_range_max(m: f64) -> f64 {
    if !(m > 0.0) {
        f64::INFINITY
    } else if m >= 20.0 {
        ((m - 0.1) * 1000.0).round() / 1000.0
    } else {
        ((m + 1.0) * 1000.0).round() / 1000.0
    }
}

/// Reads the scans of a CARMEN or full-rate log (plain or gzipped): for CARMEN the
/// default choice of laser kinds ([`default_kinds`]), for full-rate every line.
pub fn read(path: &Path, format: Format) -> Result<Vec<LoggedScan>> {
    let format = Some(if format == Format::Carmen { LogFormat::Carmen } else { LogFormat::FullRate });
    super::read(path, &super::Options { topics: Vec::new(), format }).map(|l| l.scans)
}

/// Every laser scan of a CARMEN or full-rate log, all kinds.
pub fn read_log(path: &Path, format: Format) -> Result<Log> {
    super::read_all(path, if format == Format::Carmen { LogFormat::Carmen } else { LogFormat::FullRate })
}

/// What the scan pass needs from the survey: each kind's largest reading, for the kinds
/// whose lines carry no maximum range (§3).
pub(crate) struct Survey {
    format: Format,
    log_max: Vec<(&'static str, f64)>,
}

/// The reader loop: every laser line of the log (streamed through gunzip), parsed, with its
/// seq, in order; the message kinds counted into `topics`.
fn each_raw(path: &Path, format: Format, topics: &mut TopicCounter, f: &mut dyn FnMut(usize, Raw) -> Result<()>) -> Result<()> {
    let reader = open_maybe_gz(path)?;
    let mut odom = None;
    let mut seq = 0usize;
    for (lineno, line) in reader.lines().enumerate() {
        let at = |msg: String| read_error(path, format!("line {}: {msg}", lineno + 1));
        let line = line.map_err(|e| at(e.to_string()))?;
        if format == Format::Carmen {
            if let Some(p) = parse_odom(&line).map_err(|m| at(format!("ODOM: {m}")))? {
                odom = Some(p);
                continue;
            }
            if let Some(k) = line.split_ascii_whitespace().next().filter(|k| OTHER_KINDS.contains(k)) {
                topics.add(k, k, false);
                continue;
            }
        }
        match parse_line(format, &line, &odom) {
            Ok(Some(r)) => {
                if format == Format::Carmen {
                    topics.add(r.kind, r.kind, true);
                }
                f(seq, r)?;
                seq += 1;
            }
            Ok(None) => {}
            Err(msg) => {
                let kind = line.split_ascii_whitespace().next().unwrap_or("");
                return Err(at(if format == Format::Carmen { format!("{kind}: {msg}") } else { msg }));
            }
        }
    }
    Ok(())
}

/// The first pass: the kinds, the host and the kinds' largest readings.
pub(crate) fn survey(path: &Path, format: Format) -> Result<(PassEnd, Survey)> {
    let mut topics = TopicCounter::default();
    let mut host = None;
    let mut log_max: Vec<(&'static str, f64)> = Vec::new();
    each_raw(path, format, &mut topics, &mut |_, r| {
        if host.is_none() {
            host = r.host.clone();
        }
        if r.geometry.is_none() {
            let m = r.ranges.iter().copied().filter(|x| x.is_finite()).fold(0.0f64, f64::max);
            match log_max.iter_mut().find(|(k, _)| *k == r.kind) {
                Some((_, v)) => *v = v.max(m),
                None => log_max.push((r.kind, m)),
            }
        }
        Ok(())
    })?;
    Ok((PassEnd { topics: topics.into_vec(), host, stopped: None }, Survey { format, log_max }))
}

/// The second pass: the scans of the kinds in `keep` (full-rate lines have no kind and are
/// all kept) with `seq >= skip_below`, to the sink.
pub(crate) fn scans(path: &Path, survey: &Survey, keep: &[String], skip_below: usize, sink: &mut Sink) -> Result<()> {
    let format = survey.format;
    let mut topics = TopicCounter::default();
    each_raw(path, format, &mut topics, &mut |seq, r| {
        if seq < skip_below || !(r.kind.is_empty() || keep.iter().any(|k| k == r.kind)) {
            return Ok(());
        }
        let n = r.ranges.len();
        let (angle_min, inc, range_max) = match r.geometry {
            Some(g) => g,
            None => {
                let m = survey.log_max.iter().find(|(k, _)| *k == r.kind).map(|(_, v)| *v).unwrap_or(0.0);
                let inc = match format {
                    Format::Carmen => carmen_angle_increment(n),
                    Format::FullRate => full_rate_angle_increment(n),
                };
                (-std::f64::consts::FRAC_PI_2, inc, detect_range_max(m))
            }
        };
        let scan = Scan::new(r.ranges.iter().map(|&x| x as f32).collect(), angle_min, inc, range_max)
            .map_err(|e| read_error(path, format!("scan {seq} ({}): {e}", if r.kind.is_empty() { "line" } else { r.kind })))?;
        let mut s = LoggedScan::new(seq, scan);
        s.stamp = r.stamp;
        s.pose = r.pose;
        s.topic = (!r.kind.is_empty()).then(|| r.kind.to_string());
        sink(s, 0)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn tmp(name: &str, body: &str) -> std::path::PathBuf {
        let p = std::env::temp_dir().join(format!("l2v-carmen-{}-{name}", std::process::id()));
        std::fs::File::create(&p).unwrap().write_all(body.as_bytes()).unwrap();
        p
    }

    #[test]
    fn reads_flaser_lines_and_skips_others() {
        let p = tmp("a.log", "# comment\nODOM 0 0 0\nFLASER 3 1.0 2.0 81.83 0.5 0.25 0.1 0 0 0 12.5 host 12.6\nFLASER 3 1.5 2.5 3.0 1 2 3 0 0 0 13.0 host 13.1\n");
        let s = read(&p, Format::Carmen).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].scan.ranges, vec![1.0, 2.0, 81.83]);
        assert_eq!(s[0].scan.range_max, 81.73, "10 cm below the saturation value");
        assert_eq!(s[0].pose, Some(Pose { x: 0.5, y: 0.25, theta: 0.1 }));
        assert_eq!(s[1].stamp, Some(13.0));
        assert_eq!(s[1].topic.as_deref(), Some("FLASER"));
        assert!((s[0].scan.angle_increment - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(read_log(&p, Format::Carmen).unwrap().host.as_deref(), Some("host"));
    }

    #[test]
    fn garbage_is_an_error_with_the_line() {
        let p = tmp("b.log", "FLASER 3 1.0 2.0 x 0 0 0\n");
        let e = read(&p, Format::Carmen).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("range 2"), "{e}");
        let p = tmp("c.log", "FLASER 5 1.0 2.0\n");
        assert!(read(&p, Format::Carmen).unwrap_err().to_string().contains("missing range 2"));
        let p = tmp("c2.log", "FLASER 0 0 0 0\n");
        assert!(read(&p, Format::Carmen).unwrap_err().to_string().contains("beam count 0"));
        let p = tmp("c3.log", "FLASER 1e9 1\n");
        assert!(read(&p, Format::Carmen).unwrap_err().to_string().contains("beam count"));
    }

    #[test]
    fn full_rate_lines() {
        let p = tmp("d.txt", "# header\n0 2 1.0 2.0 0.1 0.2 0.3\n1 2 1.5 2.5 0.1 0.2 0.3\n");
        let s = read(&p, Format::FullRate).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s[1].scan.ranges, vec![1.5, 2.5]);
        assert_eq!(s[1].pose, Some(Pose { x: 0.1, y: 0.2, theta: 0.3 }));
        assert_eq!(s[1].topic, None);
    }

    const RAW: &str = "RAWLASER1 0 -1.5 3.0 0.0174533 8.0 0.01 0 3 1.0 2.0 8.0 0 10.5 robby 10.6\n";
    const ROBOT: &str = "ROBOTLASER1 0 -1.0 2.0 1.0 20.0 0.01 0 3 1.0 2.0 3.0 2 7 8 1.0 2.0 0.5 0.9 1.9 0.5 0 0 0.1 0.1 0 11.5 robby 11.6\n";

    #[test]
    fn rawlaser_and_robotlaser_lines() {
        let p = tmp("e.log", &format!("ODOM 4 5 0.25 0 0 0 9.0 robby 9.1\n{RAW}{ROBOT}RLASER 2 3.0 4.0 0 0 0 0 0 0 12 robby 12.1\n"));
        let log = read_log(&p, Format::Carmen).unwrap();
        assert_eq!(log.scans.len(), 3);
        let raw = &log.scans[0];
        assert_eq!(raw.topic.as_deref(), Some("RAWLASER1"));
        assert_eq!(raw.scan.angle_min, -1.5);
        assert_eq!(raw.scan.angle_increment, 0.0174533);
        assert_eq!(raw.scan.range_max, 8.0);
        assert_eq!(raw.pose, Some(Pose { x: 4.0, y: 5.0, theta: 0.25 }), "RAWLASER takes the last ODOM pose");
        let robot = &log.scans[1];
        assert_eq!(robot.scan.ranges, vec![1.0, 2.0, 3.0]);
        assert_eq!((robot.scan.angle_min, robot.scan.angle_increment, robot.scan.range_max), (-1.0, 1.0, 20.0));
        assert_eq!(robot.pose, Some(Pose { x: 1.0, y: 2.0, theta: 0.5 }), "the laser's pose");
        assert_eq!(robot.stamp, Some(11.5));
        assert_eq!(log.scans[2].scan.range_max, detect_range_max(4.0), "RLASER: §3 from the largest RLASER reading");
        // Default: ROBOTLASER1 for the front laser (not RAWLASER1 too), RLASER for the rear.
        let s = read(&p, Format::Carmen).unwrap();
        assert_eq!(s.iter().map(|s| s.topic.clone().unwrap()).collect::<Vec<_>>(), ["ROBOTLASER1", "RLASER"]);
        assert_eq!(s.iter().map(|s| s.seq).collect::<Vec<_>>(), [1, 2], "seq counts all laser lines");
    }

    #[test]
    fn robotlaser_cut_short_is_an_error() {
        let cut = &ROBOT[..ROBOT.find(" 0.9").unwrap()];
        let p = tmp("f.log", &format!("{cut}\n"));
        let e = read(&p, Format::Carmen).unwrap_err().to_string();
        assert!(e.contains("line 1: ROBOTLASER1: missing x"), "{e}");
    }
}
