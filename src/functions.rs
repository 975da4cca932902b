//! The paper's pipeline as SQL functions: encode a scan, score a pair, draw a bitmap.

use crate::model;
use crate::errors::{check, raise};
use crate::types::L2vEmbedding;
use l2v_core::embedding::{Embedding, DIM};
use l2v_core::similarity::QueryParts;
use std::cell::RefCell;
use std::rc::Rc;
use l2v_core::bitmap::{rasterize, to_png};
use l2v_core::scan::{Scan, Window};
use pgrx::prelude::*;

/// A NULL argument is an ERROR rather than a NULL result: a scan that silently encodes to
/// NULL would drop out of every search unnoticed.
fn required<T>(v: Option<T>, name: &str) -> T {
    v.unwrap_or_else(|| raise(PgSqlErrorCode::ERRCODE_NULL_VALUE_NOT_ALLOWED, format!("invalid scan: {name} must not be NULL")))
}

/// One implementation for every argument type: the `real` forms and the `double precision`
/// forms (what `pi()`, `radians()` and drivers' floats and lists are) both come here.
fn scan_of<T: crate::types::Element>(ranges: Option<pgrx::datum::Array<'_, T>>, angle_min: Option<f64>, angle_increment: Option<f64>, range_max: Option<f64>) -> Scan {
    // NULL elements are "no return", like NaN.
    let r: Vec<f32> = crate::types::vector_of(required(ranges, "ranges"), "ranges").into_iter().map(|x| x.map_or(f32::NAN, |v| v as f32)).collect();
    check(Scan::new(r, required(angle_min, "angle_min"), required(angle_increment, "angle_increment"), required(range_max, "range_max")))
}

/// A `real` argument as the float8 the scan is made with.
fn f8(x: Option<f32>) -> Option<f64> {
    x.map(f64::from)
}

fn encode(scan: &Scan, window: Option<Window>, model: Option<&str>) -> L2vEmbedding {
    let bm = rasterize(scan, window);
    let m = model::named(model);
    let mut m = m.borrow_mut();
    let e = m.encoder().encode(&[&bm]).unwrap_or_else(|e| error!("l2v_encode: {e}"));
    L2vEmbedding(e[0])
}

/// Embeds a whole scan with the session's model (`l2v.model`). Ranges that are NULL, NaN,
/// ±inf, ≤ 0 or ≥ range_max are "no return". STABLE: the result depends on the model in
/// force; name the model (the next form) for generated columns and expression indexes.
#[pg_extern(stable, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_encode(
    ranges: Option<pgrx::datum::Array<'_, f32>>,
    angle_min: Option<f32>,
    angle_increment: Option<f32>,
    range_max: default!(Option<f32>, 10),
) -> L2vEmbedding {
    encode(&scan_of(ranges, f8(angle_min), f8(angle_increment), f8(range_max)), None, None)
}

/// The model of the call, required when it is named: a NULL model is an ERROR, not the
/// session's (that would make an IMMUTABLE function depend on a setting).
fn model_arg(model: Option<&str>) -> &str {
    model.unwrap_or_else(|| raise(PgSqlErrorCode::ERRCODE_NULL_VALUE_NOT_ALLOWED, "model must not be NULL (omit it to use l2v.model)"))
}

/// Embeds a whole scan with the named model (`l2v_models()` lists them). IMMUTABLE: the
/// model is an argument, and a bundle's model_id names its exact files.
#[pg_extern(immutable, parallel_safe, name = "l2v_encode", requires = ["l2v_embedding_type"])]
fn l2v_encode_with_model(
    ranges: Option<pgrx::datum::Array<'_, f32>>,
    angle_min: Option<f32>,
    angle_increment: Option<f32>,
    range_max: Option<f32>,
    model: Option<&str>,
) -> L2vEmbedding {
    encode(&scan_of(ranges, f8(angle_min), f8(angle_increment), f8(range_max)), None, Some(model_arg(model)))
}

/// Embeds the contiguous beams `first_beam..=last_beam` only (0-based): a partial scan,
/// the paper's subset query.
#[pg_extern(stable, parallel_safe, name = "l2v_encode", requires = ["l2v_embedding_type"])]
fn l2v_encode_window(
    ranges: Option<pgrx::datum::Array<'_, f32>>,
    angle_min: Option<f32>,
    angle_increment: Option<f32>,
    first_beam: Option<i32>,
    last_beam: Option<i32>,
    range_max: default!(Option<f32>, 10),
) -> L2vEmbedding {
    encode_window(ranges, f8(angle_min), f8(angle_increment), first_beam, last_beam, f8(range_max), None)
}

