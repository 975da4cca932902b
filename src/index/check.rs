//! `l2v_index_check(index)`: verifies an `l2v` index the way amcheck verifies a B-tree —
//! page structure (meta page, directory chain, leaf pages and their items), that every row
//! lies inside its leaf's box (the box is what the bounds are computed from, so a row
//! outside it could be pruned wrongly) and its box in the index's axes (the anytime
//! descent's key), that the graph's refs name leaf pages, and that
//! every live heap row is in the index with the same embedding.
//!
//! The heap is read first, by the table AM's index-build scan under an MVCC snapshot (as
//! amcheck's heapallindexed does), so the index's own predicate and expression decide which
//! rows and values it must hold; then the index. A row visible to that snapshot was
//! committed before it, so its index entry already exists, and the snapshot keeps VACUUM
//! from removing it meanwhile. The scan evaluates the index's predicate and expressions,
//! which are the table owner's code: it runs as the owner, in a security-restricted
//! operation with a pinned search_path ([`AsTableOwner`]), never with the caller's rights.
//! The caller needs SELECT on the table, as a query of it would.

use super::page::*;
use crate::errors::{raise, raise_detail, raise_hint};
use crate::security::AsTableOwner;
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

/// The heap of an `l2v` index, after the checks a caller must pass: it is a plain index
/// of this access method, and the caller may read its table in full.
fn heap_of(index: pg_sys::Oid) -> pg_sys::Oid {
    // SAFETY: syscache look-ups by OID (no locks needed to read them; the relations are
    // locked by the caller right after, and a concurrent drop then fails cleanly there).
    unsafe {
        match pg_sys::get_rel_relkind(index) as u8 {
            0 => raise(PgSqlErrorCode::ERRCODE_UNDEFINED_OBJECT, "l2v_index_check: no such relation"),
            pg_sys::RELKIND_PARTITIONED_INDEX => raise_hint(
                PgSqlErrorCode::ERRCODE_WRONG_OBJECT_TYPE,
                "l2v_index_check: this is a partitioned index, which holds no rows itself",
                "Check each partition's index: SELECT l2v_index_check(inhrelid::regclass) FROM pg_inherits WHERE inhparent = 'the_index'::regclass;",
            ),
            pg_sys::RELKIND_INDEX => {}
            _ => raise(PgSqlErrorCode::ERRCODE_WRONG_OBJECT_TYPE, "l2v_index_check: not an index"),
        }
        let heap = pg_sys::IndexGetRelation(index, false);
        if pg_sys::pg_class_aclcheck(heap, pg_sys::GetUserId(), pg_sys::ACL_SELECT as pg_sys::AclMode) != pg_sys::AclResult::ACLCHECK_OK {
            let name = crate::catalog::qualified_name(heap).unwrap_or_default();
            raise(PgSqlErrorCode::ERRCODE_INSUFFICIENT_PRIVILEGE, format!("permission denied for table {name}"));
        }
        // The check sees every row; under row-level security the caller may see fewer.
        if pg_sys::check_enable_rls(heap, pg_sys::InvalidOid, false) == pg_sys::CheckEnableRlsResult::RLS_ENABLED as i32 {
            raise_hint(
                PgSqlErrorCode::ERRCODE_INSUFFICIENT_PRIVILEGE,
                "l2v_index_check: row-level security hides rows of this table from you",
                "Run it as the table's owner or a role with BYPASSRLS.",
            );
        }
        heap
    }
}

/// Live heap rows (TID key → embedding hash) the index must hold: the rows its predicate
/// accepts, with the values its expression gives, visible to a fresh MVCC snapshot. HOT
/// chains are reported at their root TID, which is what the index stores.
///
/// # Safety
/// `heap` is the table of `index`; both are open and locked (AccessShareLock at least).
unsafe fn heap_rows(heap: pg_sys::Relation, index: pg_sys::Relation) -> HashMap<i64, u64> {
    let mut out: HashMap<i64, u64> = HashMap::new();
    // SAFETY: both relations are open and locked; `ii_Concurrent` makes the scan take and
    // register its own MVCC snapshot (live rows only) instead of SnapshotAny.
    unsafe {
        let _owner = AsTableOwner::enter((*(*heap).rd_rel).relowner);
        let info = pg_sys::BuildIndexInfo(index);
        (*info).ii_Concurrent = true;
        super::build::for_each_heap_row(heap, index, info, false, |tid, emb| {
            if let Some(e) = emb {
                out.insert(tid_key(&tid), emb_hash(&e));
                if out.len() % 1024 == 0 {
                    pg_sys::check_for_interrupts!();
                }
            }
        });
    }
    out
}

