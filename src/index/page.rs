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
//! Every change goes through [`Wal`] (Generic WAL): register the buffers, change the
//! returned page images, `commit()`. A `Wal` dropped without commit (an ERROR unwinding
//! through Rust) aborts, leaving the pages untouched; a [`Buf`] dropped unlocks and unpins.
//! Declare `Buf`s before the `Wal` that registers them so the `Wal` is dropped first.

use l2v_core::embedding::DIM;
use l2v_core::paged::MAX_DEGREE;
use pgrx::pg_sys;
use std::mem::size_of;

pub const MAGIC: u32 = 0x4C32_5649; // "L2VI"
/// 2: leaf items carry ε-graph neighbours (laser2vec 0.2).
pub const VERSION: u32 = 2;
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
    /// model_id (ASCII) of the model the index was built under, NUL-padded; all zeros in
    /// indexes built before 0.3.0 (the page's unused space is zero), read as "unknown".
    pub model_id: [u8; MODEL_ID_BYTES],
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

/// One leaf's directory entry. 264 bytes.
#[repr(C)]
#[derive(Clone, Copy)]
pub struct DirItem {
    pub blkno: pg_sys::BlockNumber,
    pub _pad: u32,
    pub lo: [f32; DIM],
    pub hi: [f32; DIM],
}

const _: () = assert!(size_of::<LeafItem>() == 168);
const _: () = assert!(leaf_capacity() <= l2v_core::paged::MAX_LEAF_ROWS);
const _: () = assert!(size_of::<DirItem>() == 264);

/// Rows a leaf page holds at most (line pointer included).
pub const fn leaf_capacity() -> usize {
    let usable = pg_sys::BLCKSZ as usize - size_of::<pg_sys::PageHeaderData>() - size_of::<Opaque>();
    usable / (size_of::<LeafItem>() + size_of::<pg_sys::ItemIdData>())
}

/// A pinned and locked buffer, released on drop.
pub struct Buf {
    pub buf: pg_sys::Buffer,
}

impl Buf {
    /// Reads block `blkno` of the main fork and locks it (`BUFFER_LOCK_SHARE` / `_EXCLUSIVE`).
    /// # Safety
    /// `rel` is an open, locked index relation and `blkno` one of its blocks.
    pub unsafe fn read(rel: pg_sys::Relation, blkno: pg_sys::BlockNumber, lock: u32) -> Buf {
        Self::read_with(rel, blkno, lock, std::ptr::null_mut())
    }

    /// # Safety
    /// As [`Buf::read`]; `strategy` is null or a live access strategy.
    pub unsafe fn read_with(rel: pg_sys::Relation, blkno: pg_sys::BlockNumber, lock: u32, strategy: pg_sys::BufferAccessStrategy) -> Buf {
        // SAFETY: the caller's contract; ReadBufferExtended raises (never returns an invalid
        // buffer) for a block past the end.
        unsafe {
            let buf = pg_sys::ReadBufferExtended(rel, pg_sys::ForkNumber::MAIN_FORKNUM, blkno, pg_sys::ReadBufferMode::RBM_NORMAL, strategy);
            // From here the pin is ours: release it even if the lock call raises.
            let b = Buf { buf };
            pg_sys::LockBuffer(buf, lock as i32);
            b
        }
    }

    /// A new block at the end of `fork`, exclusively locked.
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
            let b = Buf { buf };
            pg_sys::LockBuffer(buf, pg_sys::BUFFER_LOCK_EXCLUSIVE as i32);
            b
        }
    }

    pub fn blkno(&self) -> pg_sys::BlockNumber {
        // SAFETY: `self.buf` is a valid buffer we pin until drop.
        unsafe { pg_sys::BufferGetBlockNumber(self.buf) }
    }

    pub fn page(&self) -> pg_sys::Page {
        // SAFETY: `self.buf` is pinned for our lifetime, so its page stays in shared buffers.
        unsafe { pg_sys::BufferGetPage(self.buf) }
    }
}

impl Drop for Buf {
    fn drop(&mut self) {
        // SAFETY: the pin and lock taken in `read_with`/`extend` are ours and released once, here.
        unsafe { pg_sys::UnlockReleaseBuffer(self.buf) }
    }
}

/// A Generic WAL record in progress (at most 4 buffers).
pub struct Wal {
    state: *mut pg_sys::GenericXLogState,
}

impl Wal {
    /// # Safety
    /// `rel` is an open index relation that outlives the record.
    pub unsafe fn start(rel: pg_sys::Relation) -> Wal {
        // SAFETY: the caller's contract; the state is freed by commit or Drop (abort).
        Wal { state: unsafe { pg_sys::GenericXLogStart(rel) } }
    }

    /// The page image to change; `full` for a new or rewritten page.
    /// # Safety
    /// `b` is exclusively locked and stays locked and pinned until the record is committed or
    /// aborted (declare it before the `Wal`); at most 4 buffers per record. The returned image
    /// is valid until then.
    pub unsafe fn register(&mut self, b: &Buf, full: bool) -> pg_sys::Page {
        let flags = if full { pg_sys::GENERIC_XLOG_FULL_IMAGE as i32 } else { 0 };
        // SAFETY: `state` is a live record (not yet finished or aborted); the caller keeps `b` locked.
        unsafe { pg_sys::GenericXLogRegisterBuffer(self.state, b.buf, flags) }
    }

