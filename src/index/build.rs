//! CREATE INDEX: collect (TID, embedding) from the heap, order the rows into leaves with
//! tight boxes along the rows' principal axes (`l2v_core::geometry::order_into_leaves`, `Axes`),
//! build the paper's ε-graph over them
//! (ε from the model manifest, degree capped at `MAX_DEGREE`), write the leaf pages with
//! each row's neighbour refs, the directory of leaf boxes and the meta page, all through
//! Generic WAL. Leaf `i` is block `1 + i`: the refs are computed before the pages exist.

use super::options::leaf_size;
use super::page::*;
use crate::model;
use l2v_core::embedding::{Embedding, DIM};
use l2v_core::graph::GraphParams;
use l2v_core::geometry::{bounding_box, order_into_leaves, Axes};
use l2v_core::kernel::{bf16_above, bf16_below};
use l2v_core::paged::{graph_refs, MAX_DEGREE, NO_REF};
use pgrx::pg_sys;
use pgrx::prelude::*;

/// CREATE INDEX's phases as `pg_stat_progress_create_index.phase` shows them, after
/// PostgreSQL's own "initializing" (1); the heap scan reports its blocks itself, and the
/// writing phase counts rows in `tuples_done` of `tuples_total`.
const PHASES: [(i64, &std::ffi::CStr); 4] = [
    (2, c"loading rows"),
    (3, c"ordering rows into leaves"),
    (4, c"building the epsilon-graph"),
    (5, c"writing leaves"),
];

/// # Safety
/// Called by PostgreSQL as `ambuildphasename`, from any backend reading the progress view.
#[pg_guard]
pub unsafe extern "C-unwind" fn ambuildphasename(phase: i64) -> *mut std::ffi::c_char {
    // PostgreSQL only reads the name (nbtree returns string constants too).
    PHASES.iter().find(|p| p.0 == phase).map_or(std::ptr::null_mut(), |p| p.1.as_ptr().cast_mut())
}

/// Sets `pg_stat_progress_create_index.phase` to `PHASES[i]`.
fn report_phase(i: usize) {
    // SAFETY: a plain write to this backend's own progress slot (a no-op outside a command
    // that reports progress).
    unsafe { pg_sys::pgstat_progress_update_param(pg_sys::PROGRESS_CREATEIDX_SUBPHASE as i32, PHASES[i].0) }
}

/// Sets one counter of the progress view (`PROGRESS_CREATEIDX_TUPLES_*`).
fn report_count(param: u32, n: usize) {
    // SAFETY: as in `report_phase`.
    unsafe { pg_sys::pgstat_progress_update_param(param as i32, n as i64) }
}

/// Visits every row the table AM's index-build scan yields for `index` — the rows its
/// predicate accepts, with the value its column or expression gives (NULL: not indexed) —
/// calling `f(tid, embedding)`. The one heap scan of CREATE INDEX and `l2v_index_check`.
///
/// # Safety
/// `heap` and `index` are open and locked, `info` is the index's `IndexInfo`.
pub(super) unsafe fn for_each_heap_row<F: FnMut(pg_sys::ItemPointerData, Option<[f32; DIM]>)>(
    heap: pg_sys::Relation,
    index: pg_sys::Relation,
    info: *mut pg_sys::IndexInfo,
    progress: bool,
    mut f: F,
) {
    /// # Safety
    /// Called only by the table AM scan below, with the state it was given.
    #[pg_guard]
    unsafe extern "C-unwind" fn trampoline<F: FnMut(pg_sys::ItemPointerData, Option<[f32; DIM]>)>(
        _index: pg_sys::Relation,
        tid: pg_sys::ItemPointer,
        values: *mut pg_sys::Datum,
        isnull: *mut bool,
        _alive: bool,
        state: *mut std::ffi::c_void,
    ) {
        // SAFETY: called by the table AM with this index's one column: `values[0]` is an
        // l2v_embedding datum (a pointer to 128 bytes) unless `isnull[0]`; `state` is the
        // closure passed below, alive for the whole scan.
        unsafe {
            let f = &mut *(state as *mut F);
            let emb = (!*isnull).then(|| std::ptr::read_unaligned((*values).cast_mut_ptr::<[f32; DIM]>()));
            f(*tid, emb);
        }
    }
    // SAFETY: both relations are open and locked by the caller; the callback state outlives
    // the scan, which runs to completion (or raises) before this returns.
    unsafe {
        let am = (*heap).rd_tableam.as_ref().expect("a table has a table AM");
        am.index_build_range_scan.expect("table AMs implement index_build_range_scan")(
            heap,
            index,
            info,
            true,  // allow_sync
            false, // anyvisible
            progress,
            0,
            pg_sys::InvalidBlockNumber,
            Some(trampoline::<F>),
            (&mut f as *mut F).cast(),
            std::ptr::null_mut(),
        );
    }
}

