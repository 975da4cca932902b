//! `l2v ingest`: logs into `l2v_logs`/`l2v_scans` (sql/schema.sql).
//!
//! Per log: checksum the bytes; a log already complete with the same topic choice is done.
//! Otherwise survey it (topics; a wrong `--topic` fails here, before anything is written),
//! then stream its scans (`readers::Reader::scans`, memory bounded by a chunk of the file
//! and a batch) and send those not yet in the table in batches: each batch is one
//! transaction that binary-COPYs into a temp staging table and `INSERT … SELECT
//! l2v_encode(…) … ON CONFLICT DO NOTHING`. A corrupt record part-way fails the log after
//! the batches before it. An interrupted run leaves whole batches only, written in seq
//! order; the next run skips the seqs that are there, and the reader does not decode (nor,
//! where the file's index allows, read) the scans below the last one committed, so it
//! resumes without duplicates or gaps. A truncated file gives every complete scan before
//! the cut, and the summary says at which byte it stopped.

use crate::db::{self, err};
use crate::progress::Progress;
use indicatif::MultiProgress;
use l2v_core::readers::{self, LogFormat, LoggedScan, Options};
use postgres::binary_copy::BinaryCopyInWriter;
use postgres::types::{ToSql, Type};
use postgres::Client;
use sha2::{Digest, Sha256};
use std::collections::HashSet;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

pub struct Settings {
    pub db: String,
    pub topics: Vec<String>,
    pub format: Option<LogFormat>,
    pub robot: Option<String>,
    /// Store each scan's ranges (the default; `--no-ranges` leaves them out): what
    /// `l2v reencode` re-encodes from when the model changes.
    pub keep_ranges: bool,
    pub embed: bool,
    pub jobs: usize,
    pub batch: usize,
    /// Test hook: exit (code 75, as if killed) once this many scans are committed.
    pub fail_after: Option<usize>,
}

/// Exit status of a run stopped by `--fail-after`.
pub const FAIL_AFTER_EXIT: i32 = 75;

#[derive(Default)]
struct Report {
    path: String,
    format: &'static str,
    log_id: i64,
    in_file: usize,
    added: usize,
    /// Scans that were there without ranges and got them (a re-run after `--no-ranges`).
    filled: usize,
    already: usize,
    seconds: f64,
    error: Option<String>,
    skipped: bool,
    /// Where a bag's poses came from (`/odom`, `/tf`), see `readers::poses`.
    poses: Option<String>,
    /// A truncated file: where reading stopped.
    stopped: Option<String>,
}

const STAGING: &str = "CREATE TEMP TABLE IF NOT EXISTS l2v_staging (
    seq integer, stamp timestamptz, topic text, frame text,
    x double precision, y double precision, theta double precision,
    angle_min real, angle_increment real, range_min real, range_max real, beams integer,
    ranges real[], encode_ranges real[]
) ON COMMIT DELETE ROWS";

const STAGING_TYPES: [Type; 14] = [
    Type::INT4,
    Type::TIMESTAMPTZ,
    Type::TEXT,
    Type::TEXT,
    Type::FLOAT8,
    Type::FLOAT8,
    Type::FLOAT8,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::INT4,
    Type::FLOAT4_ARRAY,
    Type::FLOAT4_ARRAY,
];

/// Staging → l2v_scans; `embedding` is `l2v_encode(...)`, or NULL with --no-embed (the
/// extension refuses NULL arguments, so the call is left out rather than fed NULL).
/// With ranges kept, a scan already there without ranges (ingested with --no-ranges, or by
/// an l2v before 0.3) gets them, so it can be re-encoded; nothing else of it changes.
/// Each row returned says whether it was inserted (xmax 0) or had its ranges filled in.
fn insert_sql(embed: bool, keep_ranges: bool) -> String {
    let embedding = if embed { "l2v_encode(encode_ranges, angle_min, angle_increment, range_max)" } else { "NULL::l2v_embedding" };
    let conflict = if keep_ranges {
        "ON CONFLICT (log_id, seq) DO UPDATE SET ranges = EXCLUDED.ranges WHERE l2v_scans.ranges IS NULL"
    } else {
        "ON CONFLICT (log_id, seq) DO NOTHING"
    };
    format!(
        "INSERT INTO l2v_scans (log_id, seq, stamp, topic, frame, x, y, theta,
            angle_min, angle_increment, range_min, range_max, beams, ranges, embedding)
         SELECT $1, seq, stamp, topic, frame, x, y, theta, angle_min, angle_increment, range_min, range_max, beams,
            ranges, {embedding}
         FROM pg_temp.l2v_staging ORDER BY seq
         {conflict}
         RETURNING (xmax = 0) AS inserted"
    )
}

