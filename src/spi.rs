//! The extension's own SQL: every internal query runs through here, read-only and under
//! `search_path = pg_catalog, pg_temp` ([`PinnedSearchPath`]). The strings themselves also
//! name every function, operator and type schema-qualified with exact argument types; the
//! test `tests/integration/test_internal_sql.py` keeps that rule for every SQL string in
//! `src/`, and that no other file opens SPI.
//!
//! Read-only means SPI's `read_only = true`, always, like PL/pgSQL in a STABLE function:
//! the query runs on the calling statement's snapshot, with no `CommandCounterIncrement`.
//! pgrx's own `select` / `open_cursor` pass `read_only` only while the transaction has no
//! transaction id; once it has one (a `CREATE TABLE AS`, or any earlier write in the
//! transaction) they run the query read-write, and a read-write SPI statement increments the
//! command counter, which PostgreSQL refuses in a parallel-mode leader ("cannot start commands
//! during a parallel operation"): `CREATE TEMP TABLE a AS SELECT * FROM l2v_topk((SELECT
//! embedding FROM t WHERE id = 1), 200)` failed whenever the subquery got a parallel plan.
//! Also, pgrx's `Spi::get_one*` run their query as a read-write statement, which takes a
//! transaction id: an ERROR on a hot standby ("cannot assign TransactionIds during
//! recovery") and a wasted xid on a primary.

use crate::security::PinnedSearchPath;
use pgrx::datum::{DatumWithOid, FromDatum, IntoDatum};
use pgrx::pg_sys;
use pgrx::prelude::*;
use pgrx::spi::{SpiClient, SpiCursor, SpiResult, SpiTupleTable};
use std::ffi::{CStr, CString};

/// An SPI connection whose every statement is read-only (SPI `read_only = true`).
pub struct Reader<'a, 'conn>(&'a SpiClient<'conn>);

