//! The directory of an `l2v` index — per leaf, its block and the box of its rows — as a scan
//! reads it, and this backend's cache of it across scans.
//!
//! Without the cache every scan read and copied the whole directory and built the boxes of
//! the groups of leaves (`l2v_core::paged::UnitBoxes`): at 1M rows, ~700 pages and ~11 MB
//! of fresh memory, ~24 ms before the first row was scored (an anytime scan of 500 rows
//! took 24 ms; docs/results/index-bench.md). A cached directory is reused only while the
//! meta page's count of directory changes (`Meta::dir_changes`, read by the scan under the
//! meta page's lock) is the one it was cached with: every insert changes the directory (a
//! leaf's boxes, a new entry, a new page) in a WAL record that also bumps the count, under
//! the meta page's exclusive lock, so an equal count means an unchanged directory (at 1M rows
//! the check was ~1,000 directory pages pinned and compared by LSN each scan, ~0.2 ms).
//! Unlogged and temporary indexes, and an index whose storage was created in the current
//! transaction, are never cached (conservatively, as when the check was by LSN). The key
//! also holds the database, the index's OID and its relfilenode (REINDEX, TRUNCATE and
//! VACUUM FULL give a new one), and the meta page's directory head and leaf count are
//! compared too. A kept directory also keeps the query-independent part of its
//! units' box bounds as scans compute them (`l2v_core::bounds::FirstLayerCache`, ~1 KB a
//! leaf or group: the first layer, 2·32·256 of a bound's multiply-adds), within the room the
//! cap leaves it. `l2v.directory_cache_mb` bounds the memory of both, least recently used
//! directories going first; 0 turns the cache off.

use super::page::*;
use l2v_core::embedding::DIM;
use l2v_core::bounds::FirstLayerCache;
use l2v_core::geometry::Axes;
use l2v_core::kernel::bf16_value;
use l2v_core::paged::UnitBoxes;
use pgrx::guc::{GucContext, GucFlags, GucRegistry, GucSetting};
use pgrx::pg_sys;
use std::cell::RefCell;
use std::rc::Rc;

pub static DIRECTORY_CACHE_MB: GucSetting<i32> = GucSetting::<i32>::new(256);

pub fn init_gucs() {
    GucRegistry::define_int_guc(
        c"l2v.directory_cache_mb",
        c"Memory per backend for the directories of l2v indexes kept between scans (0 = none).",
        c"A scan reuses a kept directory while the index's count of directory changes is unchanged; one of 1M rows takes ~11 MB (one of 10M rows between 128 and 160 MB, hence the default of 256), and up to ~29 MB per 1M rows more for the first layer of its bounds (kept as scans compute them, within the room left). Directories of unlogged and temporary indexes are never kept.",
        &DIRECTORY_CACHE_MB,
        0,
        1 << 20,
        GucContext::Userset,
        GucFlags::UNIT_MB,
    );
}

/// What a scan needs of the directory: the leaves' blocks, where each block's leaf is, and
/// the boxes of the leaves and their groups.
pub struct Directory {
    pub blknos: Vec<pg_sys::BlockNumber>,
    /// Leaf position by block number (`u32::MAX`: not a leaf in the directory).
    pub leaf_at: Vec<u32>,
    pub boxes: Rc<UnitBoxes>,
    /// Per leaf, the buffer its page was in when a scan last read it (`Buf::read_recent`).
    pub recent: Vec<std::cell::Cell<pg_sys::Buffer>>,
}

impl Directory {
    fn heap_bytes(&self) -> usize {
        self.blknos.capacity() * 4 + self.leaf_at.capacity() * 4 + self.recent.capacity() * 4 + self.boxes.heap_bytes()
    }

