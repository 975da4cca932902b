//! Partitioned and sharded collections (issue 15, docs/scale-out.md): a collection may be a
//! partitioned table whose partitions are local tables with their own `l2v` index, or
//! `postgres_fdw` foreign tables on shard clusters. `l2v_topk` reads it with [`fan_out`]: one
//! query with a branch per leaf partition (`ORDER BY embedding <~> q LIMIT k`, shipped to a
//! shard by postgres_fdw's `extensions` option and served by its `l2v` index), run as an
//! Append whose foreign branches are Async Foreign Scans, so shards work concurrently; the
//! rows are merged into the exact top k. Where a leaf cannot be read directly (privileges,
//! row-level security), and for a lone foreign table, it reads the ordered query
//! `ORDER BY embedding <~> q` through the parent instead ([`planner_ordered`]: a Merge Append
//! over each partition's ordered scan, exact, stopping once the next row cannot enter). A
//! partitioned table never uses the parent's (storage-less) `l2v` index directly.

use pgrx::pg_sys::Oid;
use pgrx::prelude::*;

/// Whether `l2v_topk` reads this relation through the planner's ordered query: a partitioned
/// table ('p') or a foreign table ('f'). Exact whatever each partition's plan is (an `l2v`
/// index scan, a remote ordered scan, or a sort).
pub fn planner_ordered(rel: Oid) -> bool {
    let kind = crate::spi::one::<String>(
        "SELECT c.relkind::pg_catalog.text FROM pg_catalog.pg_class c WHERE c.oid OPERATOR(pg_catalog.=) $1",
        &[rel.into()],
    );
    matches!(kind.as_deref(), Some("p") | Some("f"))
}

/// Bound on how much a later row of `ORDER BY embedding <~> q` can out-score an earlier one
/// (two float4 roundings of `1 − similarity`), as in `collections.rs`.
const SORT_SLACK: f32 = 1e-6;

/// The leaf partitions of a partitioned collection the caller may read directly, quoted
/// (`"schema"."table"`), or None: not partitioned, no leaves, row-level security on the
/// collection or a leaf (reading a leaf directly would skip or add policies), or a leaf the
/// caller may not SELECT (read through the parent, its privileges are not checked).
fn leaves(rel: Oid) -> Option<Vec<String>> {
    let sql = "SELECT pg_catalog.quote_ident(n.nspname::pg_catalog.text) OPERATOR(pg_catalog.||) '.'::pg_catalog.text OPERATOR(pg_catalog.||) pg_catalog.quote_ident(c.relname::pg_catalog.text), \
                      c.relrowsecurity, pg_catalog.has_table_privilege(c.oid, 'SELECT'::pg_catalog.text), t.isleaf, c.relkind::pg_catalog.text \
                 FROM pg_catalog.pg_partition_tree($1::pg_catalog.oid::pg_catalog.regclass) t \
                 JOIN pg_catalog.pg_class c ON c.oid OPERATOR(pg_catalog.=) t.relid::pg_catalog.oid \
                 JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) c.relnamespace \
                ORDER BY t.level, 1";
    let rows: Vec<(String, bool, bool, bool, String)> = crate::spi::connect(|c| {
        c.select(sql, None, &[rel.into()], |rows| {
            let mut out = Vec::new();
            for row in rows {
                out.push((
                    row.get::<String>(1)?.unwrap_or_default(),
                    row.get::<bool>(2)?.unwrap_or(true),
                    row.get::<bool>(3)?.unwrap_or(false),
                    row.get::<bool>(4)?.unwrap_or(false),
                    row.get::<String>(5)?.unwrap_or_default(),
                ));
            }
            Ok(out)
        })
    })
    .ok()?;
    let parent_partitioned = rows.first().is_some_and(|r| r.4 == "p");
    if !parent_partitioned || rows.iter().any(|r| r.1 || !r.2) {
        return None;
    }
    let out: Vec<String> = rows.into_iter().filter(|r| r.3).map(|r| r.0).collect();
    (!out.is_empty()).then_some(out)
}

