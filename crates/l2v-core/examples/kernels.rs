//! Scoring kernels compared: rows/s per path, and the exact top-k with a fast kernel and
//! fp32 rescoring against the fp32 AVX-512 kernel scoring every row.
//!
//!     nice -n 10 cargo run --release -p l2v-core --example kernels -- [ROWS] [QUERIES] [K] [--write]
//!
//! Defaults: 1,000,000 rows, 20 queries, k = 200. The model is the shipped
//! `models/similarity.json` (`L2V_SIMILARITY=FILE`: another one). Two data sets: the synthetic robot log of
//! `fixtures/synthetic.rs` (unit-variance dimensions, like the encoder's means; reproducible
//! anywhere), and, when the evaluator benchmark has cached them, the real scans embedded by
//! the shipped encoder, tiled to ROWS with the benchmarks' jitter (σ = 0.0228 per dimension).
//! Queries are jittered copies of random rows. Times are this thread's CPU time
//! (CLOCK_THREAD_CPUTIME_ID), the better number on a shared machine; the portable fp32 path
//! is timed on a slice of the rows only (it is slow). `--write` writes the tables to
//! docs/results/kernels.md.
//!
//! The path table runs with the cascade off (the paths alone); `--cascade` measures it.
//!
//! `--cascade`: instead, the certified cascade of a monotone head ([`l2v_core::cascade`]) off,
//! with its unit stages only, and on (the linear stage first), for `auto` and `f32-avx512`
//! (one row where both resolve to the same path), on 1 and 2 threads: ms and ns per row, and
//! the rows that reach each stage, the fast kernel and fp32; with `--write` to
//! docs/results/cascade.md.
//!
//! `--threads`: instead, the exact top-k on 1, 2, … threads (up to `l2v.threads`' default:
//! the cores visible, at most 8) through `parallel::ParallelTopK`, as `l2v_topk` runs it, in
//! wall-clock time; with `--write` to docs/results/threads.md.

#[path = "../fixtures/synthetic.rs"]
mod synthetic;

use l2v_core::embedding::{Embedding, DIM};
use l2v_core::graph::SplitMix64;
use l2v_core::kernel::KernelPath;
use l2v_core::parallel::ParallelTopK;
use l2v_core::similarity::{BlockScorer, ScorerStats, SimilarityMlp};
use l2v_core::topk::{Scored, TopK};
use std::fmt::Write as _;
use std::path::Path;

const BLOCK: usize = 256;
const JITTER: f64 = 0.0228;

fn cpu_ns() -> u64 {
    clock_ns(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time of every thread of the process (the work of a parallel search, whatever the load).
fn process_cpu_ns() -> u64 {
    clock_ns(libc::CLOCK_PROCESS_CPUTIME_ID)
}

fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid pointer to a timespec.
    unsafe { libc::clock_gettime(clock, &mut t) };
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn same(a: &[Scored], b: &[Scored]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.id == y.id && x.similarity.to_bits() == y.similarity.to_bits())
}

fn jitter(e: &Embedding, r: &mut SplitMix64, sigma: f64) -> Embedding {
    Embedding(std::array::from_fn(|d| e.0[d] + (r.normal() * sigma) as f32))
}

/// The real embeddings the evaluator benchmark caches (by model id), tiled to `n` rows.
fn real_rows(n: usize) -> Option<(Vec<Embedding>, usize)> {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    let manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(models.join("manifest.json")).ok()?).ok()?;
    let cache = std::env::temp_dir().join("l2v-bench").join(format!("real-{}.f32", manifest["model_id"].as_str()?));
    let b = std::fs::read(&cache).ok()?;
    let v: Vec<f32> = b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    let base: Vec<Embedding> = v.chunks_exact(DIM).map(|c| Embedding::from_slice(c).unwrap()).collect();
    let mut r = SplitMix64(17);
    let rows = (0..n).map(|i| if i < base.len() { base[i] } else { jitter(&base[i % base.len()], &mut r, JITTER) }).collect();
    Some((rows, base.len()))
}

