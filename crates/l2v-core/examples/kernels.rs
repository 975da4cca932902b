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

#[path = "../fixtures/synthetic.rs"]
mod synthetic;

use l2v_core::embedding::{Embedding, DIM};
use l2v_core::graph::SplitMix64;
use l2v_core::kernel::KernelPath;
use l2v_core::similarity::{BlockScorer, SimilarityMlp};
use l2v_core::topk::{Scored, TopK};
use std::fmt::Write as _;
use std::path::Path;

const BLOCK: usize = 256;
const JITTER: f64 = 0.0228;

fn cpu_ns() -> u64 {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid pointer to a timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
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
    let mut r = SplitMix64(99);
    let queries: Vec<Embedding> = (0..nq).map(|_| jitter(&rows[(r.next_u64() % n as u64) as usize], &mut r, 0.05)).collect();
    let topk = |path: KernelPath, q: &Embedding| -> (Vec<Scored>, f64, u64) {
        let pq = mlp.prepare(q);
        let mut bs = BlockScorer::with_path(path);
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
            let mut bs = BlockScorer::with_path(path);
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

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let write = args.iter().any(|a| a == "--write");
    let nums: Vec<usize> = args.iter().filter(|a| !a.starts_with("--")).map(|a| a.replace('_', "").parse().expect("a number")).collect();
    let n = nums.first().copied().unwrap_or(1_000_000);
    let nq = nums.get(1).copied().unwrap_or(20);
    let k = nums.get(2).copied().unwrap_or(200);

    // L2V_SIMILARITY=FILE measures another head (e.g. an installed model's) on the same rows
    let default = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/similarity.json");
    let models = std::env::var_os("L2V_SIMILARITY").map(std::path::PathBuf::from).unwrap_or(default);
    let shown = std::env::var("L2V_SIMILARITY").unwrap_or_else(|_| "models/similarity.json".into());
    let mlp = SimilarityMlp::from_json(&std::fs::read(&models).unwrap_or_else(|e| panic!("{}: {e}", models.display()))).expect("weights");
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
        against the reference's, ids and score bits, every query (the benchmark stops otherwise).\n\n\
        Why: `bf16-amx` computes each multiply-add as three bf16 tile products (hi·hi + lo·hi + hi·lo, fp32 accumulation), \
        so its certified bound is a few thousandths of a logit and only the rows near the k-th score are rescored; \
        `vdpbf16ps` does no more multiply-adds per cycle than fp32 FMA on this CPU, and its one-product bound (about a \
        third of a logit) is wider than the spread of the shipped model's scores, so most rows are rescored and it loses \
        to fp32 — `auto` does not choose it. The bound and its derivation: crates/l2v-core/src/kernel.rs. Timings on a \
        machine shared with other work vary by ±20 % from run to run (the load average is printed above).\n";
    out.push_str(notes);
    println!("{notes}");
    if write {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/results/kernels.md");
        std::fs::write(&p, format!("# Scoring kernels\n\n{out}")).expect("write docs/results/kernels.md");
        println!("wrote {}", p.display());
    }
}