/// The partial scan with the named model.
#[pg_extern(immutable, parallel_safe, name = "l2v_encode", requires = ["l2v_embedding_type"])]
fn l2v_encode_window_with_model(
    ranges: Option<pgrx::datum::Array<'_, f32>>,
    angle_min: Option<f32>,
    angle_increment: Option<f32>,
    first_beam: Option<i32>,
    last_beam: Option<i32>,
    range_max: Option<f32>,
    model: Option<&str>,
) -> L2vEmbedding {
    encode_window(ranges, f8(angle_min), f8(angle_increment), first_beam, last_beam, f8(range_max), Some(model_arg(model)))
}

fn encode_window<T: crate::types::Element>(
    ranges: Option<pgrx::datum::Array<'_, T>>,
    angle_min: Option<f64>,
    angle_increment: Option<f64>,
    first_beam: Option<i32>,
    last_beam: Option<i32>,
    range_max: Option<f64>,
    model: Option<&str>,
) -> L2vEmbedding {
    let s = scan_of(ranges, angle_min, angle_increment, range_max);
    let w = check(s.window(required(first_beam, "first_beam") as i64, required(last_beam, "last_beam") as i64));
    encode(&s, Some(w), model)
}

// The same four forms with `double precision` angles, ranges and range_max: `pi() / 180`,
// `radians(1)` and a driver's Python floats and lists resolve to these (a `real` argument
// is accepted too: PostgreSQL widens it implicitly). Same implementation as above.

#[pg_extern(stable, parallel_safe, name = "l2v_encode", requires = ["l2v_embedding_type"])]
fn l2v_encode_float8(
    ranges: Option<pgrx::datum::Array<'_, f64>>,
    angle_min: Option<f64>,
    angle_increment: Option<f64>,
    range_max: default!(Option<f64>, 10),
) -> L2vEmbedding {
    encode(&scan_of(ranges, angle_min, angle_increment, range_max), None, None)
}

#[pg_extern(immutable, parallel_safe, name = "l2v_encode", requires = ["l2v_embedding_type"])]
fn l2v_encode_float8_with_model(
    ranges: Option<pgrx::datum::Array<'_, f64>>,
    angle_min: Option<f64>,
    angle_increment: Option<f64>,
    range_max: Option<f64>,
    model: Option<&str>,
) -> L2vEmbedding {
    encode(&scan_of(ranges, angle_min, angle_increment, range_max), None, Some(model_arg(model)))
}

#[pg_extern(stable, parallel_safe, name = "l2v_encode", requires = ["l2v_embedding_type"])]
fn l2v_encode_float8_window(
    ranges: Option<pgrx::datum::Array<'_, f64>>,
    angle_min: Option<f64>,
    angle_increment: Option<f64>,
    first_beam: Option<i32>,
    last_beam: Option<i32>,
    range_max: default!(Option<f64>, 10),
) -> L2vEmbedding {
    encode_window(ranges, angle_min, angle_increment, first_beam, last_beam, range_max, None)
}

#[pg_extern(immutable, parallel_safe, name = "l2v_encode", requires = ["l2v_embedding_type"])]
fn l2v_encode_float8_window_with_model(
    ranges: Option<pgrx::datum::Array<'_, f64>>,
    angle_min: Option<f64>,
    angle_increment: Option<f64>,
    first_beam: Option<i32>,
    last_beam: Option<i32>,
    range_max: Option<f64>,
    model: Option<&str>,
) -> L2vEmbedding {
    encode_window(ranges, angle_min, angle_increment, first_beam, last_beam, range_max, Some(model_arg(model)))
}

/// The learned similarity of `b` to the query `a`, in (0, 1), under the session's model.
#[pg_extern(stable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_similarity(a: L2vEmbedding, b: L2vEmbedding) -> f32 {
    similarity_memo(&model::current(), &a.0, &b.0)
}

thread_local! {
    /// The query the similarity functions prepared last, with its model (a `Weak`: it keeps
    /// the model's address from being reused, not the model).
    static LAST_QUERY: RefCell<Option<(std::rc::Weak<RefCell<model::Loaded>>, [u32; DIM], QueryParts)>> = const { RefCell::new(None) };
}

