//! Refuses, when a query is planned, to score a registered collection's embeddings with a
//! model they were not made with: `embedding <~> q` or `l2v_similarity(q, embedding)` (the
//! forms that use the session's model, `l2v.model`) on the embedding column of a collection
//! whose recorded model is another. Such a query would run and rank silently wrong (a
//! sequential scan has no way to know); an `l2v` index scan refuses the same mismatch on its
//! own (`src/index/scan.rs`). The named-model forms (`l2v_similarity(q, e, model)`) and
//! `l2v_topk` (which uses the collection's model) are never refused.
//!
//! It is the planner support function of those two functions (SupportRequestSimplify, which
//! the planner sends for every call it simplifies, with the query being planned), so it
//! applies from a session's first statement, before the library is otherwise loaded.
//! Only columns read straight from a table are checked (not values passed through a
//! subquery's output or a function): that is how these queries are written, and a check
//! that errs on the side of running keeps every other query unaffected.

use pgrx::pg_sys::{self, Oid};
use pgrx::prelude::*;

/// V1 call-convention record of the support function (written by hand: it takes and
/// returns `internal`).
#[no_mangle]
pub extern "C" fn pg_finfo_l2v_similarity_support() -> &'static pg_sys::Pg_finfo_record {
    const V1: pg_sys::Pg_finfo_record = pg_sys::Pg_finfo_record { api_version: 1 };
    &V1
}

#[no_mangle]
#[pg_guard]
pub unsafe extern "C-unwind" fn l2v_similarity_support(fcinfo: pg_sys::FunctionCallInfo) -> pg_sys::Datum {
    // SAFETY: PostgreSQL calls a support function with one `internal` argument, a Node
    // (the request); a SupportRequestSimplify carries the call and the planner's state,
    // both valid for this call. Returning NULL means "no simplification".
    unsafe {
        let req = (*fcinfo).args.as_slice(1)[0].value.cast_mut_ptr::<pg_sys::Node>();
        if !req.is_null() && (*req).type_ == pg_sys::NodeTag::T_SupportRequestSimplify {
            let r = req as *mut pg_sys::SupportRequestSimplify;
            if !(*r).root.is_null() && !(*r).fcall.is_null() {
                for (rel, att) in table_columns((*r).root, (*(*r).fcall).args) {
                    check_column(rel, att);
                }
            }
        }
        pg_sys::Datum::from(0)
    }
}

/// The arguments that are a table's column: (table, column number), resolving each Var in
/// the range table of its query level (`varlevelsup` levels up the planner's parents).
unsafe fn table_columns(root: *mut pg_sys::PlannerInfo, args: *mut pg_sys::List) -> Vec<(Oid, i16)> {
    let mut out = Vec::new();
    // SAFETY: `args` is the call's argument list and `root` the planner state of the query
    // being planned, with its parents; both outlive this call.
    unsafe {
        if args.is_null() {
            return out;
        }
        for i in 0..(*args).length {
            let a = pg_sys::list_nth(args, i) as *mut pg_sys::Node;
            if a.is_null() || (*a).type_ != pg_sys::NodeTag::T_Var {
                continue;
            }
            let v = a as *mut pg_sys::Var;
            if (*v).varattno <= 0 {
                continue;
            }
            let mut level = root;
            for _ in 0..(*v).varlevelsup {
                if level.is_null() {
                    break;
                }
                level = (*level).parent_root;
            }
            if level.is_null() || (*level).parse.is_null() {
                continue;
            }
            let rtable = (*(*level).parse).rtable;
            if rtable.is_null() || (*v).varno < 1 || (*v).varno as i32 > (*rtable).length {
                continue;
            }
            let rte = pg_sys::list_nth(rtable, (*v).varno as i32 - 1) as *mut pg_sys::RangeTblEntry;
            if (*rte).rtekind == pg_sys::RTEKind::RTE_RELATION {
                out.push(((*rte).relid, (*v).varattno));
            }
        }
    }
    out
}

thread_local! {
    /// The registry look-up of [`check_column`], planned once per backend (and extension
    /// schema): it runs at every planning of a query using `<~>` or `l2v_similarity` on a
    /// table's column, and planning it each time was ~0.2 ms of each such query (perf of a
    /// backend running index scans).
    static LOOKUP: std::cell::RefCell<Option<(String, crate::spi::KeptPlan)>> = const { std::cell::RefCell::new(None) };
}

/// An ERROR if the column is a registered collection's embedding column made with another
/// model than the session's.
fn check_column(rel: Oid, att: i16) {
    let schema = crate::catalog::extension_schema();
    let recorded = LOOKUP.with(|l| {
        let mut l = l.borrow_mut();
        if l.as_ref().is_none_or(|(s, _)| *s != schema) {
            let plan = crate::spi::KeptPlan::new(
                &format!(
                    "SELECT c.model_id FROM {schema}.l2v_collections c \
                       JOIN pg_catalog.pg_attribute a ON a.attrelid OPERATOR(pg_catalog.=) c.collection::pg_catalog.oid \
                        AND a.attname OPERATOR(pg_catalog.=) c.embedding_column \
                      WHERE c.collection::pg_catalog.oid OPERATOR(pg_catalog.=) $1 AND a.attnum OPERATOR(pg_catalog.=) $2"
                ),
                &[pg_sys::OIDOID, pg_sys::INT2OID],
            );
            *l = Some((schema, plan));
        }
        l.as_ref().expect("planned").1.one::<String>(&[rel.into(), att.into()])
    });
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

