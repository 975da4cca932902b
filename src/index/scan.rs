//! `ORDER BY embedding <~> q`: the paper's Algorithm 1 over leaf pages with certified
//! pruning, then exact ordered emission (`l2v_core::paged`, where the method is described).
//!
//! On the first `amgettuple` the directory is read; leaves and groups of consecutive leaves
//! (`l2v_core::paged::Groups`: leaves are in median-split order, so neighbours are alike)
//! get a certified upper bound of the similarity of their rows to `q` (IBP and CROWN
//! through the MLP over the box, or a monotone head's corner; `l2v_core::bounds::BoxBounds`),
//! computed when first needed, a unit with its siblings, groups first: a group below the
//! k-th score prunes its leaves unbounded.
//! Phase 1 runs Algorithm 1 with k = `l2v.search_k` (or the k of the `l2v_topk` call that
//! opened the scan): random leaves (`l2v.sampling_period` rows), then, while the bounds prune,
//! the unscored leaf of the highest bound, best first down the groups, until the best bound
//! left is below the k-th score; where bounds do not pay, the paper's order: the leaves of the
//! ε-graph neighbours of the best `l2v.expansion` rows and more random leaves, skipping leaves
//! whose bound is below the k-th score. Phase 2 returns rows best
//! first, scoring further leaves best bound first whenever one could still hold a better
//! row. So rows come out in non-increasing similarity, ties by TID, for any LIMIT and any
//! filter on top (the executor just keeps pulling).
//!
//! Anytime mode: `l2v.max_evaluations` and `l2v.max_time_ms` stop the scoring early (the
//! rows then come best first among those scored); `l2v_last_scan_stats()` reports.

use super::directory::Directory;
use super::page::*;
use crate::model;
use l2v_core::bounds::FirstLayerCache;
use l2v_core::embedding::{Embedding, DIM};
use l2v_core::search::{AnytimeOrder, Budget};
use l2v_core::paged::{split_ref, LeafRows, LeafStore, PagedSearch, SearchParams, SearchStats};
use pgrx::guc::{GucContext, GucFlags, GucRegistry, GucSetting};
use pgrx::pg_sys;
use pgrx::prelude::*;
use std::cell::Cell;
use std::time::{Duration, Instant};

pub static MAX_EVALUATIONS: GucSetting<i32> = GucSetting::<i32>::new(0);
pub static MAX_TIME_MS: GucSetting<i32> = GucSetting::<i32>::new(0);
pub static SEARCH_K: GucSetting<i32> = GucSetting::<i32>::new(200);
pub static SAMPLING_PERIOD: GucSetting<i32> = GucSetting::<i32>::new(200);
pub static EXPANSION: GucSetting<i32> = GucSetting::<i32>::new(0);
pub static ANYTIME_ORDER: GucSetting<AnytimeOrderGuc> = GucSetting::<AnytimeOrderGuc>::new(AnytimeOrderGuc::Auto);

/// `l2v.anytime_order` (see `l2v_core::search::AnytimeOrder`).
#[derive(pgrx::PostgresGucEnum, Clone, Copy, PartialEq, Eq, Debug)]
pub enum AnytimeOrderGuc {
    #[name = c"auto"]
    Auto,
    #[name = c"bounds"]
    Bounds,
    #[name = c"distance"]
    Distance,
}