fn new_meta(leaf: usize, epsilon: f32) -> Meta {
    let mut m = Meta {
        magic: MAGIC,
        version: VERSION,
        dim: DIM as u32,
        leaf_size: leaf as u32,
        first_dir: INVALID_BLOCK,
        last_dir: INVALID_BLOCK,
        last_leaf: INVALID_BLOCK,
        n_leaves: 0,
        epsilon,
        _reserved: 0,
        dir_changes: 0,
        model_id: [0; MODEL_ID_BYTES],
        axes: Axes::identity().0,
    };
    m.set_model_id(&model::current_id());
    m
}

/// Writes a fresh meta page into `fork` (block 0 of an empty fork).
///
/// # Safety
/// `index` is open and exclusively locked (CREATE INDEX, or the init fork's creation).
unsafe fn write_new_meta(index: pg_sys::Relation, fork: pg_sys::ForkNumber::Type, m: &Meta) {
    // SAFETY: the contract (the relation is open and ours).
    unsafe {
        let b = Buf::extend(index, fork);
        if b.blkno() != META_BLKNO {
            error!("l2v: index is not empty at build");
        }
        let wal = Wal::start(index);
        let mut p = wal.register(&b, true);
        p.init(PAGE_META);
        p.write_meta(m);
        wal.commit();
    }
}

/// Writes the leaves and directory for `rows` (already ordered) and updates the meta page.
///
/// # Safety
/// `index` is open and exclusively locked by CREATE INDEX (no concurrent readers or writers).
unsafe fn write_index(index: pg_sys::Relation, rows: &[LeafItem], leaf: usize, epsilon: f32, axes: &Axes, boxes_in_axes: &[([f32; DIM], [f32; DIM])]) -> usize {
    // SAFETY: the contract (the relation is open and ours); pages change only through `Wal`
    // images, whose lifetimes the guards check.
    unsafe {
        let mut dir: Vec<DirItem> = Vec::with_capacity(rows.len().div_ceil(leaf));
        for (i, chunk) in rows.chunks(leaf).enumerate() {
            let b = Buf::extend(index, pg_sys::ForkNumber::MAIN_FORKNUM);
            if b.blkno() != 1 + i as u32 {
                error!("l2v: leaf {i} landed in block {}, not {}", b.blkno(), 1 + i);
            }
            let wal = Wal::start(index);
            let mut p = wal.register(&b, true);
            p.init(PAGE_LEAF);
            for it in chunk {
                if p.add_item(it).is_none() {
                    error!("l2v: leaf page overflow");
                }
            }
            wal.commit();
            let (lo, hi) = bounding_box(chunk.iter().map(|r| &r.emb));
            let (klo, khi) = &boxes_in_axes[i];
            dir.push(DirItem { blkno: b.blkno(), _pad: 0, lo, hi, key_lo: klo.map(bf16_below), key_hi: khi.map(bf16_above) });
            report_count(pg_sys::PROGRESS_CREATEIDX_TUPLES_DONE, i * leaf + chunk.len());
            pg_sys::check_for_interrupts!();
        }
        let mut m = new_meta(leaf, epsilon);
        m.axes = axes.0;
        m.n_leaves = dir.len() as u32;
        m.last_leaf = dir.last().map(|d| d.blkno).unwrap_or(INVALID_BLOCK);
        // Directory pages, chained: write each page, then link the previous one to it.
        let mut prev: Option<pg_sys::BlockNumber> = None;
        let mut i = 0;
        while i < dir.len() {
            let b = Buf::extend(index, pg_sys::ForkNumber::MAIN_FORKNUM);
            let wal = Wal::start(index);
            let mut p = wal.register(&b, true);
            p.init(PAGE_DIR);
            while i < dir.len() && p.add_item(&dir[i]).is_some() {
                i += 1;
            }
            wal.commit();
            let blk = b.blkno();
            drop(b);
            match prev {
                None => m.first_dir = blk,
                Some(pb) => {
                    let pbuf = Buf::read(index, pb, pg_sys::BUFFER_LOCK_EXCLUSIVE);
                    let wal = Wal::start(index);
                    wal.register(&pbuf, false).set_next(blk);
                    wal.commit();
                }
            }
            prev = Some(blk);
            m.last_dir = blk;
        }
        let mb = Buf::read(index, META_BLKNO, pg_sys::BUFFER_LOCK_EXCLUSIVE);
        let wal = Wal::start(index);
        wal.register(&mb, false).write_meta(&m);
        wal.commit();
        dir.len()
    }
}

