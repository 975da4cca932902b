//! Whose rights and which names: the two guards every internal query and every evaluation
//! of a user's expression runs under (docs/privileges.md, "Threat model").
//!
//! - [`PinnedSearchPath`]: `search_path = pg_catalog, pg_temp` for the guard's life, so
//!   names in the extension's own SQL cannot resolve to objects a caller's `search_path`
//!   put first (an exact-type `quote_ident(name)` or `=(oid, regclass)` in a schema of
//!   theirs). Functions and operators are never looked up in `pg_temp`, so with this path
//!   only `pg_catalog` supplies them.
//! - [`AsTableOwner`]: runs a block as a table's owner in a security-restricted operation,
//!   with the pinned path, as amcheck and CREATE INDEX do before they evaluate an index's
//!   expressions or predicate: those are code the owner wrote, and must never run with the
//!   rights of whoever called us (a superuser, say).
//!
//! Both undo themselves on drop. When a PostgreSQL ERROR unwinds through them, the
//! (sub)transaction abort also pops the GUC nest level and restores the user id, so undoing
//! twice is avoided by skipping the GUC pop while panicking.

use pgrx::pg_sys;

const SAFE_SEARCH_PATH: &std::ffi::CStr = c"pg_catalog, pg_temp";

/// Settings changed until dropped, in a GUC nest level of their own (as a function's `SET`
/// clause makes one).
pub struct GucScope {
    level: i32,
}

impl GucScope {
    pub fn set(settings: &[(&std::ffi::CStr, &std::ffi::CStr)]) -> Self {
        // SAFETY: NewGUCNestLevel and set_config_option are plain calls of the GUC machinery
        // inside a transaction (every SQL-callable function and index AM callback runs in
        // one); GUC_ACTION_SAVE makes each value local to the nest level popped in Drop.
        unsafe {
            let level = pg_sys::NewGUCNestLevel();
            for (name, value) in settings {
                pg_sys::set_config_option(
                    name.as_ptr(),
                    value.as_ptr(),
                    pg_sys::GucContext::PGC_USERSET,
                    pg_sys::GucSource::PGC_S_SESSION,
                    pg_sys::GucAction::GUC_ACTION_SAVE,
                    true,
                    0,
                    false,
                );
            }
            GucScope { level }
        }
    }
}

impl Drop for GucScope {
    fn drop(&mut self) {
        if std::thread::panicking() {
            return; // an ERROR is unwinding: the transaction abort pops the level
        }
        // SAFETY: pops exactly the level this guard pushed (guards nest lexically).
        unsafe { pg_sys::AtEOXact_GUC(true, self.level) }
    }
}

/// `search_path = pg_catalog, pg_temp` until dropped.
pub struct PinnedSearchPath(#[allow(dead_code)] GucScope);

impl PinnedSearchPath {
    pub fn new() -> Self {
        PinnedSearchPath(GucScope::set(&[(c"search_path", SAFE_SEARCH_PATH)]))
    }
}

/// The table owner's rights, a security-restricted operation and the pinned search path,
/// until dropped.
pub struct AsTableOwner {
    saved_user: pg_sys::Oid,
    saved_context: i32,
    _path: PinnedSearchPath,
}

impl AsTableOwner {
    pub fn enter(owner: pg_sys::Oid) -> Self {
        let (mut saved_user, mut saved_context) = (pg_sys::Oid::INVALID, 0i32);
        // SAFETY: Get/SetUserIdAndSecContext only read and write the backend's current user
        // and security context; SECURITY_RESTRICTED_OPERATION forbids the owner's code to
        // change session state (SET ROLE, temp objects, ...) that could outlive the block.
        unsafe {
            pg_sys::GetUserIdAndSecContext(&mut saved_user, &mut saved_context);
            pg_sys::SetUserIdAndSecContext(owner, saved_context | pg_sys::SECURITY_RESTRICTED_OPERATION as i32);
        }
        AsTableOwner { saved_user, saved_context, _path: PinnedSearchPath::new() }
    }
}

impl Drop for AsTableOwner {
    fn drop(&mut self) {
        // SAFETY: restores what `enter` saved; harmless if an abort restores it again.
        unsafe { pg_sys::SetUserIdAndSecContext(self.saved_user, self.saved_context) }
        // `_path` drops after this body: its nest level was pushed after the switch, so it is
        // popped (outside a panic) before anything runs as the caller again.
    }
}
