//! Partitioned and sharded collections (issue 15, docs/scale-out.md): a collection may be a
//! partitioned table whose partitions are local tables with their own `l2v` index, or
//! `postgres_fdw` foreign tables on shard clusters. `l2v_topk` then reads it with the ordered
//! query `ORDER BY embedding <~> q` through the planner, which fans out to every partition
//! (a Merge Append over each partition's ordered index scan; for a foreign partition the
//! shard's own index scan, the operator shipped by postgres_fdw's `extensions` option) and
//! merges the ordered streams exactly, pulling rows only as needed; l2v_topk stops reading
//! once the next row cannot enter the top k. A partitioned table never uses the parent's
//! (partitioned, storage-less) `l2v` index directly: each partition's scan does.

use pgrx::pg_sys::Oid;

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
