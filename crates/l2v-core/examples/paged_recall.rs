//! Recall of the index's evaluator (`l2v_core::paged`, Algorithm 1 over leaves) in anytime
//! mode, by the size of its expansion set K, on real embeddings tiled to N rows:
//!
//!     cargo run --release -p l2v-core --example paged_recall -- [N=100000] [queries=10]
//!
//! Reads the real embeddings the evaluator benchmark caches (run
//! `cargo bench -p l2v-core --bench evaluators` once) and the bundle in models/.
use l2v_core::embedding::Embedding;
use l2v_core::evaluator::brute_force;
use l2v_core::graph::{GraphParams, SplitMix64};
use l2v_core::search::Budget;
use l2v_core::paged::*;
use std::collections::HashSet;

mod common;

fn main() {
    let (n, nq, k) = (common::arg(1, 100_000), common::arg(2, 10), 200);
    let mut r = SplitMix64(1);
    let Some((bundle, rows)) = common::setup("paged_recall", n, &mut r) else { return };
    let jitter = common::jitter;
    let ids: Vec<i64> = (0..n as i64).collect();
    let mlp = &bundle.similarity;
    let eps = bundle.manifest.epsilon.map(|e| e as f32).unwrap_or(f32::INFINITY);
    let (mut store, boxes) = MemoryLeaves::build(&ids, &rows, 47, &GraphParams { epsilon: eps, max_degree: MAX_DEGREE, ..Default::default() });
    let lo: Vec<f32> = boxes.iter().flat_map(|b| b.0 .0).collect();
    let hi: Vec<f32> = boxes.iter().flat_map(|b| b.1 .0).collect();
    let unit_boxes = std::rc::Rc::new(UnitBoxes::with_keys(lo, hi, Some(store.keys()), 0));
    // Queries: random rows (originals or tiled copies), jittered again.
    let qs: Vec<Embedding> = (0..nq).map(|_| { let i = r.below(n); jitter(&rows[i], &mut r) }).collect();
    let truths: Vec<HashSet<i64>> = qs.iter().map(|q| brute_force(&mlp.prepare(q), &ids, &rows, k).iter().map(|s| s.id).collect()).collect();
    println!("N = {n}, top-{k}, {nq} queries: mean recall in anytime mode (l2v.max_evaluations = fraction × N)\n");
    println!("| K (expansion set) | 2 % | 5 % | 10 % | 20 % | 40 % |\n|---|---:|---:|---:|---:|---:|");
    for factor in [1usize, 5, EXPANSION_FACTOR] {
        let mut line = format!("| {factor}·k |");
        for frac in [0.02, 0.05, 0.1, 0.2, 0.4] {
            let mut rec = 0.0;
            for (q, truth) in qs.iter().zip(&truths) {
                let pq = mlp.prepare(q);
                let p = SearchParams { k, expansion: factor * k, budget: Budget::evaluations((n as f64 * frac) as u64), ..Default::default() };
                let mut s = PagedSearch::over_boxes(mlp, q, unit_boxes.clone(), p);
                s.run(&mut store, &pq);
                rec += (0..k).filter_map(|_| s.next(&mut store, &pq)).filter(|x| truth.contains(&x.0)).count() as f64 / k as f64;
            }
            line += &format!(" {:.3} |", rec / nq as f64);
        }
        println!("{line}");
    }
}
