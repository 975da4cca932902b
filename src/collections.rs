//! Collections and `l2v_topk`: a collection is a table with a `bigint` id column and an
//! `l2v_embedding` column, registered in `l2v_collections` together with the model its
//! embeddings were made with, and searched with that model whatever the session's is
//! (`src/model.rs`).
//!
//! `l2v_topk` reads the collection through its `l2v` index when it has one (Algorithm 1 with
//! certified pruning, `src/index/scan.rs`, told this call's k), else scores every row (the
//! paper's naive evaluator); both are exact. It reads directly (`src/direct_read.rs`: the
//! index's ordered scan or the table's rows, no SQL query planned or rows copied through
//! SPI) unless only an SQL query reads the table as the caller's SELECT would.

use crate::model;
use crate::types::L2vEmbedding;
use l2v_core::embedding::Embedding;
use l2v_core::paged::SearchStats;
use l2v_core::topk::TopK;
use pgrx::callconv::{Arg, ArgAbi};
use pgrx::nullable::Nullable;
use pgrx::pg_sys::{Datum, Oid};
use crate::catalog::quote_ident;
use crate::errors::{raise, raise_hint};
use crate::index::record_topk_stats;
use pgrx::prelude::*;
use pgrx::FromDatum;

/// The largest k: far more than anyone reads, and a bound on the memory one call takes.
pub const MAX_K: i32 = 1_000_000;

/// Bound on how much a later row of `ORDER BY embedding <~> q` can out-score an earlier one:
/// two float4 roundings of `1 − similarity` (similarity in (0, 1), ulp ≤ 6e-8).
const SORT_SLACK: f32 = 1e-6;

/// Rows read before the scoring threads get them (per thread: enough that starting one
/// costs little next to its share).
const ROWS_PER_THREAD: usize = 16_384;

#[derive(Clone, Copy, Debug)]
pub struct Regclass(pub Oid);
pgrx::impl_sql_translatable!(Regclass, "regclass");

impl FromDatum for Regclass {
    unsafe fn from_polymorphic_datum(datum: Datum, is_null: bool, typoid: Oid) -> Option<Self> {
        unsafe { Oid::from_polymorphic_datum(datum, is_null, typoid) }.map(Regclass)
    }
}

unsafe impl<'fcx> ArgAbi<'fcx> for Regclass {
    unsafe fn unbox_arg_unchecked(arg: Arg<'_, 'fcx>) -> Self {
        unsafe { arg.unbox_arg_using_from_datum().expect("regclass argument is not null") }
    }
    unsafe fn unbox_nullable_arg(arg: Arg<'_, 'fcx>) -> Nullable<Self> {
        unsafe { arg.unbox_arg_using_from_datum().into() }
    }
}

pub(crate) struct Collection {
    /// `"schema"."table"`, for splicing into the read.
    pub(crate) relation: String,
    /// How messages name it (`regclass` text under the pinned search path: qualified).
    pub(crate) display: String,
    pub(crate) id_column: String,
    pub(crate) embedding_column: String,
    pub(crate) model_id: String,
    pub(crate) oid: Oid,
}

/// Relation kinds a collection may be: tables (plain, partitioned, foreign) and
/// materialized views. Not views: reading one runs its owner's code with the reader's rights.
const COLLECTION_RELKINDS: &str = "rpmf";

