//! On-disk layout of an `l2v` index and RAII guards for its buffers.
//!
//! Block 0 is the meta page. Every other block is a *leaf* page (items: heap TID, the
//! 128-byte embedding and the row's ε-graph neighbours as refs `block << 6 | slot`, see
//! `l2v_core::paged::make_ref`) or a *directory* page (items: a leaf's block number and its
//! bounding box lo[32], hi[32]); directory pages form a chain from the meta page.
//!
//! Line pointers of leaf pages are never moved (VACUUM marks them unused), so a ref keeps
//! naming the same slot; a ref to a slot reused later names another row of the same page,
//! which only changes the order of work, never an answer.
//!
//! Pages are read through [`PageRef`], a view borrowed from the [`Buf`] (pin + lock) that
//! holds the page, and changed through [`PageMut`], the image a [`Wal`] (Generic WAL record)
//! returns for a registered, exclusively locked `Buf`: the borrows make the compiler check
//! that no view outlives its buffer, that every `Buf` outlives the record registering it,
//! and that no image is used after `commit()`. A `Wal` dropped without commit (an ERROR
//! unwinding through Rust) aborts, leaving the pages untouched; a `Buf` dropped unlocks and
//! unpins. Raw page pointers stay inside this module; item reads are bounds-checked
//! ([`Slot`]), so a damaged page is an index-corruption ERROR ([`corrupt`]), never a wild read.

use l2v_core::embedding::DIM;
use l2v_core::kernel::{bf16_above, bf16_below, bf16_value};
use l2v_core::paged::MAX_DEGREE;
use pgrx::pg_sys;
use std::marker::PhantomData;
use std::mem::size_of;

pub const MAGIC: u32 = 0x4C32_5649; // "L2VI"
/// 2: leaf items carry ε-graph neighbours (laser2vec 0.2).
pub const VERSION: u32 = 3;
pub const META_BLKNO: pg_sys::BlockNumber = 0;
pub const INVALID_BLOCK: pg_sys::BlockNumber = pg_sys::InvalidBlockNumber;

pub const PAGE_META: u16 = 1;
pub const PAGE_LEAF: u16 = 2;
pub const PAGE_DIR: u16 = 3;
const PAGE_ID: u16 = 0x4C32;

/// Special space of every page.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct Opaque {
    pub next: pg_sys::BlockNumber,
    pub kind: u16,
    pub page_id: u16,
}

#[repr(C)]
#[derive(Clone, Copy)]
pub struct Meta {
    pub magic: u32,
    pub version: u32,
    pub dim: u32,
    pub leaf_size: u32,
    pub first_dir: pg_sys::BlockNumber,
    pub last_dir: pg_sys::BlockNumber,
    pub last_leaf: pg_sys::BlockNumber,
    pub n_leaves: u32,
    /// ε of the graph (from the model manifest at build; inserts link within it).
    pub epsilon: f32,
    pub _reserved: u32,
    /// Changes of the directory since the build: every WAL record that changes a directory
    /// page bumps it in the same record (insert), so a backend's cached directory is current
    /// exactly while it is unchanged (`directory::read`; format 3).
    pub dir_changes: u64,
    /// model_id (ASCII) of the model the index was built under, NUL-padded; all zeros in
    /// indexes built before 0.3.0 (the page's unused space is zero), read as "unknown".
    pub model_id: [u8; MODEL_ID_BYTES],
    /// The principal axes of the rows at build (`l2v_core::geometry::Axes`; the identity for
    /// an index built empty), along which the leaves were split and in which each leaf's
    /// `DirItem::key_lo`/`key_hi` box is kept (format 3).
    pub axes: [[f32; DIM]; DIM],
}

pub const MODEL_ID_BYTES: usize = 32;

impl Meta {
    pub fn set_model_id(&mut self, id: &str) {
        self.model_id = [0; MODEL_ID_BYTES];
        let b = id.as_bytes();
        let n = b.len().min(MODEL_ID_BYTES);
        self.model_id[..n].copy_from_slice(&b[..n]);
    }

