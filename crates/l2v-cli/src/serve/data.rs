//! What the viewer reads besides scans and matches (those are `query`'s): the ingested logs
//! and their trajectories. Every value is a query parameter.

use super::Error;
use crate::db::err;
use postgres::Client;
use std::time::SystemTime;

pub struct Log {
    pub id: i64,
    pub path: String,
    pub format: String,
    pub robot: Option<String>,
    pub status: String,
    pub scans: i64,
    pub posed: i64,
    pub start: Option<SystemTime>,
    pub end: Option<SystemTime>,
    /// The median seq: the scan that stands for the log in the list.
    pub middle_seq: Option<i32>,
}

impl Log {
    pub fn file(&self) -> &str {
        std::path::Path::new(&self.path).file_name().and_then(|f| f.to_str()).unwrap_or(&self.path)
    }
}

/// Whether the ingest schema is there (`l2v ingest` creates it on first use).
pub fn has_schema(c: &mut Client) -> Result<bool, Error> {
    let r = c
        .query_one("SELECT to_regclass('l2v_logs') IS NOT NULL AND to_regclass('l2v_scans') IS NOT NULL", &[])
        .map_err(err("looking for l2v_logs and l2v_scans"))?;
    Ok(r.get(0))
}

const LOG_SQL: &str = "SELECT l.id, l.path, l.format, l.robot, l.status,
        count(s.id), count(s.x), min(s.stamp), max(s.stamp),
        percentile_disc(0.5) WITHIN GROUP (ORDER BY s.seq)
    FROM l2v_logs l LEFT JOIN l2v_scans s ON s.log_id = l.id";

fn to_log(r: &postgres::Row) -> Log {
    Log {
        id: r.get(0),
        path: r.get(1),
        format: r.get(2),
        robot: r.get(3),
        status: r.get(4),
        scans: r.get(5),
        posed: r.get(6),
        start: r.get(7),
        end: r.get(8),
        middle_seq: r.get(9),
    }
}

pub fn logs(c: &mut Client) -> Result<Vec<Log>, Error> {
    let rows = c.query(&format!("{LOG_SQL} GROUP BY l.id ORDER BY l.id"), &[]).map_err(err("reading l2v_logs"))?;
    Ok(rows.iter().map(to_log).collect())
}

pub fn log(c: &mut Client, id: i64) -> Result<Option<Log>, Error> {
    let row = c.query_opt(&format!("{LOG_SQL} WHERE l.id = $1 GROUP BY l.id"), &[&id]).map_err(err("reading the log"))?;
    Ok(row.as_ref().map(to_log))
}

/// A scan's place on its log's trajectory, and its time (seconds since the epoch).
#[derive(Clone, Copy)]
pub struct Pose {
    pub seq: i32,
    pub x: f64,
    pub y: f64,
    pub stamp: Option<f64>,
}

/// The poses of a log's scans, in order.
pub fn trajectory(c: &mut Client, log_id: i64) -> Result<Vec<Pose>, Error> {
    let rows = c
        .query(
            "SELECT seq, x, y, extract(epoch FROM stamp)::float8 FROM l2v_scans WHERE log_id = $1 AND x IS NOT NULL AND y IS NOT NULL ORDER BY seq",
            &[&log_id],
        )
        .map_err(err("reading the trajectory"))?;
    Ok(rows.iter().map(|r| Pose { seq: r.get(0), x: r.get(1), y: r.get(2), stamp: r.get(3) }).collect())
}

/// About `n` seqs of a log, evenly spread from its first scan.
pub fn spread_seqs(c: &mut Client, log_id: i64, n: i64) -> Result<Vec<i32>, Error> {
    let rows = c
        .query(
            "SELECT seq FROM (SELECT seq, row_number() OVER (ORDER BY seq) - 1 AS i, count(*) OVER () AS total
                              FROM l2v_scans WHERE log_id = $1) t
             WHERE i % greatest(total / $2, 1) = 0 ORDER BY seq LIMIT $2",
            &[&log_id, &n],
        )
        .map_err(err("reading the log's scans"))?;
    Ok(rows.iter().map(|r| r.get(0)).collect())
}

/// The seqs just before and after `seq` in its log.
pub fn neighbours(c: &mut Client, log_id: i64, seq: i32) -> Result<(Option<i32>, Option<i32>), Error> {
    let r = c
        .query_one(
            "SELECT (SELECT max(seq) FROM l2v_scans WHERE log_id = $1 AND seq < $2),
                    (SELECT min(seq) FROM l2v_scans WHERE log_id = $1 AND seq > $2)",
            &[&log_id, &seq],
        )
        .map_err(err("reading the neighbouring scans"))?;
    Ok((r.get(0), r.get(1)))
}