/// The default collection, when no name is given and `l2v.collection` is empty: the only
/// registered collection whose table exists and that the caller may SELECT. Another role's
/// registration the caller cannot read never changes the caller's default.
fn default_collection(schema: &str) -> Oid {
    let sql = format!(
        "SELECT r.oid, r.oid::pg_catalog.regclass::pg_catalog.text FROM {schema}.l2v_collections c \
           JOIN pg_catalog.pg_class r ON r.oid OPERATOR(pg_catalog.=) c.collection::pg_catalog.oid \
          WHERE pg_catalog.has_table_privilege(r.oid, 'SELECT'::pg_catalog.text) \
          ORDER BY 2 LIMIT 11"
    );
    let found: Vec<(Oid, String)> = crate::spi::connect(|c| {
        c.select(&sql, None, &[], |t| {
            let mut out = Vec::new();
            for row in t {
                out.push((row.get::<Oid>(1)?.unwrap_or(Oid::INVALID), row.get::<String>(2)?.unwrap_or_default()));
            }
            Ok(out)
        })
    })
    .unwrap_or_else(|e| error!("l2v_topk: {e}"));
    match found.as_slice() {
        [] => raise_hint(
            PgSqlErrorCode::ERRCODE_UNDEFINED_OBJECT,
            "no collection you may read is registered",
            "Register a table with SELECT l2v_register_collection('scans'); (columns id bigint, embedding l2v_embedding).",
        ),
        [(oid, _)] => *oid,
        many => {
            let names: Vec<&str> = many.iter().take(10).map(|(_, n)| n.as_str()).collect();
            let more = if many.len() > 10 { ", ..." } else { "" };
            raise_hint(
                PgSqlErrorCode::ERRCODE_AMBIGUOUS_PARAMETER,
                format!("several collections you may read are registered ({}{more}); say which one to search", names.join(", ")),
                "Pass it as the third argument, l2v_topk(q, k, 'scans'), or SET l2v.collection = 'scans'.",
            )
        }
    }
}

/// Which collection a call means: the one named, else `l2v.collection` (resolved through
/// the caller's search_path, like a table name in their query), else the default.
fn resolve(collection: Option<Regclass>, schema: &str) -> Collection {
    let oid: Oid = match collection {
        Some(r) => r.0,
        None => match crate::gucs::get(&crate::gucs::COLLECTION) {
            Some(name) => crate::catalog::relation_named(&name)
                .unwrap_or_else(|| raise_hint(PgSqlErrorCode::ERRCODE_UNDEFINED_TABLE, format!("l2v.collection = '{name}' is not a table"), "SET l2v.collection to a table registered with l2v_register_collection().")),
            None => default_collection(schema),
        },
    };
    // Joined with pg_class: a registry row left by a dropped table (before 0.3.0 removed
    // them on DROP) is ignored, never followed to whatever now has its OID.
    let q = format!(
        "SELECT r.oid::pg_catalog.regclass::pg_catalog.text, c.id_column::pg_catalog.text, c.embedding_column::pg_catalog.text, \
                c.model_id, r.relkind::pg_catalog.text \
           FROM {schema}.l2v_collections c JOIN pg_catalog.pg_class r ON r.oid OPERATOR(pg_catalog.=) c.collection::pg_catalog.oid \
          WHERE r.oid OPERATOR(pg_catalog.=) $1"
    );
    let row = crate::spi::connect(|client| {
        client.select(&q, Some(1), &[oid.into()], |t| {
            if t.is_empty() {
                return Ok(None);
            }
            let row = t.first();
            let text = |i| row.get::<String>(i).map(|v| v.unwrap_or_default());
            Ok(Some((text(1)?, text(2)?, text(3)?, text(4)?, text(5)?)))
        })
    })
    .unwrap_or_else(|e| error!("l2v_topk: {e}"));
    let Some((display, id_column, embedding_column, model_id, relkind)) = row else {
        let Some(name) = crate::catalog::qualified_name(oid) else {
            raise(PgSqlErrorCode::ERRCODE_UNDEFINED_TABLE, format!("no table has OID {}", oid.to_u32()));
        };
        raise_hint(
            PgSqlErrorCode::ERRCODE_UNDEFINED_OBJECT,
            format!("table {name} is not a registered collection"),
            &format!("Register it with SELECT l2v_register_collection('{name}'); (columns id bigint, embedding l2v_embedding)."),
        );
    };
    if !COLLECTION_RELKINDS.contains(relkind.as_str()) {
        raise(PgSqlErrorCode::ERRCODE_WRONG_OBJECT_TYPE, format!("collection {display} is not a table or materialized view"));
    }
    let relation = crate::catalog::qualified_name(oid).unwrap_or_else(|| error!("collection {display} vanished"));
    Collection { relation, display, id_column, embedding_column, model_id, oid }
}