/// One data set: the table of every path.
fn table(mlp: &SimilarityMlp, rows: &[Embedding], nq: usize, k: usize, out: &mut String) {
    let n = rows.len();
    let ids: Vec<i64> = (0..n as i64).collect();
    let queries = queries(rows, nq);
    let topk = |path: KernelPath, q: &Embedding| -> (Vec<Scored>, f64, u64) {
        let pq = mlp.prepare(q);
        let mut bs = BlockScorer::with_path(path).with_cascade(false);
        let t0 = cpu_ns();
        let mut top = TopK::new(k);
        for (c, chunk) in rows.chunks(BLOCK).enumerate() {
            bs.offer_block(&pq, &ids[c * BLOCK..c * BLOCK + chunk.len()], chunk, &mut top);
        }
        let ms = (cpu_ns() - t0) as f64 / 1e6;
        (top.into_sorted(), ms, bs.stats().exact)
    };
    let paths: Vec<KernelPath> = [KernelPath::F32Scalar, KernelPath::F32Avx2, KernelPath::F32Avx512, KernelPath::Bf16Avx512, KernelPath::Bf16Amx].into_iter().filter(|p| p.available()).collect();
    // The machine is shared: every measurement round takes each path in turn, so a change
    // of load falls on all of them alike.
    // Kernel throughput: every row through the path's kernel (for the bf16 paths the fast
    // kernel with its bound alone, no rescoring). The portable path gets a slice of the rows.
    let pq = mlp.prepare(&queries[0]);
    let mut kernel_ns = vec![Vec::new(); paths.len()];
    for _ in 0..3 {
        for (pi, &path) in paths.iter().enumerate() {
            let slice = if path == KernelPath::F32Scalar { n.min(20_000) } else { n };
            let mut bs = BlockScorer::with_path(path).with_cascade(false);
            let (mut s, mut u) = (vec![0f32; BLOCK], vec![0f32; BLOCK]);
            let t0 = cpu_ns();
            for chunk in rows[..slice].chunks(BLOCK) {
                if path.is_fast() {
                    assert!(bs.fast_bounds(&pq, chunk, &mut s, &mut u));
                } else {
                    bs.score_exact(&pq, chunk, &mut s);
                }
            }
            kernel_ns[pi].push((cpu_ns() - t0) as f64 / slice as f64);
        }
    }
    // Exact top-k per query on every path but the portable one; the reference is today's
    // way, the fp32 AVX-512 kernel scoring every row (the best fp32 path here).
    let reference_path = KernelPath::F32Avx512.resolve();
    let mut ms = vec![Vec::new(); paths.len()];
    let mut rescored = vec![0u64; paths.len()];
    let mut ref_ms = Vec::new();
    for q in &queries {
        let (want, t, _) = topk(reference_path, q);
        ref_ms.push(t);
        for (pi, &path) in paths.iter().enumerate() {
            if path == KernelPath::F32Scalar {
                continue;
            }
            let (top, t, exact) = topk(path, q);
            assert!(same(&top, &want), "{} gave other answers than fp32", path.name());
            ms[pi].push(t);
            rescored[pi] += exact;
        }
    }
    let ref_med = median(&mut ref_ms);

    let _ = writeln!(out, "| path | kernel ns/row | kernel rows/s | exact top-{k}: ms/query | ns/row | rows rescored in fp32 | speed-up | answers |");
    let _ = writeln!(out, "|---|---:|---:|---:|---:|---:|---:|---|");
    for (pi, &path) in paths.iter().enumerate() {
        let kns = median(&mut kernel_ns[pi]);
        if path == KernelPath::F32Scalar {
            let _ = writeln!(out, "| {} | {kns:.0} | {:.3} M | ≈ {:.0} (by the kernel) | | 100 % | | same scores, bit for bit (tests) |", path.name(), 1e3 / kns, kns * n as f64 / 1e6);
            continue;
        }
        let med = median(&mut ms[pi]);
        let _ = writeln!(
            out,
            "| {} | {kns:.1} | {:.2} M | {med:.1} | {:.1} | {:.3} % | {:.2}× | identical (ids, score bits) |",
            path.name(),
            1e3 / kns,
            med * 1e6 / n as f64,
            100.0 * rescored[pi] as f64 / (nq * n) as f64,
            ref_med / med
        );
    }
    for p in [KernelPath::F32Avx2, KernelPath::F32Avx512, KernelPath::Bf16Avx512, KernelPath::Bf16Amx].iter().filter(|p| !p.available()) {
        let _ = writeln!(out, "| {} | not available on this CPU | | | | | | |", p.name());
    }
    let _ = writeln!(out, "\nReference (fp32 AVX-512 scoring every row, as before this change): {ref_med:.1} ms/query.\n");
}