    /// The recorded model_id; None for an index built before models were recorded.
    pub fn model_id(&self) -> Option<String> {
        let end = self.model_id.iter().position(|&c| c == 0).unwrap_or(MODEL_ID_BYTES);
        (end > 0).then(|| String::from_utf8_lossy(&self.model_id[..end]).into_owned())
    }
}

/// One indexed row. 168 bytes, a multiple of MAXALIGN.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct LeafItem {
    pub tid: pg_sys::ItemPointerData,
    pub _pad: u16,
    pub emb: [f32; DIM],
    /// Nearest first, `NO_REF`-padded.
    pub neighbours: [u32; MAX_DEGREE],
}

/// One leaf's directory entry. 392 bytes.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct DirItem {
    pub blkno: pg_sys::BlockNumber,
    pub _pad: u32,
    /// The box of the leaf's rows: what the certified bounds are computed from.
    pub lo: [f32; DIM],
    pub hi: [f32; DIM],
    /// The box of the rows in the meta page's axes, in bf16 rounded outward: the key of an
    /// anytime descent by distance (an order, not a certificate, so 128 bytes do).
    pub key_lo: [u16; DIM],
    pub key_hi: [u16; DIM],
}

impl DirItem {
    /// The entry of a leaf in block `blkno` holding the one row `e` (`at`: `e` in the axes).
    pub fn of_row(blkno: pg_sys::BlockNumber, e: &[f32; DIM], at: &[f32; DIM]) -> DirItem {
        DirItem { blkno, _pad: 0, lo: *e, hi: *e, key_lo: at.map(bf16_below), key_hi: at.map(bf16_above) }
    }

    /// Widens the boxes to hold the row `e` (`at`: `e` in the axes).
    pub fn widen(&mut self, e: &[f32; DIM], at: &[f32; DIM]) {
        for i in 0..DIM {
            self.lo[i] = self.lo[i].min(e[i]);
            self.hi[i] = self.hi[i].max(e[i]);
            if at[i] < bf16_value(self.key_lo[i]) {
                self.key_lo[i] = bf16_below(at[i]);
            }
            if at[i] > bf16_value(self.key_hi[i]) {
                self.key_hi[i] = bf16_above(at[i]);
            }
        }
    }

    /// Whether the row `e` (`at` in the axes) lies in both boxes.
    pub fn holds(&self, e: &[f32; DIM], at: &[f32; DIM]) -> bool {
        (0..DIM).all(|i| self.lo[i] <= e[i] && e[i] <= self.hi[i] && bf16_value(self.key_lo[i]) <= at[i] && at[i] <= bf16_value(self.key_hi[i]))
    }
}

/// A type stored as page items and read back from page bytes.
///
/// # Safety
/// `Copy` plain data without padding invariants: every bit pattern of its size is a valid
/// value (so a damaged page gives wrong numbers, never undefined behaviour).
pub unsafe trait OnPage: Copy {}
// SAFETY: integers and floats only (`ItemPointerData` is three u16s).
unsafe impl OnPage for LeafItem {}
// SAFETY: integers and floats only.
unsafe impl OnPage for DirItem {}

const _: () = assert!(size_of::<LeafItem>() == 168);
const _: () = assert!(leaf_capacity() <= l2v_core::paged::MAX_LEAF_ROWS);
const _: () = assert!(size_of::<DirItem>() == 392);
const _: () = assert!(size_of::<Meta>() + size_of::<pg_sys::PageHeaderData>() + size_of::<Opaque>() <= pg_sys::BLCKSZ as usize);

/// Rows a leaf page holds at most (line pointer included).
pub const fn leaf_capacity() -> usize {
    let usable = pg_sys::BLCKSZ as usize - size_of::<pg_sys::PageHeaderData>() - size_of::<Opaque>();
    usable / (size_of::<LeafItem>() + size_of::<pg_sys::ItemIdData>())
}

/// A pinned and locked buffer, released on drop.
pub struct Buf {
    buf: pg_sys::Buffer,
    exclusive: bool,
}