/// The collection's valid `l2v` index on its embedding column, if it has one that was built
/// with the collection's model (an index built with another model — or rebuilt by an
/// `l2v reencode` that commits while this statement's snapshot still sees the old model —
/// is not used: every row is scored instead, still exactly).
fn usable_l2v_index(c: &Collection) -> Option<Oid> {
    let index = crate::spi::one::<Oid>(
        "SELECT i.indexrelid FROM pg_catalog.pg_index i \
           JOIN pg_catalog.pg_class ic ON ic.oid OPERATOR(pg_catalog.=) i.indexrelid \
           JOIN pg_catalog.pg_am am ON am.oid OPERATOR(pg_catalog.=) ic.relam \
           JOIN pg_catalog.pg_attribute a ON a.attrelid OPERATOR(pg_catalog.=) i.indrelid AND a.attnum OPERATOR(pg_catalog.=) i.indkey[0] \
          WHERE i.indrelid OPERATOR(pg_catalog.=) $1 AND am.amname OPERATOR(pg_catalog.=) 'l2v'::pg_catalog.name \
            AND a.attname OPERATOR(pg_catalog.=) $2 AND i.indisvalid AND i.indpred IS NULL \
          ORDER BY i.indexrelid LIMIT 1",
        &[c.oid.into(), c.embedding_column.clone().into()],
    );
    index.filter(|ix| crate::index::index_model(*ix).is_none_or(|m| m == c.model_id))
}

/// Exact top-k of a collection by learned similarity to `query`, best first.
// PARALLEL RESTRICTED: it opens cursors through SPI, which parallel workers cannot.
#[pg_extern(stable, parallel_restricted, requires = ["l2v_collections_table"])]
fn l2v_topk(
    query: Option<L2vEmbedding>,
    k: Option<i32>,
    collection: default!(Option<Regclass>, "NULL"),
) -> TableIterator<'static, (name!(id, i64), name!(similarity, f32))> {
    let (_, top) = topk(query, k, collection);
    TableIterator::new(top)
}

