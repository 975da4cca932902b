//! `l2v_topk_episodes`: the best scan of each of the k best distinct passes. A robot that
//! drives past a place sees it in several consecutive frames, and `l2v_topk`'s top 10 is then
//! five frames of one pass; people ask *during which times* something was seen.
//!
//! A pass is defined over the ranking, best first: a scan belongs to the pass of a better
//! scan of the same log at most `gap` away from it in time (chained through better scans of
//! that pass), else it starts a pass of its own, represented by it. This depends only on the
//! scans ranked above, so the answer is that of the full ranking whatever prefix of it was
//! read: there is no second evaluator here, only `l2v_topk`'s (`collections::topk`), asked for
//! more rows (10 × k, then 4 × as many) until k passes are found or the collection is
//! exhausted.

use crate::catalog::quote_ident;
use crate::collections::{topk, Collection, Regclass, MAX_K};
use crate::errors::{raise, raise_hint};
use crate::types::L2vEmbedding;
use pgrx::pg_sys::Oid;
use pgrx::prelude::*;
use std::collections::{BTreeSet, HashMap};

/// Column types read as a time: numbers as they are, timestamps as seconds since the epoch.
const NUMBER_TYPES: [u32; 6] = [20, 21, 23, 700, 701, 1700];
const TIMESTAMP_TYPES: [u32; 2] = [1114, 1184];

/// The type of a column of the collection, None if it has no such column.
fn column_type(c: &Collection, column: &str) -> Option<Oid> {
    crate::spi::one::<Oid>(
        "SELECT a.atttypid FROM pg_catalog.pg_attribute a \
          WHERE a.attrelid OPERATOR(pg_catalog.=) $1 AND a.attname OPERATOR(pg_catalog.=) $2::pg_catalog.name \
            AND a.attnum OPERATOR(pg_catalog.>) 0::pg_catalog.int2 AND NOT a.attisdropped",
        &[c.oid.into(), column.to_owned().into()],
    )
}

/// The SQL expression giving a scan's time as float8 (seconds for timestamps).
fn time_expr(c: &Collection, column: &str) -> String {
    let hint = "Name the column holding each scan's time with time_column => '...': a number (seconds, or the units of gap) or a timestamp.";
    let Some(t) = column_type(c, column) else {
        raise_hint(
            PgSqlErrorCode::ERRCODE_UNDEFINED_COLUMN,
            format!("collection {} has no column \"{column}\": l2v_topk_episodes needs each scan's time to group scans into passes", c.display),
            hint,
        )
    };
    let col = quote_ident(column);
    if NUMBER_TYPES.contains(&t.to_u32()) {
        format!("{col}::pg_catalog.float8")
    } else if TIMESTAMP_TYPES.contains(&t.to_u32()) {
        format!("pg_catalog.date_part('epoch'::pg_catalog.text, {col})")
    } else {
        raise_hint(
            PgSqlErrorCode::ERRCODE_DATATYPE_MISMATCH,
            format!("column \"{column}\" of collection {} is not a time: l2v_topk_episodes needs a number, timestamp or timestamptz", c.display),
            hint,
        )
    }
}

/// Ordered key of a float8 (total order; NaN never reaches here).
fn key(t: f64) -> u64 {
    let b = t.to_bits();
    if b >> 63 == 1 { !b } else { b | (1 << 63) }
}

fn null(what: &str) -> ! {
    raise(PgSqlErrorCode::ERRCODE_NULL_VALUE_NOT_ALLOWED, format!("l2v_topk_episodes: {what} must not be NULL"))
}