/// Checks the `l2v` index `index`; raises ERRCODE_INDEX_CORRUPTED listing what is wrong,
/// else returns what it counted.
#[pg_extern(volatile, parallel_restricted, requires = ["l2v_index_am"])]
fn l2v_index_check(index: crate::collections::Regclass) -> pgrx::JsonB {
    let oid = index.0;
    let heap_oid = heap_of(oid);
    let mut problems: Vec<String> = Vec::new();
    let mut note = |p: String| {
        if problems.len() < MAX_PROBLEMS {
            problems.push(p);
        }
    };
    let (mut leaves, mut dir_pages, mut rows, mut edges, mut stale, mut unused_pages) = (0u64, 0u64, 0u64, 0u64, 0u64, 0u64);
    let mut in_index: HashMap<i64, u64> = HashMap::new();
    let epsilon: f32;
    let model_id: Option<String>;
    let name: String;
    let heap;
    // SAFETY: the table and the index are opened and locked here and closed at the end (an
    // ERROR releases them with the transaction); every page is read under a share lock held
    // by its `Buf`, and `kind_of` is indexed only by blocks checked to be below `nblocks`.
    unsafe {
        // The table first, then the index, as every other path locks them.
        let heap_rel = pg_sys::table_open(heap_oid, pg_sys::AccessShareLock as pg_sys::LOCKMODE);
        let rel = pg_sys::index_open(oid, pg_sys::AccessShareLock as pg_sys::LOCKMODE);
        if (*(*rel).rd_rel).relam != pg_sys::get_index_am_oid(c"l2v".as_ptr(), false) {
            let am = std::ffi::CStr::from_ptr(pg_sys::get_am_name((*(*rel).rd_rel).relam)).to_string_lossy().into_owned();
            raise(PgSqlErrorCode::ERRCODE_WRONG_OBJECT_TYPE, format!("l2v_index_check: the index uses access method {am}, not l2v"));
        }
        name = rel_name(rel);
        heap = heap_rows(heap_rel, rel);
        let nblocks = pg_sys::RelationGetNumberOfBlocksInFork(rel, pg_sys::ForkNumber::MAIN_FORKNUM);
        let meta = {
            let mb = Buf::read(rel, META_BLKNO, pg_sys::BUFFER_LOCK_SHARE);
            check_meta(rel, mb.view())
        };
        epsilon = meta.epsilon;
        model_id = meta.model_id();
        let axes = l2v_core::geometry::Axes(meta.axes);
        if axes.0.iter().flatten().any(|x| !x.is_finite()) {
            note("the meta page's principal axes are not finite".into());
        }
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
            let p = b.view();
            if p.kind() != PAGE_DIR {
                note(format!("block {blk} in the directory chain is not a directory page"));
                break;
            }
            kind_of[blk as usize] = PAGE_DIR;
            dir_pages += 1;
            for off in 1..=p.n_items() {
                match p.slot::<DirItem>(off) {
                    Slot::Item(d) => dir.push(d),
                    Slot::Unused => note(format!("directory block {blk} item {off} is unused")),
                    Slot::Damaged(what) => note(format!("directory block {blk}: {what}")),
                }
            }
            last_dir = blk;
            blk = p.next();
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
            let p = b.view();
            if p.kind() != PAGE_LEAF {
                note(format!("block {} is in the directory but is not a leaf page", d.blkno));
                continue;
            }
            leaves += 1;
            for off in 1..=p.n_items() {
                let it = match p.slot::<LeafItem>(off) {
                    Slot::Item(it) => it,
                    Slot::Unused => continue,
                    Slot::Damaged(what) => {
                        note(format!("leaf block {}: {what}", d.blkno));
                        continue;
                    }
                };
                rows += 1;
                let emb = it.emb;
                if emb.iter().any(|x| !x.is_finite()) {
                    note(format!("leaf block {} item {off} holds a non-finite embedding", d.blkno));
                }
                if !d.holds(&emb, &axes.apply(&emb)) {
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
                        if nb == d.blkno && p.get::<LeafItem>(slot as u16 + 1).is_none() {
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
                let p = buf.view();
                match p.kind() {
                    // A page added by an insert that then failed: empty, never linked.
                    0 if p.is_new() => unused_pages += 1,
                    PAGE_LEAF if p.n_items() == 0 => unused_pages += 1,
                    kind => note(format!("block {b} (kind {kind}) is not reachable from the meta page")),
                }
            }
        }
        pg_sys::index_close(rel, pg_sys::AccessShareLock as pg_sys::LOCKMODE);
        pg_sys::table_close(heap_rel, pg_sys::AccessShareLock as pg_sys::LOCKMODE);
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
        raise_detail(PgSqlErrorCode::ERRCODE_INDEX_CORRUPTED, format!("l2v index \"{name}\" is corrupted: {}", problems[0]), problems.join("; "));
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
        "model_id": model_id,
    }))
}
