//! Time of the index's evaluator (`l2v_core::paged`) in memory, exact, against the brute-force
//! kernel, on real embeddings tiled to N rows (no PostgreSQL: the cost of the method itself).
//!
//!     cargo run --release -p l2v-core --example paged_time -- [N=1000000] [queries=10]
use l2v_core::embedding::{Embedding, DIM};
use l2v_core::evaluator::brute_force;
use l2v_core::graph::{GraphParams, SplitMix64};
use l2v_core::paged::*;
use std::path::Path;
use std::time::Instant;

fn main() {
    let arg = |i: usize, d: usize| std::env::args().nth(i).map(|s| s.parse().expect("a number")).unwrap_or(d);
    let (n, nq, k) = (arg(1, 1_000_000), arg(2, 10), 200);
    let args: Vec<String> = std::env::args().skip(1).collect();
    println!("Command: `cargo run --release -p l2v-core --example paged_time -- {}`  \n", args.join(" "));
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
    let mut r = SplitMix64(1);
    let mut jitter = |e: &Embedding, r: &mut SplitMix64| Embedding(std::array::from_fn(|d| e.0[d] + (r.normal() * 0.0228) as f32));
    let rows: Vec<Embedding> = (0..n).map(|i| if i < base.len() { base[i] } else { jitter(&base[i % base.len()], &mut r) }).collect();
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
    for i in 0..nq {
        let q = jitter(&rows[(i * 7919) % n], &mut r);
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