impl Buf {
    /// Reads block `blkno` of the main fork and locks it (`BUFFER_LOCK_SHARE` / `_EXCLUSIVE`).
    ///
    /// # Safety
    /// `rel` is an open, locked index relation and `blkno` one of its blocks.
    pub unsafe fn read(rel: pg_sys::Relation, blkno: pg_sys::BlockNumber, lock: u32) -> Buf {
        // SAFETY: the same contract.
        unsafe { Self::read_with(rel, blkno, lock, std::ptr::null_mut()) }
    }

    /// # Safety
    /// As [`Buf::read`]; `strategy` is null or a live access strategy.
    pub unsafe fn read_with(rel: pg_sys::Relation, blkno: pg_sys::BlockNumber, lock: u32, strategy: pg_sys::BufferAccessStrategy) -> Buf {
        // SAFETY: the caller's contract; ReadBufferExtended raises (never returns an invalid
        // buffer) for a block past the end.
        unsafe {
            let buf = pg_sys::ReadBufferExtended(rel, pg_sys::ForkNumber::MAIN_FORKNUM, blkno, pg_sys::ReadBufferMode::RBM_NORMAL, strategy);
            // From here the pin is ours: release it even if the lock call raises.
            let b = Buf { buf, exclusive: lock == pg_sys::BUFFER_LOCK_EXCLUSIVE };
            pg_sys::LockBuffer(buf, lock as i32);
            b
        }
    }

    /// As [`Buf::read`] with a share lock, trying `recent` first (the buffer this block was
    /// in when last read; `InvalidBuffer` for none): `ReadRecentBuffer` pins it without the
    /// buffer-table look-up when it still holds the block (~3 % of an anytime scan of 1M
    /// rows went to that look-up, perf). Sets `recent` to the buffer read.
    ///
    /// # Safety
    /// As [`Buf::read`]; `recent` is `InvalidBuffer` or a buffer `read_recent` returned in
    /// this backend (a shared buffer's number stays valid while the server runs, and
    /// `ReadRecentBuffer` checks it still holds this relation file's block before pinning).
    pub unsafe fn read_recent(rel: pg_sys::Relation, blkno: pg_sys::BlockNumber, recent: &std::cell::Cell<pg_sys::Buffer>) -> Buf {
        // SAFETY: the caller's contract. Temporary indexes (local buffers) take the plain
        // read: only shared buffers are measured and tested here.
        unsafe {
            let r = recent.get();
            let shared = (*(*rel).rd_rel).relpersistence != pg_sys::RELPERSISTENCE_TEMP as std::ffi::c_char;
            if shared && r > 0 && pg_sys::ReadRecentBuffer((*rel).rd_node, pg_sys::ForkNumber::MAIN_FORKNUM, blkno, r) {
                let b = Buf { buf: r, exclusive: false };
                // ReadRecentBuffer counts the hit in pgBufferUsage (EXPLAIN BUFFERS) but not
                // in the relation's statistics, which ReadBufferExtended would: count it
                // there (pgstat_count_buffer_read and _hit), so pg_statio_*_indexes stay
                // right.
                if (*rel).pgstat_info.is_null() && (*rel).pgstat_enabled {
                    pg_sys::pgstat_assoc_relation(rel);
                }
                if let Some(st) = (*rel).pgstat_info.as_mut() {
                    st.t_counts.t_blocks_fetched += 1;
                    st.t_counts.t_blocks_hit += 1;
                }
                pg_sys::LockBuffer(r, pg_sys::BUFFER_LOCK_SHARE as i32);
                return b;
            }
            let b = Self::read(rel, blkno, pg_sys::BUFFER_LOCK_SHARE);
            recent.set(if shared { b.buf } else { pg_sys::InvalidBuffer as pg_sys::Buffer });
            b
        }
    }

