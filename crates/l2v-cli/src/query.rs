//! `l2v query` and `l2v render`: the scans most like one, by learned similarity
//! (`l2v_topk` over the `l2v_scans` collection), as a table or as bitmaps side by side.

use crate::db::{self, err};
use l2v_core::bitmap::{rasterize, Bitmap, SIZE};
use l2v_core::readers::{self, LoggedScan, Options};
use l2v_core::scan::{Scan, Window};
use postgres::Client;
use std::collections::HashMap;
use std::path::Path;
use std::time::SystemTime;

pub struct Match {
    pub similarity: f32,
    pub scan_id: i64,
    pub log_id: i64,
    pub path: String,
    pub seq: i32,
    pub stamp: Option<SystemTime>,
    pub topic: Option<String>,
    pub pose: Option<(f64, f64, f64)>,
    pub beams: i32,
    pub embedded: bool,
    pub has_ranges: bool,
}

const SCAN_COLUMNS: &str = "s.id, l.id, l.path, s.seq, s.stamp, s.topic, s.x, s.y, s.theta, s.beams, s.embedding IS NOT NULL, s.ranges IS NOT NULL";

fn to_match(r: &postgres::Row, similarity: f32, at: usize) -> Match {
    Match {
        similarity,
        scan_id: r.get(at),
        log_id: r.get(at + 1),
        path: r.get(at + 2),
        seq: r.get(at + 3),
        stamp: r.get(at + 4),
        topic: r.get(at + 5),
        pose: match (r.get::<_, Option<f64>>(at + 6), r.get::<_, Option<f64>>(at + 7), r.get::<_, Option<f64>>(at + 8)) {
            (Some(x), Some(y), Some(t)) => Some((x, y, t)),
            _ => None,
        },
        beams: r.get(at + 9),
        embedded: r.get(at + 10),
        has_ranges: r.get(at + 11),
    }
}

/// Scan `seq` of log `log_id`, if there is one.
pub fn scan_at(c: &mut Client, log_id: i64, seq: i32) -> Result<Option<Match>, String> {
    let row = c
        .query_opt(&format!("SELECT {SCAN_COLUMNS} FROM l2v_scans s JOIN l2v_logs l ON l.id = s.log_id WHERE s.log_id = $1 AND s.seq = $2"), &[&log_id, &seq])
        .map_err(err("reading the scan"))?;
    Ok(row.map(|r| to_match(&r, f32::NAN, 0)))
}

/// How the scans most like a query are ranked: `l2v_topk`'s frames, or
/// `l2v_topk_episodes`' passes (the best scan of each, a pass being the scans of one log
/// at most `gap` seconds apart).
#[derive(Clone, Copy)]
pub enum Ranking {
    Frames,
    Episodes { gap: f64 },
}

