//! `l2v reencode`: moves a collection to another model without losing anything and
//! without readers ever seeing a half-migrated collection.
//!
//! 1. New embeddings are computed in batches, each committed, into a side table
//!    `<schema>.l2v_reencode_<oid>` (id, embedding) from the collection's ranges with
//!    `l2v_encode(…, model)`; an interrupted run resumes after the last committed batch.
//! 2. One transaction then swaps them in: it locks out writers (readers go on), encodes
//!    rows added meanwhile, writes the new embeddings, REINDEXes the collection's `l2v`
//!    indexes under the new model, records the model in `l2v_collections` and drops the
//!    side table. Until it commits readers see the old model's embeddings, index and
//!    registry; after, the new ones: `l2v_topk` reads all three under one snapshot.

use crate::db::{self, err};
use postgres::Client;
use std::io::Write;
use std::time::Instant;

pub struct Settings {
    pub db: String,
    pub collection: String,
    /// Target model; None = the server's default for this connection (`l2v.model`).
    pub model: Option<String>,
    pub batch: usize,
    pub ranges: String,
    pub angle_min: String,
    pub angle_increment: String,
    pub range_max: String,
    /// Stop (as if killed) after this many committed batches: for the resume test.
    pub fail_after: Option<usize>,
}

struct Target {
    oid: u32,
    /// `schema.table`, quoted.
    table: String,
    side: String,
    id: String,
    embedding: String,
    model_from: String,
}

fn quote(s: &str) -> String {
    format!("\"{}\"", s.replace('"', "\"\""))
}

fn target(c: &mut Client, collection: &str) -> Result<Target, String> {
    let row = c
        .query_opt(
            "SELECT r.oid, pg_catalog.quote_ident(n.nspname::pg_catalog.text), pg_catalog.quote_ident(r.relname::pg_catalog.text),
                    l.id_column::text, l.embedding_column::text, l.model_id
               FROM l2v_collections l JOIN pg_catalog.pg_class r ON r.oid = l.collection::pg_catalog.oid
               JOIN pg_catalog.pg_namespace n ON n.oid = r.relnamespace
              WHERE l.collection = pg_catalog.to_regclass($1::pg_catalog.text)",
            &[&collection],
        )
        .map_err(err("looking up the collection"))?
        .ok_or_else(|| format!("{collection} is not a registered collection (SELECT l2v_register_collection('{collection}') registers it)"))?;
    let oid: u32 = row.get(0);
    let (nsp, rel): (String, String) = (row.get(1), row.get(2));
    Ok(Target {
        oid,
        table: format!("{nsp}.{rel}"),
        side: format!("{nsp}.{}", quote(&format!("l2v_reencode_{oid}"))),
        id: quote(&row.get::<_, String>(3)),
        embedding: quote(&row.get::<_, String>(4)),
        model_from: row.get(5),
    })
}

fn progress(done: i64, total: i64, started: Instant) {
    let s = started.elapsed().as_secs_f64().max(1e-3);
    eprint!("\rreencode: {done}/{total} rows ({:.0} %), {:.0} rows/s   ", 100.0 * done as f64 / total.max(1) as f64, done as f64 / s);
    let _ = std::io::stderr().flush();
}