    /// A new block at the end of `fork`, exclusively locked.
    ///
    /// # Safety
    /// `rel` is an open index relation locked against concurrent DROP (any index lock).
    pub unsafe fn extend(rel: pg_sys::Relation, fork: pg_sys::ForkNumber::Type) -> Buf {
        // SAFETY: the caller's contract; the extension lock is released before the buffer
        // lock is taken, as PostgreSQL's own AMs do (no lock-order inversion with readers).
        unsafe {
            // Two backends extending at once must not get the same block.
            pg_sys::LockRelationForExtension(rel, pg_sys::ExclusiveLock as i32);
            let buf = pg_sys::ReadBufferExtended(rel, fork, pg_sys::InvalidBlockNumber, pg_sys::ReadBufferMode::RBM_NORMAL, std::ptr::null_mut());
            pg_sys::UnlockRelationForExtension(rel, pg_sys::ExclusiveLock as i32);
            let b = Buf { buf, exclusive: true };
            pg_sys::LockBuffer(buf, pg_sys::BUFFER_LOCK_EXCLUSIVE as i32);
            b
        }
    }

    pub fn blkno(&self) -> pg_sys::BlockNumber {
        // SAFETY: `self.buf` is a valid buffer we pin until drop.
        unsafe { pg_sys::BufferGetBlockNumber(self.buf) }
    }

    /// The page, to read for as long as this guard holds it.
    pub fn view(&self) -> PageRef<'_> {
        // SAFETY: `self.buf` is pinned and locked for our lifetime, so its page stays in
        // shared buffers and nobody changes it (a share lock) or only we do (exclusive).
        PageRef { page: unsafe { pg_sys::BufferGetPage(self.buf) }, _life: PhantomData }
    }
}

impl Drop for Buf {
    fn drop(&mut self) {
        // SAFETY: the pin and lock taken in `read_with`/`extend` are ours and released once, here.
        unsafe { pg_sys::UnlockReleaseBuffer(self.buf) }
    }
}

/// A read-only view of a page that stays pinned and locked for `'a` (a [`Buf`], or the
/// image of a [`PageMut`]). PostgreSQL verified the header when the block was read
/// (pd_lower ≤ pd_upper ≤ pd_special ≤ BLCKSZ); everything past it is checked here.
#[derive(Clone, Copy)]
pub struct PageRef<'a> {
    page: pg_sys::Page,
    _life: PhantomData<&'a ()>,
}

/// What line pointer `off` of a page holds.
pub enum Slot<T> {
    /// Unused (VACUUM freed it).
    Unused,
    Item(T),
    /// Not an item of this kind: the reason, for the corruption report.
    Damaged(String),
}

impl<'a> PageRef<'a> {
    fn header(&self) -> pg_sys::PageHeaderData {
        // SAFETY: every page starts with its header; the view's page is valid for 'a.
        unsafe { std::ptr::read(self.page as *const pg_sys::PageHeaderData) }
    }


    pub fn is_new(&self) -> bool {
        self.header().pd_upper == 0
    }

    /// The page's kind, or 0 when it is not an initialised `l2v` page.
    pub fn kind(&self) -> u16 {
        if self.is_new() || self.header().pd_special as usize != pg_sys::BLCKSZ as usize - size_of::<Opaque>() {
            return 0;
        }
        let o = self.opaque();
        if o.page_id != PAGE_ID {
            0
        } else {
            o.kind
        }
    }

    /// The special space; meaningful only on an `l2v` page (`kind() != 0`).
    fn opaque(&self) -> Opaque {
        // SAFETY: the last `size_of::<Opaque>()` bytes are inside the page whatever it holds;
        // every bit pattern is a valid `Opaque`.
        unsafe { std::ptr::read_unaligned((self.page as *const u8).add(pg_sys::BLCKSZ as usize - size_of::<Opaque>()) as *const Opaque) }
    }

    /// The next page of a directory chain (INVALID_BLOCK at its end or on a non-l2v page).
    pub fn next(&self) -> pg_sys::BlockNumber {
        if self.kind() == 0 {
            INVALID_BLOCK
        } else {
            self.opaque().next
        }
    }

    /// The meta page's contents (any bits on another page: [`check_meta`] rejects them).
    pub fn meta(&self) -> Meta {
        // SAFETY: `Meta` (< 100 bytes) lies inside the page after the header whatever the
        // page holds; every bit pattern is a valid `Meta`.
        unsafe { std::ptr::read_unaligned(pg_sys::PageGetContents(self.page) as *const Meta) }
    }

