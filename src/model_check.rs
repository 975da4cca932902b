//! Refuses, at parse analysis, a query that would score a registered collection's
//! embeddings with a model they were not made with: `embedding <~> q` or
//! `l2v_similarity(q, embedding)` (the forms that use the session's model, `l2v.model`) on
//! the embedding column of a collection whose recorded model is another. Such a query would
//! run and rank silently wrong (a sequential scan has no way to know); an `l2v` index scan
//! refuses the same mismatch on its own (`src/index/scan.rs`). The named-model forms
//! (`l2v_similarity(q, e, model)`) and `l2v_topk` (which uses the collection's model) are
//! never refused.
//!
//! Only columns read straight from a table are checked (not values passed through a
//! subquery's output or a function): that is how these queries are written, and a check
//! that errs on the side of running keeps every other query unaffected.

use pgrx::pg_sys::{self, Oid};
use pgrx::prelude::*;
use std::cell::Cell;
use std::sync::atomic::{AtomicU32, Ordering};

static mut PREV: pg_sys::post_parse_analyze_hook_type = None;

/// OIDs of `l2v_similarity_distance(e, e)` (the function of `<~>`) and
/// `l2v_similarity(e, e)`; 0 = not looked up (reset when pg_proc changes).
static DISTANCE_FN: AtomicU32 = AtomicU32::new(0);
static SIMILARITY_FN: AtomicU32 = AtomicU32::new(0);
/// Set when the look-up found no extension in this database.
static ABSENT: AtomicU32 = AtomicU32::new(0);

thread_local! { static BUSY: Cell<bool> = const { Cell::new(false) }; }

#[pg_guard]
unsafe extern "C-unwind" fn forget_functions(_arg: pg_sys::Datum, _cacheid: i32, _hash: u32) {
    DISTANCE_FN.store(0, Ordering::Relaxed);
    SIMILARITY_FN.store(0, Ordering::Relaxed);
    ABSENT.store(0, Ordering::Relaxed);
}

/// Installs the hook (from `_PG_init`).
pub fn init() {
    // SAFETY: _PG_init runs once per backend before any query of ours; chaining the previous
    // hook keeps other extensions' hooks working.
    unsafe {
        PREV = pg_sys::post_parse_analyze_hook;
        pg_sys::post_parse_analyze_hook = Some(hook);
        pg_sys::CacheRegisterSyscacheCallback(pg_sys::SysCacheIdentifier::PROCOID as i32, Some(forget_functions), pg_sys::Datum::from(0));
    }
}

/// Restores `BUSY` however the block ends (an ERROR unwinds through it). Made lazily: a
/// `Busy` made and dropped would clear the flag it did not set.
struct Busy;
impl Busy {
    fn enter() -> Option<Busy> {
        BUSY.with(|b| (!b.replace(true)).then(|| Busy))
    }
}
impl Drop for Busy {
    fn drop(&mut self) {
        BUSY.with(|b| b.set(false));
    }
}

#[pg_guard]
unsafe extern "C-unwind" fn hook(pstate: *mut pg_sys::ParseState, query: *mut pg_sys::Query, jstate: *mut pg_sys::JumbleState) {
    unsafe {
        if let Some(prev) = PREV {
            prev(pstate, query, jstate);
        }
        // Not while the extension's own script runs, not for utility statements, and not
        // for the look-ups below (they are parsed too).
        if pg_sys::creating_extension || query.is_null() || (*query).commandType == pg_sys::CmdType::CMD_UTILITY || !pg_sys::IsTransactionState() {
            return;
        }
        let Some(_busy) = Busy::enter() else { return };
        let Some((distance, similarity)) = functions() else { return };
        let mut w = Walk { distance, similarity, rtables: Vec::new(), found: Vec::new() };
        walk_query(query, &mut w);
        for (rel, att) in w.found {
            check_column(rel, att);
        }
    }
}

/// The two function OIDs, looked up once (None when the extension is not in this database).
fn functions() -> Option<(Oid, Oid)> {
    if ABSENT.load(Ordering::Relaxed) != 0 {
        return None;
    }
    let (d, s) = (DISTANCE_FN.load(Ordering::Relaxed), SIMILARITY_FN.load(Ordering::Relaxed));
    if d != 0 && s != 0 {
        return Some((Oid::from(d), Oid::from(s)));
    }
    let lookup = |name: &str| {
        crate::spi::one::<Oid>(
            "SELECT p.oid FROM pg_catalog.pg_proc p \
               JOIN pg_catalog.pg_extension e ON e.extnamespace OPERATOR(pg_catalog.=) p.pronamespace \
              WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name AND p.proname OPERATOR(pg_catalog.=) $1 \
                AND p.pronargs OPERATOR(pg_catalog.=) 2::pg_catalog.int2",
            &[name.into()],
        )
    };
    match (lookup("l2v_similarity_distance"), lookup("l2v_similarity")) {
        (Some(d), Some(s)) => {
            DISTANCE_FN.store(d.to_u32(), Ordering::Relaxed);
            SIMILARITY_FN.store(s.to_u32(), Ordering::Relaxed);
            Some((d, s))
        }
        _ => {
            ABSENT.store(1, Ordering::Relaxed);
            None
        }
    }
}

