//! Catalog look-ups the glue needs: the extension's schema, the `l2v_embedding` type's OID
//! (cached, and forgotten whenever `pg_type` changes, so DROP/CREATE EXTENSION in the same
//! backend is seen), a relation named by a user, and a relation's quoted name.

use crate::errors::raise;
use pgrx::pg_sys::{self, Oid};
use pgrx::prelude::*;
use std::ffi::{CStr, CString};
use std::sync::atomic::{AtomicU32, Ordering};

/// A double-quoted SQL identifier (always quoted: cheap and never ambiguous).
pub fn quote_ident(s: &str) -> String {
    format!("\"{}\"", s.replace('"', "\"\""))
}

/// The extension's schema, quoted, for splicing `schema.l2v_collections` and
/// `OPERATOR(schema.<~>)` into internal SQL: the namespace of its `l2v_embedding` type (an
/// extension's objects live in its schema, and ALTER EXTENSION SET SCHEMA moves them all),
/// read from the syscache. An SPI query here was planned at every planning of a query
/// using `<~>` (the model check) and cost more than that planning itself.
pub fn extension_schema() -> String {
    let ty = embedding_type_oid();
    // SAFETY: a syscache look-up of a type OID; the tuple is only read before it is
    // released, and get_namespace_name returns a palloc'd copy (NULL if there is none).
    let name = unsafe {
        let tup = pg_sys::SearchSysCache1(pg_sys::SysCacheIdentifier::TYPEOID as i32, pg_sys::Datum::from(ty));
        if tup.is_null() {
            None
        } else {
            let nsp = (*pg_sys::heap_tuple_get_struct::<pg_sys::FormData_pg_type>(tup)).typnamespace;
            pg_sys::ReleaseSysCache(tup);
            let n = pg_sys::get_namespace_name(nsp);
            (!n.is_null()).then(|| CStr::from_ptr(n).to_string_lossy().into_owned())
        }
    };
    name.map(|s| quote_ident(&s)).unwrap_or_else(|| error!("the laser2vec extension is not installed in this database"))
}

static EMBEDDING_TYPE: AtomicU32 = AtomicU32::new(0);

#[pg_guard]
unsafe extern "C-unwind" fn forget_type_oid(_arg: pg_sys::Datum, _cacheid: i32, _hash: u32) {
    EMBEDDING_TYPE.store(0, Ordering::Relaxed);
}

/// Registers the invalidation callback (from `_PG_init`).
pub fn init() {
    // SAFETY: registering a syscache callback is what _PG_init is for; the callback only
    // clears a cache and so is safe to call at any point PostgreSQL processes invalidations.
    unsafe { pg_sys::CacheRegisterSyscacheCallback(pg_sys::SysCacheIdentifier::TYPEOID as i32, Some(forget_type_oid), pg_sys::Datum::from(0)) }
}

/// OID of `l2v_embedding` in the extension's schema.
pub fn embedding_type_oid() -> Oid {
    let cached = EMBEDDING_TYPE.load(Ordering::Relaxed);
    if cached != 0 {
        return Oid::from(cached);
    }
    let oid = crate::spi::one::<Oid>(
        "SELECT t.oid FROM pg_catalog.pg_type t \
           JOIN pg_catalog.pg_extension e ON e.extnamespace OPERATOR(pg_catalog.=) t.typnamespace \
          WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name \
            AND t.typname OPERATOR(pg_catalog.=) 'l2v_embedding'::pg_catalog.name",
        &[],
    )
    .unwrap_or_else(|| error!("type l2v_embedding not found: is the laser2vec extension installed in this database?"));
    EMBEDDING_TYPE.store(oid.to_u32(), Ordering::Relaxed);
    oid
}

/// The relation a user names (`l2v.collection`), resolved through the caller's own
/// `search_path` as a table name in their query would be; None if there is none. Only a
/// name is resolved here: no function or operator is looked up.
pub fn relation_named(name: &str) -> Option<Oid> {
    let c = CString::new(name).unwrap_or_else(|_| raise(PgSqlErrorCode::ERRCODE_INVALID_NAME, "a relation name must not contain NUL"));
    // SAFETY: stringToQualifiedNameList parses (or raises ERROR on bad syntax) into a List
    // in the current memory context; RangeVarGetRelidExtended with RVR_MISSING_OK and no
    // lock only reads the catalogs.
    let oid = unsafe {
        let names = pg_sys::stringToQualifiedNameList(c.as_ptr());
        let rv = pg_sys::makeRangeVarFromNameList(names);
        pg_sys::RangeVarGetRelidExtended(rv, pg_sys::NoLock as _, pg_sys::RVROption::RVR_MISSING_OK, None, std::ptr::null_mut())
    };
    (oid != Oid::INVALID).then_some(oid)
}

/// `schema.relation` of a relation, each part quoted where SQL needs it (as `quote_ident`
/// does), for splicing into SQL and for messages; None if it does not exist.
pub fn qualified_name(rel: Oid) -> Option<String> {
    // SAFETY: syscache look-ups returning palloc'd copies (or NULL for a missing relation).
    unsafe {
        let name = pg_sys::get_rel_name(rel);
        if name.is_null() {
            return None;
        }
        let nsp = pg_sys::get_namespace_name(pg_sys::get_rel_namespace(rel));
        if nsp.is_null() {
            return None;
        }
        let q = |p: *mut std::ffi::c_char| CStr::from_ptr(pg_sys::quote_identifier(p)).to_string_lossy().into_owned();
        Some(format!("{}.{}", q(nsp), q(name)))
    }
}
