//! VACUUM: remove the dead TIDs from the leaf pages (Generic WAL per changed page). Their
//! line pointers become unused without moving the others, so the ε-graph refs of the
//! remaining rows stay valid (see `page`). Leaf boxes are not shrunk: a box that is too
//! wide is still a valid bound; REINDEX tightens.

use super::page::*;
use pgrx::pg_sys;
use pgrx::prelude::*;

/// # Safety
/// `stats` is null or the result of an earlier pass of this VACUUM.
unsafe fn new_stats(stats: *mut pg_sys::IndexBulkDeleteResult) -> *mut pg_sys::IndexBulkDeleteResult {
    if stats.is_null() {
        // SAFETY: zeroed memory of the struct's size, in VACUUM's memory context.
        unsafe { pg_sys::palloc0(std::mem::size_of::<pg_sys::IndexBulkDeleteResult>()) as *mut pg_sys::IndexBulkDeleteResult }
    } else {
        stats
    }
}

/// Visits every leaf page; `dead(tid)` says which rows to delete (None: count only).
///
/// # Safety
/// `info` and `stats` come from VACUUM, with `info.index` open and locked.
unsafe fn each_leaf(
    info: *mut pg_sys::IndexVacuumInfo,
    stats: *mut pg_sys::IndexBulkDeleteResult,
    mut dead: Option<&mut dyn FnMut(&mut pg_sys::ItemPointerData) -> bool>,
) {
    // SAFETY: `info` and `stats` are VACUUM's (contract); pages are read through `Buf` views
    // and changed through `Wal` images (exclusive lock when deleting).
    unsafe {
        let index = (*info).index;
        let nblocks = pg_sys::RelationGetNumberOfBlocksInFork(index, pg_sys::ForkNumber::MAIN_FORKNUM);
        let mut live = 0f64;
        for blk in 1..nblocks {
            pg_sys::vacuum_delay_point();
            let lock = if dead.is_some() { pg_sys::BUFFER_LOCK_EXCLUSIVE } else { pg_sys::BUFFER_LOCK_SHARE };
            let b = Buf::read_with(index, blk, lock, (*info).strategy);
            match b.view().kind() {
                PAGE_LEAF => {}
                PAGE_META | PAGE_DIR => continue,
                // Extended by an insert that then failed: never linked, nothing to delete.
                0 if b.view().is_new() => continue,
                // A damaged leaf skipped would keep its dead TIDs, which new rows then reuse.
                kind => corrupt(index, blk, format!("is not an l2v page (page kind {kind})")),
            }
            let mut gone: Vec<pg_sys::OffsetNumber> = Vec::new();
            for (off, mut it) in page_items::<LeafItem>(index, &b, PAGE_LEAF, leaf_capacity()) {
                let is_dead = match dead.as_mut() {
                    Some(f) => f(&mut it.tid),
                    None => false,
                };
                if is_dead {
                    gone.push(off);
                } else {
                    live += 1.0;
                }
            }
            if !gone.is_empty() {
                let wal = Wal::start(index);
                wal.register(&b, false).delete_items(&gone);
                wal.commit();
                (*stats).tuples_removed += gone.len() as f64;
            }
        }
        (*stats).num_pages = nblocks;
        (*stats).num_index_tuples = live;
    }
}

/// # Safety
/// Called by VACUUM as `ambulkdelete`, with a live callback and its state.
#[pg_guard]
pub unsafe extern "C-unwind" fn ambulkdelete(
    info: *mut pg_sys::IndexVacuumInfo,
    stats: *mut pg_sys::IndexBulkDeleteResult,
    callback: pg_sys::IndexBulkDeleteCallback,
    callback_state: *mut std::ffi::c_void,
) -> *mut pg_sys::IndexBulkDeleteResult {
    // SAFETY: VACUUM's arguments, passed on; the callback is called with a TID we own.
    unsafe {
        let stats = new_stats(stats);
        let cb = callback.expect("bulk-delete callback");
        let mut f = |tid: &mut pg_sys::ItemPointerData| cb(tid as *mut _, callback_state);
        each_leaf(info, stats, Some(&mut f));
        stats
    }
}

/// # Safety
/// Called by VACUUM as `amvacuumcleanup`.
#[pg_guard]
pub unsafe extern "C-unwind" fn amvacuumcleanup(
    info: *mut pg_sys::IndexVacuumInfo,
    stats: *mut pg_sys::IndexBulkDeleteResult,
) -> *mut pg_sys::IndexBulkDeleteResult {
    // SAFETY: VACUUM's `info` (live for the call) and `stats` (null or our own result).
    unsafe {
        if (*info).analyze_only {
            return stats;
        }
        if stats.is_null() {
            // No bulk delete ran (nothing dead): count the rows for the statistics.
            let stats = new_stats(stats);
            each_leaf(info, stats, None);
            return stats;
        }
        (*stats).num_pages = pg_sys::RelationGetNumberOfBlocksInFork((*info).index, pg_sys::ForkNumber::MAIN_FORKNUM);
        stats
    }
}
