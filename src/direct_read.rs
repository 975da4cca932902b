//! `l2v_topk`'s direct read of a collection (issue 12 item 5): the table's rows through the
//! table access method (a sequential scan under the statement's snapshot) or through its
//! `l2v` index (`index_beginscan` with `<~> q` as the ordering key, Algorithm 1 of
//! `src/index/scan.rs`), without planning an SQL query or copying rows into SPI tuple
//! tables. Reading a row through SPI cost more than scoring it.
//!
//! It sees what `SELECT id, embedding FROM collection` would: the active snapshot, the same
//! privilege check (SELECT on the table, else on both columns; USAGE on its schema, which
//! naming it in a query needs), AccessShareLock. Where a SELECT would do more than read
//! this one relation — row-level security policies that apply to the caller, inheritance
//! children, a materialized view not yet populated (an ERROR), a security module's
//! permission hook — or the catalog no longer matches the registration, [`DirectRead::open`]
//! returns None and `l2v_topk` reads through SQL as before, which does all of that.

use crate::types::L2vEmbedding;
use l2v_core::embedding::{Embedding, DIM};
use pgrx::pg_sys;
use pgrx::IntoDatum;
use std::ffi::CString;

const LOCK: pg_sys::LOCKMODE = pg_sys::AccessShareLock as pg_sys::LOCKMODE;

/// Rows between interrupt checks of a sequential read.
const INTERRUPT_EVERY: usize = 4096;

/// The collection's table, open and locked, with where its two columns are.
pub(crate) struct DirectRead {
    rel: pg_sys::Relation,
    id_attnum: i32,
    id_type: pg_sys::Oid,
    emb_attnum: i32,
}

impl DirectRead {
    /// The table `oid` opened for a direct read of columns `id_column` and
    /// `embedding_column`, or None where reading it through SQL is needed (see the module
    /// notes). An ERROR, as the SELECT would raise it, when the caller may not read them.
    pub(crate) fn open(oid: pg_sys::Oid, id_column: &str, embedding_column: &str) -> Option<DirectRead> {
        let (id_name, emb_name) = (CString::new(id_column).ok()?, CString::new(embedding_column).ok()?);
        // SAFETY: plain catalog and relcache calls inside the calling statement's
        // transaction; the relation is opened with a lock and closed by `Drop` (or released
        // by the transaction's abort if an ERROR comes first).
        unsafe {
            // A security module (sepgsql) checks a query's permissions through this hook:
            // only an SQL query consults it.
            if std::ptr::addr_of!(pg_sys::ExecutorCheckPerms_hook).read().is_some() {
                return None;
            }
            // The scans read under the statement's snapshot: without one (never inside a
            // query), SQL takes its own.
            if !pg_sys::ActiveSnapshotSet() {
                return None;
            }
            let rel = pg_sys::try_table_open(oid, LOCK);
            if rel.is_null() {
                return None; // dropped meanwhile: the SQL read reports it
            }
            let mut read = DirectRead { rel, id_attnum: 0, id_type: pg_sys::InvalidOid, emb_attnum: 0 };
            let form = &*(*rel).rd_rel;
            let kind = form.relkind as u8;
            if !(kind == pg_sys::RELKIND_RELATION || kind == pg_sys::RELKIND_MATVIEW) || form.relhassubclass || !form.relispopulated {
                return None;
            }
            let id_attnum = pg_sys::get_attnum(oid, id_name.as_ptr());
            let emb_attnum = pg_sys::get_attnum(oid, emb_name.as_ptr());
            if id_attnum <= 0 || emb_attnum <= 0 {
                return None;
            }
            let id_type = pg_sys::get_atttype(oid, id_attnum);
            if ![pg_sys::INT8OID, pg_sys::INT4OID, pg_sys::INT2OID].contains(&id_type)
                || pg_sys::get_atttype(oid, emb_attnum) != crate::catalog::embedding_type_oid()
            {
                return None;
            }
            check_select(oid, form.relnamespace, kind, &[id_attnum, emb_attnum]);
            // Policies that apply to the caller (RLS_ENABLED) are applied by the SQL read;
            // with row_security = off and policies that would apply, this raises the same
            // ERROR the SELECT would.
            if pg_sys::check_enable_rls(oid, pg_sys::InvalidOid, false) == pg_sys::CheckEnableRlsResult::RLS_ENABLED as i32 {
                return None;
            }
            (read.id_attnum, read.id_type, read.emb_attnum) = (id_attnum as i32, id_type, emb_attnum as i32);
            Some(read)
        }
    }