struct Walk {
    distance: Oid,
    similarity: Oid,
    /// Range tables of the queries being walked, innermost last (for `varlevelsup`).
    rtables: Vec<*mut pg_sys::List>,
    /// (table, column) pairs scored by the session's model.
    found: Vec<(Oid, i16)>,
}

unsafe fn walk_query(q: *mut pg_sys::Query, w: &mut Walk) {
    unsafe {
        w.rtables.push((*q).rtable);
        pg_sys::query_tree_walker(q, Some(walker), (w as *mut Walk).cast(), 0);
        w.rtables.pop();
    }
}

#[pg_guard]
unsafe extern "C-unwind" fn walker(node: *mut pg_sys::Node, ctx: *mut std::ffi::c_void) -> bool {
    unsafe {
        if node.is_null() {
            return false;
        }
        let w = &mut *(ctx as *mut Walk);
        match (*node).type_ {
            pg_sys::NodeTag::T_Query => {
                walk_query(node.cast(), w);
                return false;
            }
            pg_sys::NodeTag::T_OpExpr => {
                let op = node as *mut pg_sys::OpExpr;
                if (*op).opfuncid == w.distance {
                    note_args((*op).args, w);
                }
            }
            pg_sys::NodeTag::T_FuncExpr => {
                let f = node as *mut pg_sys::FuncExpr;
                if (*f).funcid == w.distance || (*f).funcid == w.similarity {
                    note_args((*f).args, w);
                }
            }
            _ => {}
        }
        pg_sys::expression_tree_walker(node, Some(walker), ctx)
    }
}

/// Records the arguments that are a table's column.
unsafe fn note_args(args: *mut pg_sys::List, w: &mut Walk) {
    unsafe {
        if args.is_null() {
            return;
        }
        for i in 0..(*args).length {
            let a = pg_sys::list_nth(args, i) as *mut pg_sys::Node;
            if a.is_null() || (*a).type_ != pg_sys::NodeTag::T_Var {
                continue;
            }
            let v = a as *mut pg_sys::Var;
            let level = (*v).varlevelsup as usize;
            if level >= w.rtables.len() || (*v).varattno <= 0 {
                continue;
            }
            let rtable = w.rtables[w.rtables.len() - 1 - level];
            if rtable.is_null() || (*v).varno < 1 || (*v).varno as i32 > (*rtable).length {
                continue;
            }
            let rte = pg_sys::list_nth(rtable, (*v).varno as i32 - 1) as *mut pg_sys::RangeTblEntry;
            if (*rte).rtekind == pg_sys::RTEKind::RTE_RELATION {
                w.found.push(((*rte).relid, (*v).varattno));
            }
        }
    }
}

/// An ERROR if the column is a registered collection's embedding column made with another
/// model than the session's.
fn check_column(rel: Oid, att: i16) {
    let schema = crate::catalog::extension_schema();
    let recorded = crate::spi::one::<String>(
        &format!(
            "SELECT c.model_id FROM {schema}.l2v_collections c \
               JOIN pg_catalog.pg_attribute a ON a.attrelid OPERATOR(pg_catalog.=) c.collection::pg_catalog.oid \
                AND a.attname OPERATOR(pg_catalog.=) c.embedding_column \
              WHERE c.collection::pg_catalog.oid OPERATOR(pg_catalog.=) $1 AND a.attnum OPERATOR(pg_catalog.=) $2"
        ),
        &[rel.into(), att.into()],
    );
    let Some(recorded) = recorded else { return };
    let session = crate::model::current_id();
    if recorded != session {
        let name = crate::catalog::qualified_name(rel).unwrap_or_default();
        crate::errors::raise_hint(
            PgSqlErrorCode::ERRCODE_OBJECT_NOT_IN_PREREQUISITE_STATE,
            format!("collection {name} was embedded with model {recorded}, but this query would score it with this session's model (l2v.model) {session}"),
            &format!("Use l2v_topk(q, k, '{name}') (it uses the collection's model), SET l2v.model = '{recorded}', name the model (l2v_similarity(q, e, '{recorded}')), or re-encode the collection (l2v reencode)."),
        );
    }
}
