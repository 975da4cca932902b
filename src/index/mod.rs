//! The `l2v` index access method: leaves of 47 rows (one page each) ordered so each leaf's
//! bounding box is tight, every row linked to its ε-graph neighbours, a directory of leaf
//! boxes, and for `ORDER BY embedding <~> q` the paper's Algorithm 1 over the leaves with
//! certified pruning by an upper bound of the similarity over each box (interval bound
//! propagation and CROWN through the MLP, or for a monotone head one forward pass at the
//! box's lowest first-layer activations; `l2v_core::bounds::BoxBounds`), then exact
//! ordered emission (`l2v_core::paged`).
//!
//! Phases: [`build`] (CREATE INDEX), [`insert`], [`scan`] (reading the leaf boxes through
//! [`directory`], kept across scans), [`vacuum`], [`cost`], and
//! [`check`] (`l2v_index_check`); the page layout and RAII buffer / Generic WAL guards are
//! in [`page`], reloptions in [`options`].

use pgrx::pg_sys;
use pgrx::prelude::*;

mod build;
mod check;
mod cost;
mod directory;
mod insert;
mod options;
mod page;
mod scan;
mod vacuum;

pub use scan::{forget_last_scan_stats, last_scan_stats, record_topk_stats, KHint};

/// The model an `l2v` index was built with (its meta page), None if it predates recording
/// models. Takes AccessShareLock on the index: waits for a REINDEX in progress to commit.
pub fn index_model(index: pg_sys::Oid) -> Option<String> {
    // SAFETY: the index is opened and locked for the read and closed after; the meta page
    // is read under a share lock by the buffer guard.
    unsafe {
        let rel = pg_sys::index_open(index, pg_sys::AccessShareLock as pg_sys::LOCKMODE);
        let m = {
            let b = page::Buf::read(rel, page::META_BLKNO, pg_sys::BUFFER_LOCK_SHARE);
            page::check_meta(rel, b.view())
        };
        pg_sys::index_close(rel, pg_sys::AccessShareLock as pg_sys::LOCKMODE);
        m.model_id()
    }
}

/// Reloptions and settings (from `_PG_init`).
pub fn init() {
    options::init();
    scan::init_gucs();
    directory::init_gucs();
}

/// V1 call-convention record for the handler, which is written by hand because it returns
/// an `IndexAmRoutine` node rather than an SQL value.
#[no_mangle]
pub extern "C" fn pg_finfo_l2v_amhandler() -> &'static pg_sys::Pg_finfo_record {
    const V1: pg_sys::Pg_finfo_record = pg_sys::Pg_finfo_record { api_version: 1 };
    &V1
}

/// # Safety
/// Called by PostgreSQL through the V1 convention declared above.
#[no_mangle]
#[pg_guard]
pub unsafe extern "C-unwind" fn l2v_amhandler(_fcinfo: pg_sys::FunctionCallInfo) -> pg_sys::Datum {
    // SAFETY: palloc0 returns zeroed memory of the node's size in the caller's context (or
    // raises), and we fill it before handing it out.
    unsafe {
        let am = pg_sys::palloc0(std::mem::size_of::<pg_sys::IndexAmRoutine>()) as *mut pg_sys::IndexAmRoutine;
        let a = &mut *am;
        a.type_ = pg_sys::NodeTag::T_IndexAmRoutine;
        a.amstrategies = 0;
        a.amsupport = 1;
        a.amoptsprocnum = 0;
        a.amcanorder = false;
        a.amcanorderbyop = true;
        a.amcanbackward = false;
        a.amcanunique = false;
        a.amcanmulticol = false;
        a.amoptionalkey = true;
        a.amsearcharray = false;
        a.amsearchnulls = false;
        a.amstorage = false;
        a.amclusterable = false;
        a.ampredlocks = false;
        a.amcanparallel = false;
        a.amcaninclude = false;
        a.amusemaintenanceworkmem = false;
        a.amparallelvacuumoptions = 0;
        a.amkeytype = pg_sys::InvalidOid;

        a.ambuild = Some(build::ambuild);
        a.ambuildempty = Some(build::ambuildempty);
        a.aminsert = Some(insert::aminsert);
        a.ambulkdelete = Some(vacuum::ambulkdelete);
        a.amvacuumcleanup = Some(vacuum::amvacuumcleanup);
        a.amcanreturn = None;
        a.amcostestimate = Some(cost::amcostestimate);
        a.amoptions = Some(options::amoptions);
        a.amproperty = None;
        a.ambuildphasename = Some(build::ambuildphasename);
        a.amvalidate = Some(amvalidate);
        a.amadjustmembers = None;
        a.ambeginscan = Some(scan::ambeginscan);
        a.amrescan = Some(scan::amrescan);
        a.amgettuple = Some(scan::amgettuple);
        a.amgetbitmap = None;
        a.amendscan = Some(scan::amendscan);
        a.ammarkpos = None;
        a.amrestrpos = None;
        a.amestimateparallelscan = None;
        a.aminitparallelscan = None;
        a.amparallelrescan = None;
        pg_sys::Datum::from(am)
    }
}

/// # Safety
/// Called by PostgreSQL as `amvalidate`; it reads nothing.
#[pg_guard]
unsafe extern "C-unwind" fn amvalidate(_opclassoid: pg_sys::Oid) -> bool {
    true
}

extension_sql!(
    r#"
CREATE FUNCTION l2v_amhandler(internal) RETURNS index_am_handler
    LANGUAGE c STRICT AS 'MODULE_PATHNAME', 'l2v_amhandler';
CREATE ACCESS METHOD l2v TYPE INDEX HANDLER l2v_amhandler;
COMMENT ON ACCESS METHOD l2v IS 'laser2vec: exact best-first search for ORDER BY embedding <~> query, leaves pruned by a certified bound of the learned similarity';
CREATE OPERATOR CLASS l2v_similarity_ops DEFAULT FOR TYPE l2v_embedding USING l2v AS
    OPERATOR 1 <~> (l2v_embedding, l2v_embedding) FOR ORDER BY float_ops,
    FUNCTION 1 l2v_similarity(l2v_embedding, l2v_embedding);
"#,
    name = "l2v_index_am",
    requires = ["l2v_similarity_operator", l2v_similarity]
);
