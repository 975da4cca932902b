//! INSERT: append the row to the last leaf (or a new leaf when it is full) and widen that
//! leaf's boxes in the directory (its rows' box, and their box in the index's axes), in one Generic WAL record. Inserts are serialised by the
//! exclusive lock on the meta page; rows arriving in log order stay in tight-ish leaves
//! because consecutive scans of a robot log are alike. REINDEX re-packs everything.
//!
//! The new row joins the ε-graph through the rows of the leaf it lands in (or, for a new
//! leaf, of the previous last leaf): those within ε become its neighbours, and on its own
//! page it is added to the lists of rows within ε that have a free slot — consecutive scans
//! of a log link to each other, which is what Algorithm 1 walks.

use super::page::*;
use l2v_core::embedding::{Embedding, DIM};
use l2v_core::paged::{make_ref, neighbours_among, split_ref, MAX_DEGREE, NO_REF};
use pgrx::pg_sys;
use pgrx::prelude::*;

/// The rows of a leaf page with their refs; an index-corruption ERROR if it is damaged.
///
/// # Safety
/// `index` is open; `leaf` is one of its blocks, locked.
unsafe fn rows_of(index: pg_sys::Relation, leaf: &Buf) -> Vec<(Embedding, u32)> {
    // SAFETY: the contract of `page_items`.
    unsafe {
        let blkno = leaf.blkno();
        page_items::<LeafItem>(index, leaf, PAGE_LEAF, leaf_capacity())
            .into_iter()
            .map(|(off, it)| (Embedding(it.emb), make_ref(blkno, off as usize - 1)))
            .collect()
    }
}

/// Adds the new row (`new_ref`, at offset `at`) to the lists of `near`, its neighbours on
/// its own page (the image `page`), that have a free slot.
fn link_back(page: &mut PageMut<'_>, at: u16, near: &[u32; MAX_DEGREE], new_ref: u32) {
    for r in near.iter().take_while(|r| **r != NO_REF) {
        let off = split_ref(*r).1 as u16 + 1;
        if off == at {
            continue;
        }
        page.update_item::<LeafItem>(off, |it| {
            if let Some(slot) = it.neighbours.iter().position(|n| *n == NO_REF) {
                it.neighbours[slot] = new_ref;
            }
        });
    }
}

/// The meta page's last directory page, exclusively locked; an index-corruption ERROR if it
/// is not a directory page (an entry added to another page would damage it further).
///
/// # Safety
/// `index` is open and `m` its meta page (checked, so `m.last_dir` is one of its blocks).
unsafe fn last_dir(index: pg_sys::Relation, m: &Meta) -> Buf {
    // SAFETY: the contract.
    unsafe {
        let b = Buf::read(index, m.last_dir, pg_sys::BUFFER_LOCK_EXCLUSIVE);
        if b.view().kind() != PAGE_DIR {
            corrupt(index, m.last_dir, format!("is the meta page's last directory page, but is not a directory page (page kind {})", b.view().kind()));
        }
        b
    }
}

