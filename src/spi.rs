//! Read-only SPI lookups. pgrx's `Spi::get_one*` run their query as a read-write statement,
//! which takes a transaction id: an ERROR on a hot standby ("cannot assign TransactionIds
//! during recovery") and a wasted xid on a primary. Every catalog lookup goes through here.

use pgrx::datum::{DatumWithOid, FromDatum, IntoDatum};
use pgrx::prelude::*;

/// The first column of the first row of a read-only query, or None (no row, NULL, error).
pub fn one<T: FromDatum + IntoDatum>(sql: &str, args: &[DatumWithOid<'_>]) -> Option<T> {
    Spi::connect(|c| c.select(sql, Some(1), args)?.first().get_one::<T>()).ok().flatten()
}