    pub fn n_items(&self) -> u16 {
        let lower = self.header().pd_lower as usize;
        let hdr = size_of::<pg_sys::PageHeaderData>();
        (lower.saturating_sub(hdr) / size_of::<pg_sys::ItemIdData>()) as u16
    }

    /// Where item `off` (1-based) starts, checked to lie inside the page with `T`'s size:
    /// `Ok(None)` for an unused line pointer, `Err` (the reason) for anything l2v never writes.
    fn item_start<T: OnPage>(&self, off: u16) -> Result<Option<usize>, String> {
        if off == 0 || off > self.n_items() {
            return Err(format!("item {off} does not exist ({} line pointers)", self.n_items()));
        }
        let h = self.header();
        // SAFETY: `off` is within the line pointer array, which lies below pd_lower (checked
        // by PostgreSQL to be inside the page).
        let (start, len, flags) = unsafe {
            let id = pg_sys::PageGetItemId(self.page, off);
            ((*id).lp_off() as usize, (*id).lp_len() as usize, (*id).lp_flags())
        };
        match flags {
            pg_sys::LP_UNUSED => Ok(None),
            pg_sys::LP_NORMAL if len != size_of::<T>() => Err(format!("item {off} is {len} bytes, not {}", size_of::<T>())),
            pg_sys::LP_NORMAL if start < h.pd_upper as usize || start + len > h.pd_special as usize => {
                Err(format!("item {off} (bytes {start}..{}) lies outside the page's item space", start + len))
            }
            pg_sys::LP_NORMAL => Ok(Some(start)),
            flags => Err(format!("item {off} has line pointer state {flags}, which l2v never writes")),
        }
    }

    /// Item `off` (1-based), copied out, checked to lie inside the page with `T`'s size.
    pub fn slot<T: OnPage>(&self, off: u16) -> Slot<T> {
        match self.with_item::<T, T>(off, |t| *t) {
            Err(what) => Slot::Damaged(what),
            Ok(None) => Slot::Unused,
            Ok(Some(t)) => Slot::Item(t),
        }
    }

    /// Item `off` handed to `f` where it lies on the page, without a copy when its address
    /// suits `T`'s alignment (always for l2v's items: MAXALIGN'd, of 4-byte fields), else
    /// copied; as [`Self::slot`] otherwise (`Ok(None)`: unused).
    pub fn with_item<T: OnPage, R>(&self, off: u16, f: impl FnOnce(&T) -> R) -> Result<Option<R>, String> {
        let Some(start) = self.item_start::<T>(off)? else { return Ok(None) };
        // SAFETY: the item's `size_of::<T>()` bytes lie inside the page (`item_start`), which
        // the caller's buffer lock keeps in place and unchanged for `self`'s lifetime, longer
        // than `f`'s borrow; the pointer is checked aligned for `T` before it is referenced;
        // any bit pattern is a valid `T` (`OnPage`).
        unsafe {
            let ptr = (self.page as *const u8).add(start) as *const T;
            if ptr.is_aligned() {
                Ok(Some(f(&*ptr)))
            } else {
                Ok(Some(f(&std::ptr::read_unaligned(ptr))))
            }
        }
    }

    /// Item `off` copied out, or None for an unused or damaged line pointer.
    pub fn get<T: OnPage>(&self, off: u16) -> Option<T> {
        match self.slot(off) {
            Slot::Item(t) => Some(t),
            _ => None,
        }
    }

    pub fn has_room<T>(&self) -> bool {
        // SAFETY: reads pd_lower and pd_upper, inside the page header.
        unsafe { pg_sys::PageGetFreeSpace(self.page) >= size_of::<T>() }
    }
}

/// The items of `b`'s page with their offsets, copied out (unused line pointers skipped);
/// an index-corruption ERROR unless it is a page of `kind` with at most `max` line pointers,
/// every one unused or an intact `T`.
///
/// # Safety
/// `rel` is open and `b` one of its blocks.
pub unsafe fn page_items<T: OnPage>(rel: pg_sys::Relation, b: &Buf, kind: u16, max: usize) -> Vec<(u16, T)> {
    let mut out = Vec::with_capacity(b.view().n_items() as usize);
    // SAFETY: the contract.
    unsafe { page_each(rel, b, kind, max, |off, t: &T| out.push((off, *t))) };
    out
}

