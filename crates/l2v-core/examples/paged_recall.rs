//! Recall of the index's evaluator (`l2v_core::paged`, Algorithm 1 over leaves) in anytime
//! mode, by the size of its expansion set K, on real embeddings tiled to N rows:
//!
//!     cargo run --release -p l2v-core --example paged_recall -- [N=100000] [queries=10]
//!
//! Reads the real embeddings the evaluator benchmark caches (run
//! `cargo bench -p l2v-core --bench evaluators` once) and the bundle in models/.
use l2v_core::embedding::{Embedding, DIM};
use l2v_core::evaluator::brute_force;
use l2v_core::graph::{GraphParams, SplitMix64};
use l2v_core::paged::*;
use std::collections::HashSet;
use std::path::Path;

fn main() {
    let arg = |i: usize, d: usize| std::env::args().nth(i).map(|s| s.parse().expect("a number")).unwrap_or(d);
    let (n, nq, k) = (arg(1, 100_000), arg(2, 10), 200);
    let args: Vec<String> = std::env::args().skip(1).collect();
    println!("Command: `cargo run --release -p l2v-core --example paged_recall -- {}`  \n", args.join(" "));
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    let bundle = l2v_core::bundle::Bundle::from_dir(&models).expect("models/");
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!("Model {} (similarity.json sha256 {}); load average at start {}  \n", bundle.manifest.model_id, bundle.manifest.files.similarity.sha256, load.split(' ').take(3).collect::<Vec<_>>().join(" "));
    let cache = std::env::temp_dir().join("l2v-bench").join(format!("real-{}.f32", bundle.manifest.model_id));
    let Ok(b) = std::fs::read(&cache) else {
        eprintln!("SKIP: no cached real embeddings at {} (run cargo bench -p l2v-core --bench evaluators)", cache.display());
        return;
    };
    let v: Vec<f32> = b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    let base: Vec<Embedding> = v.chunks_exact(DIM).map(|c| Embedding::from_slice(c).unwrap()).collect();
    // Tiled with the jitter of the benchmarks (σ = 0.0228 per dimension).
    let mut r = SplitMix64(1);
    let mut jitter = |e: &Embedding, r: &mut SplitMix64| Embedding(std::array::from_fn(|d| e.0[d] + (r.normal() * 0.0228) as f32));
    let rows: Vec<Embedding> = (0..n).map(|i| if i < base.len() { base[i] } else { jitter(&base[i % base.len()], &mut r) }).collect();
    let ids: Vec<i64> = (0..n as i64).collect();
    let mlp = &bundle.similarity;
    let eps = bundle.manifest.epsilon.map(|e| e as f32).unwrap_or(f32::INFINITY);
    let (mut store, boxes) = MemoryLeaves::build(&ids, &rows, 47, &GraphParams { epsilon: eps, max_degree: MAX_DEGREE, ..Default::default() });
    let lo: Vec<f32> = boxes.iter().flat_map(|b| b.0 .0).collect();
    let hi: Vec<f32> = boxes.iter().flat_map(|b| b.1 .0).collect();
    let nl = boxes.len();
    let qs: Vec<Embedding> = (0..nq).map(|i| jitter(&rows[(i * 7919) % n], &mut r)).collect();
    let truths: Vec<HashSet<i64>> = qs.iter().map(|q| brute_force(&mlp.prepare(q), &ids, &rows, k).iter().map(|s| s.id).collect()).collect();
    println!("N = {n}, top-{k}, {nq} queries: mean recall in anytime mode (l2v.max_evaluations = fraction × N)\n");
    println!("| K (expansion set) | 2 % | 5 % | 10 % | 20 % | 40 % |\n|---|---:|---:|---:|---:|---:|");
    for factor in [1usize, 5, EXPANSION_FACTOR] {
        let mut line = format!("| {factor}·k |");
        for frac in [0.02, 0.05, 0.1, 0.2, 0.4] {
            let mut rec = 0.0;
            for (q, truth) in qs.iter().zip(&truths) {
                let pq = mlp.prepare(q);
                let p = SearchParams { k, expansion: factor * k, max_evaluations: Some((n as f64 * frac) as u64), ..Default::default() };
                let mut s = PagedSearch::new(nl, box_bound_fn(mlp, q, lo.clone(), hi.clone()), p);
                s.run(&mut store, &pq);
                rec += (0..k).filter_map(|_| s.next(&mut store, &pq)).filter(|x| truth.contains(&x.0)).count() as f64 / k as f64;
            }
            line += &format!(" {:.3} |", rec / nq as f64);
        }
        println!("{line}");
    }
}