/// The queries of a data set: jittered copies of random rows (the same in both tables).
fn queries(rows: &[Embedding], nq: usize) -> Vec<Embedding> {
    let mut r = SplitMix64(99);
    (0..nq).map(|_| jitter(&rows[(r.next_u64() % rows.len() as u64) as usize], &mut r, 0.05)).collect()
}

/// Exact top-k on 1..=max threads, wall clock, the process-wide (auto) kernel path; every
/// answer checked against one thread's, ids and score bits.
fn threads_table(mlp: &SimilarityMlp, rows: &[Embedding], nq: usize, k: usize, out: &mut String) {
    let n = rows.len();
    let ids: Vec<i64> = (0..n as i64).collect();
    let max = l2v_core::parallel::default_threads();
    // As l2v_topk: batches of 16,384 rows per thread.
    let run = |threads: usize, q: &Embedding| -> (Vec<Scored>, f64, f64) {
        let pq = mlp.prepare(q);
        let (t0, c0) = (std::time::Instant::now(), process_cpu_ns());
        let mut t = ParallelTopK::with(k, threads, BlockScorer::new);
        let batch = threads * 16_384;
        for (c, chunk) in rows.chunks(batch).enumerate() {
            t.offer(&pq, &ids[c * batch..c * batch + chunk.len()], chunk);
        }
        let top = t.into_topk().into_sorted();
        (top, t0.elapsed().as_secs_f64() * 1e3, (process_cpu_ns() - c0) as f64 / 1e6)
    };
    let (mut ms, mut cpu) = (vec![Vec::new(); max], vec![Vec::new(); max]);
    // Round-robin over thread counts per query, so a change of load falls on all alike.
    for q in &queries(rows, nq) {
        let (want, t, c) = run(1, q);
        ms[0].push(t);
        cpu[0].push(c);
        for th in 2..=max {
            let (top, t, c) = run(th, q);
            assert!(same(&top, &want), "{th} threads gave other answers than one");
            ms[th - 1].push(t);
            cpu[th - 1].push(c);
        }
    }
    let _ = writeln!(out, "| threads | exact top-{k}: p50 wall ms/query | speed-up | p50 CPU ms/query, all threads | answers |");
    let _ = writeln!(out, "|---:|---:|---:|---:|---|");
    let one = median(&mut ms[0].clone());
    for (i, (m, c)) in ms.iter_mut().zip(cpu.iter_mut()).enumerate() {
        let med = median(m);
        let _ = writeln!(out, "| {} | {med:.1} | {:.2}× | {:.1} | {} |", i + 1, one / med, median(c), if i == 0 { "the reference" } else { "identical to 1 thread (ids, score bits)" });
    }
    let _ = writeln!(out);
}

/// The command line (`--write`, then ROWS QUERIES K) and the shipped model.
struct Setup {
    args: Vec<String>,
    write: bool,
    n: usize,
    nq: usize,
    k: usize,
    mlp: SimilarityMlp,
}