/// The evaluator behind `l2v_topk` (and `l2v_topk_episodes`): the collection searched and
/// its exact top k, best first (ties: smaller id first).
pub(crate) fn topk(query: Option<L2vEmbedding>, k: Option<i32>, collection: Option<Regclass>) -> (Collection, Vec<(i64, f32)>) {
    let query = query.unwrap_or_else(|| raise(PgSqlErrorCode::ERRCODE_NULL_VALUE_NOT_ALLOWED, "l2v_topk: query must not be NULL"));
    let k = k.unwrap_or_else(|| raise(PgSqlErrorCode::ERRCODE_NULL_VALUE_NOT_ALLOWED, "l2v_topk: k must not be NULL"));
    if k <= 0 || k > MAX_K {
        raise(PgSqlErrorCode::ERRCODE_INVALID_PARAMETER_VALUE, format!("k must be between 1 and {MAX_K}, got {k}"));
    }
    let schema = crate::catalog::extension_schema();
    let c = resolve(collection, &schema);
    // Scored with the model the collection's embeddings were made with, whatever the
    // session's model is: after a new model is installed and made the default, existing
    // collections answer exactly as before until they are re-encoded.
    let m = model::try_get(&c.model_id).unwrap_or_else(|| {
        raise_hint(
            PgSqlErrorCode::ERRCODE_UNDEFINED_OBJECT,
            format!("collection {} was embedded with model {}, which is not installed", c.display, c.model_id),
            &model::install_hint(&c.model_id),
        )
    });
    let m = m.borrow();
    let prepared = m.bundle.similarity.prepare(&query.0);
    let (id, emb) = (quote_ident(&c.id_column), quote_ident(&c.embedding_column));
    // The read runs with the caller's rights (permission and row-level security as for their
    // own SELECT); every name in it is quoted or schema-qualified, under the pinned path.
    // No WHERE clause: NULL ids and embeddings are skipped below, and a filter on them would
    // keep the planner from the index's ordered scan.
    let from = format!("FROM {}", c.relation);
    let mut top = TopK::new(k as usize);
    // A partitioned or foreign collection: the planner's ordered fan-out (src/shards.rs).
    let planner = crate::shards::planner_ordered(c.oid);
    let index = if planner { None } else { usable_l2v_index(&c) };
    let indexed = planner || index.is_some();
    // With an l2v index the rows arrive best first (exact best-first search over certified
    // bounds), so reading stops once k rows are in and the next is strictly worse; without
    // one every row is scored (the paper's naive evaluator), in blocks.
    let sql = if indexed {
        format!("SELECT {id}::pg_catalog.int8, {emb} {from} ORDER BY {emb} OPERATOR({schema}.<~>) $1")
    } else {
        format!("SELECT {id}::pg_catalog.int8, {emb} {from}")
    };
    let fetch = if indexed { (k as i64 + 1).min(10_000) } else { 10_000 };
    // k + 1: reading stops at the first row strictly below the k-th score, so the index is
    // asked for k + 1 rows, and Algorithm 1 finds them all before any is returned (asked
    // for k, the (k + 1)-th came from the ordered emission, which bounds and scores leaves
    // of its own: at 1M rows, k = 1, twice the bounds).
    let _hint = indexed.then(|| crate::index::KHint::set(k as usize + 1));
    // The internal query's `<~>` and index scan use the collection's model too. A cursor
    // without LIMIT is planned for reading every row, and for that a sort of the table looks
    // cheaper than the index's ordered scan (auto_explain showed exactly that, a Seq Scan
    // and a Sort); but reading stops after about k rows, which only the ordered scan
    // makes cheap. Sorting stays possible (a collection without a usable ordered path still
    // answers), only priced out.
    let model_id = std::ffi::CString::new(c.model_id.clone()).unwrap_or_else(|_| error!("model_id holds NUL"));
    let mut settings = vec![(c"l2v.model", model_id.as_c_str())];
    if indexed {
        settings.push((c"enable_sort", c"off"));
    }
    let _settings = crate::security::GucScope::set(&settings);
    // Without an index every row is scored in blocks: the fastest exact kernel the CPU has
    // (l2v.kernel), fp32 rescoring wherever a fast score's certified bound reaches the k-th.
    crate::gucs::apply_kernel();
    // l2v_last_scan_stats() reports this call, never an earlier query.
    crate::index::forget_last_scan_stats();
    let sorted = |top: TopK| top.into_sorted().into_iter().map(|s| (s.id, s.similarity)).collect::<Vec<_>>();
    // A partitioned collection: every leaf's ordered scan at once, shards concurrently (src/shards.rs).
    if let Some(top) = crate::shards::fan_out(c.oid, &schema, &id, &emb, &query, k, &|e| prepared.score(e)) {
        record_topk_stats("partitions", SearchStats { rows_returned: top.len() as u64, ..Default::default() });
        return (c, sorted(top));
    }
    // Without an index: read in batches, each scored on threads (pure arithmetic; this
    // thread alone talks to the database) sharing one top k, this thread reading the next
    // batch while n − 1 threads score the last, then scoring what they have not taken
    // (l2v.threads = n > 1; a thread that waited for the read idled a core); with 1, it
    // does both in turn.
    let threads = l2v_core::parallel::threads();
    let scorers = threads.max(1);
    let mut scored = l2v_core::parallel::ParallelTopK::with(k as usize, scorers, l2v_core::similarity::BlockScorer::new);
    let batch_rows = scorers * ROWS_PER_THREAD;
    // The direct read (src/direct_read.rs): the index's ordered scan or the table's rows,
    // without an SQL query; None where only SQL reads the collection as the caller's SELECT
    // would (row-level security, inheritance, ...).
    let direct = if planner || !crate::gucs::TOPK_DIRECT_READ.get() {
        None
    } else {
        crate::direct_read::DirectRead::open(c.oid, &c.id_column, &c.embedding_column)
    };
    if let Some(d) = &direct {
        // The index's order is exact (non-increasing similarity, the same bits as `score`).
        let through_index = index.and_then(|ix| d.ordered(ix, &query, |id, e| offer_ordered(&mut top, id, prepared.score(&e), 0.0)));
        if through_index.is_some() {
            record_topk_stats("index", crate::index::last_scan_stats().unwrap_or_default());
            return (c, sorted(top));
        }
        let mut rows = d.rows();
        score_every_row(&mut scored, &prepared, threads, |b| Ok::<_, std::convert::Infallible>(rows.next_batch(batch_rows, &mut b.0, &mut b.1)))
            .unwrap_or_else(|never| match never {});
        drop(rows);
        let s = scored.stats();
        let top = scored.into_topk();
        record_topk_stats("table", SearchStats { rows_scored: s.rows, rows_exact: s.exact, rows_returned: top.len() as u64, ..Default::default() });
        return (c, sorted(top));
    }
    // Through SQL: the query runs as the caller's own SELECT would.
    let mut read = 0u64;
    crate::spi::connect(|client| {
        let args = if indexed { vec![query.into()] } else { vec![] };
        let mut cursor = client.open_cursor(&sql, &args)?;
        if !indexed {
            return score_every_row(&mut scored, &prepared, threads, |b| read_batch(&mut cursor, fetch, batch_rows, b));
        }
        // Through the index: rows best first, scored here one at a time.
        'fetching: loop {
            let batch = cursor.fetch(fetch as _)?;
            if batch.is_empty() {
                break;
            }
            for row in batch {
                read += 1;
                let (Some(id), Some(e)) = (row.get::<i64>(1)?, row.get::<L2vEmbedding>(2)?) else {
                    continue;
                };
                if !offer_ordered(&mut top, id, prepared.score(&e.0), SORT_SLACK) {
                    break 'fetching;
                }
            }
        }
        Ok::<_, pgrx::spi::Error>(())
    })
    .unwrap_or_else(|e| error!("l2v_topk: {e}"));
    let label = if planner { "partitions" } else if indexed { "sql-index" } else { "sql" };
    let (top, stats) = if indexed {
        // The index scan's own counts, or (the planner sorted instead) the rows read.
        let stats = crate::index::last_scan_stats().unwrap_or(SearchStats { rows_scored: read, rows_exact: read, rows_returned: read, ..Default::default() });
        (top, stats)
    } else {
        let s = scored.stats();
        let top = scored.into_topk();
        let n = top.len() as u64;
        (top, SearchStats { rows_scored: s.rows, rows_exact: s.exact, rows_returned: n, ..Default::default() })
    };
    record_topk_stats(label, stats);
    (c, sorted(top))
}