thread_local! {
    /// The row an `l2v` index scan returned last, with its query, model and similarity
    /// ([`remember_returned`]).
    static RETURNED: RefCell<Option<(std::rc::Weak<RefCell<model::Loaded>>, [u32; DIM], [u32; DIM], f32)>> = const { RefCell::new(None) };
}

/// Records that an index scan under `m` just returned the row `v` with similarity `s` to
/// `q`: `ORDER BY embedding <~> q` evaluates the operator on that row next (the executor
/// projects the sort key), and scoring it again cost ~1 µs a row returned (a sixth of an
/// anytime scan of 500 rows at 1M; `perf record` of the backend). `s` is the exact f32
/// network's, the bits [`similarity_memo`] would compute, so reusing it changes no answer.
pub fn remember_returned(m: &model::Model, q: &Embedding, v: &Embedding, s: f32) {
    RETURNED.with(|c| *c.borrow_mut() = Some((Rc::downgrade(m), q.0.map(f32::to_bits), v.0.map(f32::to_bits), s)));
}

/// `m`'s similarity of (`q`, `v`), reusing the preparation of `q` when the last call had the
/// same query bits and model: an index scan's `ORDER BY embedding <~> q` evaluates the
/// operator for every row it returns, and preparing the query cost ~15 µs a call (200 rows:
/// ~3 ms, most of an anytime scan's time at 1M rows).
fn similarity_memo(m: &model::Model, q: &Embedding, v: &Embedding) -> f32 {
    let bits = q.0.map(f32::to_bits);
    let returned = RETURNED.with(|c| {
        c.borrow().as_ref().filter(|(w, qb, vb, _)| *qb == bits && *vb == v.0.map(f32::to_bits) && std::ptr::eq(w.as_ptr(), Rc::as_ptr(m))).map(|r| r.3)
    });
    if let Some(s) = returned {
        return s;
    }
    let loaded = m.borrow();
    let mlp = &loaded.bundle.similarity;
    let kept = LAST_QUERY.with(|c| {
        c.borrow().as_ref().filter(|(w, b, _)| *b == bits && std::ptr::eq(w.as_ptr(), Rc::as_ptr(m))).map(|(_, _, p)| p.clone())
    });
    let pq = match kept {
        Some(parts) => mlp.prepared(parts),
        None => {
            let pq = mlp.prepare(q);
            LAST_QUERY.with(|c| *c.borrow_mut() = Some((Rc::downgrade(m), bits, pq.parts())));
            pq
        }
    };
    pq.score(v)
}

/// The learned similarity under the named model.
#[pg_extern(immutable, strict, parallel_safe, name = "l2v_similarity", requires = ["l2v_embedding_type"])]
fn l2v_similarity_with_model(a: L2vEmbedding, b: L2vEmbedding, model: &str) -> f32 {
    similarity_memo(&model::get(model), &a.0, &b.0)
}

/// `row <~> query` = 1 − l2v_similarity(query, row): a distance for
/// `ORDER BY embedding <~> q`. The network is not symmetric, so the right operand is the
/// query, as the `l2v` index reads it.
#[pg_extern(stable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_similarity_distance(row: L2vEmbedding, query: L2vEmbedding) -> f32 {
    1.0 - l2v_similarity(query, row)
}

/// The 256×256 bitmap the encoder sees, as PNG.
#[pg_extern(immutable, parallel_safe)]
fn l2v_render(
    ranges: Option<pgrx::datum::Array<'_, f32>>,
    angle_min: Option<f32>,
    angle_increment: Option<f32>,
    range_max: default!(Option<f32>, 10),
) -> Vec<u8> {
    to_png(&rasterize(&scan_of(ranges, f8(angle_min), f8(angle_increment), f8(range_max)), None))
}

/// `l2v_render` with `double precision` arguments.
#[pg_extern(immutable, parallel_safe, name = "l2v_render")]
fn l2v_render_float8(
    ranges: Option<pgrx::datum::Array<'_, f64>>,
    angle_min: Option<f64>,
    angle_increment: Option<f64>,
    range_max: default!(Option<f64>, 10),
) -> Vec<u8> {
    to_png(&rasterize(&scan_of(ranges, angle_min, angle_increment, range_max), None))
}

