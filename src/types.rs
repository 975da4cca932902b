//! `l2v_embedding`: 32 × float4, fixed length, exactly 128 bytes on disk (no varlena
//! header), so a table of them is as dense as the paper's representation.

use l2v_core::embedding::{Embedding, BYTES, DIM};
use pgrx::callconv::{Arg, ArgAbi, BoxRet, FcInfo};
use pgrx::datum::Datum as FcxDatum;
use pgrx::nullable::Nullable;
use pgrx::pg_sys::{self, Datum, Oid};
use pgrx::prelude::*;
use crate::errors::{check, raise};
use pgrx::{FromDatum, IntoDatum};
use std::ffi::{CStr, CString};

#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(transparent)]
pub struct L2vEmbedding(pub Embedding);

pgrx::impl_sql_translatable!(L2vEmbedding, "l2v_embedding");

impl FromDatum for L2vEmbedding {
    unsafe fn from_polymorphic_datum(datum: Datum, is_null: bool, _typoid: Oid) -> Option<Self> {
        if is_null || datum.is_null() {
            return None;
        }
        // Pass-by-reference fixed-length datum: a pointer to 128 bytes, 4-byte aligned.
        let p = datum.cast_mut_ptr::<[f32; DIM]>();
        Some(L2vEmbedding(Embedding(unsafe { std::ptr::read_unaligned(p) })))
    }
}

impl IntoDatum for L2vEmbedding {
    fn into_datum(self) -> Option<Datum> {
        unsafe {
            let p = pg_sys::palloc(BYTES) as *mut [f32; DIM];
            std::ptr::write(p, self.0 .0);
            Some(Datum::from(p))
        }
    }
    fn type_oid() -> Oid {
        crate::catalog::embedding_type_oid()
    }
}

unsafe impl<'fcx> ArgAbi<'fcx> for L2vEmbedding {
    unsafe fn unbox_arg_unchecked(arg: Arg<'_, 'fcx>) -> Self {
        let index = arg.index();
        unsafe { arg.unbox_arg_using_from_datum().unwrap_or_else(|| panic!("argument {index} must not be null")) }
    }
    unsafe fn unbox_nullable_arg(arg: Arg<'_, 'fcx>) -> Nullable<Self> {
        unsafe { arg.unbox_arg_using_from_datum().into() }
    }
}