/// Offers the next row of an ordered read (rows by non-increasing `<~>`: by exact
/// similarity from the index, or by 1 − similarity rounded to float4 if the planner sorts
/// instead, so a later row beats this one by at most SORT_SLACK) with its exact score;
/// false once it is below the k-th score by more than `slack` (SORT_SLACK where the planner
/// may have sorted, 0 for the index's exact order), when nothing later can enter (ties with
/// the k-th still may, by id).
fn offer_ordered(top: &mut TopK, id: i64, s: f32, slack: f32) -> bool {
    if top.threshold().is_some_and(|t| s + slack < t) {
        return false;
    }
    top.offer(id, s);
    true
}

/// Scores every row `read` yields (it appends a batch to the pair and says whether more may
/// follow): with `threads` > 1 this thread reads the next batch while the scorers score
/// the last.
fn score_every_row<E>(
    scored: &mut l2v_core::parallel::ParallelTopK,
    prepared: &l2v_core::similarity::PreparedQuery,
    threads: usize,
    mut read: impl FnMut(&mut (Vec<i64>, Vec<Embedding>)) -> Result<bool, E>,
) -> Result<(), E> {
    let (mut reading, mut scoring) = ((Vec::new(), Vec::new()), (Vec::new(), Vec::new()));
    loop {
        let more = if threads > 1 {
            scored.offer_while(prepared, &scoring.0, &scoring.1, || read(&mut reading))?
        } else {
            scored.offer(prepared, &scoring.0, &scoring.1);
            read(&mut reading)?
        };
        std::mem::swap(&mut reading, &mut scoring);
        reading.0.clear();
        reading.1.clear();
        if !more {
            scored.offer(prepared, &scoring.0, &scoring.1);
            return Ok(());
        }
    }
}

/// Reads rows of `cursor` (id, embedding; NULLs skipped) into `batch` until it holds `want`
/// or the rows run out; whether any may remain.
fn read_batch(cursor: &mut pgrx::spi::SpiCursor<'_>, fetch: i64, want: usize, batch: &mut (Vec<i64>, Vec<Embedding>)) -> Result<bool, pgrx::spi::Error> {
    while batch.1.len() < want {
        let rows = cursor.fetch(fetch as _)?;
        if rows.is_empty() {
            return Ok(false);
        }
        for row in rows {
            if let (Some(id), Some(e)) = (row.get::<i64>(1)?, row.get::<L2vEmbedding>(2)?) {
                batch.0.push(id);
                batch.1.push(e.0);
            }
        }
    }
    Ok(true)
}