/// The k scans most like `q` by `ranking`, best first (ties: smaller id first, as
/// `l2v_topk`). With a window, the query is the partial scan of those beams (the paper's
/// subset query), encoded from its stored ranges with the collection's model.
pub fn ranked(c: &mut Client, q: &Match, k: i32, window: Option<Window>, ranking: Ranking) -> Result<Vec<Match>, String> {
    let what = format!("scan {} of log {} ({})", q.seq, q.log_id, q.path);
    if window.is_none() && !q.embedded {
        return Err(format!("{what} has no embedding (ingested with --no-embed?)"));
    }
    if window.is_some() && !q.has_ranges {
        return Err(format!("{what} has no stored ranges, so a part of it cannot be encoded (ingested with --no-ranges)"));
    }
    let (first, last) = window.map(|w| (w.first as i32, w.last as i32)).unwrap_or((0, 0));
    let gap = match ranking {
        Ranking::Episodes { gap } => gap,
        Ranking::Frames => 0.0,
    };
    let mut params: Vec<&(dyn postgres::types::ToSql + Sync)> = vec![&q.scan_id, &k];
    let query = if window.is_some() {
        params.extend([&first as &(dyn postgres::types::ToSql + Sync), &last]);
        "l2v_encode(q.ranges, q.angle_min, q.angle_increment, $3, $4, q.range_max,
                    (SELECT m.model_id FROM l2v_collections m WHERE m.collection = 'l2v_scans'::regclass))"
            .to_string()
    } else {
        "q.embedding".to_string()
    };
    let search = match ranking {
        Ranking::Frames => format!("l2v_topk({query}, $2, 'l2v_scans'::regclass)"),
        Ranking::Episodes { .. } => {
            params.push(&gap);
            format!("l2v_topk_episodes({query}, $2, 'l2v_scans'::regclass, gap => ${}, time_column => 'stamp', log_column => 'log_id')", params.len())
        }
    };
    let rows = c
        .query(
            &format!(
                "SELECT t.similarity, {SCAN_COLUMNS}
                 FROM l2v_scans q, {search} t
                 JOIN l2v_scans s ON s.id = t.id JOIN l2v_logs l ON l.id = s.log_id
                 WHERE q.id = $1
                 ORDER BY t.similarity DESC, s.id"
            ),
            &params,
        )
        .map_err(err(match ranking {
            Ranking::Frames => "l2v_topk",
            Ranking::Episodes { .. } => "l2v_topk_episodes",
        }))?;
    Ok(rows.iter().map(|r| to_match(r, r.get(0), 1)).collect())
}

/// The scan `like` (LOG:SEQ) and the top-k scans by similarity to it, best first (the
/// scan itself among them, normally first).
pub fn top_k(c: &mut Client, like: &str, k: i32) -> Result<(Match, Vec<Match>), String> {
    let (_, log_id, path, seq) = db::find_scan(c, like)?;
    let q = scan_at(c, log_id, seq)?.ok_or_else(|| format!("log {log_id} ({path}) has no scan {seq}"))?;
    let matches = ranked(c, &q, k, None, Ranking::Frames)?;
    Ok((q, matches))
}

pub fn time_text(t: Option<SystemTime>) -> String {
    // Seconds since the epoch: the logs' own clock, which for some formats is time since boot.
    t.and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok()).map(|d| format!("{:.3}", d.as_secs_f64())).unwrap_or_else(|| "-".into())
}

fn row(rank: &str, m: &Match) -> String {
    let file = Path::new(&m.path).file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
    let pose = m.pose.map(|(x, y, t)| format!("{x:.2} {y:.2} {t:.2}")).unwrap_or_else(|| "-".into());
    let sim = if m.similarity.is_nan() { "-".to_string() } else { format!("{:.4}", m.similarity) };
    format!("{rank:>5} {sim:>10} {:>6} {:<36} {:>6} {:>18} {:<14} {pose}", m.log_id, file, m.seq, time_text(m.stamp), m.topic.as_deref().unwrap_or("-"))
}

pub fn print(query: &Match, matches: &[Match]) {
    println!("{:>5} {:>10} {:>6} {:<36} {:>6} {:>18} {:<14} pose", "rank", "similarity", "log", "file", "seq", "time (s)", "topic");
    println!("{}", row("query", query));
    for (i, m) in matches.iter().enumerate() {
        let me = if m.scan_id == query.scan_id { " (the query itself)" } else { "" };
        println!("{}{me}", row(&(i + 1).to_string(), m));
    }
}

