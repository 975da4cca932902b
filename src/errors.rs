//! Raising SQL ERRORs from Rust: every bad input ends here, as a clear message with an
//! SQLSTATE, never a crash.

use pgrx::pg_sys::panic::ErrorReport;
use pgrx::prelude::*;

pub fn raise(code: PgSqlErrorCode, msg: impl Into<String>) -> ! {
    ErrorReport::new(code, msg.into(), "laser2vec").report(PgLogLevel::ERROR);
    unreachable!("ERROR does not return")
}

pub fn raise_hint(code: PgSqlErrorCode, msg: impl Into<String>, hint: &str) -> ! {
    ErrorReport::new(code, msg.into(), "laser2vec").set_hint(hint).report(PgLogLevel::ERROR);
    unreachable!("ERROR does not return")
}

pub fn raise_detail(code: PgSqlErrorCode, msg: impl Into<String>, detail: impl Into<String>) -> ! {
    ErrorReport::new(code, msg.into(), "laser2vec").set_detail(detail.into()).report(PgLogLevel::ERROR);
    unreachable!("ERROR does not return")
}

/// An `l2v-core` result, or an ERROR with its message.
pub fn check<T>(r: l2v_core::Result<T>) -> T {
    r.unwrap_or_else(|e| raise(PgSqlErrorCode::ERRCODE_INVALID_PARAMETER_VALUE, e.to_string()))
}