fn setup() -> Setup {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let write = args.iter().any(|a| a == "--write");
    let nums: Vec<usize> = args.iter().filter(|a| !a.starts_with("--")).map(|a| a.replace('_', "").parse().expect("a number")).collect();
    // L2V_SIMILARITY=FILE measures another head (e.g. an installed model's) on the same rows
    let default = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/similarity.json");
    let models = std::env::var_os("L2V_SIMILARITY").map(std::path::PathBuf::from).unwrap_or(default);
    let mlp = SimilarityMlp::from_json(&std::fs::read(&models).unwrap_or_else(|e| panic!("{}: {e}", models.display()))).expect("weights");
    Setup { write, n: nums.first().copied().unwrap_or(1_000_000), nq: nums.get(1).copied().unwrap_or(20), k: nums.get(2).copied().unwrap_or(200), mlp, args }
}

fn main() {
    let Setup { args, write, n, nq, k, mlp } = setup();
    if args.iter().any(|a| a == "--threads") {
        return threads_main(Setup { args, write, n, nq, k, mlp });
    }
    if args.iter().any(|a| a == "--cascade") {
        // `--stages=32x32,64x64`: other stages than the built-in ones (same answers).
        let mlp = match args.iter().find_map(|a| a.strip_prefix("--stages=")) {
            None => mlp,
            Some(spec) => {
                let stages: Vec<(usize, usize)> = spec.split(',').map(|p| p.split_once('x').map(|(u, o)| (u.parse().expect("units"), o.parse().expect("units"))).expect("UNITSxUNITS")).collect();
                mlp.with_cascade_stages(&stages).expect("stages that fit a monotone model")
            }
        };
        return cascade_main(Setup { args, write, n, nq, k, mlp });
    }
    let shown = std::env::var("L2V_SIMILARITY").unwrap_or_else(|_| "models/similarity.json".into());
    let cpu = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())).unwrap_or_default();
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let mut out = String::new();
    let _ = writeln!(out, "Command: `nice -n 10 cargo run --release -p l2v-core --example kernels -- {}`  ", args.join(" "));
    let _ = writeln!(
        out,
        "Machine: {cpu} ({} CPUs visible, shared with other work; one thread used); load average at start {}.  \n\
         Model: {shown} ({}×{} hidden, {} multiply-adds per row); {nq} queries (jittered rows), k = {k}; \
         blocks of {BLOCK} rows through `BlockScorer::offer_block`. Auto resolves to `{}` here.\n",
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        load.split(' ').take(3).collect::<Vec<_>>().join(" "),
        mlp.hidden().0,
        mlp.hidden().1,
        DIM * mlp.hidden().0 + mlp.hidden().0 * mlp.hidden().1 + mlp.hidden().1,
        KernelPath::Auto.resolve().name()
    );
    let _ = writeln!(out, "## {n} rows: synthetic robot log\n");
    print!("{out}");
    let mut t = String::new();
    table(&mlp, &synthetic::robot_log(n, 7), nq, k, &mut t);
    print!("{t}");
    out.push_str(&t);
    match real_rows(n) {
        Some((rows, base)) => {
            let h = format!("## {n} rows: real embeddings ({base} scans of ../shared/data by the shipped encoder, tiled with jitter)\n\n");
            print!("{h}");
            let mut t = String::new();
            table(&mlp, &rows, nq, k, &mut t);
            print!("{t}");
            out.push_str(&h);
            out.push_str(&t);
        }
        None => println!("(no cached real embeddings: run `cargo bench -p l2v-core --bench evaluators -- --scenarios real --rows 0 --nard-queries 0` once)"),
    }
    let notes = "Columns: *kernel* — every row through the path's kernel (for the bf16 paths the fast kernel and its \
        certified bound only, no rescoring; median of 3 passes). *exact top-k* — the whole search, median over the queries: \
        fast kernel, then fp32 rescoring of every row whose bound reaches the running k-th score (and of every row until k are \
        in). *rows rescored* — the share of all rows scored in fp32. *speed-up* — against the reference. *answers* — the top k \
        against the reference's, ids and score bits, every query (the benchmark stops otherwise). The certified cascade of \
        monotone heads is off in this table (the paths alone); `--cascade` measures it (docs/results/cascade.md).\n\n\
        Why: `bf16-amx` computes each multiply-add as three bf16 tile products (hi·hi + lo·hi + hi·lo, fp32 accumulation), \
        so its certified bound is a few thousandths of a logit and only the rows near the k-th score are rescored. \
        `bf16-avx512` (`vdpbf16ps`) does one bf16 product per multiply-add: its bound keeps 8 bits per operand, so how \
        many rows it rescores depends on how wide the model's scores spread against it, and its speed on the CPU \
        (on Intel Sapphire Rapids no more multiply-adds per cycle than fp32 FMA; on AMD EPYC with AVX512-BF16 about \
        three times as many). `auto` takes AMX, else AVX512-BF16, else fp32, and a scorer that rescores more than a \
        quarter of its rows turns to fp32. The bound and its derivation: crates/l2v-core/src/kernel.rs. Timings on a \
        machine shared with other work vary by ±20 % from run to run (the load average is printed above).\n";
    out.push_str(notes);
    println!("{notes}");
    if write {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/results/kernels.md");
        std::fs::write(&p, format!("# Scoring kernels\n\n{out}")).expect("write docs/results/kernels.md");
        println!("wrote {}", p.display());
    }
}

