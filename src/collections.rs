//! Collections and `l2v_topk`: a collection is a table with a `bigint` id column and an
//! `l2v_embedding` column, registered in `l2v_collections` together with the model its
//! embeddings were made with, so a query under another model is refused.
//!
//! `l2v_topk` reads the collection through its `l2v` index when it has one (Algorithm 1 with
//! certified pruning, `src/index/scan.rs`, told this call's k), else scores every row (the
//! paper's naive evaluator); both are exact.

use crate::model;
use crate::types::L2vEmbedding;
use l2v_core::embedding::Embedding;
use l2v_core::topk::TopK;
use pgrx::callconv::{Arg, ArgAbi};
use pgrx::nullable::Nullable;
use pgrx::pg_sys::{Datum, Oid};
use crate::errors::{raise, raise_hint};
use pgrx::prelude::*;
use pgrx::FromDatum;

/// The largest k: far more than anyone reads, and a bound on the memory one call takes.
pub const MAX_K: i32 = 1_000_000;

/// Bound on how much a later row of `ORDER BY embedding <~> q` can out-score an earlier one:
/// two float4 roundings of `1 − similarity` (similarity in (0, 1), ulp ≤ 6e-8).
const SORT_SLACK: f32 = 1e-6;

/// Rows scored per block by the similarity kernel.
const BLOCK: usize = 256;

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

struct Collection {
    relation: String,
    id_column: String,
    embedding_column: String,
    model_id: String,
}

fn quote_ident(s: &str) -> String {
    format!("\"{}\"", s.replace('"', "\"\""))
}

/// Which collection a call means: the one named, else `l2v.collection`, else the only
/// registered one.
fn resolve(collection: Option<Regclass>, schema: &str) -> Collection {
    let oid: Oid = match collection {
        Some(r) => r.0,
        None => match crate::gucs::get(&crate::gucs::COLLECTION) {
            Some(name) => crate::spi::one::<Oid>("SELECT to_regclass($1)::oid", &[name.clone().into()])
                .unwrap_or_else(|| raise_hint(PgSqlErrorCode::ERRCODE_UNDEFINED_TABLE, format!("l2v.collection = '{name}' is not a table"), "SET l2v.collection to a table registered with l2v_register_collection().")),
            None => {
                let n = crate::spi::one::<i64>(&format!("SELECT count(*) FROM {schema}.l2v_collections"), &[]).unwrap_or(0);
                match n {
                    0 => raise_hint(
                        PgSqlErrorCode::ERRCODE_UNDEFINED_OBJECT,
                        "no collection is registered",
                        "Register a table with SELECT l2v_register_collection('scans'); (columns id bigint, embedding l2v_embedding).",
                    ),
                    1 => crate::spi::one::<Oid>(&format!("SELECT collection::oid FROM {schema}.l2v_collections"), &[]).expect("one row"),
                    _ => raise_hint(
                        PgSqlErrorCode::ERRCODE_AMBIGUOUS_PARAMETER,
                        format!("{n} collections are registered; say which one to search"),
                        "Pass it as the third argument, l2v_topk(q, k, 'scans'), or SET l2v.collection = 'scans'.",
                    ),
                }
            }
        },
    };
    let q = format!(
        "SELECT collection::text, id_column::text, embedding_column::text, model_id FROM {schema}.l2v_collections WHERE collection::oid = $1"
    );
    Spi::connect(|client| {
        let t = client.select(&q, Some(1), &[oid.into()])?;
        if t.is_empty() {
            let name = crate::spi::one::<String>("SELECT $1::regclass::text", &[oid.into()]).unwrap_or_else(|| format!("{oid:?}"));
            raise_hint(
                PgSqlErrorCode::ERRCODE_UNDEFINED_OBJECT,
                format!("table {name} is not a registered collection"),
                &format!("SELECT l2v_register_collection('{name}'); registers it (columns id bigint, embedding l2v_embedding)."),
            );
        }
        let row = t.first();
        Ok::<_, pgrx::spi::Error>(Collection {
            relation: row.get::<String>(1)?.unwrap_or_default(),
            id_column: row.get::<String>(2)?.unwrap_or_default(),
            embedding_column: row.get::<String>(3)?.unwrap_or_default(),
            model_id: row.get::<String>(4)?.unwrap_or_default(),
        })
    })
    .unwrap_or_else(|e| error!("l2v_topk: {e}"))
}

