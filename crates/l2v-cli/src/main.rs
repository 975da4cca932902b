//! `l2v`: the command-line side of laser2vec — read robot logs, rasterize scans the way the
//! extension does, ingest logs into PostgreSQL, and ask for the scans most like one.
//!
//! The command line is declared with clap (derive) in `cli.rs`; this file runs each command.

mod check_bundle;
mod cli;
mod db;
mod eval;
mod ingest;
mod progress;
mod query;
mod reencode;
mod serve;
mod simulate;

use clap::Parser;
use cli::{Cli, Cmd, LogArgs, ReadArgs};
use l2v_core::bitmap::rasterize;
use l2v_core::readers::carmen::{self, Format};
use l2v_core::readers::{self, LogFormat, LoggedScan, Options};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

fn read_opts(a: &ReadArgs) -> Options {
    Options { topics: a.topic.clone(), format: a.format }
}

/// `bitmaps`/`copy`: CARMEN and full-rate logs through `carmen::read`, as they always were
/// (the parity test compares its output with training's reader); other formats by content.
fn read_log(a: &LogArgs) -> Result<Vec<LoggedScan>, String> {
    let format = match a.read.format {
        Some(f) => f,
        None => readers::detect(&a.log).map_err(|e| e.to_string())?,
    };
    let scans = match format {
        LogFormat::Carmen => carmen::read(&a.log, Format::Carmen),
        LogFormat::FullRate => carmen::read(&a.log, Format::FullRate),
        _ => readers::read(&a.log, &Options { topics: a.read.topic.clone(), format: Some(format) }).map(|l| l.scans),
    }
    .map_err(|e| e.to_string())?;
    Ok(scans.into_iter().step_by(a.every()).take(a.limit()).collect())
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x}")).unwrap_or_else(|| "\\N".into())
}

fn bitmaps(a: &LogArgs, window: Option<&[i64]>, out: &mut impl Write) -> Result<(), String> {
    let window = window.map(|w| (w[0], w[1]));
    for s in read_log(a)? {
        let w = window.map(|(f, l)| s.scan.window(f, l)).transpose().map_err(|e| e.to_string())?;
        let bm = rasterize(&s.scan, w);
        writeln!(out, "{{\"index\":{},\"pixels\":{},\"sha256\":\"{}\"}}", s.seq, bm.occupied(), bm.sha256_hex()).map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn copy(a: &LogArgs, out: &mut impl Write) -> Result<(), String> {
    for s in read_log(a)? {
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

/// `export`: every format, every laser topic asked for, as JSON lines (see `l2v export --help`).
fn export(a: &LogArgs, out: &mut impl Write) -> Result<(), String> {
    let log = readers::read(&a.log, &read_opts(&a.read)).map_err(|e| e.to_string())?;
    let w = |e: std::io::Error| e.to_string();
    let topics: Vec<serde_json::Value> = log
        .topics
        .iter()
        .map(|t| serde_json::json!({"name": t.name, "kind": t.kind, "count": t.count, "laser": t.laser}))
        .collect();
    let mut head = serde_json::json!({
        "file": a.log.display().to_string(), "format": log.format.name(), "pose_source": log.pose_source,
        "topics": topics, "scans": log.scans.len(),
        "posed": log.scans.iter().filter(|s| s.pose.is_some()).count(),
    });
    if let Some(stop) = &log.stopped {
        // A truncated file: every complete scan before the cut is exported.
        head["stopped"] = serde_json::Value::from(stop.as_str());
        eprintln!("l2v: {}: truncated: {stop}", a.log.display());
    }
    writeln!(out, "{head}").map_err(w)?;
    for s in log.scans.iter().step_by(a.every()).take(a.limit()) {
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

fn info(files: &[PathBuf], read: &ReadArgs, out: &mut impl Write) -> Result<(), String> {
    let opts = read_opts(read);
    let w = |e: std::io::Error| e.to_string();
    for f in files {
        let log = readers::read(f, &opts).map_err(|e| e.to_string())?;
        let f = f.display();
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

fn run(cmd: Cmd) -> Result<(), String> {
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    match cmd {
        Cmd::Bitmaps { log, window } => bitmaps(&log, window.as_deref(), &mut out)?,
        Cmd::Copy(log) => copy(&log, &mut out)?,
        Cmd::Export(log) => export(&log, &mut out)?,
        Cmd::CheckBundle { dir, onnxruntime } => check_bundle::run(&dir, &onnxruntime, &mut out)?,
        Cmd::Eval(a) => {
            let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
            let s = eval::Settings {
                quick: a.quick,
                out: a.out,
                data: a.data.unwrap_or_else(|| root.join("../shared/data")),
                onnxruntime: a.onnxruntime,
                models: a.models,
                seed: a.seed,
                command: std::iter::once("l2v".to_string()).chain(std::env::args().skip(1)).collect::<Vec<_>>().join(" "),
            };
            drop(out);
            return eval::run(&s);
        }
        Cmd::Info { files, read } => info(&files, &read, &mut out)?,
        Cmd::Ingest(a) => {
            let s = ingest::Settings {
                db: a.db,
                topics: a.read.topic,
                format: a.read.format,
                robot: a.robot,
                // --keep-ranges (the default since 0.3) is still accepted.
                keep_ranges: !a.no_ranges,
                embed: !a.no_embed,
                jobs: a.jobs.max(1),
                batch: a.batch.max(1),
                fail_after: a.fail_after,
            };
            drop(out);
            return ingest::run(&a.files, &s);
        }
        Cmd::Reencode(a) => {
            let s = reencode::Settings {
                db: a.db,
                collection: a.collection,
                model: a.model,
                batch: a.batch.max(1),
                ranges: a.ranges,
                angle_min: a.angle_min,
                angle_increment: a.angle_increment,
                range_max: a.range_max,
                fail_after: a.fail_after,
            };
            drop(out);
            return reencode::run(&s);
        }
        Cmd::Query { db, like, k } => {
            let mut c = db::connect(&db)?;
            let (q, m) = query::top_k(&mut c, &like, k)?;
            drop(out);
            query::print(&q, &m);
            return Ok(());
        }
        Cmd::Render(a) => {
            if let Some(log) = &a.log {
                let seqs = a.seq.as_deref().expect("clap: --log requires --seq");
                query::render_file(log, seqs, &read_opts(&a.read), &a.out)?;
                writeln!(out, "wrote {} ({} scans)", a.out.display(), seqs.len()).map_err(|e| e.to_string())?;
            } else {
                let (db, like) = (a.db.as_deref().expect("clap: --db or --log"), a.like.as_deref().expect("clap: --db requires --like"));
                let mut c = db::connect(db)?;
                let (q, m) = query::render_matches(&mut c, like, a.k, &a.out)?;
                drop(out);
                query::print(&q, &m);
                println!("wrote {} (the query, then its {} best matches)", a.out.display(), m.len());
                return Ok(());
            }
        }
        Cmd::Serve { db, port, bind } => {
            drop(out);
            return serve::run(&db, port, &bind);
        }
        Cmd::Simulate { out: path, scans, seed } => {
            let s = simulate::run(&path, scans, seed)?;
            writeln!(out, "wrote {} ({} scans, {} places) and {}", path.display(), s.scans, s.places, s.labels.display()).map_err(|e| e.to_string())?;
        }
    }
    out.flush().map_err(|e| e.to_string())
}

/// Exit 0 for a run and for --help/--version, 2 for a usage mistake (clap's errors, with a
/// usage line), 1 for a failure (the message alone).
fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli.cmd) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("l2v: {e}");
            ExitCode::from(1)
        }
    }
}
