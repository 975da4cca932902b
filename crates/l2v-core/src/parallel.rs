//! All cores for one query: blocks of rows scored on worker threads.
//!
//! The threads do pure arithmetic on rows the caller already read (the kernels of
//! [`crate::similarity`] and [`crate::kernel`], a top-k set each): no allocation through the
//! database, no errors raised, no signals, so the extension can use them inside a backend.
//! The calling thread takes a share itself and joins the others before returning
//! (`std::thread::scope`), so no thread outlives a call and a panic in one reaches the
//! caller.
//!
//! Answers do not depend on the thread count: the threads take blocks of rows in turn from a
//! shared counter (a thread slowed by the load, or joining late, takes fewer) and share one
//! [`TopK`]. Each scores a block with the shared k-th score as its cut (read without a lock,
//! [`SharedThreshold`]), so two threads rule out as many rows as one, and offers the rows
//! that reach it to the shared set under its lock. A row of the top k of all rows reaches
//! every cut (a cut is the k-th score of rows offered so far), so it is offered; the set is
//! then the top k of all rows whatever the order, by the one key of [`crate::topk`]. Every
//! row's score is the fp32 kernel's, the same bits in any block, so ids and score bits are
//! identical for 1 and N threads (tested).
//!
//! AMX: Linux grants the tile state per process (`arch_prctl(ARCH_REQ_XCOMP_PERM)` applies
//! to every thread of the process, present and future; see the kernel's
//! Documentation/arch/x86/xstate.rst), so [`crate::kernel::amx_enabled`], asked once, holds
//! for the workers too; each kernel call loads its own tile configuration on its thread.

use crate::embedding::Embedding;
use crate::similarity::{BlockScorer, PreparedQuery, ScorerStats};
use crate::topk::{SharedThreshold, TopK};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Upper end of the thread count: one query should not take a large server's every core.
pub const MAX_THREADS: usize = 8;

/// Rows per kernel call within a thread's share (hidden activations stay in cache).
pub const BLOCK: usize = 256;

/// Rows below which one more thread costs more (a spawn and a join, tens of µs) than it
/// saves: a share is at least this long.
pub const MIN_ROWS_PER_THREAD: usize = 2048;

static THREADS: AtomicUsize = AtomicUsize::new(0);

/// The default: the cores this process may use, at most [`MAX_THREADS`], as found the first
/// time (`available_parallelism` reads the affinity mask and cgroup files: ~3 % of an anytime
/// index scan of 500 rows when asked every scan, in `perf`).
pub fn default_threads() -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *CORES.get_or_init(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).clamp(1, MAX_THREADS))
}

/// Sets the process-wide thread count for one query (`0`: [`default_threads`]); clamped to
/// `1..=MAX_THREADS`. The extension's `l2v.threads`; tests and benchmarks force one.
pub fn set_threads(n: usize) {
    THREADS.store(n.min(MAX_THREADS), Ordering::Relaxed);
}

/// The thread count a query uses now.
pub fn threads() -> usize {
    match THREADS.load(Ordering::Relaxed) {
        0 => default_threads(),
        n => n,
    }
}

/// Runs `work(i, &mut parts[i])` for every part, part 0 on the calling thread and the others
/// on scoped threads, and returns once all are done: the one place threads are started.
/// The threads start with every signal blocked, so the process's signals (a database's
/// cancel and latch handlers) keep running on the calling thread only. A thread the OS
/// refuses to start leaves its part to the calling thread.
pub fn for_each_part<T: Send>(parts: &mut [T], work: impl Fn(usize, &mut T) + Sync) {
    match parts {
        [] => {}
        [one] => work(0, one),
        _ => run_parts(parts, 1, work, || ()),
    }
}

/// Runs parts `1..` on threads of their own while the calling thread runs `caller` (the
/// database reading the next rows, say), then part 0 on the calling thread (a lone part
/// gets a thread: the reading and the work still overlap); returns `caller`'s result once
/// all are done. Work that claims its share as it goes ([`ParallelTopK`]) leaves part 0
/// what the others have not taken, so the calling thread does not idle once it has read.
/// If `caller` panics (a database error), the threads finish their parts first.
pub fn for_each_part_while<T: Send, R>(parts: &mut [T], work: impl Fn(usize, &mut T) + Sync, caller: impl FnOnce() -> R) -> R {
    match parts.len() {
        0 => caller(),
        1 => run_parts(parts, 0, work, caller),
        _ => run_parts(parts, 1, work, caller),
    }
}

