//! Planner costs. The index is only useful for `ORDER BY embedding <~> q`: without an
//! ORDER BY it costs infinity. With one, the startup cost is reading the directory and
//! bounding every leaf plus the leaves expanded before the first row can be emitted; the
//! total adds scoring every remaining row (the worst case). With a LIMIT the planner charges
//! only a fraction of (total − startup), so `ORDER BY <~> LIMIT k` picks the index.

use pgrx::pg_sys;
use pgrx::prelude::*;

/// Rows per leaf and directory entries per page, for the estimate.
const LEAF_ROWS: f64 = super::options::DEFAULT_LEAF_SIZE as f64;
const DIR_PER_PAGE: f64 = 30.0;
/// Cost of scoring a row (the MLP, ~12k multiply-adds) and of bounding a leaf box (~3×),
/// in units of cpu_operator_cost.
const ROW_SCORE: f64 = 10.0;
const BOX_BOUND: f64 = 30.0;
/// Share of the rows scored before the first row comes out (measured: see
/// scripts/bench_index.sh).
const FIRST_ROW_FRACTION: f64 = 0.05;

/// # Safety
/// Called by the planner as `amcostestimate`, with valid planner nodes and out-pointers.
#[pg_guard]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C-unwind" fn amcostestimate(
    root: *mut pg_sys::PlannerInfo,
    path: *mut pg_sys::IndexPath,
    loop_count: f64,
    startup: *mut pg_sys::Cost,
    total: *mut pg_sys::Cost,
    selectivity: *mut pg_sys::Selectivity,
    correlation: *mut f64,
    pages: *mut f64,
) {
    // SAFETY: the planner passes live `root`/`path` nodes and writable out-parameters;
    // genericcostestimate reads only those nodes.
    unsafe {
        if (*path).indexorderbys.is_null() {
            // Infinite, not disable_cost: with enable_seqscan = off a seq scan costs
            // disable_cost too, and `SELECT count(*)` must still not pick this index.
            *startup = f64::INFINITY;
            *total = f64::INFINITY;
            *selectivity = 0.0;
            *correlation = 0.0;
            *pages = 0.0;
            return;
        }
        let mut costs = pg_sys::GenericCosts::default();
        pg_sys::genericcostestimate(root, path, loop_count, &mut costs);
        let info = (*path).indexinfo;
        let n = (*info).tuples.max(1.0);
        let leaves = (n / LEAF_ROWS).ceil();
        let dir_pages = (leaves / DIR_PER_PAGE).ceil();
        let op = pg_sys::cpu_operator_cost;
        let rpc = costs.spc_random_page_cost;
        let all_rows = n * ROW_SCORE * op + leaves * rpc;
        let s = dir_pages * pg_sys::seq_page_cost + leaves * BOX_BOUND * op + FIRST_ROW_FRACTION * all_rows;
        *startup = s;
        *total = s + (1.0 - FIRST_ROW_FRACTION) * all_rows + n * pg_sys::cpu_index_tuple_cost;
        *selectivity = 1.0;
        *correlation = 0.0;
        *pages = leaves + dir_pages + 1.0;
    }
}