/// [`page_items`] handed to `f` one at a time, without collecting them (the scan reads
/// every leaf it scores this way: a vector per leaf was a copy and an allocation too many).
///
/// # Safety
/// `rel` is open and `b` one of its blocks.
pub unsafe fn page_each<T: OnPage>(rel: pg_sys::Relation, b: &Buf, kind: u16, max: usize, mut f: impl FnMut(u16, &T)) {
    let (p, blk) = (b.view(), b.blkno());
    // SAFETY (for `corrupt`): the contract.
    unsafe {
        if p.kind() != kind {
            corrupt(rel, blk, format!("is not {} page (page kind {})", kind_name(kind), p.kind()));
        }
        let n = p.n_items() as usize;
        if n > max {
            corrupt(rel, blk, format!("has {n} line pointers, more than the {max} {} page can hold", kind_name(kind)));
        }
        for off in 1..=n as u16 {
            if let Err(what) = p.with_item::<T, ()>(off, |t| f(off, t)) {
                corrupt(rel, blk, what);
            }
        }
    }
}

fn kind_name(kind: u16) -> &'static str {
    match kind {
        PAGE_META => "a meta",
        PAGE_LEAF => "a leaf",
        PAGE_DIR => "a directory",
        _ => "an l2v",
    }
}

/// Most directory entries a page holds.
pub const fn dir_capacity() -> usize {
    let usable = pg_sys::BLCKSZ as usize - size_of::<pg_sys::PageHeaderData>() - size_of::<Opaque>();
    usable / (size_of::<DirItem>() + size_of::<pg_sys::ItemIdData>())
}

/// The ERROR for a damaged index: SQLSTATE XX002 (index corrupted), naming the index, the
/// block and what is wrong with it.
///
/// # Safety
/// `rel` is an open relation.
pub unsafe fn corrupt(rel: pg_sys::Relation, blk: pg_sys::BlockNumber, what: impl std::fmt::Display) -> ! {
    // SAFETY: the contract of `rel_name`.
    let name = unsafe { rel_name(rel) };
    crate::errors::raise_hint(
        pgrx::PgSqlErrorCode::ERRCODE_INDEX_CORRUPTED,
        format!("l2v index \"{name}\" is corrupted: block {blk} {what}"),
        "REINDEX it.",
    )
}

/// A Generic WAL record in progress (at most 4 buffers), over buffers that outlive it
/// (`'b`); the images it hands out ([`PageMut`]) borrow it, so none is used after
/// `commit()` or the abort on drop.
pub struct Wal<'b> {
    state: *mut pg_sys::GenericXLogState,
    registered: std::cell::Cell<usize>,
    _bufs: PhantomData<&'b Buf>,
}

impl<'b> Wal<'b> {
    /// # Safety
    /// `rel` is an open index relation that outlives the record.
    pub unsafe fn start(rel: pg_sys::Relation) -> Wal<'b> {
        // SAFETY: the caller's contract; the state is freed by commit or Drop (abort).
        Wal { state: unsafe { pg_sys::GenericXLogStart(rel) }, registered: std::cell::Cell::new(0), _bufs: PhantomData }
    }

    /// The image of `b`'s page to change (`full`: a new or rewritten page, logged whole).
    /// `b` must be exclusively locked; it stays so while `'b` lasts.
    pub fn register(&self, b: &'b Buf, full: bool) -> PageMut<'_> {
        if !b.exclusive {
            pgrx::error!("l2v: a page changed under Generic WAL must be locked exclusively");
        }
        let n = self.registered.get() + 1;
        if n > pg_sys::MAX_GENERIC_XLOG_PAGES as usize {
            pgrx::error!("l2v: more than {} pages in one Generic WAL record", pg_sys::MAX_GENERIC_XLOG_PAGES);
        }
        self.registered.set(n);
        let flags = if full { pg_sys::GENERIC_XLOG_FULL_IMAGE as i32 } else { 0 };
        // SAFETY: `state` is a live record (commit consumes `self`, so not yet finished or
        // aborted); `b` is pinned and exclusively locked for `'b`, which outlives the record.
        PageMut { page: unsafe { pg_sys::GenericXLogRegisterBuffer(self.state, b.buf, flags) }, _wal: PhantomData }
    }

    pub fn commit(mut self) {
        let s = std::mem::replace(&mut self.state, std::ptr::null_mut());
        // SAFETY: `s` is the live record; no image is borrowed any more (they borrow `self`),
        // and taking it out of `self` makes Drop skip the abort.
        unsafe { pg_sys::GenericXLogFinish(s) };
    }
}