    /// A sequential read of every row under the active snapshot, in batches.
    pub(crate) fn rows(&self) -> HeapRows<'_> {
        // SAFETY: the relation is open and locked for `self`'s life, which bounds the scan's
        // and the slot's (`HeapRows` borrows `self`); the active snapshot is the calling
        // statement's, pushed for at least as long as this function call runs.
        unsafe {
            let scan = pg_sys::table_beginscan(self.rel, pg_sys::GetActiveSnapshot(), 0, std::ptr::null_mut());
            let slot = pg_sys::table_slot_create(self.rel, std::ptr::null_mut());
            HeapRows { read: self, scan, slot, done: false }
        }
    }

    /// The id and embedding of the tuple in `slot`, None if either is NULL.
    ///
    /// # Safety
    /// `slot` holds a tuple of this relation.
    unsafe fn row(&self, slot: *mut pg_sys::TupleTableSlot) -> Option<(i64, Embedding)> {
        // SAFETY: attribute numbers were checked against the catalog under our lock; an
        // l2v_embedding datum is a pointer to exactly DIM float4 (fixed length, never
        // toasted), valid while the slot holds the tuple, and copied out here.
        unsafe {
            let mut null = false;
            let id = pg_sys::slot_getattr(slot, self.id_attnum, &mut null);
            if null {
                return None;
            }
            let id = match self.id_type {
                pg_sys::INT8OID => id.value() as i64,
                pg_sys::INT4OID => id.value() as i32 as i64,
                _ => id.value() as i16 as i64,
            };
            let e = pg_sys::slot_getattr(slot, self.emb_attnum, &mut null);
            if null || e.is_null() {
                return None;
            }
            Some((id, Embedding(std::ptr::read_unaligned(e.cast_mut_ptr::<[f32; DIM]>()))))
        }
    }

    /// The rows of `index` (an `l2v` index of this table, on the embedding column) best
    /// first under the active snapshot, handed to `take` until it returns false: the
    /// index's own ordered scan, as `ORDER BY embedding <~> query` runs it, without the
    /// planner. None (nothing read) if the index cannot be opened or is not valid.
    pub(crate) fn ordered(&self, index: pg_sys::Oid, query: &L2vEmbedding, mut take: impl FnMut(i64, Embedding) -> bool) -> Option<()> {
        // SAFETY: the index is opened and locked like the table (closed on every return);
        // the scan, its ordering key (whose argument is a palloc'd copy of the query, alive
        // until the statement ends) and the slot are ended and dropped before it is closed;
        // `index_getnext_slot` returns only tuples visible to the snapshot.
        unsafe {
            let ix = pg_sys::try_index_open(index, LOCK);
            if ix.is_null() {
                return None;
            }
            // Checked again under the lock: the catalog query that chose it ran before.
            let ok = !(*ix).rd_index.is_null() && (*(*ix).rd_index).indisvalid && (*(*ix).rd_index).indrelid == (*self.rel).rd_id;
            if !ok {
                pg_sys::index_close(ix, LOCK);
                return None;
            }
            let scan = pg_sys::index_beginscan(self.rel, ix, pg_sys::GetActiveSnapshot(), 0, 1);
            // The ordering key as the executor builds it for `embedding <~> query`: strategy
            // 1 on column 1; the AM reads only its argument (no comparison function).
            let mut key: pg_sys::ScanKeyData = std::mem::zeroed();
            key.sk_attno = 1;
            key.sk_strategy = 1;
            key.sk_argument = query.into_datum().unwrap_or(pg_sys::Datum::from(0usize));
            pg_sys::index_rescan(scan, std::ptr::null_mut(), 0, &mut key, 1);
            let slot = pg_sys::table_slot_create(self.rel, std::ptr::null_mut());
            while pg_sys::index_getnext_slot(scan, pg_sys::ScanDirection::ForwardScanDirection, slot) {
                if let Some((id, e)) = self.row(slot) {
                    if !take(id, e) {
                        break;
                    }
                }
            }
            pg_sys::ExecDropSingleTupleTableSlot(slot);
            pg_sys::index_endscan(scan);
            pg_sys::index_close(ix, LOCK);
            Some(())
        }
    }
}