/// Parts `on_caller..` on scoped threads (signals blocked), `caller` then parts
/// `..on_caller` and any part the OS refused a thread for on the calling thread.
fn run_parts<T: Send, R>(parts: &mut [T], on_caller: usize, work: impl Fn(usize, &mut T) + Sync, caller: impl FnOnce() -> R) -> R {
    let slots: Vec<Mutex<&mut T>> = parts.iter_mut().map(Mutex::new).collect();
    let run = |i: usize| work(i, &mut slots[i].lock().unwrap_or_else(|e| e.into_inner()));
    std::thread::scope(|s| {
        let mut refused = Vec::new();
        {
            let _blocked = SignalsBlocked::new();
            for i in on_caller..slots.len() {
                let run = &run;
                if std::thread::Builder::new().name(format!("l2v-score-{i}")).spawn_scoped(s, move || run(i)).is_err() {
                    refused.push(i);
                }
            }
        }
        let r = caller();
        (0..on_caller).chain(refused).for_each(run);
        r
    })
}

/// Every signal blocked on the calling thread while it lives (threads started meanwhile
/// inherit the mask); the previous mask restored on drop, also when unwinding.
struct SignalsBlocked {
    #[cfg(unix)]
    old: Option<libc::sigset_t>,
}

impl SignalsBlocked {
    fn new() -> Self {
        #[cfg(unix)]
        // SAFETY: sigfillset and pthread_sigmask only write the two local sets they are
        // given (zeroed, valid sigset_t storage); pthread_sigmask changes this thread's mask.
        unsafe {
            let mut all: libc::sigset_t = std::mem::zeroed();
            let mut old: libc::sigset_t = std::mem::zeroed();
            libc::sigfillset(&mut all);
            let ok = libc::pthread_sigmask(libc::SIG_BLOCK, &all, &mut old) == 0;
            SignalsBlocked { old: ok.then_some(old) }
        }
        #[cfg(not(unix))]
        SignalsBlocked {}
    }
}

impl Drop for SignalsBlocked {
    fn drop(&mut self) {
        #[cfg(unix)]
        if let Some(old) = &self.old {
            // SAFETY: restores the mask `new` saved, on the thread that saved it (the guard
            // is private and lives in one block of `for_each_part`, never moved).
            unsafe { libc::pthread_sigmask(libc::SIG_SETMASK, old, std::ptr::null_mut()) };
        }
    }
}

/// How many parts `n` items split into for `threads` threads: every part at least
/// `min_per_part` long, at most `threads` parts, at least one.
pub fn parts_for(n: usize, threads: usize, min_per_part: usize) -> usize {
    (n / min_per_part.max(1)).clamp(1, threads.max(1))
}

/// The range of part `i` of `n` items in `parts` contiguous parts (sizes differ by at most one).
pub fn part_range(n: usize, parts: usize, i: usize) -> std::ops::Range<usize> {
    let (q, r) = (n / parts, n % parts);
    let start = i * q + i.min(r);
    start..start + q + usize::from(i < r)
}

/// One thread's state: its scorer, and the rows of a block that may enter the top k.
struct Part {
    scorer: BlockScorer,
    entering: Vec<(i64, f32)>,
}

/// The one top k the threads share, and its k-th score for reading without the lock.
struct Shared {
    top: Mutex<TopK>,
    kth: SharedThreshold,
}

impl Part {
    /// Blocks of the rows claimed in turn from `next` (a block index) until none is left:
    /// each scored with the shared k-th score as its cut, the rows that reach it offered to
    /// the shared top k (after the first blocks, a few rows a block, so the lock is rarely
    /// taken and never waited on long).
    fn offer_claimed(&mut self, pq: &PreparedQuery, ids: &[i64], rows: &[Embedding], next: &AtomicUsize, shared: &Shared) {
        loop {
            let start = next.fetch_add(1, Ordering::Relaxed).saturating_mul(BLOCK);
            if start >= rows.len() {
                return;
            }
            let r = start..(start + BLOCK).min(rows.len());
            let (ids, t) = (&ids[r.clone()], shared.kth.get());
            let entering = &mut self.entering;
            entering.clear();
            self.scorer.score_reaching(pq, &rows[r], t, |i, s| {
                // Ties with the k-th may still enter (by id); lower scores cannot.
                if t.is_none_or(|t| s.total_cmp(&t).is_ge()) {
                    entering.push((ids[i], s));
                }
            });
            if !entering.is_empty() {
                let mut top = shared.top.lock().unwrap_or_else(|e| e.into_inner());
                for (id, s) in entering.iter() {
                    top.offer(*id, *s);
                }
                if let Some(t) = top.threshold() {
                    shared.kth.raise(t);
                }
            }
        }
    }
}

/// The exact top k of rows offered in batches, scored on [`threads`] threads (see the module
/// notes). Offer large batches (thousands of rows per thread); finish with
/// [`Self::into_topk`].
pub struct ParallelTopK {
    parts: Vec<Part>,
    shared: Shared,
}

impl ParallelTopK {
    /// With the process-wide thread count and kernel path.
    pub fn new(k: usize) -> Self {
        ParallelTopK::with(k, threads(), BlockScorer::new)
    }

