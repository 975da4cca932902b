//! `l2v`: the command-line side of laser2vec — read robot logs, rasterize scans the way the
//! extension does, and turn logs into rows for PostgreSQL's COPY.

use l2v_core::bitmap::rasterize;
use l2v_core::readers::carmen::{self, Format};
use l2v_core::readers::LoggedScan;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

const USAGE: &str = "\
usage:
  l2v bitmaps --log FILE [--format carmen|fullrate] [--limit N] [--window FIRST LAST]
      one JSON line per scan: {\"index\", \"pixels\", \"sha256\"} of its 256x256 bitmap
  l2v copy --log FILE [--format carmen|fullrate] [--limit N] [--every N]
      COPY text rows: seq, stamp, x, y, theta, angle_min, angle_increment, range_max, ranges
";

struct Args {
    cmd: String,
    log: Option<PathBuf>,
    format: Option<Format>,
    limit: usize,
    every: usize,
    window: Option<(i64, i64)>,
}

fn parse_args() -> Result<Args, String> {
    let mut it = std::env::args().skip(1);
    let cmd = it.next().ok_or("missing command")?;
    let mut a = Args { cmd, log: None, format: None, limit: usize::MAX, every: 1, window: None };
    let num = |v: Option<String>, what: &str| -> Result<i64, String> {
        v.ok_or(format!("{what} needs a value"))?.parse::<i64>().map_err(|_| format!("{what} needs an integer"))
    };
    while let Some(flag) = it.next() {
        match flag.as_str() {
            "--log" => a.log = Some(PathBuf::from(it.next().ok_or("--log needs a file")?)),
            "--format" => {
                a.format = Some(match it.next().as_deref() {
                    Some("carmen") => Format::Carmen,
                    Some("fullrate") => Format::FullRate,
                    other => return Err(format!("unknown --format {other:?}")),
                })
            }
            "--limit" => a.limit = num(it.next(), "--limit")?.max(0) as usize,
            "--every" => a.every = num(it.next(), "--every")?.max(1) as usize,
            "--window" => a.window = Some((num(it.next(), "--window")?, num(it.next(), "--window")?)),
            "-h" | "--help" => return Err(String::new()),
            other => return Err(format!("unknown argument {other}")),
        }
    }
    Ok(a)
}

/// The shared data's naming: `NAME.scans.txt[.gz]` is the full-rate format, the rest CARMEN.
fn guess_format(p: &Path) -> Format {
    if p.to_string_lossy().contains(".scans.txt") {
        Format::FullRate
    } else {
        Format::Carmen
    }
}

fn read_log(a: &Args) -> Result<Vec<LoggedScan>, String> {
    let log = a.log.as_ref().ok_or("--log FILE is required")?;
    let scans = carmen::read(log, a.format.unwrap_or_else(|| guess_format(log))).map_err(|e| e.to_string())?;
    Ok(scans.into_iter().step_by(a.every).take(a.limit).collect())
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x}")).unwrap_or_else(|| "\\N".into())
}

fn run(a: Args) -> Result<(), String> {
    let out = std::io::stdout();
    let mut out = std::io::BufWriter::new(out.lock());
    let w = |e: std::io::Error| e.to_string();
    match a.cmd.as_str() {
        "bitmaps" => {
            for s in read_log(&a)? {
                let window = a.window.map(|(f, l)| s.scan.window(f, l)).transpose().map_err(|e| e.to_string())?;
                let bm = rasterize(&s.scan, window);
                writeln!(out, "{{\"index\":{},\"pixels\":{},\"sha256\":\"{}\"}}", s.seq, bm.occupied(), bm.sha256_hex()).map_err(w)?;
            }
        }
        "copy" => {
            for s in read_log(&a)? {
                let ranges: Vec<String> = s.scan.ranges.iter().map(|r| format!("{r}")).collect();
                let (x, y, t) = s.pose.as_ref().map(|p| (Some(p.x), Some(p.y), Some(p.theta))).unwrap_or((None, None, None));
                writeln!(
                    out,
                    "{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{{{}}}",
                    s.seq,
                    opt(s.stamp),
                    opt(x),
                    opt(y),
                    opt(t),
                    s.scan.angle_min,
                    s.scan.angle_increment,
                    s.scan.range_max,
                    ranges.join(",")
                )
                .map_err(w)?;
            }
        }
        other => return Err(format!("unknown command {other}")),
    }
    out.flush().map_err(w)
}

fn main() -> ExitCode {
    match parse_args().and_then(run) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.is_empty() => {
            print!("{USAGE}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("l2v: {e}\n{USAGE}");
            ExitCode::from(2)
        }
    }
}