fn threads_main(Setup { args, write, n, nq, k, mlp }: Setup) {
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let cpu = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())).unwrap_or_default();
    let mut out = String::new();
    let _ = writeln!(out, "Command: `nice -n 10 cargo run --release -p l2v-core --example kernels -- {}`  ", args.join(" "));
    let _ = writeln!(
        out,
        "{cpu}, {} CPUs visible (shared with other work); load average at start {}. Path `{}` (auto); {nq} queries, k = {k}; \
         wall-clock time of `ParallelTopK` (one top k shared by the threads, blocks of 256 rows taken in turn), batches of 16,384 rows per thread as in `l2v_topk`, \
         and the CPU time of all its threads (the work: if it stays that of one thread, the wall time divides by the \
         threads wherever the cores are free; on a loaded machine the wall time shows the load).\n",
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        load.split(' ').take(3).collect::<Vec<_>>().join(" "),
        KernelPath::Auto.resolve().name()
    );
    let _ = writeln!(out, "## {n} rows: synthetic robot log\n");
    threads_table(&mlp, &synthetic::robot_log(n, 7), nq, k, &mut out);
    if let Some((rows, base)) = real_rows(n) {
        let _ = writeln!(out, "## {n} rows: real embeddings ({base} scans, tiled with jitter)\n");
        threads_table(&mlp, &rows, nq, k, &mut out);
    }
    out.push_str(
        "Reading the table: the CPU column is the work of a query summed over its threads; where it stays near one \
         thread's, the threads add no work, and the wall time is that work divided by the threads whenever that many \
         cores are free. On a shared machine whose load average exceeds its cores a second thread finds no free core, \
         and the wall time shows the load, not the method (compare the load average above). The threads: \
         crates/l2v-core/src/parallel.rs; in SQL: `l2v.threads`, docs/results/index-bench.md.\n",
    );
    print!("{out}");
    if write {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/results/threads.md");
        std::fs::write(&p, format!("# All cores for one query\n\n{out}")).expect("write docs/results/threads.md");
        println!("wrote {}", p.display());
    }
}

