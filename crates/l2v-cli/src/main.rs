//! `l2v`: the command-line side of laser2vec — read robot logs, rasterize scans the way the
//! extension does, ingest logs into PostgreSQL, and ask for the scans most like one.

mod args;
mod check_bundle;
mod db;
mod eval;
mod ingest;
mod progress;
mod query;
mod reencode;
mod serve;
mod simulate;

use args::Spec;
use l2v_core::bitmap::rasterize;
use l2v_core::readers::carmen::{self, Format};
use l2v_core::readers::{self, LogFormat, LoggedScan, Options};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

const USAGE: &str = "\
usage:
  l2v info FILE... [--format F] [--topic T]...
      what a log holds: format, topics, scans, beams, time span
  l2v ingest FILE... --db URL [--topic T]... [--robot NAME] [--no-ranges] [--no-embed]
                     [--jobs N] [--batch N] [--format F]
      logs into l2v_logs / l2v_scans (sql/schema.sql, created on first use), embedding each
      scan with l2v_encode and keeping its ranges (--no-ranges: not, and then the scans
      cannot be re-encoded for a new model); idempotent: a log already ingested adds nothing
      (but the ranges its scans lack), an interrupted run resumes
  l2v reencode --db URL --collection T [--model ID] [--batch N]
               [--ranges COL] [--angle-min COL] [--angle-increment COL] [--range-max COL]
      re-encodes a collection with another installed model (default: the server's l2v.model)
      from its stored ranges: batched and resumable, then one transaction writes the new
      embeddings, rebuilds its l2v indexes and records the model, so readers never see a
      half-migrated collection (columns default to l2v_scans': ranges, angle_min, ...)
  l2v query --db URL --like LOG:SEQ [--k 20]
      the k scans most like scan SEQ of LOG (a log id or part of its path), by l2v_topk
  l2v render --db URL --like LOG:SEQ [--k 5] --out FILE.png
  l2v render --log FILE --seq N[,N...] --out FILE.png
      the bitmaps the encoder sees, side by side (the query first)
  l2v serve --db URL [--port 8765] [--bind 127.0.0.1]
      a local read-only web viewer: the logs, each log's trajectory and bitmaps, each scan's
      top-k and passes as images on their trajectories, with k and a beam window to choose
  l2v simulate --out FILE [--scans N] [--seed S]
      a CARMEN FLASER log from a laser in a generated floor plan, place labels in
      FILE.places.csv
  l2v bitmaps --log FILE [--format carmen|fullrate] [--limit N] [--window FIRST LAST]
      one JSON line per scan: {\"index\", \"pixels\", \"sha256\"} of its 256x256 bitmap
  l2v copy --log FILE [--format F] [--topic T]... [--limit N] [--every N]
      COPY text rows: seq, stamp, x, y, theta, angle_min, angle_increment, range_max, ranges
  l2v export --log FILE [--format F] [--topic T]... [--limit N] [--every N]
      JSON lines, what training reads (python3 -m training train --logs): first
      {\"file\", \"format\", \"pose_source\", \"topics\", \"scans\"}, then one line a scan:
      {\"seq\", \"topic\", \"frame\", \"stamp\", \"pose\": [x, y, theta] or null, \"angle_min\",
      \"angle_increment\", \"range_min\", \"range_max\", \"ranges\"} (null: a NaN or infinite
      reading); ROS bags' poses from /odom or /tf
  l2v eval [--quick] [--out DIR] [--data DIR] [--onnxruntime LIB] [--models DIR] [--seed S]
      the paper's experiments on the shared real data (episode recall, revisits, MNSS/SNMS,
      subset retrieval, bytes per scan) for Laser2Vec and four baselines: Markdown, CSV and
      PNG in DIR (default docs/results); --quick is a < 2 min pass; DATA defaults to
      $L2V_DATA_DIR or ../shared/data (absent: says SKIP and succeeds)
  l2v check-bundle DIR [--onnxruntime LIB]
      load a model bundle as the extension does and check it reproduces its reference.json
      (PyTorch outputs) within 1e-4; LIB defaults to $L2V_ONNXRUNTIME

FILE: a CARMEN log (FLASER, ROBOTLASER1/2, RAWLASER1-4; .gz or plain), a full-rate log, a
BreezySLAM .dat, a DP-SLAM log, a ROS 1 bag (2.0 or 1.2), a ROS 2 bag (.mcap, .db3 or a
rosbag2 folder). The format is guessed from the content; F: carmen, fullrate, breezyslam,
dpslam, rosbag1, mcap, rosbag2-sqlite3. --topic: a ROS topic or a CARMEN message kind
(default: every laser topic; for CARMEN one kind per laser). URL: a libpq connection string
(\"host=/tmp port=5432 user=me dbname=robots\" or postgresql://...).
";

/// Why a run failed: a usage mistake (exit 2, with the usage) or a failure (exit 1).
enum Fail {
    Usage(String),
    Run(String),
}

impl From<String> for Fail {
    fn from(e: String) -> Self {
        Fail::Run(e)
    }
}

impl From<&str> for Fail {
    fn from(e: &str) -> Self {
        Fail::Run(e.to_string())
    }
}

trait Usage<T> {
    fn usage(self) -> Result<T, Fail>;
}

impl<T> Usage<T> for Result<T, String> {
    fn usage(self) -> Result<T, Fail> {
        self.map_err(Fail::Usage)
    }
}

fn format_arg(a: &args::Args) -> Result<Option<LogFormat>, String> {
    a.get("--format")
        .map(|f| {
            LogFormat::from_name(f).ok_or_else(|| {
                let names: Vec<&str> = LogFormat::ALL.iter().map(|f| f.name()).collect();
                format!("unknown --format {f:?} (one of {})", names.join(", "))
            })
        })
        .transpose()
}

fn read_opts(a: &args::Args) -> Result<Options, Fail> {
    Ok(Options { topics: a.all("--topic"), format: format_arg(a).usage()? })
}

/// `bitmaps`/`copy`: CARMEN and full-rate logs through `carmen::read`, as they always were
/// (the parity test compares its output with training's reader); other formats by content.
fn read_log(a: &args::Args) -> Result<Vec<LoggedScan>, Fail> {
    let log = PathBuf::from(a.require("--log").usage()?);
    let limit = a.num::<i64>("--limit", i64::MAX).usage()?.max(0) as usize;
    let every = a.num::<i64>("--every", 1).usage()?.max(1) as usize;
    let format = match format_arg(a).usage()? {
        Some(f) => f,
        None => readers::detect(&log).map_err(|e| e.to_string())?,
    };
    let scans = match format {
        LogFormat::Carmen => carmen::read(&log, Format::Carmen),
        LogFormat::FullRate => carmen::read(&log, Format::FullRate),
        _ => readers::read(&log, &Options { topics: a.all("--topic"), format: Some(format) }).map(|l| l.scans),
    }
    .map_err(|e| e.to_string())?;
    Ok(scans.into_iter().step_by(every).take(limit).collect())
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x}")).unwrap_or_else(|| "\\N".into())
}

const LOG_FLAGS: [Spec; 6] = [("--log", 1), ("--format", 1), ("--limit", 1), ("--every", 1), ("--window", 2), ("--topic", 1)];

fn bitmaps(a: args::Args, out: &mut impl Write) -> Result<(), Fail> {
    let window = a.all("--window");
    let int = |v: &String| v.parse::<i64>().map_err(|_| Fail::Usage("--window needs integers".into()));
    let window: Option<(i64, i64)> = match window.as_slice() {
        [] => None,
        [.., f, l] => Some((int(f)?, int(l)?)),
        _ => return Err(Fail::Usage("--window needs FIRST LAST".into())),
    };
    for s in read_log(&a)? {
        let w = window.map(|(f, l)| s.scan.window(f, l)).transpose().map_err(|e| e.to_string())?;
        let bm = rasterize(&s.scan, w);
        writeln!(out, "{{\"index\":{},\"pixels\":{},\"sha256\":\"{}\"}}", s.seq, bm.occupied(), bm.sha256_hex()).map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn copy(a: args::Args, out: &mut impl Write) -> Result<(), Fail> {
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
        .map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn json_f64(v: Option<f64>) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x}"),
        _ => "null".into(),
    }
}

fn json_str(s: Option<&str>) -> String {
    s.map(|s| serde_json::Value::from(s).to_string()).unwrap_or_else(|| "null".into())
}

/// `export`: every format, every laser topic asked for, as JSON lines (see the usage).
fn export(a: args::Args, out: &mut impl Write) -> Result<(), Fail> {
    let path = PathBuf::from(a.require("--log").usage()?);
    let limit = a.num::<i64>("--limit", i64::MAX).usage()?.max(0) as usize;
    let every = a.num::<i64>("--every", 1).usage()?.max(1) as usize;
    let log = readers::read(&path, &read_opts(&a)?).map_err(|e| e.to_string())?;
    let w = |e: std::io::Error| e.to_string();
    let topics: Vec<serde_json::Value> = log
        .topics
        .iter()
        .map(|t| serde_json::json!({"name": t.name, "kind": t.kind, "count": t.count, "laser": t.laser}))
        .collect();
    let mut head = serde_json::json!({
        "file": path.display().to_string(), "format": log.format.name(), "pose_source": log.pose_source,
        "topics": topics, "scans": log.scans.len(),
        "posed": log.scans.iter().filter(|s| s.pose.is_some()).count(),
    });
    if let Some(stop) = &log.stopped {
        // A truncated file: every complete scan before the cut is exported.
        head["stopped"] = serde_json::Value::from(stop.as_str());
        eprintln!("l2v: {}: truncated: {stop}", path.display());
    }
    writeln!(out, "{head}").map_err(w)?;
    for s in log.scans.iter().step_by(every).take(limit) {
        let pose = s.pose.as_ref().map(|p| format!("[{},{},{}]", json_f64(Some(p.x)), json_f64(Some(p.y)), json_f64(Some(p.theta)))).unwrap_or_else(|| "null".into());
        let mut ranges = String::with_capacity(s.scan.ranges.len() * 6);
        for (i, r) in s.scan.ranges.iter().enumerate() {
            if i > 0 {
                ranges.push(',');
            }
            if r.is_finite() {
                ranges += &format!("{r}");
            } else {
                ranges += "null";
            }
        }
        writeln!(
            out,
            "{{\"seq\":{},\"topic\":{},\"frame\":{},\"stamp\":{},\"pose\":{pose},\"angle_min\":{},\"angle_increment\":{},\"range_min\":{},\"range_max\":{},\"ranges\":[{ranges}]}}",
            s.seq,
            json_str(s.topic.as_deref()),
            json_str(s.frame.as_deref()),
            json_f64(s.stamp),
            json_f64(Some(s.scan.angle_min)),
            json_f64(Some(s.scan.angle_increment)),
            json_f64(s.range_min),
            json_f64(Some(s.scan.range_max)),
        )
        .map_err(w)?;
    }
    Ok(())
}

fn info(a: args::Args, out: &mut impl Write) -> Result<(), Fail> {
    if a.positional.is_empty() {
        return Err(Fail::Usage("info needs a FILE".into()));
    }
    let opts = read_opts(&a)?;
    let w = |e: std::io::Error| e.to_string();
    for f in &a.positional {
        let log = readers::read(Path::new(f), &opts).map_err(|e| e.to_string())?;
        writeln!(out, "{f}: {} log, {} laser scans{}", log.format.name(), log.scans.len(), log.host.map(|h| format!(", recorded on {h}")).unwrap_or_default()).map_err(w)?;
        for t in &log.topics {
            let kept: Vec<&LoggedScan> = log.scans.iter().filter(|s| s.topic.as_deref() == Some(t.name.as_str())).collect();
            let mut line = format!("  {:<28} {:<30} {:>7} msgs", t.name, t.kind, t.count);
            if let (Some(first), Some(last)) = (kept.first(), kept.last()) {
                let s = &first.scan;
                let span = (s.angle_increment * (s.ranges.len().max(1) - 1) as f64).to_degrees();
                line += &format!(", {} read: {} beams over {span:.1}°, range_max {}", kept.len(), s.ranges.len(), s.range_max as f32);
                if let (Some(t0), Some(t1)) = (first.stamp, last.stamp) {
                    line += &format!(", {:.1} s", t1 - t0);
                }
            } else if t.laser {
                line += ", not read (not chosen; name it with --topic)";
            }
            writeln!(out, "{line}").map_err(w)?;
        }
        if log.topics.is_empty() {
            writeln!(out, "  {} scans", log.scans.len()).map_err(w)?;
        }
        let posed = log.scans.iter().filter(|s| s.pose.is_some()).count();
        match (&log.pose_source, log.format) {
            (Some(src), _) => writeln!(out, "  poses: {src}").map_err(w)?,
            (None, LogFormat::RosBag1 | LogFormat::Mcap | LogFormat::Rosbag2Sqlite) => {
                writeln!(out, "  poses: none (no /odom or /tf messages)").map_err(w)?
            }
            (None, _) => writeln!(out, "  poses: {posed} of {} scans, from the log's lines", log.scans.len()).map_err(w)?,
        }
    }
    Ok(())
}

fn run(argv: Vec<String>) -> Result<(), Fail> {
    let mut it = argv.into_iter();
    let cmd = it.next().ok_or(Fail::Usage("missing command".into()))?;
    let rest: Vec<String> = it.collect();
    let out = std::io::stdout();
    let mut out = std::io::BufWriter::new(out.lock());
    let db_flag: Spec = ("--db", 1);
    match cmd.as_str() {
        "bitmaps" => bitmaps(args::parse(rest, &LOG_FLAGS).usage()?, &mut out)?,
        "copy" => copy(args::parse(rest, &LOG_FLAGS).usage()?, &mut out)?,
        "export" => export(args::parse(rest, &LOG_FLAGS).usage()?, &mut out)?,
        "check-bundle" => {
            let a = args::parse(rest, &[("--onnxruntime", 1)]).usage()?;
            let [dir] = a.positional.as_slice() else {
                return Err(Fail::Usage("check-bundle needs one bundle DIR".into()));
            };
            let lib = a.get("--onnxruntime").map(PathBuf::from).or_else(|| std::env::var_os("L2V_ONNXRUNTIME").map(PathBuf::from));
            let lib = lib.ok_or(Fail::Usage("check-bundle needs --onnxruntime LIB or $L2V_ONNXRUNTIME".into()))?;
            check_bundle::run(Path::new(dir), &lib, &mut out)?;
        }
        "eval" => {
            let a = args::parse(rest, &[("--quick", 0), ("--out", 1), ("--data", 1), ("--onnxruntime", 1), ("--models", 1), ("--seed", 1)]).usage()?;
            let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
            let s = eval::Settings {
                quick: a.has("--quick"),
                out: a.get("--out").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("docs/results")),
                data: a.get("--data").map(PathBuf::from).or_else(|| std::env::var_os("L2V_DATA_DIR").map(PathBuf::from)).unwrap_or_else(|| root.join("../shared/data")),
                onnxruntime: a.get("--onnxruntime").map(PathBuf::from).or_else(|| std::env::var_os("L2V_ONNXRUNTIME").map(PathBuf::from)),
                models: a.get("--models").map(PathBuf::from),
                seed: a.num("--seed", 1u64).usage()?,
                command: std::iter::once("l2v".to_string()).chain(std::env::args().skip(1)).collect::<Vec<_>>().join(" "),
            };
            drop(out);
            return Ok(eval::run(&s)?);
        }
        "info" => info(args::parse(rest, &[("--format", 1), ("--topic", 1)]).usage()?, &mut out)?,
        "ingest" => {
            let a = args::parse(
                rest,
                &[db_flag, ("--topic", 1), ("--robot", 1), ("--keep-ranges", 0), ("--no-ranges", 0), ("--no-embed", 0), ("--jobs", 1), ("--batch", 1), ("--format", 1), ("--fail-after", 1)],
            ).usage()?;
            let s = ingest::Settings {
                db: a.require("--db").usage()?.to_string(),
                topics: a.all("--topic"),
                format: format_arg(&a).usage()?,
                robot: a.get("--robot").map(str::to_string),
                // --keep-ranges (the default since 0.3) is still accepted.
                keep_ranges: !a.has("--no-ranges"),
                embed: !a.has("--no-embed"),
                jobs: a.num("--jobs", 1usize).usage()?.max(1),
                batch: a.num("--batch", 500usize).usage()?.max(1),
                fail_after: a.get("--fail-after").map(|v| v.parse().map_err(|_| Fail::Usage("--fail-after needs a number".into()))).transpose()?,
            };
            drop(out);
            let files: Vec<PathBuf> = a.positional.iter().map(PathBuf::from).collect();
            if files.is_empty() {
                return Err(Fail::Usage("ingest needs at least one FILE".into()));
            }
            return Ok(ingest::run(&files, &s)?);
        }
        "reencode" => {
            let a = args::parse(
                rest,
                &[db_flag, ("--collection", 1), ("--model", 1), ("--batch", 1), ("--ranges", 1), ("--angle-min", 1), ("--angle-increment", 1), ("--range-max", 1), ("--fail-after", 1)],
            ).usage()?;
            let col = |flag: &str, default: &str| a.get(flag).unwrap_or(default).to_string();
            let s = reencode::Settings {
                db: a.require("--db").usage()?.to_string(),
                collection: a.require("--collection").usage()?.to_string(),
                model: a.get("--model").map(str::to_string),
                batch: a.num("--batch", 2000usize).usage()?.max(1),
                ranges: col("--ranges", "ranges"),
                angle_min: col("--angle-min", "angle_min"),
                angle_increment: col("--angle-increment", "angle_increment"),
                range_max: col("--range-max", "range_max"),
                fail_after: a.get("--fail-after").map(|v| v.parse().map_err(|_| Fail::Usage("--fail-after needs a number".into()))).transpose()?,
            };
            drop(out);
            return Ok(reencode::run(&s)?);
        }
        "query" => {
            let a = args::parse(rest, &[db_flag, ("--like", 1), ("--k", 1)]).usage()?;
            let mut c = db::connect(a.require("--db").usage()?)?;
            let (q, m) = query::top_k(&mut c, a.require("--like").usage()?, a.num("--k", 20).usage()?)?;
            drop(out);
            query::print(&q, &m);
            return Ok(());
        }
        "render" => {
            let a = args::parse(rest, &[db_flag, ("--like", 1), ("--k", 1), ("--out", 1), ("--log", 1), ("--seq", 1), ("--topic", 1), ("--format", 1)]).usage()?;
            let png = PathBuf::from(a.require("--out").usage()?);
            if let Some(log) = a.get("--log") {
                let seqs = a.require("--seq").usage()?.split(',').map(|s| s.trim().parse::<usize>().map_err(|_| Fail::Usage(format!("--seq {s:?} is not a number")))).collect::<Result<Vec<_>, _>>()?;
                query::render_file(Path::new(log), &seqs, &read_opts(&a)?, &png)?;
                writeln!(out, "wrote {} ({} scans)", png.display(), seqs.len()).map_err(|e| e.to_string())?;
            } else {
                let mut c = db::connect(a.require("--db").usage()?)?;
                let (q, m) = query::render_matches(&mut c, a.require("--like").usage()?, a.num("--k", 5).usage()?, &png)?;
                drop(out);
                query::print(&q, &m);
                println!("wrote {} (the query, then its {} best matches)", png.display(), m.len());
                return Ok(());
            }
        }
        "serve" => {
            let a = args::parse(rest, &[db_flag, ("--port", 1), ("--bind", 1)]).usage()?;
            drop(out);
            return Ok(serve::run(a.require("--db").usage()?, a.num("--port", 8765u16).usage()?, a.get("--bind").unwrap_or("127.0.0.1"))?);
        }
        "simulate" => {
            let a = args::parse(rest, &[("--out", 1), ("--scans", 1), ("--seed", 1)]).usage()?;
            let path = PathBuf::from(a.require("--out").usage()?);
            let s = simulate::run(&path, a.num("--scans", 2000usize).usage()?, a.num("--seed", 1u64).usage()?)?;
            writeln!(out, "wrote {} ({} scans, {} places) and {}", path.display(), s.scans, s.places, s.labels.display()).map_err(|e| e.to_string())?;
        }
        "-h" | "--help" | "help" => return Err(Fail::Usage(String::new())),
        other => return Err(Fail::Usage(format!("unknown command {other}"))),
    }
    Ok(out.flush().map_err(|e| e.to_string())?)
}

fn main() -> ExitCode {
    match run(std::env::args().skip(1).collect()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Fail::Usage(e)) if e.is_empty() => {
            print!("{USAGE}");
            ExitCode::SUCCESS
        }
        Err(Fail::Usage(e)) => {
            eprintln!("l2v: {e}\n{USAGE}");
            ExitCode::from(2)
        }
        Err(Fail::Run(e)) => {
            eprintln!("l2v: {e}");
            ExitCode::from(1)
        }
    }
}