unsafe impl BoxRet for L2vEmbedding {
    unsafe fn box_into<'fcx>(self, fcinfo: &mut FcInfo<'fcx>) -> FcxDatum<'fcx> {
        match self.into_datum() {
            Some(d) => unsafe { fcinfo.return_raw_datum(d) },
            None => fcinfo.return_null(),
        }
    }
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_shell"])]
fn l2v_embedding_in(input: &CStr) -> L2vEmbedding {
    let text = input.to_str().unwrap_or_else(|_| error!("invalid l2v_embedding: not valid UTF-8"));
    match Embedding::parse(text) {
        Ok(e) => L2vEmbedding(e),
        Err(e) => raise(PgSqlErrorCode::ERRCODE_INVALID_TEXT_REPRESENTATION, e.to_string()),
    }
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_shell"])]
fn l2v_embedding_out(e: L2vEmbedding) -> CString {
    CString::new(e.0.to_text()).expect("no NUL in numbers")
}

/// Binary form: 32 float4 in network byte order, as `real[]`'s elements are sent.
#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_shell"])]
fn l2v_embedding_recv(mut internal: pgrx::datum::Internal) -> L2vEmbedding {
    let buf = unsafe { internal.get_mut::<pg_sys::StringInfoData>() }.unwrap_or_else(|| error!("l2v_embedding_recv: no buffer"));
    let mut v = [0f32; DIM];
    for x in v.iter_mut() {
        *x = f32::from_bits(unsafe { pg_sys::pq_getmsgint(buf, 4) });
    }
    L2vEmbedding(check(Embedding::from_slice(&v)))
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_shell"])]
fn l2v_embedding_send(e: L2vEmbedding) -> Vec<u8> {
    let mut out = Vec::with_capacity(BYTES);
    for x in e.0 .0 {
        out.extend_from_slice(&x.to_bits().to_be_bytes());
    }
    out
}

/// An array element type the extension reads as numbers: `real`, `double precision`,
/// `integer`, `numeric` (one implementation for every array a scan or an embedding comes in).
pub trait Element: pgrx::datum::UnboxDatum {
    fn number(x: Self::As<'_>) -> f64;
}
impl Element for f32 {
    fn number(x: f32) -> f64 {
        x as f64
    }
}
impl Element for f64 {
    fn number(x: f64) -> f64 {
        x
    }
}
impl Element for i32 {
    fn number(x: i32) -> f64 {
        x as f64
    }
}
impl Element for pgrx::AnyNumeric {
    fn number(x: pgrx::AnyNumeric) -> f64 {
        // NaN stays NaN (refused by the caller); beyond float8's range is an ERROR.
        f64::try_from(x).unwrap_or_else(|e| raise(PgSqlErrorCode::ERRCODE_NUMERIC_VALUE_OUT_OF_RANGE, format!("invalid number: {e}")))
    }
}

/// The elements of a one-dimensional array whose subscripts start at 1 (what `'{…}'` and
/// `ARRAY[…]` make), as float8. A 2-D array or one with other subscripts is an ERROR naming
/// `what`: reading it flat would silently reorder or misplace its elements.
pub fn vector_of<T: Element>(a: pgrx::datum::Array<'_, T>, what: &str) -> Vec<Option<f64>> {
    let v: Vec<Option<f64>> = a.iter().map(|x| x.map(T::number)).collect();
    let p = a.into_array_type();
    // SAFETY: `p` is the detoasted ArrayType the Array wrapped; its header is followed by
    // `ndim` dimensions and then `ndim` lower bounds (ARR_DIMS, ARR_LBOUND).
    let (ndim, lbound) = unsafe {
        let ndim = (*p).ndim;
        let dims = (p as *const u8).add(std::mem::size_of::<pg_sys::ArrayType>()) as *const i32;
        (ndim, if ndim > 0 { std::ptr::read_unaligned(dims.add(ndim as usize)) } else { 1 })
    };
    if ndim > 1 {
        raise(PgSqlErrorCode::ERRCODE_ARRAY_ELEMENT_ERROR, format!("{what} must be a one-dimensional array, not one of {ndim} dimensions"));
    }
    if lbound != 1 {
        raise(PgSqlErrorCode::ERRCODE_ARRAY_ELEMENT_ERROR, format!("{what} must be an array whose subscripts start at 1, not at {lbound}"));
    }
    v
}

/// An embedding from an array of numbers, whatever their SQL type (the casts below).
fn embedding_of<T: Element>(a: pgrx::datum::Array<'_, T>) -> L2vEmbedding {
    let v: Vec<f32> = vector_of(a, "an embedding")
        .into_iter()
        .enumerate()
        .map(|(i, x)| x.unwrap_or_else(|| error!("invalid embedding: element {} is NULL", i + 1)) as f32)
        .collect();
    L2vEmbedding(check(Embedding::from_slice(&v)))
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_embedding_from_array(a: pgrx::datum::Array<'_, f32>) -> L2vEmbedding {
    embedding_of(a)
}

/// `double precision[]` (what drivers send for a list of floats) → embedding.
#[pg_extern(immutable, strict, parallel_safe, name = "l2v_embedding_from_array", requires = ["l2v_embedding_type"])]
fn l2v_embedding_from_float8_array(a: pgrx::datum::Array<'_, f64>) -> L2vEmbedding {
    embedding_of(a)
}

#[pg_extern(immutable, strict, parallel_safe, name = "l2v_embedding_from_array", requires = ["l2v_embedding_type"])]
fn l2v_embedding_from_numeric_array(a: pgrx::datum::Array<'_, pgrx::AnyNumeric>) -> L2vEmbedding {
    embedding_of(a)
}

#[pg_extern(immutable, strict, parallel_safe, name = "l2v_embedding_from_array", requires = ["l2v_embedding_type"])]
fn l2v_embedding_from_int4_array(a: pgrx::datum::Array<'_, i32>) -> L2vEmbedding {
    embedding_of(a)
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_embedding_to_array(e: L2vEmbedding) -> Vec<f32> {
    e.0 .0.to_vec()
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_embedding_eq(a: L2vEmbedding, b: L2vEmbedding) -> bool {
    a.0 .0 == b.0 .0
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_embedding_ne(a: L2vEmbedding, b: L2vEmbedding) -> bool {
    a.0 .0 != b.0 .0
}

/// A total order of embeddings (component by component), for btree: sorting, DISTINCT,
/// GROUP BY, UNIQUE. It says nothing about similarity. Components are finite (checked at
/// input), and -0 equals 0 as under `=`.
fn order(a: &L2vEmbedding, b: &L2vEmbedding) -> std::cmp::Ordering {
    for (x, y) in a.0 .0.iter().zip(b.0 .0.iter()) {
        match x.partial_cmp(y) {
            Some(std::cmp::Ordering::Equal) | None => continue,
            Some(o) => return o,
        }
    }
    std::cmp::Ordering::Equal
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_embedding_cmp(a: L2vEmbedding, b: L2vEmbedding) -> i32 {
    order(&a, &b) as i32
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_embedding_lt(a: L2vEmbedding, b: L2vEmbedding) -> bool {
    order(&a, &b).is_lt()
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_embedding_le(a: L2vEmbedding, b: L2vEmbedding) -> bool {
    order(&a, &b).is_le()
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_embedding_gt(a: L2vEmbedding, b: L2vEmbedding) -> bool {
    order(&a, &b).is_gt()
}

#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_embedding_ge(a: L2vEmbedding, b: L2vEmbedding) -> bool {
    order(&a, &b).is_ge()
}

/// Hash consistent with `=` (-0 and 0 hash alike), for hash aggregation, DISTINCT and hash
/// indexes: FNV-1a over the components' bits, then a final mix.
#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_embedding_hash(e: L2vEmbedding) -> i32 {
    let mut h: u32 = 0x811c_9dc5;
    for x in e.0 .0 {
        let bits = if x == 0.0 { 0u32 } else { x.to_bits() };
        for b in bits.to_le_bytes() {
            h ^= b as u32;
            h = h.wrapping_mul(0x0100_0193);
        }
    }
    h ^= h >> 16;
    h = h.wrapping_mul(0x85eb_ca6b);
    h ^= h >> 13;
    h as i32
}

/// Euclidean distance between embeddings: what a generic vector index would rank by
/// (the paper's ε-graph is built with it).
#[pg_extern(immutable, strict, parallel_safe, requires = ["l2v_embedding_type"])]
fn l2v_l2_distance(a: L2vEmbedding, b: L2vEmbedding) -> f32 {
    a.0.l2(&b.0)
}

extension_sql!(
    "CREATE TYPE l2v_embedding; -- shell, completed below once its I/O functions exist\n",
    name = "l2v_embedding_shell",
    bootstrap
);

extension_sql!(
    r#"
CREATE TYPE l2v_embedding (
    INPUT = l2v_embedding_in,
    OUTPUT = l2v_embedding_out,
    RECEIVE = l2v_embedding_recv,
    SEND = l2v_embedding_send,
    INTERNALLENGTH = 128,
    ALIGNMENT = int4,
    STORAGE = plain
);
COMMENT ON TYPE l2v_embedding IS 'Laser2Vec embedding of a 2D laser scan: 32 float4, 128 bytes';
"#,
    name = "l2v_embedding_type",
    requires = [l2v_embedding_in, l2v_embedding_out, l2v_embedding_recv, l2v_embedding_send]
);

extension_sql!(
    r#"
CREATE CAST (real[] AS l2v_embedding) WITH FUNCTION l2v_embedding_from_array(real[]) AS ASSIGNMENT;
CREATE CAST (l2v_embedding AS real[]) WITH FUNCTION l2v_embedding_to_array(l2v_embedding) AS ASSIGNMENT;
-- HASHES: l2v_embedding_hash agrees with = (-0 and 0 hash alike; NaN is refused at input).
-- MERGES: = is the equality of l2v_embedding_btree_ops, whose order (l2v_embedding_cmp) is
-- total and calls two embeddings equal exactly when = does. So hash and merge joins on
-- embeddings give the nested loop's answer.
CREATE OPERATOR = (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_embedding_eq,
    COMMUTATOR = =, NEGATOR = <>, RESTRICT = eqsel, JOIN = eqjoinsel, HASHES, MERGES
);
CREATE OPERATOR <> (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_embedding_ne,
    COMMUTATOR = <>, NEGATOR = =, RESTRICT = neqsel, JOIN = neqjoinsel
);
CREATE OPERATOR <-> (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_l2_distance, COMMUTATOR = <->
);
"#,
    name = "l2v_embedding_operators",
    requires = [l2v_embedding_from_array, l2v_embedding_to_array, l2v_embedding_eq, l2v_embedding_ne, l2v_l2_distance]
);

extension_sql!(
    r#"
CREATE CAST (double precision[] AS l2v_embedding) WITH FUNCTION l2v_embedding_from_array(double precision[]) AS ASSIGNMENT;
CREATE CAST (numeric[] AS l2v_embedding) WITH FUNCTION l2v_embedding_from_array(numeric[]) AS ASSIGNMENT;
CREATE CAST (integer[] AS l2v_embedding) WITH FUNCTION l2v_embedding_from_array(integer[]) AS ASSIGNMENT;
CREATE OPERATOR < (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_embedding_lt,
    COMMUTATOR = >, NEGATOR = >=, RESTRICT = scalarltsel, JOIN = scalarltjoinsel
);
CREATE OPERATOR <= (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_embedding_le,
    COMMUTATOR = >=, NEGATOR = >, RESTRICT = scalarlesel, JOIN = scalarlejoinsel
);
CREATE OPERATOR > (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_embedding_gt,
    COMMUTATOR = <, NEGATOR = <=, RESTRICT = scalargtsel, JOIN = scalargtjoinsel
);
CREATE OPERATOR >= (
    LEFTARG = l2v_embedding, RIGHTARG = l2v_embedding, FUNCTION = l2v_embedding_ge,
    COMMUTATOR = <=, NEGATOR = <, RESTRICT = scalargesel, JOIN = scalargejoinsel
);
CREATE OPERATOR CLASS l2v_embedding_btree_ops DEFAULT FOR TYPE l2v_embedding USING btree AS
    OPERATOR 1 <, OPERATOR 2 <=, OPERATOR 3 =, OPERATOR 4 >=, OPERATOR 5 >,
    FUNCTION 1 l2v_embedding_cmp(l2v_embedding, l2v_embedding);
CREATE OPERATOR CLASS l2v_embedding_hash_ops DEFAULT FOR TYPE l2v_embedding USING hash AS
    OPERATOR 1 =,
    FUNCTION 1 l2v_embedding_hash(l2v_embedding);
"#,
    name = "l2v_embedding_order",
    requires = [
        "l2v_embedding_operators",
        l2v_embedding_from_float8_array,
        l2v_embedding_from_numeric_array,
        l2v_embedding_from_int4_array,
        l2v_embedding_cmp,
        l2v_embedding_lt,
        l2v_embedding_le,
        l2v_embedding_gt,
        l2v_embedding_ge,
        l2v_embedding_hash
    ]
);