/// Number of occupied pixels of a scan's bitmap (what the encoder sees, as a number).
#[pg_extern(immutable, parallel_safe)]
fn l2v_bitmap_pixels(
    ranges: Option<pgrx::datum::Array<'_, f32>>,
    angle_min: Option<f32>,
    angle_increment: Option<f32>,
    range_max: default!(Option<f32>, 10),
) -> i32 {
    rasterize(&scan_of(ranges, f8(angle_min), f8(angle_increment), f8(range_max)), None).occupied() as i32
}

/// `l2v_bitmap_pixels` with `double precision` arguments.
#[pg_extern(immutable, parallel_safe, name = "l2v_bitmap_pixels")]
fn l2v_bitmap_pixels_float8(
    ranges: Option<pgrx::datum::Array<'_, f64>>,
    angle_min: Option<f64>,
    angle_increment: Option<f64>,
    range_max: default!(Option<f64>, 10),
) -> i32 {
    rasterize(&scan_of(ranges, angle_min, angle_increment, range_max), None).occupied() as i32
}

/// The models this backend can use: the built-in bundle, `l2v.model_dir`'s, and those
/// installed under `l2v.model_path`; `in_use` marks the session's model (`l2v.model`).
#[pg_extern(volatile, parallel_safe)]
fn l2v_models() -> TableIterator<'static, (name!(model_id, String), name!(source, String), name!(in_use, bool), name!(manifest, pgrx::JsonB))> {
    let current = model::current_id();
    let current_source = model::current().borrow().bundle.source.clone();
    let rows: Vec<_> = model::catalog()
        .into_iter()
        .map(|(id, source, manifest)| {
            let in_use = id == current && source == current_source;
            (id, source, in_use, pgrx::JsonB(manifest))
        })
        .collect();
    TableIterator::new(rows)
}

/// Identity of the session's model: its manifest, where it came from, the ONNX Runtime path.
#[pg_extern(stable, parallel_safe)]
fn l2v_model_info() -> pgrx::JsonB {
    let m = model::current();
    let m = m.borrow();
    let mut v = m.bundle.manifest_json.clone();
    if let Some(o) = v.as_object_mut() {
        o.insert("source".into(), serde_json::Value::String(m.bundle.source.clone()));
        o.insert("onnxruntime_library".into(), serde_json::Value::String(model::runtime_library().display().to_string()));
        let (h1, h2) = m.bundle.similarity.hidden();
        o.insert("similarity_hidden".into(), serde_json::json!([h1, h2]));
    }
    pgrx::JsonB(v)
}

extension_sql!(
    r#"
CREATE OPERATOR <~> (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_similarity_distance
);
COMMENT ON OPERATOR <~> (l2v_embedding, l2v_embedding) IS 'row <~> query = 1 - l2v_similarity(query, row): learned Laser2Vec distance (the right operand is the query)';
"#,
    name = "l2v_similarity_operator",
    requires = [l2v_similarity_distance]
);

// `<=>`: the same distance under the spelling SQL parsers of BI tools accept (Superset's
// sqlglot rejects `<~>`), and pgvector's operator for its similarity-based (cosine)
// distance; `<->` stays the Euclidean distance, as in pgvector. In the l2v index's
// operator family, so `ORDER BY embedding <=> q LIMIT k` is served by the index.
extension_sql!(
    r#"
CREATE OPERATOR <=> (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_similarity_distance
);
ALTER OPERATOR FAMILY l2v_similarity_ops USING l2v ADD
    OPERATOR 2 <=> (l2v_embedding, l2v_embedding) FOR ORDER BY float_ops;
"#,
    name = "l2v_similarity_operator_alias",
    requires = ["l2v_index_am"]
);

extension_sql!(
    r#"
-- The planner support function that refuses scoring a collection with another model than
-- its own (src/model_check.rs).
CREATE FUNCTION l2v_similarity_support(internal) RETURNS internal
    LANGUAGE c STRICT AS 'MODULE_PATHNAME', 'l2v_similarity_support';
ALTER FUNCTION l2v_similarity_distance(l2v_embedding, l2v_embedding) SUPPORT l2v_similarity_support;
ALTER FUNCTION l2v_similarity(l2v_embedding, l2v_embedding) SUPPORT l2v_similarity_support;
"#,
    name = "l2v_similarity_support",
    requires = [l2v_similarity_distance, l2v_similarity]
);