/// Does the collection's embedding column have a valid `l2v` index?
fn has_l2v_index(c: &Collection) -> bool {
    crate::spi::one::<bool>(
        "SELECT EXISTS (SELECT 1 FROM pg_index i JOIN pg_class ic ON ic.oid = i.indexrelid JOIN pg_am am ON am.oid = ic.relam \
           JOIN pg_attribute a ON a.attrelid = i.indrelid AND a.attnum = i.indkey[0] \
          WHERE i.indrelid = $1::regclass AND am.amname = 'l2v' AND a.attname = $2 AND i.indisvalid AND i.indpred IS NULL)",
        &[c.relation.clone().into(), c.embedding_column.clone().into()],
    )
    .unwrap_or(false)
}

fn ext_schema() -> String {
    crate::spi::one::<String>("SELECT quote_ident(n.nspname) FROM pg_extension e JOIN pg_namespace n ON n.oid = e.extnamespace WHERE e.extname = 'laser2vec'", &[])
        .unwrap_or_else(|| error!("the laser2vec extension is not installed in this database"))
}

/// Exact top-k of a collection by learned similarity to `query`, best first.
// PARALLEL RESTRICTED: it opens cursors through SPI, which parallel workers cannot.
#[pg_extern(stable, parallel_restricted, requires = ["l2v_collections_table"])]
fn l2v_topk(
    query: Option<L2vEmbedding>,
    k: Option<i32>,
    collection: default!(Option<Regclass>, "NULL"),
) -> TableIterator<'static, (name!(id, i64), name!(similarity, f32))> {
    let query = query.unwrap_or_else(|| raise(PgSqlErrorCode::ERRCODE_NULL_VALUE_NOT_ALLOWED, "l2v_topk: query must not be NULL"));
    let k = k.unwrap_or_else(|| raise(PgSqlErrorCode::ERRCODE_NULL_VALUE_NOT_ALLOWED, "l2v_topk: k must not be NULL"));
    if k <= 0 || k > MAX_K {
        raise(PgSqlErrorCode::ERRCODE_INVALID_PARAMETER_VALUE, format!("k must be between 1 and {MAX_K}, got {k}"));
    }
    let schema = ext_schema();
    let c = resolve(collection, &schema);
    let m = model::current();
    let m = m.borrow();
    if c.model_id != m.bundle.model_id() {
        raise_hint(
            PgSqlErrorCode::ERRCODE_DATA_EXCEPTION,
            format!("collection {} was embedded with model {}, but the model in force is {}", c.relation, c.model_id, m.bundle.model_id()),
            "Re-encode its embeddings with this model and register it again, or set l2v.model_dir to the bundle it was made with.",
        );
    }
    let prepared = m.bundle.similarity.prepare(&query.0);
    let (id, emb) = (quote_ident(&c.id_column), quote_ident(&c.embedding_column));
    // No WHERE clause: NULL ids and embeddings are skipped below, and a filter on them would
    // keep the planner from the index's ordered scan.
    let from = format!("FROM {}", c.relation);
    let mut top = TopK::new(k as usize);
    let indexed = has_l2v_index(&c);
    // With an l2v index the rows arrive best first (exact best-first search over certified
    // bounds), so reading stops once k rows are in and the next is strictly worse; without
    // one every row is scored (the paper's naive evaluator), in blocks.
    let sql = if indexed {
        format!("SELECT {id}::bigint, {emb} {from} ORDER BY {emb} OPERATOR({schema}.<~>) $1")
    } else {
        format!("SELECT {id}::bigint, {emb} {from}")
    };
    let fetch = if indexed { (k as i64 + 1).min(10_000) } else { 10_000 };
    let _hint = indexed.then(|| crate::index::KHint::set(k as usize));
    Spi::connect(|client| {
        let args = if indexed { vec![query.into()] } else { vec![] };
        let mut cursor = client.open_cursor(&sql, &args);
        let mut ids = Vec::with_capacity(BLOCK);
        let mut rows: Vec<Embedding> = Vec::with_capacity(BLOCK);
        'fetching: loop {
            let batch = cursor.fetch(fetch as _)?;
            if batch.is_empty() {
                break;
            }
            for row in batch {
                let (Some(id), Some(e)) = (row.get::<i64>(1)?, row.get::<L2vEmbedding>(2)?) else {
                    continue;
                };
                if indexed {
                    let s = prepared.score(&e.0);
                    // Rows come by non-decreasing `<~>`: by exact similarity from the index,
                    // or by 1 − similarity rounded to float4 if the planner sorts instead, so
                    // a later row beats this one by at most SORT_SLACK. Past the k-th score by
                    // more than that nothing can enter (ties with it still may, by id).
                    if top.threshold().is_some_and(|t| s + SORT_SLACK < t) {
                        break 'fetching;
                    }
                    top.offer(id, s);
                    continue;
                }
                ids.push(id);
                rows.push(e.0);
                if rows.len() == BLOCK {
                    for (id, s) in ids.drain(..).zip(prepared.score_many(&rows)) {
                        top.offer(id, s);
                    }
                    rows.clear();
                }
            }
        }
        for (id, s) in ids.drain(..).zip(prepared.score_many(&rows)) {
            top.offer(id, s);
        }
        Ok::<_, pgrx::spi::Error>(())
    })
    .unwrap_or_else(|e| error!("l2v_topk: {e}"));
    TableIterator::new(top.into_sorted().into_iter().map(|s| (s.id, s.similarity)))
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
ALTER TABLE l2v_collections ENABLE ROW LEVEL SECURITY;
CREATE POLICY l2v_collections_read ON l2v_collections FOR SELECT USING (true);
CREATE POLICY l2v_collections_owner ON l2v_collections FOR ALL
    USING (pg_catalog.pg_has_role((SELECT c.relowner FROM pg_catalog.pg_class c WHERE c.oid = collection), 'USAGE'))
    WITH CHECK (pg_catalog.pg_has_role((SELECT c.relowner FROM pg_catalog.pg_class c WHERE c.oid = collection), 'USAGE'));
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
    schema_name text := (SELECT n.nspname FROM pg_extension e JOIN pg_namespace n ON n.oid = e.extnamespace WHERE e.extname = 'laser2vec');
    id_type regtype;
    emb_type text;