extension_sql!(
    r#"
CREATE TABLE l2v_collections (
    collection regclass PRIMARY KEY,
    id_column name NOT NULL,
    embedding_column name NOT NULL,
    model_id text NOT NULL,
    registered_at timestamptz NOT NULL DEFAULT now()
);
COMMENT ON TABLE l2v_collections IS 'Tables l2v_topk searches, with the model their embeddings were made with';
SELECT pg_catalog.pg_extension_config_dump('l2v_collections', '');
-- Everyone may read the registry; a row may be written only by roles that own its table.
-- A row whose table no longer exists (left by a version before 0.3.0, which did not remove
-- rows on DROP) may be deleted by anyone: it names nothing.
ALTER TABLE l2v_collections ENABLE ROW LEVEL SECURITY;
CREATE POLICY l2v_collections_read ON l2v_collections FOR SELECT USING (true);
CREATE POLICY l2v_collections_owner ON l2v_collections FOR ALL
    USING (pg_catalog.pg_has_role((SELECT c.relowner FROM pg_catalog.pg_class c WHERE c.oid OPERATOR(pg_catalog.=) collection::pg_catalog.oid), 'USAGE'::pg_catalog.text))
    WITH CHECK (pg_catalog.pg_has_role((SELECT c.relowner FROM pg_catalog.pg_class c WHERE c.oid OPERATOR(pg_catalog.=) collection::pg_catalog.oid), 'USAGE'::pg_catalog.text));
CREATE POLICY l2v_collections_dangling ON l2v_collections FOR DELETE
    USING (NOT EXISTS (SELECT 1 FROM pg_catalog.pg_class c WHERE c.oid OPERATOR(pg_catalog.=) collection::pg_catalog.oid));
GRANT SELECT, INSERT, UPDATE, DELETE ON l2v_collections TO PUBLIC;
"#,
    name = "l2v_collections_table",
    requires = ["l2v_embedding_type"]
);

extension_sql!(
    r#"
CREATE FUNCTION l2v_register_collection(
    collection regclass, id_column name DEFAULT 'id', embedding_column name DEFAULT 'embedding'
) RETURNS void LANGUAGE plpgsql SET search_path = pg_catalog, pg_temp AS $fn$
DECLARE
    schema_name text := (SELECT n.nspname FROM pg_catalog.pg_extension e JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) e.extnamespace
                          WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name);
    embedding_type pg_catalog.oid;
    kind pg_catalog."char";
    id_type pg_catalog.oid;
    emb_type pg_catalog.oid;
