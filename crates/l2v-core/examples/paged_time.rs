//! Time of the index's evaluator (`l2v_core::paged`) in memory, exact, against the brute-force
//! kernel, on real embeddings tiled to N rows (no PostgreSQL: the cost of the method itself).
//!
//!     cargo run --release -p l2v-core --example paged_time -- [N=1000000] [queries=10]
use l2v_core::evaluator::brute_force;
use l2v_core::graph::{GraphParams, SplitMix64};
use l2v_core::paged::*;
use std::time::Instant;

mod common;

fn main() {
    let (n, nq, k) = (common::arg(1, 1_000_000), common::arg(2, 10), 200);
    let mut r = SplitMix64(1);
    let Some((bundle, rows)) = common::setup("paged_time", n, &mut r) else { return };
    let jitter = common::jitter;
    let ids: Vec<i64> = (0..n as i64).collect();
    let mlp = &bundle.similarity;
    let eps = bundle.manifest.epsilon.map(|e| e as f32).unwrap_or(f32::INFINITY);
    let t = Instant::now();
    let (mut store, boxes) = MemoryLeaves::build(&ids, &rows, 47, &GraphParams { epsilon: eps, max_degree: MAX_DEGREE, ..Default::default() });
    println!("N = {n}: leaves + ε-graph built in {:.1} s", t.elapsed().as_secs_f64());
    let lo: Vec<f32> = boxes.iter().flat_map(|b| b.0 .0).collect();
    let hi: Vec<f32> = boxes.iter().flat_map(|b| b.1 .0).collect();
    let nl = boxes.len();
    let (mut tb, mut trun, mut temit, mut scored, mut bounded) = (Vec::new(), Vec::new(), Vec::new(), 0u64, 0u64);
    for _ in 0..nq {
        let q = { let j = r.below(n); jitter(&rows[j], &mut r) };
        let pq = mlp.prepare(&q);
        let t = Instant::now();
        let want = brute_force(&pq, &ids, &rows, k);
        tb.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let mut s = PagedSearch::new(nl, box_bound_fn(mlp, &q, lo.clone(), hi.clone()), SearchParams { k, ..Default::default() });
        s.run(&mut store, &pq);
        trun.push(t.elapsed().as_secs_f64() * 1e3);
        bounded += s.stats().bounds_computed;
        let t = Instant::now();
        let got: Vec<i64> = (0..k).filter_map(|_| s.next(&mut store, &pq).map(|x| x.0)).collect();
        temit.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!(got, want.iter().map(|s| s.id).collect::<Vec<_>>(), "exact");
        scored += s.stats().rows_scored;
    }
    let med = |v: &mut Vec<f64>| { v.sort_by(f64::total_cmp); v[v.len() / 2] };
    println!("median ms over {nq} queries, top-{k}: brute-force kernel {:.1}; index evaluator: Algorithm 1 with pruning {:.1} + emission {:.1}; rows scored {:.0}, leaf bounds computed {:.0} of {nl} per query (exact, checked)",
        med(&mut tb), med(&mut trun), med(&mut temit), scored as f64 / nq as f64, bounded as f64 / nq as f64);
}
