//! INSERT: append the row to the last leaf (or a new leaf when it is full) and widen that
//! leaf's box in the directory, in one Generic WAL record. Inserts are serialised by the
//! exclusive lock on the meta page; rows arriving in log order stay in tight-ish leaves
//! because consecutive scans of a robot log are alike. REINDEX re-packs everything.

use super::page::*;
use l2v_core::embedding::DIM;
use pgrx::pg_sys;
use pgrx::prelude::*;

fn widen(d: &mut DirItem, e: &[f32; DIM]) {
    for i in 0..DIM {
        d.lo[i] = d.lo[i].min(e[i]);
        d.hi[i] = d.hi[i].max(e[i]);
    }
}

#[pg_guard]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C-unwind" fn aminsert(
    index: pg_sys::Relation,
    values: *mut pg_sys::Datum,
    isnull: *mut bool,
    heap_tid: pg_sys::ItemPointer,
    _heap: pg_sys::Relation,
    _check_unique: pg_sys::IndexUniqueCheck::Type,
    _index_unchanged: bool,
    _index_info: *mut pg_sys::IndexInfo,
) -> bool {
    unsafe {
        if *isnull {
            return false;
        }
        let emb = std::ptr::read_unaligned((*values).cast_mut_ptr::<[f32; DIM]>());
        if emb.iter().any(|x| !x.is_finite()) {
            error!("l2v: cannot index a non-finite embedding");
        }
        let item = LeafItem { tid: *heap_tid, _pad: 0, emb };
        let meta_buf = Buf::read(index, META_BLKNO, pg_sys::BUFFER_LOCK_EXCLUSIVE);
        let mut m = check_meta(index, meta_buf.page());

        // Fast path: room on the last leaf.
        if m.last_leaf != INVALID_BLOCK && m.last_dir != INVALID_BLOCK {
            let leaf = Buf::read(index, m.last_leaf, pg_sys::BUFFER_LOCK_EXCLUSIVE);
            if page_kind(leaf.page()) == PAGE_LEAF && has_room::<LeafItem>(leaf.page()) {
                let dir = Buf::read(index, m.last_dir, pg_sys::BUFFER_LOCK_EXCLUSIVE);
                let off = n_items(dir.page());
                let entry: Option<DirItem> = if off > 0 { get_item(dir.page(), off) } else { None };
                match entry {
                    Some(d) if d.blkno == m.last_leaf => {
                        let mut wal = Wal::start(index);
                        let lp = wal.register(&leaf, false);
                        let dp = wal.register(&dir, false);
                        if !add_item(lp, &item) {
                            error!("l2v: leaf page overflow");
                        }
                        widen(&mut *item_ptr::<DirItem>(dp, off), &emb);
                        wal.commit();
                        return false;
                    }
                    _ => error!("l2v index \"{}\": directory does not end with the last leaf; REINDEX it", rel_name(index)),
                }
            }
        }

        // A new leaf, and its directory entry on the last directory page or a new one.
        let leaf = Buf::extend(index, pg_sys::ForkNumber::MAIN_FORKNUM);
        let entry = DirItem { blkno: leaf.blkno(), _pad: 0, lo: emb, hi: emb };
        let old_dir = if m.last_dir != INVALID_BLOCK { Some(Buf::read(index, m.last_dir, pg_sys::BUFFER_LOCK_EXCLUSIVE)) } else { None };
        let room = old_dir.as_ref().map(|d| has_room::<DirItem>(d.page())).unwrap_or(false);
        let new_dir = if room { None } else { Some(Buf::extend(index, pg_sys::ForkNumber::MAIN_FORKNUM)) };

        let mut wal = Wal::start(index);
        let mp = wal.register(&meta_buf, false);
        let lp = wal.register(&leaf, true);
        init_page(lp, PAGE_LEAF);
        if !add_item(lp, &item) {
            error!("l2v: leaf page overflow");
        }
        match (&old_dir, &new_dir) {
            (Some(od), None) => {
                let dp = wal.register(od, false);
                add_item(dp, &entry);
            }
            (od, Some(nd)) => {
                let np = wal.register(nd, true);
                init_page(np, PAGE_DIR);
                add_item(np, &entry);
                match od {
                    Some(od) => {
                        let op = wal.register(od, false);
                        (*opaque(op)).next = nd.blkno();
                    }
                    None => m.first_dir = nd.blkno(),
                }
                m.last_dir = nd.blkno();
            }
            (None, None) => unreachable!("no directory page and no new one"),
        }
        m.last_leaf = leaf.blkno();
        m.n_leaves += 1;
        write_meta(mp, &m);
        wal.commit();
        false
    }
}