/// The cascade off, its unit stages alone, and with the linear stage first: per path and
/// thread count, the exact top-k's wall time per query (median), its CPU time over all
/// threads, and where the rows went (summed over queries).
fn cascade_table(mlp: &SimilarityMlp, stages_only: Option<&SimilarityMlp>, rows: &[Embedding], nq: usize, k: usize, out: &mut String) {
    let n = rows.len();
    let ids: Vec<i64> = (0..n as i64).collect();
    let mut paths: Vec<KernelPath> = [KernelPath::Auto, KernelPath::F32Avx512].into_iter().map(|p| p.resolve()).collect();
    paths.dedup();
    // Mode 0: cascade off; 1: the unit stages alone (no linear stage); 2: as shipped.
    let modes: &[u8] = if stages_only.is_some() { &[0, 1, 2] } else { &[0, 2] };
    let run = |path: KernelPath, mode: u8, threads: usize, q: &Embedding| {
        let (mlp, cascade) = match mode {
            1 => (stages_only.expect("listed"), true),
            m => (mlp, m == 2),
        };
        let pq = mlp.prepare(q);
        let (t0, c0) = (std::time::Instant::now(), process_cpu_ns());
        let mut t = ParallelTopK::with(k, threads, || BlockScorer::with_path(path).with_cascade(cascade));
        let batch = threads * 16_384;
        for (c, chunk) in rows.chunks(batch).enumerate() {
            t.offer(&pq, &ids[c * batch..c * batch + chunk.len()], chunk);
        }
        let stats = t.stats();
        let top = t.into_topk().into_sorted();
        (top, t0.elapsed().as_secs_f64() * 1e3, (process_cpu_ns() - c0) as f64 / 1e6, stats)
    };
    // Configurations: path × cascade × threads, taken in turn per query (a change of load
    // falls on all alike); every answer checked against the first's (ids, score bits).
    let mut configs = Vec::new();
    for &path in &paths {
        for &mode in modes {
            for threads in [1usize, 2] {
                configs.push((path, mode, threads));
            }
        }
    }
    let mut ms = vec![Vec::new(); configs.len()];
    let mut cpu = vec![Vec::new(); configs.len()];
    let mut st = vec![ScorerStats::default(); configs.len()];
    for q in &queries(rows, nq) {
        let mut want = None;
        for (ci, &(path, mode, threads)) in configs.iter().enumerate() {
            let (top, t, c, s) = run(path, mode, threads, q);
            match &want {
                None => want = Some(top),
                Some(w) => assert!(same(&top, w), "{} cascade mode {mode} {threads} threads gave other answers", path.name()),
            }
            ms[ci].push(t);
            cpu[ci].push(c);
            st[ci] = st[ci] + s;
        }
    }
    let pct = |v: u64| format!("{:.2} %", 100.0 * v as f64 / (nq * n) as f64);
    let stage_sizes: Vec<(usize, usize)> = mlp.cascade().map(|c| c.stages().to_vec()).unwrap_or_default();
    let stage_cols: String = stage_sizes.iter().map(|(u, o)| format!(" rows into stage {u}×{o} |")).collect();
    let _ = writeln!(out, "| path | cascade | threads | p50 wall ms/query | p50 CPU ms/query, all threads | CPU ns/row | speed-up (CPU) | rows into the linear stage |{stage_cols} rows past the cascade | rows through the fast kernel | rows scored in fp32 | answers |");
    let _ = writeln!(out, "|---|---|---:|---:|---:|---:|---:|---:|{}---:|---:|---:|---|", "---:|".repeat(stage_sizes.len()));
    let cpu_med: Vec<f64> = cpu.iter_mut().map(|c| median(c)).collect();
    for (ci, &(path, mode, threads)) in configs.iter().enumerate() {
        let med = median(&mut ms[ci]);
        let s = st[ci];
        let cascade = mode > 0;
        // Against the same path and thread count with the cascade off.
        let off = configs.iter().position(|c| *c == (path, 0, threads)).expect("listed");
        let stages: String = s.stage[..stage_sizes.len()].iter().map(|v| format!(" {} |", if cascade { pct(*v) } else { "–".into() })).collect();
        let _ = writeln!(
            out,
            "| {} | {} | {threads} | {med:.1} | {:.1} | {:.1} | {:.2}× | {} |{stages} {} | {} | {} | {} |",
            path.name(),
            ["off", "unit stages only", "on (linear + unit stages)"][mode as usize],
            cpu_med[ci],
            cpu_med[ci] * 1e6 / n as f64,
            cpu_med[off] / cpu_med[ci],
            if mode == 2 { pct(s.linear) } else { "–".into() },
            if cascade { pct(s.survived) } else { "–".into() },
            pct(s.fast),
            pct(s.exact),
            if ci == 0 { "the reference" } else { "identical (ids, score bits)" }
        );
    }
    let _ = writeln!(out);
}