impl Drop for DirectRead {
    fn drop(&mut self) {
        if std::thread::panicking() {
            return; // an ERROR is unwinding: the abort releases the relation and its lock
        }
        // SAFETY: opened by `open` with this lock, closed once; no scan of it is left
        // (`HeapRows` borrows `self`, so it is dropped first).
        unsafe { pg_sys::table_close(self.rel, LOCK) }
    }
}

/// A sequential read in progress ([`DirectRead::rows`]).
pub(crate) struct HeapRows<'a> {
    read: &'a DirectRead,
    scan: pg_sys::TableScanDesc,
    slot: *mut pg_sys::TupleTableSlot,
    done: bool,
}

impl HeapRows<'_> {
    /// Appends rows (NULL ids and embeddings skipped) to `ids` and `rows` until they hold
    /// `want` or the table ends; whether any may remain.
    pub(crate) fn next_batch(&mut self, want: usize, ids: &mut Vec<i64>, rows: &mut Vec<Embedding>) -> bool {
        let mut since_check = 0;
        while !self.done && rows.len() < want {
            // SAFETY: scan and slot are live (dropped only with `self`) and of this relation.
            unsafe {
                if !pg_sys::table_scan_getnextslot(self.scan, pg_sys::ScanDirection::ForwardScanDirection, self.slot) {
                    self.done = true;
                    break;
                }
                if let Some((id, e)) = self.read.row(self.slot) {
                    ids.push(id);
                    rows.push(e);
                }
            }
            since_check += 1;
            if since_check == INTERRUPT_EVERY {
                since_check = 0;
                pg_sys::check_for_interrupts!();
            }
        }
        !self.done
    }
}

impl Drop for HeapRows<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            return; // the abort releases the scan's buffer pins and memory
        }
        // SAFETY: begun in `DirectRead::rows`, ended once, before the relation is closed.
        unsafe {
            pg_sys::ExecDropSingleTupleTableSlot(self.slot);
            pg_sys::table_endscan(self.scan);
        }
    }
}

/// What `SELECT <columns> FROM <schema>.<table>` checks before it reads: USAGE on the
/// schema (naming the table needs it), then SELECT on the table or, failing that, on every
/// column read (as the executor's permission check does); the same ERROR when one fails.
///
/// # Safety
/// `oid` is a relation this transaction has open.
unsafe fn check_select(oid: pg_sys::Oid, namespace: pg_sys::Oid, relkind: u8, columns: &[i16]) {
    // SAFETY: catalog look-ups; aclcheck_error raises (never returns) on a failed check.
    unsafe {
        let user = pg_sys::GetUserId();
        let select = pg_sys::ACL_SELECT as pg_sys::AclMode;
        if pg_sys::pg_namespace_aclcheck(namespace, user, pg_sys::ACL_USAGE as pg_sys::AclMode) != pg_sys::AclResult::ACLCHECK_OK {
            pg_sys::aclcheck_error(pg_sys::AclResult::ACLCHECK_NO_PRIV, pg_sys::ObjectType::OBJECT_SCHEMA, pg_sys::get_namespace_name(namespace));
        }
        if pg_sys::pg_class_aclcheck(oid, user, select) != pg_sys::AclResult::ACLCHECK_OK
            && !columns.iter().all(|a| pg_sys::pg_attribute_aclcheck(oid, *a, user, select) == pg_sys::AclResult::ACLCHECK_OK)
        {
            pg_sys::aclcheck_error(pg_sys::AclResult::ACLCHECK_NO_PRIV, pg_sys::get_relkind_objtype(relkind as std::ffi::c_char), pg_sys::get_rel_name(oid));
        }
    }
}
