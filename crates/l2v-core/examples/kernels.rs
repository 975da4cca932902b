//! Scoring kernels compared: rows/s per path, and the exact top-k with a fast kernel and
//! fp32 rescoring against the fp32 AVX-512 kernel scoring every row.
//!
//!     nice -n 10 cargo run --release -p l2v-core --example kernels -- [ROWS] [QUERIES] [K] [--write]
//!
//! Defaults: 1,000,000 rows, 20 queries, k = 200. The model is the shipped
//! `models/similarity.json`; rows are the synthetic robot log of `evaluator::synthetic`
//! (unit-variance dimensions, like the encoder's means), queries jittered copies of random
//! rows. Times are this thread's CPU time (CLOCK_THREAD_CPUTIME_ID), the better number on a
//! shared machine; the portable fp32 path is timed on a slice of the rows (it is slow).
//! `--write` also writes the table to docs/results/kernels.md.

use l2v_core::embedding::Embedding;
use l2v_core::evaluator::synthetic;
use l2v_core::graph::SplitMix64;
use l2v_core::kernel::KernelPath;
use l2v_core::similarity::{BlockScorer, SimilarityMlp};
use l2v_core::topk::{Scored, TopK};
use std::fmt::Write as _;
use std::path::Path;

const BLOCK: usize = 256;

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

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let write = args.iter().any(|a| a == "--write");
    let nums: Vec<usize> = args.iter().filter(|a| !a.starts_with("--")).map(|a| a.replace('_', "").parse().expect("a number")).collect();
    let n = nums.first().copied().unwrap_or(1_000_000);
    let nq = nums.get(1).copied().unwrap_or(20);
    let k = nums.get(2).copied().unwrap_or(200);

    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/similarity.json");
    let mlp = SimilarityMlp::from_json(&std::fs::read(&models).expect("models/similarity.json")).expect("weights");
    let rows = synthetic::robot_log(n, 7);
    let ids: Vec<i64> = (0..n as i64).collect();
    let mut r = SplitMix64(99);
    let queries: Vec<Embedding> = (0..nq)
        .map(|_| {
            let e = rows[(r.next_u64() % n as u64) as usize];
            Embedding(std::array::from_fn(|d| e.0[d] + (r.normal() * 0.05) as f32))
        })
        .collect();

    let mut out = String::new();
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let _ = writeln!(out, "Command: `nice -n 10 cargo run --release -p l2v-core --example kernels -- {}`  ", args.join(" "));
    let _ = writeln!(
        out,
        "{n} rows (synthetic robot log), {nq} queries (jittered rows), k = {k}, models/similarity.json ({}×{} hidden); \
         one thread, CPU time; load average at start {}  \n",
        mlp.hidden().0,
        mlp.hidden().1,
        load.split(' ').take(3).collect::<Vec<_>>().join(" ")
    );

    // Reference answers: fp32 AVX-512 (or the best fp32 path here) scoring every row.
    let reference_path = KernelPath::F32Avx512.resolve();
    let mut reference: Vec<Vec<Scored>> = Vec::new();
    let mut ref_ms = Vec::new();
    for q in &queries {
        let pq = mlp.prepare(q);
        let mut bs = BlockScorer::with_path(reference_path);
        let t0 = cpu_ns();
        let mut top = TopK::new(k);
        for (c, chunk) in rows.chunks(BLOCK).enumerate() {
            bs.offer_block(&pq, &ids[c * BLOCK..c * BLOCK + chunk.len()], chunk, &mut top);
        }
        ref_ms.push((cpu_ns() - t0) as f64 / 1e6);
        reference.push(top.into_sorted());
    }
    let ref_med = median(&mut ref_ms);

    let _ = writeln!(out, "| path | kernel ns/row | kernel rows/s | exact top-{k} ms/query | ns/row | rows rescored in fp32 | speed-up | answers |");
    let _ = writeln!(out, "|---|---:|---:|---:|---:|---:|---:|---|");
    for path in [KernelPath::F32Scalar, KernelPath::F32Avx2, KernelPath::F32Avx512, KernelPath::Bf16Avx512, KernelPath::Bf16Amx] {
        if !path.available() {
            let _ = writeln!(out, "| {} | not available on this CPU | | | | | | |", path.name());
            continue;
        }
        // Kernel throughput: every row through the path's kernel (the fast kernel alone for
        // the bf16 paths). The portable path gets a slice of the rows.
        let slice = if path == KernelPath::F32Scalar { n.min(20_000) } else { n };
        let pq = mlp.prepare(&queries[0]);
        let mut bs = BlockScorer::with_path(path);
        let mut s = vec![0f32; BLOCK];
        let mut u = vec![0f32; BLOCK];
        let mut kernel_ns = Vec::new();
        for _ in 0..3 {
            let t0 = cpu_ns();
            for chunk in rows[..slice].chunks(BLOCK) {
                if path.is_fast() {
                    assert!(bs.fast_bounds(&pq, chunk, &mut s, &mut u));
                } else {
                    bs.score_exact(&pq, chunk, &mut s);
                }
            }
            kernel_ns.push((cpu_ns() - t0) as f64 / slice as f64);
        }
        let kns = median(&mut kernel_ns);

        // Exact top-k.
        let qn = if path == KernelPath::F32Scalar { 0 } else { nq };
        let mut ms = Vec::new();
        let mut rescored = 0u64;
        let mut all_same = true;
        for (qi, q) in queries.iter().enumerate().take(qn) {
            let pq = mlp.prepare(q);
            let mut bs = BlockScorer::with_path(path);
            let t0 = cpu_ns();
            let mut top = TopK::new(k);
            for (c, chunk) in rows.chunks(BLOCK).enumerate() {
                bs.offer_block(&pq, &ids[c * BLOCK..c * BLOCK + chunk.len()], chunk, &mut top);
            }
            ms.push((cpu_ns() - t0) as f64 / 1e6);
            rescored += bs.stats().exact;
            all_same &= same(&top.into_sorted(), &reference[qi]);
        }
        if qn == 0 {
            let _ = writeln!(
                out,
                "| {} | {kns:.1} | {:.2} M | (≈ {:.0} by the kernel) | | all | | (scores bit-identical: tested) |",
                path.name(),
                1e3 / kns,
                kns * n as f64 / 1e6
            );
            continue;
        }
        let med = median(&mut ms);
        let _ = writeln!(
            out,
            "| {} | {kns:.1} | {:.2} M | {med:.1} | {:.1} | {:.3} % | {:.2}× | {} |",
            path.name(),
            1e3 / kns,
            med * 1e6 / n as f64,
            100.0 * rescored as f64 / (qn * n) as f64,
            ref_med / med,
            if all_same { "identical (ids and score bits)" } else { "DIFFER" }
        );
        assert!(all_same, "{} gave other answers than fp32", path.name());
    }
    let _ = writeln!(
        out,
        "\nkernel: every row through the path's kernel (for bf16 paths the fast kernel with its bound, no rescoring). \
         exact top-{k}: blocks of {BLOCK} rows through `BlockScorer::offer_block`, median over the queries; speed-up against \
         the fp32 AVX-512 kernel scoring every row ({ref_med:.1} ms/query); rows rescored: the fraction of all rows scored in fp32 \
         (every row of the first blocks, until the top k is full, then those whose certified bound reaches the k-th score)."
    );
    print!("{out}");
    if write {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/results/kernels.md");
        let doc = format!("# Scoring kernels\n\n{out}");
        std::fs::write(&p, doc).expect("write docs/results/kernels.md");
        println!("wrote {}", p.display());
    }
}