    pub fn commit(mut self) {
        let s = std::mem::replace(&mut self.state, std::ptr::null_mut());
        // SAFETY: `s` is the live record; taking it out of `self` makes Drop skip the abort.
        unsafe { pg_sys::GenericXLogFinish(s) };
    }
}

impl Drop for Wal {
    fn drop(&mut self) {
        if !self.state.is_null() {
            // SAFETY: a record that was neither finished nor aborted: aborting frees it and leaves
            // the registered pages as they were.
            unsafe { pg_sys::GenericXLogAbort(self.state) }
        }
    }
}

// ---- page access -------------------------------------------------------------------------

/// # Safety
/// `page` is a BLCKSZ page image we may write (a registered `Wal` image or a local copy).
pub unsafe fn init_page(page: pg_sys::Page, kind: u16) {
    // SAFETY: the contract gives a writable BLCKSZ image; after PageInit the special space
    // is `size_of::<Opaque>()` bytes at its end, so the `Opaque` write stays inside.
    unsafe {
        pg_sys::PageInit(page, pg_sys::BLCKSZ as usize, size_of::<Opaque>());
        *opaque(page) = Opaque { next: INVALID_BLOCK, kind, page_id: PAGE_ID };
    }
}

/// # Safety
/// `page` is an initialised `l2v` page (pd_special at `BLCKSZ - size_of::<Opaque>()`,
/// which [`page_kind`] checks); writes through the pointer need a registered image.
pub unsafe fn opaque(page: pg_sys::Page) -> *mut Opaque {
    // SAFETY: by the contract the special space lies inside the page and holds an `Opaque`.
    unsafe { pg_sys::PageGetSpecialPointer(page) as *mut Opaque }
}

/// The page's kind, or 0 when it is not an initialised `l2v` page.
/// # Safety
/// `page` points to a BLCKSZ page pinned and locked (at least shared) by the caller.
pub unsafe fn page_kind(page: pg_sys::Page) -> u16 {
    // SAFETY: the header is inside any page; the special space is read only after pd_special
    // is checked to place an `Opaque` inside the page.
    unsafe {
        if pg_sys::PageIsNew(page) {
            return 0;
        }
        let hdr = page as *const pg_sys::PageHeaderData;
        if (*hdr).pd_special as usize != pg_sys::BLCKSZ as usize - size_of::<Opaque>() {
            return 0;
        }
        let o = *opaque(page);
        if o.page_id != PAGE_ID {
            0
        } else {
            o.kind
        }
    }
}

/// # Safety
/// `page` is a writable image of an initialised meta page.
pub unsafe fn write_meta(page: pg_sys::Page, m: &Meta) {
    // SAFETY: `Meta` fits in the contents of an initialised page (far below BLCKSZ minus
    // header and special space); the image is writable by the contract.
    unsafe {
        let p = pg_sys::PageGetContents(page) as *mut Meta;
        std::ptr::write_unaligned(p, *m);
        // Keep pd_lower past the struct so Generic WAL does not treat it as the hole.
        let hdr = page as *mut pg_sys::PageHeaderData;
        (*hdr).pd_lower = ((p as usize + size_of::<Meta>()) - page as usize) as u16;
    }
}

/// # Safety
/// `page` points to a pinned and locked BLCKSZ page (any contents: `Meta` is plain data).
pub unsafe fn read_meta(page: pg_sys::Page) -> Meta {
    // SAFETY: `Meta` (< 100 bytes) lies inside the page's contents whatever they are; every bit
    // pattern is a valid `Meta`, so a damaged page gives wrong values, which `check_meta` rejects.
    unsafe { std::ptr::read_unaligned(pg_sys::PageGetContents(page) as *const Meta) }
}

/// # Safety
/// `page` points to a pinned and locked BLCKSZ page whose header PostgreSQL verified on read.
pub unsafe fn n_items(page: pg_sys::Page) -> u16 {
    // SAFETY: reads pd_lower only, inside the page header.
    unsafe { pg_sys::PageGetMaxOffsetNumber(page) }
}

/// What line pointer `off` of a page holds.
pub enum Slot<T> {
    /// Unused (VACUUM freed it).
    Unused,
    Item(T),
    /// Not an item of this kind: the reason, for the corruption report.
    Damaged(String),
}