pub fn init_gucs() {
    GucRegistry::define_int_guc(
        c"l2v.max_evaluations",
        c"Most rows an l2v index scan scores before it stops (0 = no limit: exact).",
        c"With a limit the scan is approximate (anytime mode): it returns the best rows among those scored, then scores more only when those run out.",
        &MAX_EVALUATIONS,
        0,
        i32::MAX,
        GucContext::Userset,
        GucFlags::default(),
    );
    GucRegistry::define_int_guc(
        c"l2v.max_time_ms",
        c"Most milliseconds an l2v index scan spends scoring before it stops (0 = no limit: exact).",
        c"Anytime mode, like l2v.max_evaluations.",
        &MAX_TIME_MS,
        0,
        i32::MAX,
        GucContext::Userset,
        GucFlags::default(),
    );
    GucRegistry::define_int_guc(
        c"l2v.search_k",
        c"k of Algorithm 1 in l2v index scans: the best rows whose graph neighbours are scored first, and the rank whose score prunes leaves.",
        c"Any value gives exact answers; near the LIMIT of the query is fastest. l2v_topk uses its own k.",
        &SEARCH_K,
        1,
        1_000_000,
        GucContext::Userset,
        GucFlags::default(),
    );
    GucRegistry::define_int_guc(
        c"l2v.expansion",
        c"Size of Algorithm 1's set K in l2v index scans, whose members' graph neighbours are scored first (0 = 50 x k), when the scan takes the paper's order.",
        c"Scans take leaves by certified bound while the bounds prune, and the paper's order (graph expansion, random samples) otherwise; exact answers do not depend on it.",
        &EXPANSION,
        0,
        i32::MAX,
        GucContext::Userset,
        GucFlags::default(),
    );
    GucRegistry::define_enum_guc(
        c"l2v.anytime_order",
        c"Order in which an anytime l2v index scan (l2v.max_evaluations, l2v.max_time_ms) takes leaves: auto, bounds or distance.",
        c"bounds: by certified bound, as exact scans, which prunes leaves but costs about a row's score per leaf and group met; distance: by the query's distance to each leaf's box in embedding space and to its centre, nearest first, which costs almost nothing per leaf and prunes nothing (suits models whose similarity falls with embedding distance); auto (the default): distance for a monotone head (the built-in one), bounds for any other. Exact scans always use bounds.",
        &ANYTIME_ORDER,
        GucContext::Userset,
        GucFlags::default(),
    );
    GucRegistry::define_int_guc(
        c"l2v.sampling_period",
        c"t of Algorithm 1: rows scored at random first, and before each round of graph expansion in the paper's order.",
        c"Any value gives exact answers; it changes how soon an anytime scan (l2v.max_evaluations, l2v.max_time_ms) finds the best rows.",
        &SAMPLING_PERIOD,
        1,
        i32::MAX,
        GucContext::Userset,
        GucFlags::default(),
    );
}

thread_local! { static TOPK_HINT: Cell<Option<usize>> = const { Cell::new(None) }; }

/// While alive, index scans started by this backend use `k` for Algorithm 1 (l2v_topk).
pub struct KHint(Option<usize>);

impl KHint {
    pub fn set(k: usize) -> KHint {
        KHint(TOPK_HINT.with(|h| h.replace(Some(k))))
    }
}

impl Drop for KHint {
    fn drop(&mut self) {
        TOPK_HINT.with(|h| h.set(self.0));
    }
}

