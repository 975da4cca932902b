//! CREATE INDEX: collect (TID, embedding) from the heap, order the rows into leaves with
//! tight boxes (recursive median split on the widest dimension), write the leaf pages, the
//! directory of leaf boxes and the meta page, all through Generic WAL.

use super::options::leaf_size;
use super::page::*;
use l2v_core::embedding::DIM;
use pgrx::pg_sys;
use pgrx::prelude::*;

struct Collect {
    rows: Vec<LeafItem>,
    heap_tuples: f64,
}

#[pg_guard]
unsafe extern "C-unwind" fn build_callback(
    _index: pg_sys::Relation,
    tid: pg_sys::ItemPointer,
    values: *mut pg_sys::Datum,
    isnull: *mut bool,
    _alive: bool,
    state: *mut std::ffi::c_void,
) {
    unsafe {
        let st = &mut *(state as *mut Collect);
        st.heap_tuples += 1.0;
        if *isnull {
            return; // NULL embeddings are not indexed
        }
        let emb = std::ptr::read_unaligned((*values).cast_mut_ptr::<[f32; DIM]>());
        st.rows.push(LeafItem { tid: *tid, _pad: 0, emb });
        if st.rows.len() % 1024 == 0 {
            pg_sys::check_for_interrupts!();
        }
    }
}

/// Orders `rows` so that consecutive runs of `leaf` rows have tight boxes: split on the
/// widest dimension at a multiple of `leaf` rows near the median, recursively.
pub fn order_into_leaves(rows: &mut [LeafItem], leaf: usize) {
    if rows.len() <= leaf {
        return;
    }
    let (lo, hi) = bounding_box(rows.iter().map(|r| &r.emb));
    let dim = (0..DIM).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b]))).unwrap_or(0);
    let n_leaves = rows.len().div_ceil(leaf);
    let split = (n_leaves / 2) * leaf;
    rows.select_nth_unstable_by(split, |a, b| a.emb[dim].total_cmp(&b.emb[dim]));
    let (left, right) = rows.split_at_mut(split);
    order_into_leaves(left, leaf);
    order_into_leaves(right, leaf);
}

fn new_meta(leaf: usize) -> Meta {
    Meta {
        magic: MAGIC,
        version: VERSION,
        dim: DIM as u32,
        leaf_size: leaf as u32,
        first_dir: INVALID_BLOCK,
        last_dir: INVALID_BLOCK,
        last_leaf: INVALID_BLOCK,
        n_leaves: 0,
    }
}

/// Writes a fresh meta page into `fork` (block 0 of an empty fork).
unsafe fn write_new_meta(index: pg_sys::Relation, fork: pg_sys::ForkNumber::Type, m: &Meta) {
    unsafe {
        let b = Buf::extend(index, fork);
        if b.blkno() != META_BLKNO {
            error!("l2v: index is not empty at build");
        }
        let mut wal = Wal::start(index);
        let p = wal.register(&b, true);
        init_page(p, PAGE_META);
        write_meta(p, m);
        wal.commit();
    }
}

/// Writes the leaves and directory for `rows` (already ordered) and updates the meta page.
unsafe fn write_index(index: pg_sys::Relation, rows: &[LeafItem], leaf: usize) -> usize {
    unsafe {
        let mut dir: Vec<DirItem> = Vec::with_capacity(rows.len().div_ceil(leaf));
        for chunk in rows.chunks(leaf) {
            let b = Buf::extend(index, pg_sys::ForkNumber::MAIN_FORKNUM);
            let mut wal = Wal::start(index);
            let p = wal.register(&b, true);
            init_page(p, PAGE_LEAF);
            for it in chunk {
                if !add_item(p, it) {
                    error!("l2v: leaf page overflow");
                }
            }
            wal.commit();
            let (lo, hi) = bounding_box(chunk.iter().map(|r| &r.emb));
            dir.push(DirItem { blkno: b.blkno(), _pad: 0, lo, hi });
            pg_sys::check_for_interrupts!();
        }
        let mut m = new_meta(leaf);
        m.n_leaves = dir.len() as u32;
        m.last_leaf = dir.last().map(|d| d.blkno).unwrap_or(INVALID_BLOCK);
        // Directory pages, chained: write each page, then link the previous one to it.
        let mut prev: Option<pg_sys::BlockNumber> = None;
        let mut i = 0;
        while i < dir.len() {
            let b = Buf::extend(index, pg_sys::ForkNumber::MAIN_FORKNUM);
            let mut wal = Wal::start(index);
            let p = wal.register(&b, true);
            init_page(p, PAGE_DIR);
            while i < dir.len() && has_room::<DirItem>(p) {
                add_item(p, &dir[i]);
                i += 1;
            }
            wal.commit();
            let blk = b.blkno();
            drop(b);
            match prev {
                None => m.first_dir = blk,
                Some(pb) => {
                    let pbuf = Buf::read(index, pb, pg_sys::BUFFER_LOCK_EXCLUSIVE);
                    let mut wal = Wal::start(index);
                    let p = wal.register(&pbuf, false);
                    (*opaque(p)).next = blk;
                    wal.commit();
                }
            }
            prev = Some(blk);
            m.last_dir = blk;
        }
        let mb = Buf::read(index, META_BLKNO, pg_sys::BUFFER_LOCK_EXCLUSIVE);
        let mut wal = Wal::start(index);
        let p = wal.register(&mb, false);
        write_meta(p, &m);
        wal.commit();
        dir.len()
    }
}

#[pg_guard]
pub unsafe extern "C-unwind" fn ambuild(
    heap: pg_sys::Relation,
    index: pg_sys::Relation,
    index_info: *mut pg_sys::IndexInfo,
) -> *mut pg_sys::IndexBuildResult {
    unsafe {
        if pg_sys::RelationGetNumberOfBlocksInFork(index, pg_sys::ForkNumber::MAIN_FORKNUM) != 0 {
            error!("l2v: index \"{}\" already contains data", rel_name(index));
        }
        let leaf = leaf_size(index);
        write_new_meta(index, pg_sys::ForkNumber::MAIN_FORKNUM, &new_meta(leaf));
        let mut st = Collect { rows: Vec::new(), heap_tuples: 0.0 };
        pg_sys::IndexBuildHeapScan(heap, index, index_info, Some(build_callback), &mut st);
        order_into_leaves(&mut st.rows, leaf);
        write_index(index, &st.rows, leaf);
        let res = pg_sys::palloc0(std::mem::size_of::<pg_sys::IndexBuildResult>()) as *mut pg_sys::IndexBuildResult;
        (*res).heap_tuples = st.heap_tuples;
        (*res).index_tuples = st.rows.len() as f64;
        res
    }
}

/// The init fork of an unlogged index: just a meta page.
#[pg_guard]
pub unsafe extern "C-unwind" fn ambuildempty(index: pg_sys::Relation) {
    unsafe { write_new_meta(index, pg_sys::ForkNumber::INIT_FORKNUM, &new_meta(leaf_size(index))) }
}