/// Item `off` (1-based), copied out, checked to lie inside the page with `T`'s size.
///
/// # Safety
/// `page` points to a pinned and locked page whose header PostgreSQL verified on read; `off`
/// is in `1..=n_items(page)`; `T` is plain data (any bit pattern valid).
pub unsafe fn slot<T: Copy>(page: pg_sys::Page, off: u16) -> Slot<T> {
    // SAFETY: `off` is within the line pointer array (contract), which lies below pd_lower;
    // the item is read only when its line pointer is in use, exactly `size_of::<T>()` bytes
    // and between pd_upper and pd_special, i.e. inside the page; unaligned, since PostgreSQL
    // aligns items to MAXALIGN only.
    unsafe {
        let id = pg_sys::PageGetItemId(page, off);
        let hdr = page as *const pg_sys::PageHeaderData;
        let (start, len) = ((*id).lp_off() as usize, (*id).lp_len() as usize);
        match (*id).lp_flags() {
            pg_sys::LP_UNUSED => Slot::Unused,
            pg_sys::LP_NORMAL if len != size_of::<T>() => Slot::Damaged(format!("item {off} is {len} bytes, not {}", size_of::<T>())),
            pg_sys::LP_NORMAL if start < (*hdr).pd_upper as usize || start + len > (*hdr).pd_special as usize => {
                Slot::Damaged(format!("item {off} (bytes {start}..{}) lies outside the page's item space", start + len))
            }
            pg_sys::LP_NORMAL => Slot::Item(std::ptr::read_unaligned(pg_sys::PageGetItem(page, id) as *const T)),
            flags => Slot::Damaged(format!("item {off} has line pointer state {flags}, which l2v never writes")),
        }
    }
}

/// Item `off` copied out, or None for an unused or damaged line pointer.
///
/// # Safety
/// As [`slot`].
pub unsafe fn get_item<T: Copy>(page: pg_sys::Page, off: u16) -> Option<T> {
    // SAFETY: the same contract.
    match unsafe { slot(page, off) } {
        Slot::Item(t) => Some(t),
        _ => None,
    }
}

/// The items of block `blk` with their offsets, copied out (unused line pointers skipped);
/// an index-corruption ERROR unless it is a page of `kind` with at most `max` line pointers,
/// every one unused or an intact `T`.
///
/// # Safety
/// `rel` is open; `page` is its block `blk`, pinned and locked.
pub unsafe fn page_items<T: Copy>(rel: pg_sys::Relation, blk: pg_sys::BlockNumber, page: pg_sys::Page, kind: u16, max: usize) -> Vec<(u16, T)> {
    // SAFETY: offsets stay in `1..=n_items(page)`, as `slot` needs.
    unsafe {
        let found = page_kind(page);
        if found != kind {
            corrupt(rel, blk, format!("is not {} page (page kind {found})", kind_name(kind)));
        }
        let n = n_items(page) as usize;
        if n > max {
            corrupt(rel, blk, format!("has {n} line pointers, more than the {max} {} page can hold", kind_name(kind)));
        }
        let mut out = Vec::with_capacity(n);
        for off in 1..=n as u16 {
            match slot::<T>(page, off) {
                Slot::Unused => {}
                Slot::Item(t) => out.push((off, t)),
                Slot::Damaged(what) => corrupt(rel, blk, what),
            }
        }
        out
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

/// Pointer to item `off` in place, for changing it on a registered page image.
/// # Safety
/// `page` is a registered `Wal` image and item `off` a live item of `size_of::<T>()` bytes
/// (checked with [`get_item`] first).
pub unsafe fn item_ptr<T>(page: pg_sys::Page, off: u16) -> *mut T {
    // SAFETY: by the contract the item exists and is `size_of::<T>()` bytes inside the page.
    unsafe { pg_sys::PageGetItem(page, pg_sys::PageGetItemId(page, off)) as *mut T }
}

/// Adds an item (in a line pointer VACUUM freed, else at the end); its offset, or None
/// when the page is full.
/// # Safety
/// `page` is a registered `Wal` image of an initialised page.
pub unsafe fn add_item<T: Copy>(page: pg_sys::Page, item: &T) -> Option<u16> {
    // SAFETY: PageAddItemExtended copies `size_of::<T>()` bytes from `item` (a live reference)
    // into the writable image, checking the free space itself.
    unsafe {
        let off = pg_sys::PageAddItemExtended(
            page,
            item as *const T as pg_sys::Item,
            size_of::<T>(),
            pg_sys::InvalidOffsetNumber,
            0,
        );
        (off != pg_sys::InvalidOffsetNumber).then_some(off)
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

/// # Safety
/// `page` points to a pinned and locked page.
pub unsafe fn has_room<T>(page: pg_sys::Page) -> bool {
    // SAFETY: reads pd_lower and pd_upper, inside the page header.
    unsafe { pg_sys::PageGetFreeSpace(page) >= size_of::<T>() }
}

/// Checks the meta page and returns its contents; a damaged index is an ERROR (XX002).
///
/// # Safety
/// `rel` is an open index; `page` is its block 0, pinned and locked.
pub unsafe fn check_meta(rel: pg_sys::Relation, page: pg_sys::Page) -> Meta {
    // SAFETY: the caller's contract is that of `read_meta`, `page_kind` and `corrupt`.
    unsafe {
        let m = read_meta(page);
        if page_kind(page) != PAGE_META || m.magic != MAGIC || m.version != VERSION || m.dim != DIM as u32 {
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
