//! `ORDER BY embedding <~> q`: an exact incremental best-first search.
//!
//! On the first `amgettuple` the directory is read and every leaf gets a certified upper
//! bound of the similarity of its rows to `q` (IBP through the MLP over the leaf's box).
//! Leaves are expanded best bound first; a max-heap holds the rows scored so far. Before a
//! row is emitted, leaves are expanded while the best unexpanded bound is ≥ the best scored
//! row, so no unexpanded leaf can hold a better (or equal, earlier-TID) row: rows come out
//! in non-increasing similarity, ties by TID, for any LIMIT and any filter on top (the
//! executor just keeps pulling). `l2v.max_evaluations` > 0 stops expanding early once that
//! many rows were scored (anytime mode, approximate); `l2v_last_scan_stats()` reports.

use super::page::*;
use crate::model;
use l2v_core::embedding::{Embedding, DIM};
use ndarray::ArrayView2;
use pgrx::guc::{GucContext, GucFlags, GucRegistry, GucSetting};
use pgrx::pg_sys;
use pgrx::prelude::*;
use std::cell::Cell;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

pub static MAX_EVALUATIONS: GucSetting<i32> = GucSetting::<i32>::new(0);

pub fn init_gucs() {
    GucRegistry::define_int_guc(
        c"l2v.max_evaluations",
        c"Most rows an l2v index scan scores before it stops expanding leaves (0 = exact).",
        c"With a limit the scan is approximate (anytime mode): it returns the best rows among those scored, then the rest unpruned leaf by leaf.",
        &MAX_EVALUATIONS,
        0,
        i32::MAX,
        GucContext::Userset,
        GucFlags::default(),
    );
}

#[derive(Clone, Copy, Default)]
pub struct Stats {
    pub rows_scored: u64,
    pub rows_returned: u64,
    pub leaves_total: u64,
    pub leaves_visited: u64,
    pub budget_stopped: bool,
    pub valid: bool,
}

thread_local! { static LAST: Cell<Stats> = const { Cell::new(Stats { rows_scored: 0, rows_returned: 0, leaves_total: 0, leaves_visited: 0, budget_stopped: false, valid: false }) }; }

/// Counts of the last `l2v` index scan of this backend (rows scored, leaves visited and
/// pruned, rows returned), as JSON; NULL when none ran yet.
#[pg_extern(volatile, parallel_unsafe)]
fn l2v_last_scan_stats() -> Option<pgrx::JsonB> {
    let s = LAST.with(|l| l.get());
    if !s.valid {
        return None;
    }
    Some(pgrx::JsonB(serde_json::json!({
        "rows_scored": s.rows_scored,
        "rows_returned": s.rows_returned,
        "leaves_total": s.leaves_total,
        "leaves_visited": s.leaves_visited,
        "leaves_pruned": s.leaves_total - s.leaves_visited,
        "exact": !s.budget_stopped,
    })))
}

struct Cand {
    sim: f32,
    key: (u32, u16),
    tid: pg_sys::ItemPointerData,
}

fn tid_key(t: &pg_sys::ItemPointerData) -> (u32, u16) {
    (((t.ip_blkid.bi_hi as u32) << 16) | t.ip_blkid.bi_lo as u32, t.ip_posid)
}