/// A scan's bitmap (of the beams of `window`, else all), from its stored ranges, else from
/// its log file read again.
pub fn bitmap_of(c: &mut Client, m: &Match, window: Option<Window>, logs: &mut HashMap<i64, Vec<LoggedScan>>) -> Result<Bitmap, String> {
    let row = c
        .query_one("SELECT ranges, angle_min, angle_increment, range_max FROM l2v_scans WHERE id = $1", &[&m.scan_id])
        .map_err(err("reading a scan"))?;
    if let Some(ranges) = row.get::<_, Option<Vec<f32>>>(0) {
        let scan = Scan::new(ranges, row.get::<_, f32>(1) as f64, row.get::<_, f32>(2) as f64, row.get::<_, f32>(3) as f64).map_err(|e| e.to_string())?;
        return Ok(rasterize(&scan, window));
    }
    if let std::collections::hash_map::Entry::Vacant(slot) = logs.entry(m.log_id) {
        // Every topic: seq numbers all laser scans of the log.
        let log = readers::read_all(Path::new(&m.path), readers::detect(Path::new(&m.path)).map_err(|e| e.to_string())?)
            .map_err(|e| format!("{e} (its ranges are not in the database: ingest with --keep-ranges, or keep the log at its path)"))?;
        slot.insert(log.scans);
    }
    let scans = &logs[&m.log_id];
    let s = scans.iter().find(|s| s.seq as i32 == m.seq).ok_or_else(|| format!("{} has no scan {} any more", m.path, m.seq))?;
    Ok(rasterize(&s.scan, window))
}

/// Bitmaps side by side: black background, white returns, the first (the query) framed.
pub fn side_by_side(bitmaps: &[Bitmap]) -> Vec<u8> {
    const GAP: u32 = 8;
    let w = bitmaps.len() as u32 * (SIZE as u32 + GAP) + GAP;
    let h = SIZE as u32 + 2 * GAP;
    let mut img = image::GrayImage::from_pixel(w, h, image::Luma([60]));
    for (i, bm) in bitmaps.iter().enumerate() {
        let x0 = GAP + i as u32 * (SIZE as u32 + GAP);
        if i == 0 {
            for x in x0 - 3..x0 + SIZE as u32 + 3 {
                for y in GAP - 3..GAP + SIZE as u32 + 3 {
                    img.put_pixel(x, y, image::Luma([200]));
                }
            }
        }
        for r in 0..SIZE {
            for col in 0..SIZE {
                img.put_pixel(x0 + col as u32, GAP + r as u32, image::Luma([if bm.get(r, col) { 255 } else { 0 }]));
            }
        }
    }
    let mut png = Vec::new();
    image::DynamicImage::ImageLuma8(img).write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).expect("PNG into memory");
    png
}

/// `l2v render --db URL --like LOG:SEQ --k N --out FILE.png`: the query, then its best
/// matches other than itself.
pub fn render_matches(c: &mut Client, like: &str, k: i32, out: &Path) -> Result<(Match, Vec<Match>), String> {
    let (query, matches) = top_k(c, like, k.saturating_add(1))?;
    let others: Vec<&Match> = matches.iter().filter(|m| m.scan_id != query.scan_id).take(k.max(0) as usize).collect();
    let mut logs = HashMap::new();
    let mut bitmaps = vec![bitmap_of(c, &query, None, &mut logs)?];
    for m in &others {
        bitmaps.push(bitmap_of(c, m, None, &mut logs)?);
    }
    std::fs::write(out, side_by_side(&bitmaps)).map_err(|e| format!("{}: {e}", out.display()))?;
    let shown = others.len();
    let mut matches = matches;
    matches.retain(|m| m.scan_id != query.scan_id);
    matches.truncate(shown);
    Ok((query, matches))
}

/// `l2v render --log FILE --seq N…`: scans of a log file, no database.
pub fn render_file(log: &Path, seqs: &[usize], opts: &Options, out: &Path) -> Result<(), String> {
    let l = readers::read(log, opts).map_err(|e| e.to_string())?;
    let bitmaps = seqs
        .iter()
        .map(|&q| l.scans.iter().find(|s| s.seq == q).map(|s| rasterize(&s.scan, None)).ok_or_else(|| format!("{} has no scan {q}", log.display())))
        .collect::<Result<Vec<_>, _>>()?;
    std::fs::write(out, side_by_side(&bitmaps)).map_err(|e| format!("{}: {e}", out.display()))
}