/// The benchmark's model loaded again, with the same cascade stages.
fn reload(mlp: &SimilarityMlp) -> SimilarityMlp {
    let default = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/similarity.json");
    let models = std::env::var_os("L2V_SIMILARITY").map(std::path::PathBuf::from).unwrap_or(default);
    let m = SimilarityMlp::from_json(&std::fs::read(&models).expect("read again")).expect("weights");
    match mlp.cascade() {
        Some(c) => m.with_cascade_stages(c.stages()).expect("the same stages"),
        None => m,
    }
}

fn cascade_main(Setup { args, write, n, nq, k, mlp }: Setup) {
    let uptime = std::process::Command::new("uptime").output().map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string()).unwrap_or_default();
    let cpu = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())).unwrap_or_default();
    let mut out = String::new();
    let _ = writeln!(out, "Command: `nice -n 10 cargo run --release -p l2v-core --example kernels -- {}`  ", args.join(" "));
    let stages = match mlp.cascade() {
        Some(c) => format!("cascade stages (layer-1 × layer-2 units) {}", c.stages().iter().map(|(u, o)| format!("{u}×{o}")).collect::<Vec<_>>().join(", ")),
        None => "**not monotone: no cascade, both settings run the same path**".into(),
    };
    let _ = writeln!(
        out,
        "Machine: {cpu} ({} CPUs visible, shared with other work); `uptime` at start: {uptime}.  \n\
         Model: {} ({}×{} hidden; {stages}); {nq} queries (jittered rows), k = {k}; `ParallelTopK` (as `l2v_topk`), \
         batches of 16,384 rows per thread. Shares of rows are of all rows of all queries.\n",
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        std::env::var("L2V_SIMILARITY").unwrap_or_else(|_| "models/similarity.json".into()),
        mlp.hidden().0,
        mlp.hidden().1,
    );
    print!("{out}");
    let mut sets: Vec<(String, Vec<Embedding>)> = Vec::new();
    if let Some((rows, base)) = real_rows(n) {
        sets.push((format!("{n} rows: real embeddings ({base} scans of ../shared/data by the shipped encoder, tiled with jitter)"), rows));
    } else {
        println!("(no cached real embeddings: run `cargo bench -p l2v-core --bench evaluators -- --scenarios real --rows 0 --nard-queries 0` once)");
    }
    sets.push((format!("{n} rows: synthetic robot log"), synthetic::robot_log(n, 7)));
    // The same cascade without its linear stage, beside it (answers identical).
    let stages_only = mlp.cascade().is_some().then(|| reload(&mlp).with_cascade_linear(false).expect("a cascade"));
    for (title, rows) in sets {
        let mut t = format!("## {title}\n\n");
        cascade_table(&mlp, stages_only.as_ref(), &rows, nq, k, &mut t);
        print!("{t}");
        out.push_str(&t);
    }
    out.push_str(
        "Columns: *cascade* — off; *unit stages only*: the truncated networks without the linear stage; *on*: as shipped, \
         the linear stage (`c + u·x`, one multiply-add per dimension, see crates/l2v-core/src/cascade.rs) first. *rows into \
         the linear stage* — every row once the top k is full. *rows into stage u units* — rows the truncated network of `u` \
         first-layer units scored (the rows no earlier stage could rule out). *rows past the cascade* — rows \
         no stage ruled out; they go on to the fast kernel (AMX bf16x3, `auto`) or straight to fp32. *rows scored in fp32* — \
         exact scores (every row until k are in, then those whose bound reaches the k-th score). *CPU* — the CPU time of all the search's threads (the work; on a loaded machine the better \
         number), and per row; *speed-up* against the same path and threads with the cascade off. Answers: every \
         configuration's top k against the first's, ids and score bits, every query (the benchmark stops otherwise). \
         The bound and why it is certified: crates/l2v-core/src/cascade.rs. Wall times on a shared machine show its load \
         (`uptime` above); the CPU column is the work.\n",
    );
    if write {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/results/cascade.md");
        std::fs::write(&p, format!("# Certified cascade (monotone heads)\n\n{out}")).expect("write docs/results/cascade.md");
        println!("wrote {}", p.display());
    }
}