BEGIN
    SELECT a.atttypid::regtype INTO id_type FROM pg_attribute a
     WHERE a.attrelid = collection AND a.attname = id_column AND a.attnum > 0 AND NOT a.attisdropped;
    IF id_type IS NULL THEN
        RAISE EXCEPTION 'table % has no column "%"', collection, id_column;
    END IF;
    IF id_type NOT IN ('bigint'::regtype, 'integer'::regtype, 'smallint'::regtype) THEN
        RAISE EXCEPTION 'column %.% is %, but the id column must be bigint (or integer)', collection, id_column, id_type;
    END IF;
    SELECT t.typname INTO emb_type FROM pg_attribute a JOIN pg_type t ON t.oid = a.atttypid
     WHERE a.attrelid = collection AND a.attname = embedding_column AND a.attnum > 0 AND NOT a.attisdropped;
    IF emb_type IS NULL THEN
        RAISE EXCEPTION 'table % has no column "%"', collection, embedding_column;
    END IF;
    IF emb_type <> 'l2v_embedding' THEN
        RAISE EXCEPTION 'column %.% is %, but the embedding column must be l2v_embedding', collection, embedding_column, emb_type;
    END IF;
    EXECUTE format(
        'INSERT INTO %I.l2v_collections (collection, id_column, embedding_column, model_id) VALUES ($1, $2, $3, %I.l2v_model_info()->>''model_id'')
         ON CONFLICT (collection) DO UPDATE SET id_column = EXCLUDED.id_column, embedding_column = EXCLUDED.embedding_column,
             model_id = EXCLUDED.model_id, registered_at = now()', schema_name, schema_name)
    USING collection, id_column, embedding_column;
END
$fn$;
COMMENT ON FUNCTION l2v_register_collection(regclass, name, name) IS 'Makes a table searchable by l2v_topk, recording the model in force';

CREATE FUNCTION l2v_unregister_collection(collection regclass) RETURNS boolean
LANGUAGE plpgsql SET search_path = pg_catalog, pg_temp AS $fn$
DECLARE
    schema_name text := (SELECT n.nspname FROM pg_extension e JOIN pg_namespace n ON n.oid = e.extnamespace WHERE e.extname = 'laser2vec');
    n int;
BEGIN
    EXECUTE format('DELETE FROM %I.l2v_collections WHERE collection = $1', schema_name) USING collection;
    GET DIAGNOSTICS n = ROW_COUNT;
    RETURN n > 0;
END
$fn$;
"#,
    name = "l2v_collection_functions",
    requires = ["l2v_collections_table", l2v_model_info]
);