fn sha256_of(files: &[PathBuf]) -> Result<String, String> {
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    for p in files {
        let mut f = std::fs::File::open(p).map_err(|e| format!("{}: {e}", p.display()))?;
        loop {
            let n = f.read(&mut buf).map_err(|e| format!("{}: {e}", p.display()))?;
            if n == 0 {
                break;
            }
            h.update(&buf[..n]);
        }
    }
    Ok(format!("{:x}", h.finalize()))
}

fn to_time(s: f64) -> Option<SystemTime> {
    if !s.is_finite() {
        return None;
    }
    if s >= 0.0 {
        UNIX_EPOCH.checked_add(Duration::from_secs_f64(s))
    } else {
        UNIX_EPOCH.checked_sub(Duration::from_secs_f64(-s))
    }
}

/// What the encoder sees: readings below the sensor's minimum are invalid (ROS says so),
/// so they become NaN, "no return" under the bitmap's rule.
fn encode_ranges(s: &LoggedScan) -> Vec<f32> {
    let min = s.range_min.unwrap_or(0.0) as f32;
    s.scan.ranges.iter().map(|&r| if min > 0.0 && r < min { f32::NAN } else { r }).collect()
}

/// The `--topic` list as stored in `l2v_logs.topic_filter`.
fn topic_filter(topics: &[String]) -> String {
    let mut t: Vec<&str> = topics.iter().map(|t| t.trim_start_matches('/')).collect();
    t.sort_unstable();
    t.dedup();
    t.join(",")
}

/// One batch in one transaction: (scans inserted, scans whose ranges were filled in).
fn copy_batch(c: &mut Client, log_id: i64, batch: &[LoggedScan], s: &Settings) -> Result<(usize, usize), String> {
    let mut tx = c.transaction().map_err(err("starting a transaction"))?;
    let sink = tx.copy_in("COPY pg_temp.l2v_staging FROM STDIN (FORMAT binary)").map_err(err("COPY"))?;
    let mut w = BinaryCopyInWriter::new(sink, &STAGING_TYPES);
    for sc in batch {
        let seq = sc.seq as i32;
        let stamp = sc.stamp.and_then(to_time);
        let (x, y, th) = match &sc.pose {
            Some(p) => (Some(p.x), Some(p.y), Some(p.theta)),
            None => (None, None, None),
        };
        let (amin, ainc) = (sc.scan.angle_min as f32, sc.scan.angle_increment as f32);
        let rmin = sc.range_min.map(|r| r as f32);
        let rmax = sc.scan.range_max as f32;
        let beams = sc.scan.ranges.len() as i32;
        let ranges = s.keep_ranges.then(|| sc.scan.ranges.clone());
        let enc = s.embed.then(|| encode_ranges(sc));
        let row: [&(dyn ToSql + Sync); 14] = [&seq, &stamp, &sc.topic, &sc.frame, &x, &y, &th, &amin, &ainc, &rmin, &rmax, &beams, &ranges, &enc];
        w.write(&row).map_err(err("COPY"))?;
    }
    w.finish().map_err(err("COPY"))?;
    let rows = tx.query(&insert_sql(s.embed, s.keep_ranges), &[&log_id]).map_err(err("inserting scans (l2v_encode)"))?;
    let n = rows.iter().filter(|r| r.get::<_, bool>(0)).count();
    tx.execute("UPDATE l2v_logs SET scan_count = scan_count + $2 WHERE id = $1", &[&log_id, &(n as i32)]).map_err(err("updating l2v_logs"))?;
    tx.commit().map_err(err("committing"))?;
    Ok((n, rows.len() - n))
}