/// SPI's form of query arguments: their values and NULL flags (`'n'` for NULL).
fn datums(args: &[DatumWithOid<'_>]) -> (Vec<pg_sys::Datum>, Vec<std::os::raw::c_char>) {
    args.iter()
        .map(|a| (a.datum().map_or(pg_sys::Datum::from(0usize), |d| d.sans_lifetime()), if a.datum().is_some() { b' ' } else { b'n' } as std::os::raw::c_char))
        .unzip()
}

impl<'conn> Reader<'_, 'conn> {
    /// A cursor over a read-only query (`$1`, `$2`, ... bound to `args`).
    pub fn open_cursor(&self, sql: &str, args: &[DatumWithOid<'_>]) -> SpiResult<SpiCursor<'conn>> {
        let cmd = CString::new(sql).unwrap_or_else(|_| error!("internal query holds NUL"));
        let mut types: Vec<pg_sys::Oid> = args.iter().map(|a| a.oid()).collect();
        let (mut values, nulls) = datums(args);
        // SAFETY: SPI is connected (a Reader exists only inside `connect`); the three arrays
        // have `args.len()` entries and outlive the call (SPI copies the values into the
        // portal); a NULL name lets PostgreSQL name the portal. SPI_cursor_open_with_args
        // raises an ERROR rather than return NULL.
        let portal = unsafe {
            pg_sys::SPI_cursor_open_with_args(
                std::ptr::null(),
                cmd.as_ptr(),
                args.len() as i32,
                types.as_mut_ptr(),
                values.as_mut_ptr(),
                nulls.as_ptr(),
                true, // read_only: never CommandCounterIncrement (refused in parallel mode)
                0,
            )
        };
        self.cursor_of(portal)
    }

    /// A cursor over a kept plan's query (`args` in its parameters' order and types).
    fn open_kept(&self, plan: &KeptPlan, args: &[DatumWithOid<'_>]) -> SpiResult<SpiCursor<'conn>> {
        if args.len() != plan.1 {
            error!("internal query takes {} arguments, given {}", plan.1, args.len());
        }
        let (mut values, nulls) = datums(args);
        // SAFETY: SPI is connected (inside `connect`); the plan is valid (SPI_keepplan) and
        // takes `args.len()` parameters, whose arrays outlive the call (SPI copies the values
        // into the portal); a NULL name lets PostgreSQL name the portal. SPI_cursor_open
        // raises an ERROR rather than return NULL.
        let portal = unsafe { pg_sys::SPI_cursor_open(std::ptr::null(), plan.0.as_ptr(), values.as_mut_ptr(), nulls.as_ptr(), true) };
        self.cursor_of(portal)
    }

    fn cursor_of(&self, portal: pg_sys::Portal) -> SpiResult<SpiCursor<'conn>> {
        // SAFETY: `portal` is the live portal just opened; its name is a NUL-terminated string
        // PostgreSQL allocated with it.
        let name = unsafe { CStr::from_ptr((*portal).name) }.to_string_lossy().into_owned();
        self.0.find_cursor(&name)
    }

    /// Up to `limit` rows (all when None) of a read-only query, handed to `f`.
    pub fn select<R>(
        &self,
        sql: &str,
        limit: Option<i64>,
        args: &[DatumWithOid<'_>],
        f: impl FnOnce(SpiTupleTable<'_>) -> SpiResult<R>,
    ) -> SpiResult<R> {
        let mut cursor = self.open_cursor(sql, args)?;
        let table = cursor.fetch(limit.unwrap_or(i64::MAX) as _)?;
        f(table)
    }
}

/// The first column of the first row of a read-only query, or None (no row, NULL, error).
pub fn one<T: FromDatum + IntoDatum>(sql: &str, args: &[DatumWithOid<'_>]) -> Option<T> {
    let _path = PinnedSearchPath::new();
    Spi::connect(|c| Reader(&c).select(sql, Some(1), args, |t| if t.is_empty() { Ok(None) } else { t.first().get_one::<T>() }))
        .ok()
        .flatten()
}

/// A read-only query parsed and planned once, kept for the backend's life (SPI_keepplan),
/// for a query that runs at every planning of a user's statement (the model check of
/// `src/model_check.rs`), where parsing and planning it cost more than running it.
/// PostgreSQL replans a kept plan when a table it reads is altered, and under the search
/// path in force then, which [`KeptPlan::one`] pins as at parse time.
pub struct KeptPlan(std::ptr::NonNull<pg_sys::_SPI_plan>, usize);

impl KeptPlan {
    /// Plans `sql`, whose parameters `$1`, `$2`, ... have the types `types`.
    pub fn new(sql: &str, types: &[pg_sys::Oid]) -> KeptPlan {
        let _path = PinnedSearchPath::new();
        let cmd = CString::new(sql).unwrap_or_else(|_| error!("internal query holds NUL"));
        let mut types = types.to_vec();
        Spi::connect(|_c| {
            // SAFETY: SPI is connected; `types` has as many entries as the count given.
            // SPI_prepare raises an ERROR for a query that does not parse, and returns NULL
            // only for bad arguments; SPI_keepplan moves the plan out of SPI's memory.
            unsafe {
                let plan = pg_sys::SPI_prepare(cmd.as_ptr(), types.len() as i32, types.as_mut_ptr());
                let Some(plan) = std::ptr::NonNull::new(plan) else { error!("internal query could not be prepared") };
                if pg_sys::SPI_keepplan(plan.as_ptr()) != 0 {
                    error!("internal query plan could not be kept");
                }
                KeptPlan(plan, types.len())
            }
        })
    }

    /// The first column of its first row for `args`, or None (no row, NULL, error).
    pub fn one<T: FromDatum + IntoDatum>(&self, args: &[DatumWithOid<'_>]) -> Option<T> {
        let _path = PinnedSearchPath::new();
        Spi::connect(|c| {
            let mut cursor = Reader(&c).open_kept(self, args)?;
            let t = cursor.fetch(1)?;
            if t.is_empty() { Ok(None) } else { t.first().get_one::<T>() }
        })
        .ok()
        .flatten()
    }
}

/// `Spi::connect` with the pinned search path and read-only statements, for queries that
/// read several rows or open a cursor (parsing and planning, where names are resolved, happen
/// inside `f`).
pub fn connect<R>(f: impl FnOnce(&Reader<'_, '_>) -> R) -> R {
    let _path = PinnedSearchPath::new();
    // No JIT for the extension's own queries: simple projections, and the cursors have no
    // LIMIT, so they are planned for every row and their cost passes jit_above_cost; compiling
    // the plan was most of every l2v_topk call (perf of the backend: LLVM; tests/shard/bench.sh
    // at 100K rows: 125.4 ms with it, 25.7 without).
    let _jit = crate::security::GucScope::set(&[(c"jit", c"off")]);
    Spi::connect(|c| f(&Reader(&c)))
}