impl Drop for Wal<'_> {
    fn drop(&mut self) {
        if !self.state.is_null() {
            // SAFETY: a record that was neither finished nor aborted: aborting frees it and
            // leaves the registered pages as they were.
            unsafe { pg_sys::GenericXLogAbort(self.state) }
        }
    }
}

/// A page image of a [`Wal`] record, to change; valid while the record is (`'w`).
pub struct PageMut<'w> {
    page: pg_sys::Page,
    _wal: PhantomData<&'w ()>,
}

impl PageMut<'_> {
    pub fn view(&self) -> PageRef<'_> {
        PageRef { page: self.page, _life: PhantomData }
    }

    /// Makes it an empty `l2v` page of `kind`.
    pub fn init(&mut self, kind: u16) {
        // SAFETY: the image is a writable BLCKSZ page; after PageInit the special space is
        // `size_of::<Opaque>()` bytes at its end, so the `Opaque` write stays inside.
        unsafe {
            pg_sys::PageInit(self.page, pg_sys::BLCKSZ as usize, size_of::<Opaque>());
            std::ptr::write_unaligned(pg_sys::PageGetSpecialPointer(self.page) as *mut Opaque, Opaque { next: INVALID_BLOCK, kind, page_id: PAGE_ID });
        }
    }

    /// Links a directory page to the next one.
    pub fn set_next(&mut self, next: pg_sys::BlockNumber) {
        if self.view().kind() != PAGE_DIR {
            pgrx::error!("l2v: linking a page that is not a directory page");
        }
        // SAFETY: an `l2v` page (checked): its special space is an `Opaque` inside the page.
        unsafe { (*(pg_sys::PageGetSpecialPointer(self.page) as *mut Opaque)).next = next }
    }

    /// Writes the meta page's contents (an initialised meta page).
    pub fn write_meta(&mut self, m: &Meta) {
        if self.view().kind() != PAGE_META {
            pgrx::error!("l2v: writing meta contents to a page that is not the meta page");
        }
        // SAFETY: `Meta` fits in the contents of an initialised page (far below BLCKSZ minus
        // header and special space).
        unsafe {
            let p = pg_sys::PageGetContents(self.page) as *mut Meta;
            std::ptr::write_unaligned(p, *m);
            // Keep pd_lower past the struct so Generic WAL does not treat it as the hole.
            let hdr = self.page as *mut pg_sys::PageHeaderData;
            (*hdr).pd_lower = ((p as usize + size_of::<Meta>()) - self.page as usize) as u16;
        }
    }

    /// Adds an item (in a line pointer VACUUM freed, else at the end); its offset, or None
    /// when the page is full.
    pub fn add_item<T: OnPage>(&mut self, item: &T) -> Option<u16> {
        // SAFETY: PageAddItemExtended copies `size_of::<T>()` bytes from `item` (a live
        // reference) into the writable image, checking the free space itself.
        let off = unsafe { pg_sys::PageAddItemExtended(self.page, item as *const T as pg_sys::Item, size_of::<T>(), pg_sys::InvalidOffsetNumber, 0) };
        (off != pg_sys::InvalidOffsetNumber).then_some(off)
    }

    /// Changes item `off` in place with `f`; false (nothing changed) when it is not an
    /// intact `T`.
    pub fn update_item<T: OnPage>(&mut self, off: u16, f: impl FnOnce(&mut T)) -> bool {
        let Some(mut t) = self.view().get::<T>(off) else { return false };
        f(&mut t);
        // SAFETY: `get` found an intact `T` at this offset, inside the page.
        unsafe { std::ptr::write_unaligned(pg_sys::PageGetItem(self.page, pg_sys::PageGetItemId(self.page, off)) as *mut T, t) };
        true
    }

    /// Frees the line pointers `offs` (ascending) without moving the others, which keeps
    /// the refs to the remaining rows valid; inserts then reuse them.
    pub fn delete_items(&mut self, offs: &[u16]) {
        let n = self.view().n_items();
        // SAFETY: each offset is checked to be a line pointer of the page; highest first,
        // since deleting the last line pointer truncates the array.
        unsafe {
            for off in offs.iter().rev().filter(|o| **o >= 1 && **o <= n) {
                pg_sys::PageIndexTupleDeleteNoCompact(self.page, *off);
            }
            // So inserts reuse the freed line pointers instead of growing the array (slots
            // must stay below the 64 a ref can name).
            (*(self.page as *mut pg_sys::PageHeaderData)).pd_flags |= pg_sys::PD_HAS_FREE_LINES as u16;
        }
    }
}