thread_local! { static LAST: Cell<Option<(SearchStats, Option<&'static str>)>> = const { Cell::new(None) }; }

fn set_last(stats: SearchStats) {
    LAST.with(|l| l.set(Some((stats, None))));
}

/// The counts of the last `l2v` index scan of this backend, if one ran.
pub fn last_scan_stats() -> Option<SearchStats> {
    LAST.with(|l| l.get()).map(|(s, _)| s)
}

/// Forgets the last scan's counts (an `l2v_topk` call starts, and must not report an
/// earlier query's).
pub fn forget_last_scan_stats() {
    LAST.with(|l| l.set(None));
    super::directory::forget_last();
}

/// Records what an `l2v_topk` call did: `read` says how it read the collection
/// ("index", "table", "sql-index", "sql", "partitions"), `stats` its counts.
pub fn record_topk_stats(read: &'static str, stats: SearchStats) {
    LAST.with(|l| l.set(Some((stats, Some(read)))));
}

/// Counts of the last `l2v` index scan or `l2v_topk` call of this backend, as JSON; NULL
/// when none ran yet. Leaves are scored by random sampling, by ε-graph expansion (Algorithm 1) or while rows
/// are returned; pruned ones were skipped on a certified bound; rescored ones were scored
/// again to return rows first set aside as below the k-th score; bounds (of leaves and of
/// groups of leaves) are abandoned when they do not prune enough to pay for themselves; a
/// pruned group (its bound below the k-th score) settles all its leaves with one bound. After `l2v_topk`, "read" says how it read
/// the collection: "index" (its l2v index's ordered scan, called directly), "table" (every
/// row, read through the table access method), "sql-index" and "sql" (the same through an
/// SQL query: row-level security and the like), "partitions" (a partitioned or foreign
/// collection); a read of every row scores every row and uses no leaves. "directory" says how
/// the index scan got its directory of leaf boxes: "cached" (kept from an earlier scan of this
/// backend, every page unchanged), "read, kept" or "read" (`l2v.directory_cache_mb`);
/// "first_layers_kept" and "first_layers_kept_bytes" how many leaves and groups that directory
/// now keeps the first layer of their box bounds for, and in how much memory (NULL once the
/// directory is gone: a directory read for one scan is dropped with it).
#[pg_extern(volatile, parallel_unsafe)]
fn l2v_last_scan_stats() -> Option<pgrx::JsonB> {
    let (s, read) = LAST.with(|l| l.get())?;
    let scored = s.leaves_sampled + s.leaves_expanded + s.leaves_emission;
    let kept = super::directory::last_first_layers();
    Some(pgrx::JsonB(serde_json::json!({
        "read": read,
        "directory": super::directory::last_read(),
        "rows_scored": s.rows_scored,
        "rows_exact": s.rows_exact,
        "rows_held": s.rows_held,
        "rows_returned": s.rows_returned,
        "leaves_total": s.leaves_total,
        "leaves_visited": scored,
        "leaves_sampled": s.leaves_sampled,
        "leaves_expanded": s.leaves_expanded,
        "leaves_emission": s.leaves_emission,
        "leaves_pruned": s.leaves_total - scored,
        "leaves_rescored": s.leaves_rescored,
        "bounds_computed": s.bounds_computed,
        "groups_total": s.groups_total,
        "groups_bounded": s.groups_bounded,
        "groups_pruned": s.groups_pruned,
        "bounds_abandoned": s.bounds_abandoned,
        "first_layers_kept": kept.map(|k| k.1),
        "first_layers_kept_bytes": kept.map(|k| k.0),
        "exact": !s.budget_stopped,
    })))
}

/// The leaves of one index as the evaluator reads them.
struct PgLeaves {
    index: pg_sys::Relation,
    dir: std::rc::Rc<Directory>,
}

impl PgLeaves {
    /// Appends the rows of leaf `leaf` that `keep` accepts (tested where they lie on the page)
    /// to `out`; returns the rows the leaf has.
    fn read_rows(&mut self, leaf: usize, out: &mut LeafRows, mut keep: impl FnMut(&[f32; DIM]) -> bool) -> usize {
        let blk = self.dir.blknos[leaf];
        let mut n = 0;
        // SAFETY: `self.index` is the scan's index relation, open until amendscan; the page
        // is read under the share lock `b` holds, and items are tested and copied out before
        // it drops.
        unsafe {
            let b = Buf::read_recent(self.index, blk, &self.dir.recent[leaf]);
            page_each(self.index, &b, PAGE_LEAF, leaf_capacity(), |_, it: &LeafItem| {
                n += 1;
                if keep(&it.emb) {
                    out.push(Embedding(it.emb), tid_key(&it.tid), &it.neighbours);
                }
            });
        }
        pg_sys::check_for_interrupts!();
        n
    }
}

impl LeafStore for PgLeaves {
    fn read_leaf(&mut self, leaf: usize, out: &mut LeafRows) {
        self.read_rows(leaf, out, |_| true);
    }

    fn read_leaf_where(&mut self, leaf: usize, out: &mut LeafRows, keep: &mut dyn FnMut(&[f32; DIM]) -> bool) -> usize {
        self.read_rows(leaf, out, keep)
    }

    fn leaf_of(&self, r: u32) -> Option<usize> {
        self.dir.leaf_at(split_ref(r).0)
    }
}

struct State {
    query: Option<Embedding>,
    search: Option<(PagedSearch, PgLeaves)>,
    params: SearchParams,
    /// The model the scan started with and its fingerprint: the bounds and the rows scored
    /// so far are its, so every later call scores with it and checks the session still
    /// uses it (a cursor's FETCHes may straddle a `SET l2v.model`).
    model: Option<(model::Model, String)>,
}

/// Owner of the Rust state, in the scan's memory context: freed by amendscan, or by the
/// context's reset callback when an ERROR ends the query before amendscan runs.
#[repr(C)]
struct Holder {
    cb: pg_sys::MemoryContextCallback,
    state: *mut State,
}

/// # Safety
/// Called by PostgreSQL with the `Holder` registered in ambeginscan, before it is freed.
#[pg_guard]
unsafe extern "C-unwind" fn free_state(arg: *mut std::ffi::c_void) {
    // SAFETY: `arg` is that `Holder` (palloc'd in the same context, so still allocated while
    // the context's reset callbacks run); `state` is null or the Box we leaked, freed once.
    unsafe {
        let h = &mut *(arg as *mut Holder);
        if !h.state.is_null() {
            drop(Box::from_raw(h.state));
            h.state = std::ptr::null_mut();
        }
    }
}

/// # Safety
/// `scan` was opened by [`ambeginscan`] and not ended; the caller holds no other reference
/// to the state (PostgreSQL calls the AM one function at a time).
unsafe fn state<'a>(scan: pg_sys::IndexScanDesc) -> &'a mut State {
    // SAFETY: ambeginscan set `opaque` to a `Holder` whose `state` is live until amendscan.
    unsafe {
        let h = (*scan).opaque as *mut Holder;
        &mut *(*h).state
    }
}

/// # Safety
/// Called by PostgreSQL as `ambeginscan` with the index open and locked.
#[pg_guard]
pub unsafe extern "C-unwind" fn ambeginscan(index: pg_sys::Relation, nkeys: i32, norderbys: i32) -> pg_sys::IndexScanDesc {
    // SAFETY: the `Holder` is palloc0'd in the scan's context, so it lives exactly as long as
    // the reset callback registered in it; `state` is owned by it (freed once, see free_state).
    unsafe {
        let scan = pg_sys::RelationGetIndexScan(index, nkeys, norderbys);
        let st = Box::new(State { query: None, search: None, params: SearchParams::default(), model: None });
        let h = pg_sys::palloc0(std::mem::size_of::<Holder>()) as *mut Holder;
        (*h).state = Box::into_raw(st);
        (*h).cb.func = Some(free_state);
        (*h).cb.arg = h as *mut std::ffi::c_void;
        pg_sys::MemoryContextRegisterResetCallback(pg_sys::CurrentMemoryContext, &mut (*h).cb);
        (*scan).opaque = h as *mut std::ffi::c_void;
        scan
    }
}

/// # Safety
/// Called by PostgreSQL as `amrescan` on a scan from [`ambeginscan`].
#[pg_guard]
pub unsafe extern "C-unwind" fn amrescan(
    scan: pg_sys::IndexScanDesc,
    _keys: pg_sys::ScanKey,
    _nkeys: i32,
    orderbys: pg_sys::ScanKey,
    norderbys: i32,
) {
    // SAFETY: `orderbys` holds `norderbys` keys; a non-null key argument of `<~>` is an
    // l2v_embedding datum, a pointer to 128 bytes (read unaligned); `scan` is ours.
    unsafe {
        // Rows are returned from copies of the leaves (TID and score), without pins that
        // would hold VACUUM off, so a TID the scan scored may be removed and taken by a new
        // row before the scan returns it. That row is never returned in the old one's place:
        // VACUUM removes only rows whose deletion every snapshot sees, this scan's included
        // (its MVCC snapshot holds back the xmin horizon; on a standby, replaying the prune
        // waits for or cancels the query), and the new row comes after VACUUM freed the TID,
        // so after the snapshot: the heap fetch finds a tuple the snapshot cannot see and
        // skips it. Hence MVCC snapshots only (nbtree drops pins on the same argument).
        // tests/index/tid_reuse.sh stages the race and checks the answers.
        let snap = (*scan).xs_snapshot;
        if !snap.is_null() {
            let t = (*snap).snapshot_type;
            if t != pg_sys::SnapshotType::SNAPSHOT_MVCC && t != pg_sys::SnapshotType::SNAPSHOT_HISTORIC_MVCC {
                error!("l2v index scans need an MVCC snapshot");
            }
        }
        let st = state(scan);
        st.query = None;
        if norderbys > 0 && !orderbys.is_null() {
            let k = &*orderbys;
            if k.sk_flags & pg_sys::SK_ISNULL as i32 == 0 && !k.sk_argument.is_null() {
                let e = std::ptr::read_unaligned(k.sk_argument.cast_mut_ptr::<[f32; DIM]>());
                st.query = Some(Embedding(e));
            }
        }
        // A new search, started (and its model recorded) by the next amgettuple.
        st.search = None;
        st.model = None;
        let budget = MAX_EVALUATIONS.get();
        let ms = MAX_TIME_MS.get();
        st.params = SearchParams {
            k: TOPK_HINT.with(|h| h.get()).unwrap_or(SEARCH_K.get().max(1) as usize),
            expansion: EXPANSION.get().max(0) as usize,
            sample_period: SAMPLING_PERIOD.get().max(1) as usize,
            budget: Budget {
                max_evaluations: (budget > 0).then_some(budget as u64),
                deadline: (ms > 0).then(|| Instant::now() + Duration::from_millis(ms as u64)),
            },
            anytime_order: match ANYTIME_ORDER.get() {
                AnytimeOrderGuc::Auto => AnytimeOrder::Auto,
                AnytimeOrderGuc::Bounds => AnytimeOrder::Bounds,
                AnytimeOrderGuc::Distance => AnytimeOrder::BoxDistance,
            },
            ..SearchParams::default()
        };
    }
}

impl State {
    /// The model the scan started with, after checking the session's is still that one: rows
    /// returned so far came in its order, and scoring the rest with another would mix two
    /// orders silently.
    ///
    /// # Safety
    /// `index` is the scan's open index relation.
    unsafe fn model_in_force(&self, index: pg_sys::Relation) -> model::Model {
        let (started, fp) = self.model.as_ref().expect("started");
        let now = model::current();
        if !std::rc::Rc::ptr_eq(&now, started) {
            let now_fp = model::fingerprint(&now);
            if now_fp != *fp {
                crate::errors::raise_hint(
                    PgSqlErrorCode::ERRCODE_OBJECT_NOT_IN_PREREQUISITE_STATE,
                    // SAFETY: the contract of `rel_name`.
                    format!("the scan of l2v index \"{}\" started with model {fp}, but this session's model is now {now_fp}", unsafe { rel_name(index) }),
                    "Keep l2v.model, l2v.model_dir and l2v.model_path unchanged while a cursor over the index is open; close it and run the query again.",
                );
            }
        }
        started.clone()
    }

    /// Reads the directory, bounds every leaf and runs phase 1 (Algorithm 1).
    ///
    /// # Safety
    /// `index` is the scan's open index relation.
    unsafe fn start(&mut self, index: pg_sys::Relation) {
        // SAFETY: the meta page is read under the share lock of its `Buf`, copied out before
        // the lock is released; the directory and leaves are read likewise (`directory`, `PgLeaves`).
        unsafe {
            crate::gucs::apply_kernel();
            let meta = {
                let mb = Buf::read(index, META_BLKNO, pg_sys::BUFFER_LOCK_SHARE);
                check_meta(index, mb.view())
            };
            // The rows were embedded with the index's model: ordering them by another would
            // be silently wrong, so the session must be using that model.
            if let Some(built) = meta.model_id() {
                let session = model::current_id();
                if built != session {
                    crate::errors::raise_hint(
                        PgSqlErrorCode::ERRCODE_OBJECT_NOT_IN_PREREQUISITE_STATE,
                        format!("l2v index \"{}\" was built with model {built}, but this session's model (l2v.model) is {session}", rel_name(index)),
                        &format!("SET l2v.model = '{built}' to search it (l2v_topk does this for a registered collection), or re-encode the table with the new model (l2v reencode) and REINDEX."),
                    );
                }
            }
            let started = model::current();
            self.model = Some((started.clone(), model::fingerprint(&started)));
            let m = started.borrow();
            let dir = super::directory::read(index, &meta, FirstLayerCache::bytes_per_unit(&m.bundle.similarity));
            let n = dir.blknos.len();
            // Without a query (ORDER BY embedding <~> NULL) every row still comes out, in an
            // arbitrary order: all bounds equal, scored against zeros.
            let q = self.query.unwrap_or(Embedding([0.0; DIM]));
            let mut search = if self.query.is_some() {
                PagedSearch::over_boxes(&m.bundle.similarity, &q, dir.boxes.clone(), self.params.clone())
            } else {
                PagedSearch::new(n, Box::new(|_, _, out: &mut [f32]| out.fill(1.0)), self.params.clone())
            };
            let mut store = PgLeaves { index, dir };
            if self.query.is_some() {
                search.run(&mut store, &m.bundle.similarity.prepare(&q));
            }
            self.search = Some((search, store));
        }
    }
}

/// # Safety
/// Called by PostgreSQL as `amgettuple` on a scan from [`ambeginscan`], after amrescan.
#[pg_guard]
pub unsafe extern "C-unwind" fn amgettuple(scan: pg_sys::IndexScanDesc, direction: pg_sys::ScanDirection::Type) -> bool {
    // SAFETY: `scan` is live and ours; the only pages read are through `start`/`PgLeaves`,
    // and `xs_heaptid` is a plain field we set.
    unsafe {
        if direction != pg_sys::ScanDirection::ForwardScanDirection {
            error!("l2v index scans go forward only");
        }
        if (*scan).xs_want_itup {
            error!("l2v indexes do not support index-only scans");
        }
        let index = (*scan).indexRelation;
        let st = state(scan);
        if st.search.is_none() {
            st.start(index);
        }
        let q = st.query.unwrap_or(Embedding([0.0; DIM]));
        let m = st.model_in_force(index);
        let (search, store) = st.search.as_mut().expect("started");
        // Preparing the query (its first-layer product) cost ~6 µs a row returned: only when
        // a leaf must be scored.
        let out = search.next_unscored(store).unwrap_or_else(|_| {
            let m = m.borrow();
            search.next(store, &m.bundle.similarity.prepare(&q))
        });
        set_last(search.stats());
        match out {
            Some((key, score)) => {
                if let (Some(q), Some(row)) = (st.query.as_ref(), search.returned_row()) {
                    crate::functions::remember_returned(&m, q, row, score);
                }
                (*scan).xs_heaptid = key_tid(key);
                (*scan).xs_recheck = false;
                (*scan).xs_recheckorderby = false;
                true
            }
            None => false,
        }
    }
}

/// # Safety
/// Called by PostgreSQL as `amendscan`, once, on a scan from [`ambeginscan`].
#[pg_guard]
pub unsafe extern "C-unwind" fn amendscan(scan: pg_sys::IndexScanDesc) {
    // SAFETY: the `Holder` is still allocated (the scan's context is not yet reset); nulling
    // `state` after the drop keeps the reset callback from freeing it twice.
    unsafe {
        let h = (*scan).opaque as *mut Holder;
        if !h.is_null() && !(*h).state.is_null() {
            if let Some((s, _)) = &(*(*h).state).search {
                set_last(s.stats());
            }
            drop(Box::from_raw((*h).state));
            (*h).state = std::ptr::null_mut();
        }
    }
}