    /// The leaf in block `blk`, if the directory has one there.
    pub fn leaf_at(&self, blk: pg_sys::BlockNumber) -> Option<usize> {
        self.leaf_at.get(blk as usize).filter(|l| **l != u32::MAX).map(|l| *l as usize)
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
struct Key {
    db: pg_sys::Oid,
    index: pg_sys::Oid,
    relfilenode: pg_sys::Oid,
}

struct Entry {
    key: Key,
    first_dir: pg_sys::BlockNumber,
    n_leaves: u32,
    /// The meta page's count of directory changes when it was read.
    dir_changes: u64,
    dir: Rc<Directory>,
    bytes: usize,
}

thread_local! {
    /// Most recently used last.
    static CACHE: RefCell<Vec<Entry>> = const { RefCell::new(Vec::new()) };
}

thread_local! { static LAST: std::cell::Cell<Option<&'static str>> = const { std::cell::Cell::new(None) }; }

thread_local! {
    /// The directory the last scan used, while it is alive (kept, or still in a scan).
    static LAST_DIR: RefCell<std::rc::Weak<Directory>> = const { RefCell::new(std::rc::Weak::new()) };
}

/// The first layers the last scan's directory keeps now ([`UnitBoxes::first_layer_cache`]):
/// the bytes held and the leaves and groups kept; None when that directory is gone (it was
/// not kept, or has been dropped since) or before any scan.
pub fn last_first_layers() -> Option<(usize, usize)> {
    LAST_DIR.with(|d| d.borrow().upgrade()).map(|d| d.boxes.first_layer_cache())
}

/// How the last scan of this backend got its directory (`l2v_last_scan_stats()`'s
/// "directory"): "cached" (kept from an earlier scan, every page unchanged), "read, kept"
/// (read and kept for later scans) or "read" (not kept: the cache is off or too small, or
/// the index is not WAL-logged); None before any scan, or after [`forget_last`].
pub fn last_read() -> Option<&'static str> {
    LAST.with(|l| l.get())
}

pub fn forget_last() {
    LAST.with(|l| l.set(None));
    LAST_DIR.with(|d| *d.borrow_mut() = std::rc::Weak::new());
}

/// The key of `index` if its directory may be cached: its every change is WAL-logged (see
/// the module notes).
///
/// # Safety
/// `index` is an open relation.
unsafe fn cache_key(index: pg_sys::Relation) -> Option<Key> {
    // SAFETY: `index` is open, so its relcache entry and `rd_rel` are valid.
    unsafe {
        let r = &*index;
        let logged = (*r.rd_rel).relpersistence as u8 == pg_sys::RELPERSISTENCE_PERMANENT
            && r.rd_createSubid == INVALID_SUBXACT
            && r.rd_firstRelfilenodeSubid == INVALID_SUBXACT;
        logged.then_some(Key { db: r.rd_node.dbNode, index: r.rd_id, relfilenode: r.rd_node.relNode })
    }
}

/// `InvalidSubTransactionId` (c.h): the relation's storage was not created in an open
/// subtransaction of this backend.
const INVALID_SUBXACT: pg_sys::SubTransactionId = 0;

/// Drops the least recently used directories until the rest hold at most `bytes`.
fn evict_to(c: &mut Vec<Entry>, bytes: usize) {
    let mut used: usize = c.iter().map(|e| e.bytes).sum();
    while used > bytes {
        used -= c.remove(0).bytes;
    }
}

fn cap_bytes() -> usize {
    DIRECTORY_CACHE_MB.get().max(0) as usize * 1024 * 1024
}

/// The directory of `index`, whose checked meta page is `meta`: the cached one if none of
/// it changed since, else read now (and cached if allowed).
///
/// # Safety
/// `index` is the scan's open index relation.
pub unsafe fn read(index: pg_sys::Relation, meta: &Meta, first_layer_bytes_per_unit: usize) -> Rc<Directory> {
    // SAFETY: the contract; pages are read under the share lock of their `Buf`.
    unsafe {
        let cap = cap_bytes();
        // A lowered l2v.directory_cache_mb takes effect at the next scan.
        CACHE.with(|c| evict_to(&mut c.borrow_mut(), cap));
        let key = if cap > 0 { cache_key(index) } else { None };
        if let Some(key) = key {
            let found = CACHE.with(|c| {
                let mut c = c.borrow_mut();
                let i = c.iter().position(|e| e.key == key)?;
                let e = c.remove(i);
                let same = e.first_dir == meta.first_dir && e.n_leaves == meta.n_leaves && e.dir_changes == meta.dir_changes;
                let dir = same.then(|| e.dir.clone());
                if same {
                    c.push(e);
                }
                dir
            });
            if let Some(dir) = found {
                LAST.with(|l| l.set(Some("cached")));
                LAST_DIR.with(|d| *d.borrow_mut() = Rc::downgrade(&dir));
                return dir;
            }
        }
        LAST.with(|l| l.set(Some("read")));
        let dir = read_pages(index, meta);
        let dir = Rc::new(dir);
        LAST_DIR.with(|d| *d.borrow_mut() = Rc::downgrade(&dir));
        // Kept across scans when its bytes fit the cap; else read for this scan only.
        let kept = key.map(|key| (key, dir.heap_bytes())).filter(|&(_, bytes)| bytes <= cap);
        match kept {
            // A directory read for one scan keeps no first layers: a scan bounds a unit once.
            None => dir.boxes.limit_first_layer_cache(0),
            Some((key, bytes)) => {
                // The bounds' first layers of its units (`FirstLayerCache`), with what room the
                // cap leaves: all of them (~1 KB a unit, 29 MB at 1M rows) where it fits, else
                // those bounded first (the top groups, which every scan bounds).
                let units = dir.boxes.units();
                let first_layer = FirstLayerCache::bytes_for(units, units, first_layer_bytes_per_unit).min(cap - bytes);
                dir.boxes.limit_first_layer_cache(first_layer);
                let bytes = bytes + first_layer;
                CACHE.with(|c| {
                    let mut c = c.borrow_mut();
                    c.retain(|e| e.key != key);
                    evict_to(&mut c, cap - bytes);
                    c.push(Entry { key, first_dir: meta.first_dir, n_leaves: meta.n_leaves, dir_changes: meta.dir_changes, dir: dir.clone(), bytes });
                });
                LAST.with(|l| l.set(Some("read, kept")));
            }
        }
        dir
    }
}

/// Reads the directory chain from `meta.first_dir`, with each page's LSN; an index-corruption
/// ERROR for an entry or link outside the index, or a chain that loops.
///
/// # Safety
/// As [`read`].
unsafe fn read_pages(index: pg_sys::Relation, meta: &Meta) -> Directory {
    // SAFETY: every page is read under the share lock of its `Buf`, copied out before the
    // lock is released; `leaf_at` is only written at blocks below `nblocks`.
    unsafe {
        // Concurrent inserts extend the index while the directory is read (a new leaf's
        // block exists before its directory entry does), so a block past this size is
        // checked against the size at that moment before it counts as damage.
        let size_now = || pg_sys::RelationGetNumberOfBlocksInFork(index, pg_sys::ForkNumber::MAIN_FORKNUM);
        let mut nblocks = size_now();
        // (Each leaf has a block: a damaged count cannot make the reservation huge.)
        let n = (meta.n_leaves as usize).min(nblocks as usize);
        let mut blknos = Vec::with_capacity(n);
        // Room for the groups' boxes too (UnitBoxes adds ~one per leaf at fan-out 2).
        let mut lo: Vec<f32> = Vec::with_capacity(2 * n * DIM);
        let mut hi: Vec<f32> = Vec::with_capacity(2 * n * DIM);
        // The leaves' boxes in the index's axes, the descent's keys (groups' added by UnitBoxes).
        let mut key_lo: Vec<f32> = Vec::with_capacity(2 * n * DIM);
        let mut key_hi: Vec<f32> = Vec::with_capacity(2 * n * DIM);
        let mut pages = 0usize;
        let mut blk = meta.first_dir;
        while blk != INVALID_BLOCK {
            let b = Buf::read(index, blk, pg_sys::BUFFER_LOCK_SHARE);
            for (_, d) in page_items::<DirItem>(index, &b, PAGE_DIR, dir_capacity()) {
                if d.blkno >= nblocks {
                    nblocks = size_now();
                }
                if d.blkno == META_BLKNO || d.blkno >= nblocks {
                    corrupt(index, blk, format!("has a directory entry for block {}, but the index has {nblocks} blocks", d.blkno));
                }
                blknos.push(d.blkno);
                lo.extend_from_slice(&d.lo);
                hi.extend_from_slice(&d.hi);
                key_lo.extend(d.key_lo.map(bf16_value));
                key_hi.extend(d.key_hi.map(bf16_value));
            }
            let next = b.view().next();
            pages += 1;
            if next != INVALID_BLOCK && next >= nblocks {
                nblocks = size_now();
            }
            if next != INVALID_BLOCK && (next == META_BLKNO || next >= nblocks) {
                corrupt(index, blk, format!("links to directory block {next}, but the index has {nblocks} blocks"));
            }
            if pages > nblocks as usize {
                corrupt(index, blk, "is in a directory chain that loops");
            }
            blk = next;
        }
        let mut leaf_at = vec![u32::MAX; nblocks as usize];
        for (i, b) in blknos.iter().enumerate() {
            if let Some(slot) = leaf_at.get_mut(*b as usize) {
                *slot = i as u32;
            }
        }
        let boxes = Rc::new(UnitBoxes::with_keys(lo, hi, Some((Axes(meta.axes), key_lo, key_hi)), 0));
        let recent = (0..blknos.len()).map(|_| std::cell::Cell::new(pg_sys::InvalidBuffer as pg_sys::Buffer)).collect();
        Directory { blknos, leaf_at, boxes, recent }
    }
}