fn ingest_one(c: &mut Client, path: &Path, s: &Settings, bars: &MultiProgress, committed: &AtomicUsize) -> Result<Report, String> {
    let start = Instant::now();
    let mut r = Report { path: path.display().to_string(), ..Default::default() };
    let sha = sha256_of(&readers::source_files(path).map_err(|e| e.to_string())?)?;
    let filter = topic_filter(&s.topics);
    let known = c
        .query_opt("SELECT id, status, topic_filter, scan_count, format FROM l2v_logs WHERE sha256 = $1", &[&sha])
        .map_err(err("looking up l2v_logs"))?;
    if let Some(row) = &known {
        let lacks_ranges = s.keep_ranges
            && c.query_one("SELECT EXISTS (SELECT 1 FROM l2v_scans WHERE log_id = $1 AND ranges IS NULL)", &[&row.get::<_, i64>(0)])
                .map_err(err("looking for scans without ranges"))?
                .get::<_, bool>(0);
        if row.get::<_, String>(1) == "complete" && row.get::<_, String>(2) == filter && !lacks_ranges {
            r.log_id = row.get(0);
            r.already = row.get::<_, i32>(3) as usize;
            r.in_file = r.already;
            r.format = LogFormat::from_name(&row.get::<_, String>(4)).map(|f| f.name()).unwrap_or("?");
            r.skipped = true;
            r.seconds = start.elapsed().as_secs_f64();
            return Ok(r);
        }
    }
    let reader = readers::open(path, &Options { topics: s.topics.clone(), format: s.format }).map_err(|e| e.to_string())?;
    r.format = reader.format.name();
    r.poses = reader.pose_source.clone();
    let abs = path.canonicalize().unwrap_or_else(|_| path.to_path_buf()).display().to_string();
    let row = c
        .query_one(
            "INSERT INTO l2v_logs (path, format, sha256, robot, host) VALUES ($1, $2, $3, $4, $5)
             ON CONFLICT (sha256) DO UPDATE SET status = 'ingesting', robot = COALESCE(EXCLUDED.robot, l2v_logs.robot)
             RETURNING id",
            &[&abs, &r.format, &sha, &s.robot, &reader.host],
        )
        .map_err(err("registering the log in l2v_logs"))?;
    r.log_id = row.get(0);
    // (seq, topic, has ranges) of the scans already there.
    let rows: Vec<(i32, Option<String>, bool)> = c
        .query("SELECT seq, topic, ranges IS NOT NULL FROM l2v_scans WHERE log_id = $1", &[&r.log_id])
        .map_err(err("reading the scans already there"))?
        .iter()
        .map(|row| (row.get(0), row.get(1), row.get(2)))
        .collect();
    let present: HashSet<i32> = rows.iter().filter(|(_, _, ranged)| *ranged || !s.keep_ranges).map(|(q, _, _)| *q).collect();
    // Batches are written in seq order, so every chosen scan up to the last one there is
    // there (unless it lacks the ranges asked for): the reader need not decode them.
    let chosen = |t: &Option<String>| t.as_ref().is_none_or(|t| reader.keep.iter().any(|k| k == t));
    let last = rows.iter().filter(|(_, t, _)| chosen(t)).map(|(q, _, _)| *q as i64).max().unwrap_or(-1);
    let unranged = rows.iter().filter(|(_, t, ranged)| chosen(t) && s.keep_ranges && !ranged).map(|(q, _, _)| *q as i64).min().unwrap_or(i64::MAX);
    let skip_below = (last + 1).min(unranged).max(0) as usize;
    r.already = rows.iter().filter(|(q, t, _)| chosen(t) && (*q as usize) < skip_below).count();
    r.in_file = r.already;
    let name = path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
    let bar = Progress::new(bars, &name, reader.bytes);
    c.batch_execute(STAGING).map_err(err("creating the staging table"))?;
    let mut batch: Vec<LoggedScan> = Vec::with_capacity(s.batch.max(1));
    let mut failed: Option<String> = None;
    let send = |c: &mut Client, batch: &mut Vec<LoggedScan>, r: &mut Report| -> Result<(), String> {
        if batch.is_empty() {
            return Ok(());
        }
        let (n, filled) = copy_batch(c, r.log_id, batch, s)?;
        r.added += n;
        r.filled += filled;
        r.already += batch.len() - n; // there already: filled in, or a concurrent run got there first
        let total = committed.fetch_add(batch.len(), Ordering::SeqCst) + batch.len();
        batch.clear();
        if s.fail_after.is_some_and(|f| total >= f) {
            bar.abandon();
            eprintln!("l2v: --fail-after: stopping after {total} scans, as if killed");
            std::process::exit(FAIL_AFTER_EXIT);
        }
        Ok(())
    };
    let end = reader.scans(skip_below, &mut |sc, at| {
        r.in_file += 1;
        if present.contains(&(sc.seq as i32)) {
            r.already += 1;
        } else {
            batch.push(sc);
        }
        if batch.len() >= s.batch.max(1) {
            if let Err(e) = send(c, &mut batch, &mut r) {
                failed = Some(e);
                return Err(std::io::Error::other("the database failed").into());
            }
        }
        bar.update(at, r.in_file);
        Ok(())
    });
    if let Some(e) = failed {
        return Err(e);
    }
    let end = end.map_err(|e| e.to_string())?;
    send(c, &mut batch, &mut r)?;
    bar.finish();
    if let Some(stop) = &end.stopped {
        bars.suspend(|| eprintln!("l2v: {}: truncated: {stop}", path.display()));
    }
    r.stopped = end.stopped;
    c.execute(
        "UPDATE l2v_logs SET status = 'complete', topic_filter = $2, completed_at = now(),
             scan_count = (SELECT count(*) FROM l2v_scans WHERE log_id = $1),
             start_time = (SELECT min(stamp) FROM l2v_scans WHERE log_id = $1),
             end_time = (SELECT max(stamp) FROM l2v_scans WHERE log_id = $1)
         WHERE id = $1",
        &[&r.log_id, &filter],
    )
    .map_err(err("completing the log"))?;
    r.seconds = start.elapsed().as_secs_f64();
    Ok(r)
}