impl PartialEq for Cand {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Cand {}
impl PartialOrd for Cand {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Cand {
    /// Max-heap order: higher similarity first, then the smaller TID.
    fn cmp(&self, o: &Self) -> Ordering {
        self.sim.total_cmp(&o.sim).then_with(|| o.key.cmp(&self.key))
    }
}

struct State {
    query: Option<Embedding>,
    loaded: bool,
    /// (upper bound, leaf block), best first.
    leaves: Vec<(f32, pg_sys::BlockNumber)>,
    next: usize,
    heap: BinaryHeap<Cand>,
    stats: Stats,
    budget: u64,
}

/// Owner of the Rust state, in the scan's memory context: freed by amendscan, or by the
/// context's reset callback when an ERROR ends the query before amendscan runs.
#[repr(C)]
struct Holder {
    cb: pg_sys::MemoryContextCallback,
    state: *mut State,
}

#[pg_guard]
unsafe extern "C-unwind" fn free_state(arg: *mut std::ffi::c_void) {
    unsafe {
        let h = &mut *(arg as *mut Holder);
        if !h.state.is_null() {
            drop(Box::from_raw(h.state));
            h.state = std::ptr::null_mut();
        }
    }
}

unsafe fn state<'a>(scan: pg_sys::IndexScanDesc) -> &'a mut State {
    unsafe {
        let h = (*scan).opaque as *mut Holder;
        &mut *(*h).state
    }
}

#[pg_guard]
pub unsafe extern "C-unwind" fn ambeginscan(index: pg_sys::Relation, nkeys: i32, norderbys: i32) -> pg_sys::IndexScanDesc {
    unsafe {
        let scan = pg_sys::RelationGetIndexScan(index, nkeys, norderbys);
        let st = Box::new(State {
            query: None,
            loaded: false,
            leaves: Vec::new(),
            next: 0,
            heap: BinaryHeap::new(),
            stats: Stats::default(),
            budget: 0,
        });
        let h = pg_sys::palloc0(std::mem::size_of::<Holder>()) as *mut Holder;
        (*h).state = Box::into_raw(st);
        (*h).cb.func = Some(free_state);
        (*h).cb.arg = h as *mut std::ffi::c_void;
        pg_sys::MemoryContextRegisterResetCallback(pg_sys::CurrentMemoryContext, &mut (*h).cb);
        (*scan).opaque = h as *mut std::ffi::c_void;
        scan
    }
}

#[pg_guard]
pub unsafe extern "C-unwind" fn amrescan(
    scan: pg_sys::IndexScanDesc,
    _keys: pg_sys::ScanKey,
    _nkeys: i32,
    orderbys: pg_sys::ScanKey,
    norderbys: i32,
) {
    unsafe {
        let st = state(scan);
        st.query = None;
        if norderbys > 0 && !orderbys.is_null() {
            let k = &*orderbys;
            if k.sk_flags & pg_sys::SK_ISNULL as i32 == 0 && !k.sk_argument.is_null() {
                let e = std::ptr::read_unaligned(k.sk_argument.cast_mut_ptr::<[f32; DIM]>());
                st.query = Some(Embedding(e));
            }
        }
        st.loaded = false;
        st.leaves.clear();
        st.next = 0;
        st.heap.clear();
        st.stats = Stats { valid: true, ..Stats::default() };
        st.budget = MAX_EVALUATIONS.get().max(0) as u64;
    }
}

impl State {
    /// Reads the directory and bounds every leaf.
    unsafe fn load(&mut self, index: pg_sys::Relation) {
        unsafe {
            let first = {
                let mb = Buf::read(index, META_BLKNO, pg_sys::BUFFER_LOCK_SHARE);
                check_meta(index, mb.page()).first_dir
            };
            let mut blknos = Vec::new();
            let mut lo: Vec<f32> = Vec::new();
            let mut hi: Vec<f32> = Vec::new();
            let mut blk = first;
            let mut pages = 0u64;
            while blk != INVALID_BLOCK {
                let b = Buf::read(index, blk, pg_sys::BUFFER_LOCK_SHARE);
                let p = b.page();
                if page_kind(p) != PAGE_DIR {
                    error!("l2v index \"{}\": block {blk} is not a directory page; REINDEX it", rel_name(index));
                }
                for off in 1..=n_items(p) {
                    if let Some(d) = get_item::<DirItem>(p, off) {
                        blknos.push(d.blkno);
                        lo.extend_from_slice(&d.lo);
                        hi.extend_from_slice(&d.hi);
                    }
                }
                blk = (*opaque(p)).next;
                pages += 1;
                if pages > pg_sys::RelationGetNumberOfBlocksInFork(index, pg_sys::ForkNumber::MAIN_FORKNUM) as u64 {
                    error!("l2v index \"{}\": directory chain loops; REINDEX it", rel_name(index));
                }
            }
            let n = blknos.len();
            let bounds: Vec<f32> = match &self.query {
                Some(q) => {
                    let m = model::current();
                    let m = m.borrow();
                    let bb = m.bundle.similarity.box_bounds(q);
                    bb.upper_bounds(
                        ArrayView2::from_shape((n, DIM), &lo).expect("n×DIM"),
                        ArrayView2::from_shape((n, DIM), &hi).expect("n×DIM"),
                    )
                }
                None => vec![0.0; n],
            };
            self.leaves = bounds.into_iter().zip(blknos).collect();
            self.leaves.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            self.stats.leaves_total = n as u64;
            self.loaded = true;
        }
    }