/// # Safety
/// Called by PostgreSQL as `ambuild`, with both relations open and locked.
#[pg_guard]
pub unsafe extern "C-unwind" fn ambuild(
    heap: pg_sys::Relation,
    index: pg_sys::Relation,
    index_info: *mut pg_sys::IndexInfo,
) -> *mut pg_sys::IndexBuildResult {
    // SAFETY: the relations are open and locked by CREATE INDEX for the whole call; the
    // result is palloc'd in the caller's context, as ambuild must return it.
    unsafe {
        if pg_sys::RelationGetNumberOfBlocksInFork(index, pg_sys::ForkNumber::MAIN_FORKNUM) != 0 {
            error!("l2v: index \"{}\" already contains data", rel_name(index));
        }
        let leaf = leaf_size(index);
        let epsilon = graph_epsilon();
        write_new_meta(index, pg_sys::ForkNumber::MAIN_FORKNUM, &new_meta(leaf, epsilon));
        let (mut rows, mut heap_tuples) = (Vec::<LeafItem>::new(), 0f64);
        report_phase(0);
        for_each_heap_row(heap, index, index_info, true, |tid, emb| {
            heap_tuples += 1.0;
            if let Some(emb) = emb {
                rows.push(LeafItem { tid, _pad: 0, emb, neighbours: [NO_REF; MAX_DEGREE] });
                if rows.len() % 1024 == 0 {
                    pg_sys::check_for_interrupts!();
                }
            }
        });
        report_phase(1);
        let axes = Axes::principal(&rows, |r| &r.emb);
        let boxes_in_axes = order_into_leaves(&mut rows, leaf, &axes, |r| &r.emb);
        report_phase(2);
        link_rows(&mut rows, leaf, epsilon);
        report_phase(3);
        report_count(pg_sys::PROGRESS_CREATEIDX_TUPLES_TOTAL, rows.len());
        write_index(index, &rows, leaf, epsilon, &axes, &boxes_in_axes);
        let res = pg_sys::palloc0(std::mem::size_of::<pg_sys::IndexBuildResult>()) as *mut pg_sys::IndexBuildResult;
        (*res).heap_tuples = heap_tuples;
        (*res).index_tuples = rows.len() as f64;
        res
    }
}

/// ε of the model in force (its manifest's `epsilon`; without one, the M nearest rows).
fn graph_epsilon() -> f32 {
    let m = model::current();
    let e = m.borrow().bundle.manifest.epsilon;
    e.map(|e| e as f32).filter(|e| e.is_finite() && *e > 0.0).unwrap_or(f32::INFINITY)
}

/// Fills every row's neighbour refs from the ε-graph over the rows in leaf order.
fn link_rows(rows: &mut [LeafItem], leaf: usize, epsilon: f32) {
    let embs: Vec<Embedding> = rows.iter().map(|r| Embedding(r.emb)).collect();
    let params = GraphParams { epsilon, max_degree: MAX_DEGREE, ..Default::default() };
    // Minutes at 10M rows: the interrupt check lets cancel, statement_timeout and a fast
    // shutdown end the build (it unwinds out of the graph, which owns nothing else).
    let refs = graph_refs(&embs, leaf, &params, |i| 1 + i as u32, &mut || {
        pg_sys::check_for_interrupts!();
    });
    for (r, n) in rows.iter_mut().zip(refs) {
        r.neighbours = n;
    }
}

/// The init fork of an unlogged index: just a meta page.
/// # Safety
/// Called by PostgreSQL as `ambuildempty` on an open, exclusively locked unlogged index.
#[pg_guard]
pub unsafe extern "C-unwind" fn ambuildempty(index: pg_sys::Relation) {
    // SAFETY: the init fork is empty and the index locked, as `write_new_meta` needs.
    unsafe { write_new_meta(index, pg_sys::ForkNumber::INIT_FORKNUM, &new_meta(leaf_size(index), graph_epsilon())) }
}
