//! The extension's own SQL: every internal query runs through here, read-only and under
//! `search_path = pg_catalog, pg_temp` ([`PinnedSearchPath`]). The strings themselves also
//! name every function, operator and type schema-qualified with exact argument types; the
//! test `tests/integration/test_internal_sql.py` keeps that rule for every SQL string in
//! `src/`, and that no other file opens SPI.
//!
//! Read-only because pgrx's `Spi::get_one*` run their query as a read-write statement, which
//! takes a transaction id: an ERROR on a hot standby ("cannot assign TransactionIds during
//! recovery") and a wasted xid on a primary.

use crate::security::PinnedSearchPath;
use pgrx::datum::{DatumWithOid, FromDatum, IntoDatum};
use pgrx::prelude::*;
use pgrx::spi::SpiClient;

/// The first column of the first row of a read-only query, or None (no row, NULL, error).
pub fn one<T: FromDatum + IntoDatum>(sql: &str, args: &[DatumWithOid<'_>]) -> Option<T> {
    let _path = PinnedSearchPath::new();
    Spi::connect(|c| c.select(sql, Some(1), args)?.first().get_one::<T>()).ok().flatten()
}

/// `Spi::connect` with the pinned search path, for queries that read several rows or open a
/// cursor (parsing and planning, where names are resolved, happen inside `f`).
pub fn connect<R>(f: impl FnOnce(&SpiClient<'_>) -> R) -> R {
    let _path = PinnedSearchPath::new();
    Spi::connect(|c| f(&c))
}