    /// With `threads` threads, each with the scorer `scorer()` makes.
    pub fn with(k: usize, threads: usize, scorer: impl Fn() -> BlockScorer) -> Self {
        let parts = (0..threads.clamp(1, MAX_THREADS)).map(|_| Part { scorer: scorer(), entering: Vec::new() }).collect();
        ParallelTopK { parts, shared: Shared { top: Mutex::new(TopK::new(k)), kth: SharedThreshold::new() } }
    }

    pub fn threads(&self) -> usize {
        self.parts.len()
    }

    /// Offers every row (`ids[i]` is row `i`'s id) with its exact score; a batch too small to
    /// share is scored on fewer threads.
    pub fn offer(&mut self, pq: &PreparedQuery, ids: &[i64], rows: &[Embedding]) {
        let used = self.used(ids, rows);
        let (next, shared) = (AtomicUsize::new(0), &self.shared);
        for_each_part(&mut self.parts[..used], |_, p| p.offer_claimed(pq, ids, rows, &next, shared));
    }

    /// [`Self::offer`] on the other threads while the calling thread runs `caller` (reads
    /// the next batch: reading and scoring overlap), after which it scores what they have
    /// not taken yet; returns `caller`'s result.
    pub fn offer_while<R>(&mut self, pq: &PreparedQuery, ids: &[i64], rows: &[Embedding], caller: impl FnOnce() -> R) -> R {
        let used = if rows.is_empty() { 0 } else { self.used(ids, rows) };
        let (next, shared) = (AtomicUsize::new(0), &self.shared);
        for_each_part_while(&mut self.parts[..used], |_, p| p.offer_claimed(pq, ids, rows, &next, shared), caller)
    }

    /// How many threads share `rows`.
    fn used(&self, ids: &[i64], rows: &[Embedding]) -> usize {
        assert_eq!(ids.len(), rows.len(), "ParallelTopK: one id per row");
        parts_for(rows.len(), self.parts.len(), MIN_ROWS_PER_THREAD)
    }

    /// The work of every thread's scorer, summed.
    pub fn stats(&self) -> ScorerStats {
        self.parts.iter().fold(ScorerStats::default(), |a, p| a + p.scorer.stats())
    }

    /// The top k: the same set, scores and order whatever the thread count.
    pub fn into_topk(self) -> TopK {
        self.shared.top.into_inner().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::KernelPath;
    use crate::kernel::tests::real_mlp;
    use crate::synthetic::robot_log;

    #[test]
    fn part_ranges_cover_everything_once() {
        for n in [0usize, 1, 5, 7, 100, 4097] {
            for parts in 1..=5 {
                let mut next = 0;
                for i in 0..parts {
                    let r = part_range(n, parts, i);
                    assert_eq!(r.start, next);
                    next = r.end;
                }
                assert_eq!(next, n);
            }
        }
        assert_eq!(parts_for(100, 8, 2048), 1);
        assert_eq!(parts_for(5000, 8, 2048), 2);
        assert_eq!(parts_for(1 << 20, 3, 2048), 3);
    }

    /// Ids and score bits identical for 1, 2, 3 and 8 threads, on every kernel path this CPU
    /// runs, with near-ties (duplicated rows) and k above and below the row count.
    #[test]
    fn answers_do_not_depend_on_threads() {
        let mlp = real_mlp();
        let mut rows = robot_log(12_000, 7);
        // Near-ties and exact ties: copies of rows, some jittered by one ulp-scale step.
        for i in 0..400 {
            let mut e = rows[i * 13];
            if i % 2 == 0 {
                e.0[i % 32] = e.0[i % 32].next_up();
            }
            rows.push(e);
        }
        let ids: Vec<i64> = (0..rows.len() as i64).map(|i| (i * 7919) % 100_003).collect();
        for qi in 0..6 {
            // Queries near rows: the case where many rows score close to the k-th.
            let mut q = rows[qi * 1999];
            q.0[qi] += 0.01;
            let pq = mlp.prepare(&q);
            for path in KernelPath::ALL.into_iter().filter(|p| p.available() && *p != KernelPath::F32Scalar) {
                let k = [1, 200, 20_000][qi % 3];
                let run = |threads: usize| {
                    let mut t = ParallelTopK::with(k, threads, || BlockScorer::with_path(path));
                    // Batches as l2v_topk offers them: the first while "reading" the second.
                    let read = t.offer_while(&pq, &ids[..5000], &rows[..5000], || 5000);
                    t.offer(&pq, &ids[read..], &rows[read..]);
                    t.into_topk().into_sorted().iter().map(|s| (s.id, s.similarity.to_bits())).collect::<Vec<_>>()
                };
                let one = run(1);
                assert_eq!(one.len(), k.min(rows.len()));
                for threads in [2, 3, 8] {
                    assert_eq!(run(threads), one, "query {qi}, {path:?}, {threads} threads");
                }
            }
        }
    }
}
