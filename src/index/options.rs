//! Reloptions of an `l2v` index: `WITH (leaf_size = 47)`, rows per leaf page at build time.

use super::page::leaf_capacity;
use pgrx::pg_sys;
use std::cell::Cell;

/// A full page.
pub const DEFAULT_LEAF_SIZE: i32 = leaf_capacity() as i32;
pub const MIN_LEAF_SIZE: i32 = 4;

#[repr(C)]
pub struct Options {
    vl_len_: i32,
    pub leaf_size: i32,
}

thread_local! { static KIND: Cell<pg_sys::relopt_kind::Type> = const { Cell::new(0) }; }

/// Registers the reloption kind (from `_PG_init`).
pub fn init() {
    // SAFETY: called once from _PG_init, in the postmaster or a backend loading the
    // library, where registering reloption kinds is allowed; the strings are 'static.
    unsafe {
        let kind = pg_sys::add_reloption_kind();
        KIND.with(|k| k.set(kind));
        pg_sys::add_int_reloption(
            kind,
            c"leaf_size".as_ptr(),
            c"Rows per leaf page when the index is built (a leaf is one 8 kB page)".as_ptr(),
            DEFAULT_LEAF_SIZE,
            MIN_LEAF_SIZE,
            leaf_capacity() as i32,
            pg_sys::AccessExclusiveLock as i32,
        );
    }
}

/// # Safety
/// Called by PostgreSQL as `amoptions` with a reloptions datum.
#[pgrx::pg_guard]
pub unsafe extern "C-unwind" fn amoptions(reloptions: pg_sys::Datum, validate: bool) -> *mut pg_sys::bytea {
    let tab = [pg_sys::relopt_parse_elt {
        optname: c"leaf_size".as_ptr(),
        opttype: pg_sys::relopt_type::RELOPT_TYPE_INT,
        offset: std::mem::offset_of!(Options, leaf_size) as i32,
    }];
    // SAFETY: `tab` describes `Options` (offset_of) and lives across the call; the result is
    // palloc'd by build_reloptions.
    unsafe {
        pg_sys::build_reloptions(reloptions, validate, KIND.with(|k| k.get()), std::mem::size_of::<Options>(), tab.as_ptr(), 1)
            as *mut pg_sys::bytea
    }
}

/// `leaf_size` of an index relation.
///
/// # Safety
/// `index` is an open `l2v` index relation.
pub unsafe fn leaf_size(index: pg_sys::Relation) -> usize {
    // SAFETY: rd_options of an `l2v` index is null or the `Options` amoptions built.
    unsafe {
        let o = (*index).rd_options as *const Options;
        let v = if o.is_null() { DEFAULT_LEAF_SIZE } else { (*o).leaf_size };
        (v.max(MIN_LEAF_SIZE) as usize).min(leaf_capacity())
    }
}