/// # Safety
/// Called by PostgreSQL as `aminsert`, with the index open and RowExclusiveLock held.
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
    // SAFETY: `values`/`isnull` hold the one column (an l2v_embedding datum points to 128
    // bytes, read unaligned); the index is open; pages change only through `Wal` images of
    // exclusively locked buffers, the meta page's lock serialising inserts.
    unsafe {
        if *isnull {
            return false;
        }
        let emb = std::ptr::read_unaligned((*values).cast_mut_ptr::<[f32; DIM]>());
        // The type's own check (finite, |x| ≤ MAX_ABS), for values that bypassed its input.
        crate::errors::check(Embedding::from_slice(&emb));
        let mut item = LeafItem { tid: *heap_tid, _pad: 0, emb, neighbours: [NO_REF; MAX_DEGREE] };
        let meta_buf = Buf::read(index, META_BLKNO, pg_sys::BUFFER_LOCK_EXCLUSIVE);
        let mut m = check_meta(index, meta_buf.view());
        // The row in the index's axes: its leaf's key box must hold it too.
        let in_axes = l2v_core::geometry::Axes(m.axes).apply(&emb);

        // Fast path: room on the last leaf.
        if m.last_leaf != INVALID_BLOCK && m.last_dir != INVALID_BLOCK {
            let leaf = Buf::read(index, m.last_leaf, pg_sys::BUFFER_LOCK_EXCLUSIVE);
            if leaf.view().kind() != PAGE_LEAF {
                corrupt(index, m.last_leaf, "is the meta page's last leaf, but is not a leaf page");
            }
            if leaf.view().has_room::<LeafItem>() {
                let dir = last_dir(index, &m);
                let off = dir.view().n_items();
                let entry: Option<DirItem> = if off > 0 { dir.view().get(off) } else { None };
                match entry {
                    Some(d) if d.blkno == m.last_leaf => {
                        let peers = rows_of(index, &leaf);
                        item.neighbours = neighbours_among(&Embedding(emb), &peers, m.epsilon);
                        let wal = Wal::start(index);
                        let mut lp = wal.register(&leaf, false);
                        let mut dp = wal.register(&dir, false);
                        let mut mp = wal.register(&meta_buf, false);
                        let Some(at) = lp.add_item(&item) else {
                            error!("l2v: leaf page overflow");
                        };
                        link_back(&mut lp, at, &item.neighbours, make_ref(leaf.blkno(), at as usize - 1));
                        dp.update_item::<DirItem>(off, |d| d.widen(&emb, &in_axes));
                        m.dir_changes += 1;
                        mp.write_meta(&m);
                        wal.commit();
                        return false;
                    }
                    _ => corrupt(index, m.last_dir, format!("is the last directory page, but does not end with the last leaf (block {})", m.last_leaf)),
                }
            }
        }

        // A new leaf, and its directory entry on the last directory page or a new one. The
        // row's neighbours come from the previous last leaf.
        if m.last_leaf != INVALID_BLOCK {
            let prev = Buf::read(index, m.last_leaf, pg_sys::BUFFER_LOCK_SHARE);
            item.neighbours = neighbours_among(&Embedding(emb), &rows_of(index, &prev), m.epsilon);
        }
        let leaf = Buf::extend(index, pg_sys::ForkNumber::MAIN_FORKNUM);
        let entry = DirItem::of_row(leaf.blkno(), &emb, &in_axes);
        let old_dir = if m.last_dir != INVALID_BLOCK { Some(last_dir(index, &m)) } else { None };
        let room = old_dir.as_ref().map(|d| d.view().has_room::<DirItem>()).unwrap_or(false);
        let new_dir = if room { None } else { Some(Buf::extend(index, pg_sys::ForkNumber::MAIN_FORKNUM)) };

        let wal = Wal::start(index);
        let mut mp = wal.register(&meta_buf, false);
        let mut lp = wal.register(&leaf, true);
        lp.init(PAGE_LEAF);
        if lp.add_item(&item).is_none() {
            error!("l2v: leaf page overflow");
        }
        match (&old_dir, &new_dir) {
            (Some(od), None) => {
                if wal.register(od, false).add_item(&entry).is_none() {
                    error!("l2v: directory page overflow");
                }
            }
            (od, Some(nd)) => {
                let mut np = wal.register(nd, true);
                np.init(PAGE_DIR);
                if np.add_item(&entry).is_none() {
                    error!("l2v: directory page overflow");
                }
                match od {
                    Some(od) => {
                        wal.register(od, false).set_next(nd.blkno());
                    }
                    None => m.first_dir = nd.blkno(),
                }
                m.last_dir = nd.blkno();
            }
            (None, None) => unreachable!("no directory page and no new one"),
        }
        m.last_leaf = leaf.blkno();
        m.n_leaves += 1;
        m.dir_changes += 1;
        mp.write_meta(&m);
        wal.commit();
        false
    }
}