pub fn run(files: &[PathBuf], s: &Settings) -> Result<(), String> {
    if files.is_empty() {
        return Err("ingest needs at least one FILE".into());
    }
    let mut first = db::connect(&s.db)?;
    db::ensure_schema(&mut first)?;
    let bars = MultiProgress::new();
    let next = AtomicUsize::new(0);
    let committed = AtomicUsize::new(0);
    let reports = Mutex::new(Vec::new());
    let first = Mutex::new(Some(first));
    let started = Instant::now();
    std::thread::scope(|scope| {
        for _ in 0..s.jobs.clamp(1, files.len()) {
            scope.spawn(|| {
                let mut client: Option<Client> = first.lock().expect("lock").take();
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(path) = files.get(i) else { break };
                    let result = match &mut client {
                        Some(c) => ingest_one(c, path, s, &bars, &committed),
                        None => db::connect(&s.db).and_then(|mut c| {
                            let r = ingest_one(&mut c, path, s, &bars, &committed);
                            client = Some(c);
                            r
                        }),
                    };
                    let rep = result.unwrap_or_else(|e| Report { path: path.display().to_string(), error: Some(e), ..Default::default() });
                    if let Some(e) = &rep.error {
                        bars.suspend(|| eprintln!("l2v: {e}"));
                    }
                    reports.lock().expect("lock").push((i, rep));
                }
            });
        }
    });
    let mut reports = reports.into_inner().expect("lock");
    reports.sort_by_key(|(i, _)| *i);
    summary(&reports.iter().map(|(_, r)| r).collect::<Vec<_>>(), started.elapsed().as_secs_f64(), s.keep_ranges);
    let failed = reports.iter().filter(|(_, r)| r.error.is_some()).count();
    if failed > 0 {
        return Err(format!("{failed} of {} logs failed; nothing of a failed log's unfinished batch was written, run again to resume", reports.len()));
    }
    Ok(())
}

fn summary(reports: &[&Report], wall: f64, keep_ranges: bool) {
    println!("{:<44} {:>6} {:>15} {:>8} {:>8} {:>8} {:>9}  status", "log", "log_id", "format", "in file", "added", "already", "scans/s");
    let (mut added, mut file) = (0, 0);
    for r in reports {
        let name = Path::new(&r.path).file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_else(|| r.path.clone());
        let rate = if r.seconds > 0.0 && r.added > 0 { format!("{:.0}", r.added as f64 / r.seconds) } else { "-".into() };
        let status = match (&r.error, r.skipped) {
            (Some(_), _) => "FAILED".to_string(),
            (None, true) => "already ingested".to_string(),
            (None, false) => {
                let done = if r.filled > 0 { format!("complete, ranges of {} scans filled in", r.filled) } else { "complete".to_string() };
                if r.stopped.is_some() { format!("{done} (truncated file)") } else { done }
            }
        };
        println!("{:<44} {:>6} {:>15} {:>8} {:>8} {:>8} {:>9}  {status}", name, r.log_id, r.format, r.in_file, r.added, r.already, rate);
        added += r.added;
        file += r.in_file;
    }
    for r in reports.iter().filter(|r| r.poses.is_some()) {
        let name = Path::new(&r.path).file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_else(|| r.path.clone());
        println!("poses of {name}: {}", r.poses.as_deref().unwrap_or_default());
    }
    for r in reports.iter().filter(|r| r.stopped.is_some()) {
        let name = Path::new(&r.path).file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_else(|| r.path.clone());
        println!("truncated {name}: {}", r.stopped.as_deref().unwrap_or_default());
    }
    println!("{} logs, {file} scans, {added} added in {wall:.1} s ({:.0} scans/s)", reports.len(), if wall > 0.0 { added as f64 / wall } else { 0.0 });
    if !keep_ranges && added > 0 {
        println!("warning: --no-ranges: the ranges were not stored, so these scans cannot be re-encoded when the model changes (l2v reencode) without the log files");
    }
}