pub fn run(s: &Settings) -> Result<(), String> {
    let mut c = db::connect(&s.db)?;
    let t = target(&mut c, &s.collection)?;
    let model: String = match &s.model {
        Some(m) => m.clone(),
        None => c.query_one("SELECT l2v_model_info()->>'model_id'", &[]).map_err(err("reading the server's model"))?.get(0),
    };
    // The target model must be installed (l2v_models() reads every bundle's manifest).
    let known: bool = c
        .query_one("SELECT EXISTS (SELECT 1 FROM l2v_models() WHERE model_id = $1)", &[&model])
        .map_err(err("listing the installed models"))?
        .get(0);
    if !known {
        return Err(format!("model {model} is not installed on the server (SELECT model_id, source FROM l2v_models() lists them)"));
    }
    if t.model_from == model {
        println!("{}: already embedded with model {model}; nothing to do", s.collection);
        c.batch_execute(&format!("DROP TABLE IF EXISTS {}", t.side)).map_err(err("dropping a leftover side table"))?;
        return Ok(());
    }
    let (r, amin, ainc, rmax) = (quote(&s.ranges), quote(&s.angle_min), quote(&s.angle_increment), quote(&s.range_max));
    // Ranges are what a new model embeds: without them there is nothing to re-encode from.
    let cols: i64 = c
        .query_one(
            "SELECT count(*) FROM pg_catalog.pg_attribute WHERE attrelid = $1::pg_catalog.oid AND attnum > 0 AND NOT attisdropped
                AND attname::text = ANY ($2::text[])",
            &[&t.oid, &vec![s.ranges.clone(), s.angle_min.clone(), s.angle_increment.clone(), s.range_max.clone()]],
        )
        .map_err(err("checking the columns"))?
        .get(0);
    if cols != 4 {
        return Err(format!(
            "{} lacks some of the columns {}, {}, {}, {} the scans' geometry is read from (name them with --ranges, --angle-min, --angle-increment, --range-max)",
            s.collection, s.ranges, s.angle_min, s.angle_increment, s.range_max
        ));
    }
    let missing: i64 = c
        .query_one(&format!("SELECT count(*) FROM {} WHERE {r} IS NULL AND {} IS NOT NULL", t.table, t.embedding), &[])
        .map_err(err("counting rows without ranges"))?
        .get(0);
    if missing > 0 {
        return Err(format!(
            "{missing} rows of {} have an embedding but no ranges (they were ingested with --no-ranges, or by an l2v before 0.3 without --keep-ranges): \
             nothing to re-encode them from. Ingest their logs again (l2v ingest FILE --db URL), which fills the ranges in, then run l2v reencode again.",
            s.collection
        ));
    }
    // A side table left by a run for another model is stale.
    let exists: bool = c.query_one("SELECT to_regclass($1::text) IS NOT NULL", &[&t.side]).map_err(err("looking for a side table"))?.get(0);
    if exists {
        let other: bool = c
            .query_one(&format!("SELECT EXISTS (SELECT 1 FROM {} WHERE model_id <> $1)", t.side), &[&model])
            .map_err(err("reading the side table"))?
            .get(0);
        if other {
            c.batch_execute(&format!("DROP TABLE {}", t.side)).map_err(err("dropping a side table of another model"))?;
        }
    }
    c.batch_execute(&format!("CREATE TABLE IF NOT EXISTS {} (id bigint PRIMARY KEY, embedding l2v_embedding NOT NULL, model_id text NOT NULL)", t.side))
        .map_err(err("creating the side table"))?;
    let total: i64 = c
        .query_one(&format!("SELECT count(*) FROM {} WHERE {} IS NOT NULL AND {r} IS NOT NULL", t.table, t.id), &[])
        .map_err(err("counting rows"))?
        .get(0);
    let mut done: i64 = c.query_one(&format!("SELECT count(*) FROM {}", t.side), &[]).map_err(err("reading the side table"))?.get(0);
    if done > 0 {
        eprintln!("reencode: resuming, {done} of {total} rows already encoded with {model}");
    }
    let resumed_from = done;
    let started = Instant::now();
    let batch_sql = format!(
        "INSERT INTO {side} (id, embedding, model_id)
         SELECT c.{id}, l2v_encode(c.{r}, c.{amin}, c.{ainc}, c.{rmax}, model => $1::text), $1 FROM {table} c
          WHERE c.{id} > coalesce((SELECT max(id) FROM {side}), -9223372036854775808) AND c.{id} IS NOT NULL AND c.{r} IS NOT NULL
          ORDER BY c.{id} LIMIT $2",
        side = t.side,
        id = t.id,
        table = t.table
    );
    let mut batches = 0usize;
    loop {
        let n = c.execute(&batch_sql, &[&model, &(s.batch as i64)]).map_err(err("encoding a batch"))?;
        if n == 0 {
            break;
        }
        done += n as i64;
        batches += 1;
        progress(done, total, started);
        if s.fail_after == Some(batches) {
            eprintln!();
            return Err(format!("stopped after {batches} batches (--fail-after); run again to resume"));
        }
    }
    eprintln!();
    // The swap: one transaction, writers locked out, readers never blocked by the UPDATE.
    let swap = Instant::now();
    let mut tx = c.transaction().map_err(err("starting the swap"))?;
    tx.batch_execute(&format!("LOCK TABLE {} IN SHARE ROW EXCLUSIVE MODE", t.table)).map_err(err("locking the collection"))?;
    let late = tx
        .execute(
            &format!(
                "INSERT INTO {side} (id, embedding, model_id)
                 SELECT c.{id}, l2v_encode(c.{r}, c.{amin}, c.{ainc}, c.{rmax}, model => $1::text), $1 FROM {table} c
                  WHERE c.{id} IS NOT NULL AND c.{r} IS NOT NULL AND NOT EXISTS (SELECT 1 FROM {side} s WHERE s.id = c.{id})",
                side = t.side,
                id = t.id,
                table = t.table
            ),
            &[&model],
        )
        .map_err(err("encoding rows added during the run"))?;
    let updated = tx
        .execute(&format!("UPDATE {table} c SET {e} = s.embedding FROM {side} s WHERE c.{id} = s.id", table = t.table, e = t.embedding, side = t.side, id = t.id), &[])
        .map_err(err("writing the new embeddings"))?;
    // The rebuilt indexes record the model they are built under.
    tx.execute("SELECT pg_catalog.set_config('l2v.model', $1, true)", &[&model]).map_err(err("setting l2v.model"))?;
    let indexes: Vec<String> = tx
        .query(
            "SELECT pg_catalog.quote_ident(n.nspname::text) || '.' || pg_catalog.quote_ident(ic.relname::text)
               FROM pg_catalog.pg_index i JOIN pg_catalog.pg_class ic ON ic.oid = i.indexrelid
               JOIN pg_catalog.pg_am am ON am.oid = ic.relam JOIN pg_catalog.pg_namespace n ON n.oid = ic.relnamespace
              WHERE i.indrelid = $1::pg_catalog.oid AND am.amname = 'l2v'",
            &[&t.oid],
        )
        .map_err(err("finding the collection's l2v indexes"))?
        .iter()
        .map(|r| r.get(0))
        .collect();
    for ix in &indexes {
        tx.batch_execute(&format!("REINDEX INDEX {ix}")).map_err(err("rebuilding an l2v index"))?;
    }
    tx.execute("UPDATE l2v_collections SET model_id = $1, registered_at = now() WHERE collection::oid = $2::oid", &[&model, &t.oid])
        .map_err(err("recording the collection's model"))?;
    tx.batch_execute(&format!("DROP TABLE {}", t.side)).map_err(err("dropping the side table"))?;
    tx.commit().map_err(err("committing the swap"))?;
    let (swap_s, encode_s) = (swap.elapsed().as_secs_f64(), (started.elapsed() - swap.elapsed()).as_secs_f64());
    println!(
        "{}: {updated} rows re-encoded from model {} to {model} ({late} added during the run), {} l2v index(es) rebuilt; \
         {:.1} s encoding {} rows in this run ({:.0} rows/s), {:.1} s swap",
        s.collection,
        t.model_from,
        indexes.len(),
        encode_s,
        done - resumed_from,
        (done - resumed_from) as f64 / encode_s.max(1e-3),
        swap_s
    );
    Ok(())
}