/// A heap TID as the evaluator's row key (block, then offset: the order ties are broken in).
pub fn tid_key(t: &pg_sys::ItemPointerData) -> i64 {
    let blk = ((t.ip_blkid.bi_hi as u32) << 16) | t.ip_blkid.bi_lo as u32;
    ((blk as i64) << 16) | t.ip_posid as i64
}

pub fn key_tid(k: i64) -> pg_sys::ItemPointerData {
    let blk = (k >> 16) as u32;
    pg_sys::ItemPointerData {
        ip_blkid: pg_sys::BlockIdData { bi_hi: (blk >> 16) as u16, bi_lo: (blk & 0xffff) as u16 },
        ip_posid: (k & 0xffff) as u16,
    }
}

/// Checks the meta page and returns its contents; a damaged index is an ERROR (XX002).
///
/// # Safety
/// `rel` is an open index; `p` is its block 0.
pub unsafe fn check_meta(rel: pg_sys::Relation, p: PageRef<'_>) -> Meta {
    // SAFETY: `rel` is open (contract), as `corrupt` and RelationGetNumberOfBlocksInFork need.
    unsafe {
        let m = p.meta();
        if p.kind() == PAGE_META && m.magic == MAGIC && m.version != VERSION {
            // Not damage: an index of another release's on-disk format (the 0.1.0 library
            // wrote format 1); ALTER EXTENSION laser2vec UPDATE rebuilds such indexes.
            crate::errors::raise_hint(
                pgrx::PgSqlErrorCode::ERRCODE_INDEX_CORRUPTED,
                format!("l2v index \"{}\" has on-disk format {}; this library reads format {VERSION}", rel_name(rel), m.version),
                "REINDEX it (ALTER EXTENSION laser2vec UPDATE rebuilds every l2v index).",
            );
        }
        if p.kind() != PAGE_META || m.magic != MAGIC || m.dim != DIM as u32 {
            corrupt(rel, META_BLKNO, "is not a valid meta page");
        }
        // The block numbers it names must exist: reading past the end would be a bare I/O error.
        let nblocks = pg_sys::RelationGetNumberOfBlocksInFork(rel, pg_sys::ForkNumber::MAIN_FORKNUM);
        for (what, b) in [("first directory page", m.first_dir), ("last directory page", m.last_dir), ("last leaf", m.last_leaf)] {
            if b != INVALID_BLOCK && (b == META_BLKNO || b >= nblocks) {
                corrupt(rel, META_BLKNO, format!("names block {b} as its {what}, but the index has {nblocks} blocks"));
            }
        }
        m
    }
}

/// # Safety
/// `rel` is an open relation.
pub unsafe fn rel_name(rel: pg_sys::Relation) -> String {
    // SAFETY: an open relation's rd_rel is its pg_class row; relname is NUL-terminated NameData.
    unsafe { std::ffi::CStr::from_ptr((*(*rel).rd_rel).relname.data.as_ptr()).to_string_lossy().into_owned() }
}