/// The best scan of each of the k best distinct passes: (id, similarity), best first.
/// Joinable like `l2v_topk`. A scan whose time is NULL (or NaN) is a pass of its own; scans
/// whose log is NULL are of one log, as GROUP BY has it; `log_column => NULL` makes the whole
/// collection one log.
#[pg_extern(stable, parallel_restricted, requires = ["l2v_collections_table"])]
fn l2v_topk_episodes(
    query: Option<L2vEmbedding>,
    k: Option<i32>,
    collection: default!(Option<Regclass>, "NULL"),
    gap: default!(Option<f64>, 10),
    time_column: default!(Option<&str>, "'stamp'"),
    log_column: default!(Option<&str>, "'log'"),
) -> TableIterator<'static, (name!(id, i64), name!(similarity, f32))> {
    if query.is_none() {
        null("query")
    }
    let k = k.unwrap_or_else(|| null("k"));
    if k <= 0 || k > MAX_K {
        raise(PgSqlErrorCode::ERRCODE_INVALID_PARAMETER_VALUE, format!("k must be between 1 and {MAX_K}, got {k}"));
    }
    let gap = gap.unwrap_or_else(|| null("gap"));
    if !gap.is_finite() || gap < 0.0 {
        raise_hint(
            PgSqlErrorCode::ERRCODE_INVALID_PARAMETER_VALUE,
            format!("gap must be a finite number >= 0, got {gap}"),
            "gap is the longest time between two scans of one pass, in the time column's units (seconds for a timestamp).",
        );
    }
    let time_column = time_column.unwrap_or_else(|| null("time_column"));
    let mut want = (k as i64 * 10).max(k as i64 + 100).min(MAX_K as i64) as i32;
    loop {
        let (c, ranked) = topk(query, Some(want), collection);
        let time = time_expr(&c, time_column);
        let log = match log_column {
            Some(l) => {
                if column_type(&c, l).is_none() {
                    raise_hint(
                        PgSqlErrorCode::ERRCODE_UNDEFINED_COLUMN,
                        format!("collection {} has no column \"{l}\": l2v_topk_episodes groups scans of the same log", c.display),
                        "Name the column that tells logs (runs, robots) apart with log_column => '...', or pass log_column => NULL if the collection is one log.",
                    )
                }
                format!("{}::pg_catalog.text", quote_ident(l))
            }
            None => "NULL::pg_catalog.text".to_owned(),
        };
        // With the caller's rights, like l2v_topk's own read; every name quoted or qualified.
        let sql = format!(
            "SELECT {id}::pg_catalog.int8, {log}, {time} FROM {relation} WHERE {id} OPERATOR(pg_catalog.=) ANY ($1)",
            id = quote_ident(&c.id_column),
            relation = c.relation,
        );
        let ids: Vec<i64> = ranked.iter().map(|r| r.0).collect();
        let when: HashMap<i64, (Option<String>, Option<f64>)> = crate::spi::connect(|client| {
            client.select(&sql, None, &[ids.clone().into()], |rows| {
                let mut m = HashMap::with_capacity(ids.len());
                for row in rows {
                    if let Some(id) = row.get::<i64>(1)? {
                        m.entry(id).or_insert((row.get::<String>(2)?, row.get::<f64>(3)?));
                    }
                }
                Ok(m)
            })
        })
        .unwrap_or_else(|e| error!("l2v_topk_episodes: {e}"));
        let mut seen: HashMap<Option<String>, BTreeSet<u64>> = HashMap::new();
        let mut passes = Vec::new();
        for &(id, similarity) in &ranked {
            let (log, t) = when.get(&id).cloned().unwrap_or((None, None));
            let Some(t) = t.filter(|t| !t.is_nan()) else {
                passes.push((id, similarity));
                continue;
            };
            let times = seen.entry(log).or_default();
            let (lo, hi) = (key(t - gap), key(t + gap));
            if times.range(lo..=hi).next().is_none() {
                passes.push((id, similarity));
            }
            times.insert(key(t));
            if passes.len() == k as usize {
                break;
            }
        }
        // Done when k passes are found, or the ranking held every row of the collection.
        if passes.len() >= k as usize || (ranked.len() as i64) < want as i64 || want == MAX_K {
            passes.truncate(k as usize);
            return TableIterator::new(passes);
        }
        want = (want as i64 * 4).min(MAX_K as i64) as i32;
    }
}
