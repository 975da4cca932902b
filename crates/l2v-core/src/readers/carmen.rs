//! CARMEN logs (`FLASER n r… x y theta odom_x odom_y odom_theta timestamp host logger_ts`)
//! and the full-rate text logs of the shared data (`index n r… x y theta`).
//!
//! Both hold 180° scans starting at −90° with step π/(n−1) (docs/model-bundle.md §3);
//! numbers are parsed as float64 and ranges rounded to float32, as training does.

use super::{open_maybe_gz, LoggedScan};
use crate::error::{Error, Result};
use crate::scan::{Pose, Scan};
use std::io::BufRead;
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// `FLASER` lines of a CARMEN log.
    Carmen,
    /// One scan a line: `index n r_0 … r_{n-1} x y theta`.
    FullRate,
}

struct Raw {
    ranges: Vec<f64>,
    pose: Option<Pose>,
    stamp: Option<f64>,
}

fn parse_f64(tok: Option<&str>, what: &str) -> std::result::Result<f64, String> {
    let t = tok.ok_or_else(|| format!("missing {what}"))?;
    t.parse::<f64>().map_err(|_| format!("{what} \"{t}\" is not a number"))
}

fn parse_line(format: Format, line: &str) -> std::result::Result<Option<Raw>, String> {
    let mut it = line.split_ascii_whitespace();
    match format {
        Format::Carmen => {
            if it.next() != Some("FLASER") {
                return Ok(None);
            }
        }
        Format::FullRate => {
            if line.starts_with('#') || line.trim().is_empty() {
                return Ok(None);
            }
            parse_f64(it.next(), "scan index")?;
        }
    }
    let n = parse_f64(it.next(), "beam count")?;
    if !(n >= 1.0 && n <= crate::scan::MAX_BEAMS as f64 && n.fract() == 0.0) {
        return Err(format!("beam count {n} is not a positive integer up to {}", crate::scan::MAX_BEAMS));
    }
    let mut ranges = Vec::with_capacity(n as usize);
    for i in 0..n as usize {
        ranges.push(parse_f64(it.next(), &format!("range {i}"))?);
    }
    let pose = match (it.next(), it.next(), it.next()) {
        (Some(x), Some(y), Some(t)) => Some(Pose { x: parse_f64(Some(x), "x")?, y: parse_f64(Some(y), "y")?, theta: parse_f64(Some(t), "theta")? }),
        _ => None,
    };
    let stamp = if format == Format::Carmen {
        // odom x y theta, then the timestamp
        let _ = (it.next(), it.next(), it.next());
        it.next().and_then(|t| t.parse::<f64>().ok())
    } else {
        None
    };
    Ok(Some(Raw { ranges, pose, stamp }))
}

/// Reads every scan of a CARMEN or full-rate log (plain or gzipped). `range_max` is the
/// log's sensor maximum: the largest reading in the log.
pub fn read(path: &Path, format: Format) -> Result<Vec<LoggedScan>> {
    let reader = open_maybe_gz(path)?;
    let mut raws = Vec::new();
    for (lineno, line) in reader.lines().enumerate() {
        let line = line.map_err(|e| Error::Read { path: path.display().to_string(), msg: format!("line {}: {e}", lineno + 1) })?;
        match parse_line(format, &line) {
            Ok(Some(r)) => raws.push(r),
            Ok(None) => {}
            Err(msg) => return Err(Error::Read { path: path.display().to_string(), msg: format!("line {}: {msg}", lineno + 1) }),
        }
    }
    let range_max = raws.iter().flat_map(|r| r.ranges.iter()).copied().filter(|r| r.is_finite()).fold(0.0f64, f64::max);
    let range_max = if range_max > 0.0 { range_max } else { f64::INFINITY };
    raws.into_iter()
        .enumerate()
        .map(|(seq, r)| {
            let n = r.ranges.len();
            let inc = if n > 1 { std::f64::consts::PI / (n - 1) as f64 } else { std::f64::consts::PI };
            let scan = Scan::new(r.ranges.iter().map(|&x| x as f32).collect(), -std::f64::consts::FRAC_PI_2, inc, range_max)
                .map_err(|e| Error::Read { path: path.display().to_string(), msg: format!("scan {seq}: {e}") })?;
            Ok(LoggedScan { seq, scan, stamp: r.stamp, pose: r.pose })
        })
        .collect()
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
        assert_eq!(s[0].scan.range_max, 81.83);
        assert_eq!(s[0].pose, Some(Pose { x: 0.5, y: 0.25, theta: 0.1 }));
        assert_eq!(s[1].stamp, Some(13.0));
        assert!((s[0].scan.angle_increment - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn garbage_is_an_error_with_the_line() {
        let p = tmp("b.log", "FLASER 3 1.0 2.0 x 0 0 0\n");
        let e = read(&p, Format::Carmen).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("range 2"), "{e}");
        let p = tmp("c.log", "FLASER 5 1.0 2.0\n");
        assert!(read(&p, Format::Carmen).unwrap_err().to_string().contains("missing range 2"));
    }

    #[test]
    fn full_rate_lines() {
        let p = tmp("d.txt", "# header\n0 2 1.0 2.0 0.1 0.2 0.3\n1 2 1.5 2.5 0.1 0.2 0.3\n");
        let s = read(&p, Format::FullRate).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s[1].scan.ranges, vec![1.5, 2.5]);
    }
}
