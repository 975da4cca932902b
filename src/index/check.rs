//! `l2v_index_check(index)`: verifies an `l2v` index the way amcheck verifies a B-tree —
//! page structure (meta page, directory chain, leaf pages and their items), that every row
//! lies inside its leaf's box (the box is what the bounds are computed from, so a row
//! outside it could be pruned wrongly), that the graph's refs name leaf pages, and that
//! every live heap row is in the index with the same embedding.
//!
//! The heap is read first (through SPI, so the caller needs SELECT on the table), then the
//! index: a row visible to that read was committed before it, so its index entry already
//! exists, and the statement's snapshot keeps VACUUM from removing it meanwhile.

use super::page::*;
use crate::errors::{raise, raise_detail};
use l2v_core::paged::{split_ref, NO_REF};
use pgrx::pg_sys;
use pgrx::prelude::*;
use std::collections::HashMap;

/// Problems reported in the ERROR, at most.
const MAX_PROBLEMS: usize = 10;

fn emb_hash(e: &[f32]) -> u64 {
    // FNV-1a over the bytes: equality of embeddings without keeping them.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for x in e {
        for b in x.to_bits().to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

fn parse_tid(t: &str) -> Option<i64> {
    let (b, o) = t.trim().strip_prefix('(')?.strip_suffix(')')?.split_once(',')?;
    Some(((b.trim().parse::<u32>().ok()? as i64) << 16) | o.trim().parse::<u16>().ok()? as i64)
}

struct Target {
    heap: String,
    column: String,
    predicate: Option<String>,
}

fn target(index: pg_sys::Oid) -> Target {
    let row = Spi::connect(|c| {
        let t = c.select(
            "SELECT am.amname::text, i.indrelid::regclass::text, a.attname::text, pg_get_expr(i.indpred, i.indrelid) \
               FROM pg_class ic JOIN pg_am am ON am.oid = ic.relam JOIN pg_index i ON i.indexrelid = ic.oid \
               LEFT JOIN pg_attribute a ON a.attrelid = i.indrelid AND a.attnum = i.indkey[0] \
              WHERE ic.oid = $1",
            Some(1),
            &[index.into()],
        )?;
        if t.is_empty() {
            return Ok(None);
        }
        let r = t.first();
        Ok::<_, pgrx::spi::Error>(Some((r.get::<String>(1)?, r.get::<String>(2)?, r.get::<String>(3)?, r.get::<String>(4)?)))
    })
    .unwrap_or_else(|e| error!("l2v_index_check: {e}"));
    match row {
        None => raise(PgSqlErrorCode::ERRCODE_WRONG_OBJECT_TYPE, "l2v_index_check: not an index"),
        Some((am, _, _, _)) if am.as_deref() != Some("l2v") => {
            raise(PgSqlErrorCode::ERRCODE_WRONG_OBJECT_TYPE, format!("l2v_index_check: the index uses access method {}, not l2v", am.unwrap_or_default()))
        }
        Some((_, _, None, _)) => raise(PgSqlErrorCode::ERRCODE_FEATURE_NOT_SUPPORTED, "l2v_index_check: only indexes on a column can be checked"),
        Some((_, heap, Some(column), predicate)) => Target { heap: heap.unwrap_or_default(), column, predicate },
    }
}

/// Live heap rows (TID key → embedding hash) the index must hold.
fn heap_rows(t: &Target) -> HashMap<i64, u64> {
    let col = format!("\"{}\"", t.column.replace('"', "\"\""));
    let pred = t.predicate.as_ref().map(|p| format!(" AND ({p})")).unwrap_or_default();
    let sql = format!("SELECT ctid::text, {col} FROM ONLY {} WHERE {col} IS NOT NULL{pred}", t.heap);
    let mut out = HashMap::new();
    Spi::connect(|c| {
        let mut cur = c.open_cursor(&sql, &[]);
        loop {
            let batch = cur.fetch(10_000)?;
            if batch.is_empty() {
                break;
            }
            for row in batch {
                let (Some(tid), Some(e)) = (row.get::<String>(1)?, row.get::<crate::types::L2vEmbedding>(2)?) else {
                    continue;
                };
                out.insert(parse_tid(&tid).unwrap_or(-1), emb_hash(&e.0 .0));
            }
        }
        Ok::<_, pgrx::spi::Error>(())
    })
    .unwrap_or_else(|e| error!("l2v_index_check: {e}"));
    out
}

/// Checks the `l2v` index `index`; raises ERRCODE_INDEX_CORRUPTED listing what is wrong,
/// else returns what it counted.
#[pg_extern(volatile, parallel_restricted, requires = ["l2v_index_am"])]
fn l2v_index_check(index: crate::collections::Regclass) -> pgrx::JsonB {
    let oid = index.0;
    let t = target(oid);
    let heap = heap_rows(&t);
    let mut problems: Vec<String> = Vec::new();
    let mut note = |p: String| {
        if problems.len() < MAX_PROBLEMS {
            problems.push(p);
        }
    };
    let (mut leaves, mut dir_pages, mut rows, mut edges, mut stale, mut unused_pages) = (0u64, 0u64, 0u64, 0u64, 0u64, 0u64);
    let mut in_index: HashMap<i64, u64> = HashMap::new();
    let epsilon: f32;
    unsafe {
        let rel = pg_sys::index_open(oid, pg_sys::AccessShareLock as pg_sys::LOCKMODE);
        let nblocks = pg_sys::RelationGetNumberOfBlocksInFork(rel, pg_sys::ForkNumber::MAIN_FORKNUM);
        let meta = {
            let mb = Buf::read(rel, META_BLKNO, pg_sys::BUFFER_LOCK_SHARE);
            check_meta(rel, mb.page())
        };
        epsilon = meta.epsilon;
        // The directory chain.
        let mut dir: Vec<DirItem> = Vec::new();
        let mut kind_of = vec![0u16; nblocks as usize];
        let mut blk = meta.first_dir;
        let mut last_dir = INVALID_BLOCK;
        while blk != INVALID_BLOCK {
            if blk >= nblocks || kind_of[blk as usize] != 0 {
                note(format!("directory chain reaches block {blk} twice or past the end ({nblocks} blocks)"));
                break;
            }
            let b = Buf::read(rel, blk, pg_sys::BUFFER_LOCK_SHARE);
            if page_kind(b.page()) != PAGE_DIR {
                note(format!("block {blk} in the directory chain is not a directory page"));
                break;
            }
            kind_of[blk as usize] = PAGE_DIR;
            dir_pages += 1;
            for off in 1..=n_items(b.page()) {
                match get_item::<DirItem>(b.page(), off) {
                    Some(d) => dir.push(d),
                    None => note(format!("directory block {blk} item {off} is not a directory entry")),
                }
            }
            last_dir = blk;
            blk = (*opaque(b.page())).next;
        }
        if last_dir != meta.last_dir {
            note(format!("meta page says the last directory page is {}, the chain ends at {last_dir}", meta.last_dir));
        }
        if dir.len() as u64 != meta.n_leaves as u64 {
            note(format!("meta page counts {} leaves, the directory has {}", meta.n_leaves, dir.len()));
        }
        if dir.last().map(|d| d.blkno).unwrap_or(INVALID_BLOCK) != meta.last_leaf {
            note(format!("meta page says the last leaf is block {}, the directory ends with another", meta.last_leaf));
        }
        for d in &dir {
            if d.blkno == META_BLKNO || d.blkno >= nblocks || kind_of[d.blkno as usize] != 0 {
                note(format!("directory entry names block {} twice, or the meta page, or past the end", d.blkno));
                continue;
            }
            kind_of[d.blkno as usize] = PAGE_LEAF;
        }
        // Leaves.
        for d in &dir {
            if d.blkno >= nblocks || kind_of[d.blkno as usize] != PAGE_LEAF {
                continue;
            }
            pg_sys::check_for_interrupts!();
            let b = Buf::read(rel, d.blkno, pg_sys::BUFFER_LOCK_SHARE);
            let p = b.page();
            if page_kind(p) != PAGE_LEAF {
                note(format!("block {} is in the directory but is not a leaf page", d.blkno));
                continue;
            }
            leaves += 1;
            for off in 1..=n_items(p) {
                let id = pg_sys::PageGetItemId(p, off);
                if (*id).lp_flags() == pg_sys::LP_UNUSED {
                    continue;
                }
                let Some(it) = get_item::<LeafItem>(p, off) else {
                    note(format!("leaf block {} item {off} has the wrong size or state", d.blkno));
                    continue;
                };
                rows += 1;
                let emb = it.emb;
                if emb.iter().any(|x| !x.is_finite()) {
                    note(format!("leaf block {} item {off} holds a non-finite embedding", d.blkno));
                }
                if (0..emb.len()).any(|i| emb[i] < d.lo[i] || emb[i] > d.hi[i]) {
                    note(format!("leaf block {} item {off} lies outside its leaf's box", d.blkno));
                }
                let mut ended = false;
                for r in it.neighbours {
                    if r == NO_REF {
                        ended = true;
                        continue;
                    }
                    if ended {
                        note(format!("leaf block {} item {off}: a neighbour after the end of the list", d.blkno));
                        break;
                    }
                    edges += 1;
                    let (nb, slot) = split_ref(r);
                    if nb >= nblocks || kind_of[nb as usize] != PAGE_LEAF {
                        note(format!("leaf block {} item {off}: a neighbour in block {nb}, which is not a leaf", d.blkno));
                    } else if slot >= leaf_capacity() {
                        note(format!("leaf block {} item {off}: a neighbour in slot {slot}, past a leaf's capacity", d.blkno));
                    } else {
                        // A slot VACUUM freed (or reused) is a stale edge: harmless, counted.
                        if nb == d.blkno && get_item::<LeafItem>(p, slot as u16 + 1).is_none() {
                            stale += 1;
                        }
                    }
                }
                let key = tid_key(&it.tid);
                if in_index.insert(key, emb_hash(&emb)).is_some() {
                    note(format!("heap TID {:?} is in the index twice", (key >> 16, key & 0xffff)));
                }
            }
        }
        for (b, k) in kind_of.iter().enumerate().skip(1) {
            if *k == 0 {
                let buf = Buf::read(rel, b as u32, pg_sys::BUFFER_LOCK_SHARE);
                match page_kind(buf.page()) {
                    // A page added by an insert that then failed: empty, never linked.
                    0 if pg_sys::PageIsNew(buf.page()) => unused_pages += 1,
                    PAGE_LEAF if n_items(buf.page()) == 0 => unused_pages += 1,
                    kind => note(format!("block {b} (kind {kind}) is not reachable from the meta page")),
                }
            }
        }
        pg_sys::index_close(rel, pg_sys::AccessShareLock as pg_sys::LOCKMODE);
    }
    let mut missing = 0u64;
    for (key, h) in &heap {
        match in_index.get(key) {
            None => {
                missing += 1;
                note(format!("heap row {:?} is not in the index", (key >> 16, key & 0xffff)));
            }
            Some(ih) if ih != h => note(format!("heap row {:?} has another embedding in the index", (key >> 16, key & 0xffff))),
            _ => {}
        }
    }
    if !problems.is_empty() {
        raise_detail(PgSqlErrorCode::ERRCODE_INDEX_CORRUPTED, format!("l2v index check failed: {}", problems[0]), problems.join("; "));
    }
    pgrx::JsonB(serde_json::json!({
        "format_version": VERSION,
        "leaves": leaves,
        "directory_pages": dir_pages,
        "unused_pages": unused_pages,
        "index_rows": rows,
        "heap_rows": heap.len(),
        "heap_rows_missing": missing,
        "edges": edges,
        "stale_edges": stale,
        "epsilon": epsilon.is_finite().then_some(epsilon),
    }))
}