BEGIN
    SELECT t.oid INTO embedding_type FROM pg_catalog.pg_type t JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) t.typnamespace
     WHERE n.nspname OPERATOR(pg_catalog.=) schema_name::pg_catalog.name AND t.typname OPERATOR(pg_catalog.=) 'l2v_embedding'::pg_catalog.name;
    SELECT c.relkind INTO kind FROM pg_catalog.pg_class c WHERE c.oid OPERATOR(pg_catalog.=) collection::pg_catalog.oid;
    IF kind IS NULL OR kind OPERATOR(pg_catalog.<>) ALL (ARRAY['r', 'p', 'm', 'f']::pg_catalog."char"[]) THEN
        RAISE EXCEPTION '% is not a table or materialized view', collection
            USING ERRCODE = 'wrong_object_type', HINT = 'A collection is a table (plain, partitioned or foreign) or a materialized view; not a view.';
    END IF;
    SELECT a.atttypid INTO id_type FROM pg_catalog.pg_attribute a
     WHERE a.attrelid OPERATOR(pg_catalog.=) collection::pg_catalog.oid AND a.attname OPERATOR(pg_catalog.=) id_column
       AND a.attnum OPERATOR(pg_catalog.>) 0::pg_catalog.int2 AND NOT a.attisdropped;
    IF id_type IS NULL THEN
        RAISE EXCEPTION 'table % has no column "%"', collection, id_column USING ERRCODE = 'undefined_column';
    END IF;
    -- By OID, not by name: a domain or a type of another schema called l2v_embedding (or
    -- bigint) is not the type.
    IF id_type OPERATOR(pg_catalog.<>) ALL (ARRAY[20, 23, 21]::pg_catalog.oid[]) THEN
        RAISE EXCEPTION 'column %.% is %, but the id column must be bigint (or integer)', collection, id_column, id_type::pg_catalog.regtype
            USING ERRCODE = 'datatype_mismatch';
    END IF;
    SELECT a.atttypid INTO emb_type FROM pg_catalog.pg_attribute a
     WHERE a.attrelid OPERATOR(pg_catalog.=) collection::pg_catalog.oid AND a.attname OPERATOR(pg_catalog.=) embedding_column
       AND a.attnum OPERATOR(pg_catalog.>) 0::pg_catalog.int2 AND NOT a.attisdropped;
    IF emb_type IS NULL THEN
        RAISE EXCEPTION 'table % has no column "%"', collection, embedding_column USING ERRCODE = 'undefined_column';
    END IF;
    IF emb_type OPERATOR(pg_catalog.<>) embedding_type THEN
        RAISE EXCEPTION 'column %.% is %, but the embedding column must be %.l2v_embedding', collection, embedding_column,
            emb_type::pg_catalog.regtype, pg_catalog.quote_ident(schema_name) USING ERRCODE = 'datatype_mismatch';
    END IF;
    EXECUTE pg_catalog.format(
        'INSERT INTO %I.l2v_collections (collection, id_column, embedding_column, model_id) VALUES ($1, $2, $3, %I.l2v_model_info() OPERATOR(pg_catalog.->>) ''model_id''::pg_catalog.text)
         ON CONFLICT (collection) DO UPDATE SET id_column = EXCLUDED.id_column, embedding_column = EXCLUDED.embedding_column,
             model_id = EXCLUDED.model_id, registered_at = pg_catalog.now()', schema_name, schema_name)
    USING collection, id_column, embedding_column;
END
$fn$;
COMMENT ON FUNCTION l2v_register_collection(regclass, name, name) IS 'Makes a table searchable by l2v_topk, recording the model in force';

CREATE FUNCTION l2v_unregister_collection(collection regclass) RETURNS boolean
LANGUAGE plpgsql SET search_path = pg_catalog, pg_temp AS $fn$
DECLARE
    schema_name text := (SELECT n.nspname FROM pg_catalog.pg_extension e JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) e.extnamespace
                          WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name);
    n int;
BEGIN
    EXECUTE pg_catalog.format('DELETE FROM %I.l2v_collections WHERE collection::pg_catalog.oid OPERATOR(pg_catalog.=) $1::pg_catalog.oid', schema_name)
    USING collection;
    GET DIAGNOSTICS n = ROW_COUNT;
    RETURN n OPERATOR(pg_catalog.>) 0;
END
$fn$;

-- A dropped table leaves the registry with it (DROP TABLE, DROP SCHEMA ... CASCADE, DROP
-- OWNED). SECURITY DEFINER (owned by the superuser who created the extension, which owns
-- l2v_collections and so is not bound by its row-level security): the dropping role may not
-- be the one that registered the table, and a failing event trigger would make its DROP
-- fail. It takes no input but PostgreSQL's own list of the objects this command dropped,
-- can only run as an event trigger, and pins search_path.
CREATE FUNCTION l2v_forget_dropped_collections() RETURNS event_trigger
LANGUAGE plpgsql SECURITY DEFINER SET search_path = pg_catalog, pg_temp AS $fn$
DECLARE
    schema_name text := (SELECT n.nspname FROM pg_catalog.pg_extension e JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) e.extnamespace
                          WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name);
BEGIN
    IF schema_name IS NULL THEN
        RETURN;  -- the extension itself is being dropped
    END IF;
    EXECUTE pg_catalog.format(
        'DELETE FROM %I.l2v_collections WHERE collection::pg_catalog.oid OPERATOR(pg_catalog.=) ANY (
             SELECT d.objid FROM pg_catalog.pg_event_trigger_dropped_objects() d
              WHERE d.classid OPERATOR(pg_catalog.=) ''pg_catalog.pg_class''::pg_catalog.regclass::pg_catalog.oid
                AND d.objsubid OPERATOR(pg_catalog.=) 0)', schema_name);
END
$fn$;
REVOKE ALL ON FUNCTION l2v_forget_dropped_collections() FROM PUBLIC;
CREATE EVENT TRIGGER l2v_forget_dropped_collections ON sql_drop EXECUTE FUNCTION l2v_forget_dropped_collections();
"#,
    name = "l2v_collection_functions",
    requires = ["l2v_collections_table", l2v_model_info]
);