    unsafe fn expand(&mut self, index: pg_sys::Relation, blk: pg_sys::BlockNumber) {
        unsafe {
            let mut rows: Vec<Embedding> = Vec::new();
            let mut tids: Vec<pg_sys::ItemPointerData> = Vec::new();
            {
                let b = Buf::read(index, blk, pg_sys::BUFFER_LOCK_SHARE);
                let p = b.page();
                if page_kind(p) != PAGE_LEAF {
                    error!("l2v index \"{}\": block {blk} is not a leaf page; REINDEX it", rel_name(index));
                }
                for off in 1..=n_items(p) {
                    if let Some(it) = get_item::<LeafItem>(p, off) {
                        rows.push(Embedding(it.emb));
                        tids.push(it.tid);
                    }
                }
            }
            let sims = match &self.query {
                Some(q) if !rows.is_empty() => {
                    let m = model::current();
                    let m = m.borrow();
                    m.bundle.similarity.prepare(q).score_many(&rows)
                }
                _ => vec![0.0; rows.len()],
            };
            for (sim, tid) in sims.into_iter().zip(tids) {
                self.heap.push(Cand { sim, key: tid_key(&tid), tid });
            }
            self.stats.rows_scored += rows.len() as u64;
            self.stats.leaves_visited += 1;
        }
    }
}

#[pg_guard]
pub unsafe extern "C-unwind" fn amgettuple(scan: pg_sys::IndexScanDesc, direction: pg_sys::ScanDirection::Type) -> bool {
    unsafe {
        if direction != pg_sys::ScanDirection::ForwardScanDirection {
            error!("l2v index scans go forward only");
        }
        if (*scan).xs_want_itup {
            error!("l2v indexes do not support index-only scans");
        }
        let index = (*scan).indexRelation;
        let st = state(scan);
        if !st.loaded {
            st.load(index);
        }
        loop {
            if st.next >= st.leaves.len() {
                break;
            }
            let expand = match st.heap.peek() {
                None => true,
                Some(best) => {
                    if st.leaves[st.next].0 < best.sim {
                        false
                    } else if st.budget > 0 && st.stats.rows_scored >= st.budget {
                        st.stats.budget_stopped = true;
                        false
                    } else {
                        true
                    }
                }
            };
            if !expand {
                break;
            }
            let blk = st.leaves[st.next].1;
            st.next += 1;
            st.expand(index, blk);
            pg_sys::check_for_interrupts!();
        }
        let out = st.heap.pop();
        if out.is_some() {
            st.stats.rows_returned += 1;
        }
        LAST.with(|l| l.set(st.stats));
        match out {
            Some(c) => {
                (*scan).xs_heaptid = c.tid;
                (*scan).xs_recheck = false;
                (*scan).xs_recheckorderby = false;
                true
            }
            None => false,
        }
    }
}

#[pg_guard]
pub unsafe extern "C-unwind" fn amendscan(scan: pg_sys::IndexScanDesc) {
    unsafe {
        let h = (*scan).opaque as *mut Holder;
        if !h.is_null() && !(*h).state.is_null() {
            LAST.with(|l| l.set((*(*h).state).stats));
            drop(Box::from_raw((*h).state));
            (*h).state = std::ptr::null_mut();
        }
    }
}