/// Exact top-k of a partitioned collection by one query that runs every leaf's ordered scan
/// at once: a UNION ALL of `(SELECT id, e, e <~> q FROM leaf ORDER BY 4 LIMIT k)`, which the
/// planner makes an Append whose foreign leaves are Async Foreign Scans, each with the ORDER
/// BY and LIMIT shipped to its shard and served by the shard's l2v index (shards run
/// concurrently; PostgreSQL 15's Merge Append would run them one after another). Every row
/// returned is a candidate. A leaf that returned its whole LIMIT could hold more: when its
/// last row's score is within SORT_SLACK of the k-th score (rows ordered by float4
/// `1 − similarity` may out-score an earlier one by that much, and ties go by id), that leaf
/// alone is read again with four times the LIMIT, its candidates replaced, until none can
/// enter. None where `leaves` says the leaves cannot be read directly.
pub fn fan_out(
    rel: Oid,
    schema: &str,
    id: &str,
    emb: &str,
    query: &crate::types::L2vEmbedding,
    k: i32,
    score: &dyn Fn(&l2v_core::embedding::Embedding) -> f32,
) -> Option<l2v_core::topk::TopK> {
    let leaves = leaves(rel)?;
    // per leaf: its candidates (id, score) in its order, and the LIMIT they were read with
    let mut cand: Vec<Vec<(i64, f32)>> = vec![Vec::new(); leaves.len()];
    let mut limit: Vec<i64> = vec![k as i64; leaves.len()];
    let mut todo: Vec<usize> = (0..leaves.len()).collect();
    loop {
        let sql = todo
            .iter()
            .map(|&i| {
                format!(
                    "(SELECT {i}::pg_catalog.int4, {id}::pg_catalog.int8, {emb}, {emb} OPERATOR({schema}.<~>) $1 FROM {leaf} ORDER BY 4 LIMIT {lim})",
                    leaf = leaves[i],
                    lim = limit[i]
                )
            })
            .collect::<Vec<_>>()
            .join(" UNION ALL ");
        let sql = format!("SELECT * FROM ({sql}) s");
        // rows read per leaf this round (a NULL id or embedding counts, and is skipped)
        let mut read = vec![0i64; leaves.len()];
        for &i in &todo {
            cand[i].clear();
        }
        crate::spi::connect(|client| {
            let mut cursor = client.open_cursor(&sql, &[(*query).into()])?;
            loop {
                let batch = cursor.fetch(10_000)?;
                if batch.is_empty() {
                    break;
                }
                for row in batch {
                    let leaf = row.get::<i32>(1)?.unwrap_or(0) as usize;
                    read[leaf] += 1;
                    if let (Some(rid), Some(e)) = (row.get::<i64>(2)?, row.get::<crate::types::L2vEmbedding>(3)?) {
                        cand[leaf].push((rid, score(&e.0)));
                    }
                }
            }
            Ok::<_, pgrx::spi::Error>(())
        })
        .unwrap_or_else(|e: pgrx::spi::Error| error!("l2v_topk: {e}"));
        let mut top = l2v_core::topk::TopK::new(k as usize);
        for (rid, s) in cand.iter().flatten() {
            top.offer(*rid, *s);
        }
        let t = top.threshold();
        todo.retain(|&i| read[i] == limit[i] && cand[i].last().is_none_or(|&(_, s)| t.is_none_or(|t| s + SORT_SLACK >= t)));
        if todo.is_empty() {
            return Some(top);
        }
        for &i in &todo {
            limit[i] = limit[i].saturating_mul(4);
        }
    }
}

// In-database tests: a file named tests.rs (tests/integration/test_internal_sql.py reads
// every other file of src/ as the extension's own SQL).
#[cfg(any(test, feature = "pg_test"))]
#[path = "shards/tests.rs"]
mod shard_tests;
