//! The database side shared by the subcommands: connecting, the ingest schema, finding a
//! scan by `LOG:SEQ`.

use postgres::{Client, NoTls};
use std::time::Duration;

/// `sql/schema.sql`, applied on first use.
pub const SCHEMA: &str = include_str!("../../../sql/schema.sql");

/// Connects, with a timeout where the URL sets none, so an unreachable host fails fast.
pub fn connect(url: &str) -> Result<Client, String> {
    let mut cfg: postgres::Config = url.parse().map_err(|e| format!("--db {url:?} is not a connection string: {e}"))?;
    if cfg.get_connect_timeout().is_none() {
        cfg.connect_timeout(Duration::from_secs(10));
    }
    if cfg.get_application_name().is_none() {
        cfg.application_name("l2v");
    }
    cfg.connect(NoTls).map_err(|e| format!("cannot connect to the database ({url}): {}", describe(&e)))
}

/// A postgres error with the server's message, detail and hint, which `Display` leaves out.
pub fn describe(e: &postgres::Error) -> String {
    match e.as_db_error() {
        Some(db) => {
            let mut s = format!("{}: {}", db.severity(), db.message());
            if let Some(d) = db.detail() {
                s += &format!(" ({d})");
            }
            if let Some(h) = db.hint() {
                s += &format!("; hint: {h}");
            }
            s
        }
        None => {
            let mut s = e.to_string();
            let mut src = std::error::Error::source(e);
            while let Some(x) = src {
                s += &format!(": {x}");
                src = x.source();
            }
            s
        }
    }
}

pub fn err(what: &str) -> impl Fn(postgres::Error) -> String + '_ {
    move |e| format!("{what}: {}", describe(&e))
}

/// Creates the ingest tables where missing. The advisory lock keeps parallel first runs
/// (`--jobs`, or two `l2v ingest` at once) from racing on CREATE.
pub fn ensure_schema(c: &mut Client) -> Result<(), String> {
    let mut tx = c.transaction().map_err(err("starting a transaction"))?;
    tx.batch_execute("SELECT pg_advisory_xact_lock(hashtext('l2v ingest schema'))").map_err(err("locking"))?;
    tx.batch_execute(SCHEMA).map_err(err("creating the ingest schema (sql/schema.sql)"))?;
    tx.commit().map_err(err("creating the ingest schema"))
}

/// A scan named `LOG:SEQ`, LOG being a log id or a unique part of a log's path.
pub fn find_scan(c: &mut Client, like: &str) -> Result<(i64, i64, String, i32), String> {
    let (log, seq) = like.rsplit_once(':').ok_or_else(|| format!("--like {like:?}: expected LOG:SEQ, e.g. 3:120 or intel:120"))?;
    let seq: i32 = seq.parse().map_err(|_| format!("--like {like:?}: SEQ must be an integer"))?;
    let logs = if let Ok(id) = log.parse::<i64>() {
        c.query("SELECT id, path FROM l2v_logs WHERE id = $1", &[&id])
    } else {
        c.query("SELECT id, path FROM l2v_logs WHERE strpos(path, $1) > 0 ORDER BY id", &[&log])
    }
    .map_err(err("looking up the log"))?;
    let (log_id, path): (i64, String) = match logs.as_slice() {
        [one] => (one.get(0), one.get(1)),
        [] => return Err(format!("no ingested log matches {log:?} (l2v ingest it first; logs are named by id or a part of their path)")),
        many => {
            let names: Vec<String> = many.iter().map(|r| format!("{} {}", r.get::<_, i64>(0), r.get::<_, String>(1))).collect();
            return Err(format!("{log:?} matches {} logs; name one by id: {}", many.len(), names.join(", ")));
        }
    };
    let row = c
        .query_opt("SELECT id FROM l2v_scans WHERE log_id = $1 AND seq = $2", &[&log_id, &seq])
        .map_err(err("looking up the scan"))?
        .ok_or_else(|| format!("log {log_id} ({path}) has no scan {seq}"))?;
    Ok((row.get(0), log_id, path, seq))
}
