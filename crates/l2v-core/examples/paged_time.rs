//! Time of the index's evaluator (`l2v_core::paged`) in memory, against the brute-force
//! kernel, on real embeddings tiled to N rows (no PostgreSQL: the cost of the method itself),
//! by the fan-out of the bound hierarchy (1: every leaf bounded on its own, the index before
//! groups), exact and in anytime mode; every exact answer is checked against brute force.
//!
//!     cargo run --release -p l2v-core --example paged_time -- [N=1000000] [queries=10] [--threads T] [--write] [--per-query] [--only exact|anytime] [--fanout F] [--floor] [--graph] [--no-kept-layers] [--kernel PATH] [--order bounds|distance] [--gate M|off] [--centre-weight W] [--no-cascade] [--coordinates]
//!
//! `--write` also writes the table to docs/results/paged.md; `--threads T` scores on T threads
//! (default: the cores, at most 8; the brute-force kernel stays on one); `--floor` also
//! counts, per exact query, the rows of the leaves whose bound reaches the final k-th score:
//! the least any order of work with these bounds can score; `--graph` runs the paper's order
//! after the first sample (expansion and random samples) instead of the descent by bound;
//! `--no-kept-layers` computes every box bound whole (no `FirstLayerCache`: the units'
//! first layers are kept across the queries of a run otherwise, as the index keeps them);
//! `--kernel PATH` sets the scoring path (`l2v.kernel`'s names; default `auto`); `--order
//! distance` orders anytime searches by box distance ([`AnytimeOrder::BoxDistance`], `l2v.anytime_order`); `--gate M|off` sets the distance gate of a descent by
//! distance (`SearchParams::distance_gate`: rows scored with the similarity only while among
//! the M nearest read; default 4·k); `--no-cascade` scores without the cascade
//! (`l2v.cascade = off`); `--coordinates` splits the leaves along the embedding's
//! coordinates and keys the descent by distance by their boxes there, as the index did before
//! principal axes ([`l2v_core::geometry::Axes`]).
use l2v_core::evaluator::brute_force;
use l2v_core::graph::{GraphParams, SplitMix64};
use l2v_core::paged::*;
use l2v_core::search::Budget;
use std::collections::HashSet;
use std::fmt::Write as _;
use std::time::Instant;

mod common;

fn main() {
    let (n, nq, k) = (common::arg(1, 1_000_000), common::arg(2, 10), 200);
    let write = std::env::args().any(|a| a == "--write");
    // Each query's time and counts on stderr.
    let per_query = std::env::args().any(|a| a == "--per-query");
    // Per exact query, the rows of the leaves whose bound reaches the final k-th score (the
    // least a search with these bounds scores), on stderr, and their mean in the table.
    let floor = std::env::args().any(|a| a == "--floor");
    // The paper's order after the first sample (graph expansion, random samples) instead of
    // the descent by bound.
    let descend = !std::env::args().any(|a| a == "--graph");
    // Box bounds computed whole every time, as before the kept first layers
    // (`l2v_core::bounds::FirstLayerCache`), for comparison.
    let keep_first_layers = !std::env::args().any(|a| a == "--no-kept-layers");
    let argv: Vec<String> = std::env::args().collect();
    if let Some(t) = argv.iter().position(|a| a == "--threads").and_then(|i| argv.get(i + 1)) {
        l2v_core::parallel::set_threads(t.parse().expect("--threads N"));
    }
    if let Some(name) = argv.iter().position(|a| a == "--kernel").and_then(|i| argv.get(i + 1)) {
        l2v_core::kernel::set_kernel_path(l2v_core::kernel::KernelPath::from_name(name).expect("--kernel auto|f32-scalar|f32-avx2|f32-avx512|bf16-avx512|bf16-amx"));
    }
    let anytime_order = match argv.iter().position(|a| a == "--order").and_then(|i| argv.get(i + 1)).map(String::as_str) {
        None | Some("bounds") => AnytimeOrder::Bounds,
        Some("distance") => AnytimeOrder::BoxDistance,
        Some(o) => panic!("--order bounds|distance, not {o}"),
    };
    // `--gate M|off`: the distance gate's rows (`SearchParams::distance_gate`; default GATE_FACTOR·k).
    let distance_gate = match argv.iter().position(|a| a == "--gate").and_then(|i| argv.get(i + 1)).map(String::as_str) {
        None => 0,
        Some("off") => usize::MAX,
        Some(m) => m.parse().expect("--gate M|off"),
    };
    // `--centre-weight W`: the weight of a leaf box's centre in a descent by distance
    // (`SearchParams::centre_weight`; default CENTRE_WEIGHT, 0 the box distance alone).
    let centre_weight = argv.iter().position(|a| a == "--centre-weight").and_then(|i| argv.get(i + 1)).map_or(CENTRE_WEIGHT, |w| w.parse().expect("--centre-weight W"));
    if std::env::args().any(|a| a == "--no-cascade") {
        l2v_core::cascade::set_enabled(false);
    }
    let mut r = SplitMix64(1);
    let Some((bundle, rows)) = common::setup("paged_time", n, &mut r) else { return };
    let jitter = common::jitter;
    let ids: Vec<i64> = (0..n as i64).collect();
    let mlp = &bundle.similarity;
    let eps = bundle.manifest.epsilon.map(|e| e as f32).unwrap_or(f32::INFINITY);
    let t = Instant::now();
    // `--coordinates`: leaves split along the embedding's coordinates and keyed by their boxes
    // there (the index before principal axes), for comparison.
    let axes = if std::env::args().any(|a| a == "--coordinates") { l2v_core::geometry::Axes::identity() } else { l2v_core::geometry::Axes::principal(&rows, |r| &r.0) };
    let (mut store, boxes) = MemoryLeaves::build_in(&ids, &rows, 47, &GraphParams { epsilon: eps, max_degree: MAX_DEGREE, ..Default::default() }, axes);
    let mut out = String::new();
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let _ = writeln!(out, "Command: `cargo run --release -p l2v-core --example paged_time -- {}`  \n", argv[1..].join(" "));
    let _ = writeln!(out, "Model {}; load average at start {}; kernel path {:?}, {} thread(s), anytime order {:?} (distance gate {}, centre weight {}), cascade {}, leaves split and keyed along {}  \n", bundle.manifest.model_id, load.split(' ').take(3).collect::<Vec<_>>().join(" "), l2v_core::kernel::kernel_path(), l2v_core::parallel::threads(), anytime_order, match distance_gate { 0 => format!("{}·k", GATE_FACTOR), usize::MAX => "off".into(), m => m.to_string() }, centre_weight, if l2v_core::cascade::enabled() { "on" } else { "off" }, if store.axes.is_identity() { "the coordinates" } else { "the principal axes" });
    let _ = writeln!(out, "N = {n} real embeddings (tiled, σ {} jitter), {} leaves of 47 rows; leaves + ε-graph built in {:.1} s. Top-{k}, {nq} random queries, median ms per query; one query at a time.\n", common::JITTER, boxes.len(), t.elapsed().as_secs_f64());
    let all = l2v_core::geometry::bounding_box(boxes.iter().flat_map(|b| [&b.0 .0, &b.1 .0]));
    let lo: Vec<f32> = boxes.iter().flat_map(|b| b.0 .0).collect();
    let hi: Vec<f32> = boxes.iter().flat_map(|b| b.1 .0).collect();
    let qs: Vec<_> = (0..nq).map(|_| { let j = r.below(n); jitter(&rows[j], &mut r) }).collect();
    let mut tb = Vec::new();
    let truths: Vec<Vec<i64>> = qs.iter().map(|q| {
        let t = Instant::now();
        let want = brute_force(&mlp.prepare(q), &ids, &rows, k);
        tb.push(t.elapsed().as_secs_f64() * 1e3);
        want.iter().map(|s| s.id).collect()
    }).collect();
    let med = |v: &mut Vec<f64>| { v.sort_by(f64::total_cmp); v[v.len() / 2] };
    let _ = writeln!(out, "Brute-force kernel (every row scored): {:.1} ms.\n", med(&mut tb));
    let _ = writeln!(out, "| mode | group fan-out | start (bounder) | Algorithm 1 | emission | total | rows scored (of them exact) | bounds computed (of them groups) | groups pruned | recall (worst query) |");
    let _ = writeln!(out, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    // `--only exact|anytime` and `--fanout F`: one part of the table (profiling).
    let only = argv.iter().position(|a| a == "--only").and_then(|i| argv.get(i + 1)).cloned();
    let fanouts: Vec<usize> = match argv.iter().position(|a| a == "--fanout").and_then(|i| argv.get(i + 1)) {
        Some(f) => vec![f.parse().expect("--fanout F")],
        None => vec![1, GROUP_FANOUT, 8],
    };
    let mut floor_notes = Vec::new();
    for budget in [Budget::EXACT, Budget::evaluations(100_000), Budget::evaluations(20_000), Budget::evaluations(10_000), Budget::evaluations(7_500), Budget::evaluations(5_000), Budget::evaluations(4_000), Budget::evaluations(3_000), Budget::evaluations(2_000)] {
        if only.as_deref().is_some_and(|o| (o == "exact") != budget.is_exact()) {
            continue;
        }
        for &fanout in &fanouts {
            // Once per set of leaves, as the index keeps them across scans.
            let unit_boxes = std::rc::Rc::new(UnitBoxes::with_keys(lo.clone(), hi.clone(), Some(store.keys()), fanout));
            if !keep_first_layers {
                unit_boxes.limit_first_layer_cache(0);
            }
            let (mut ts, mut trun, mut temit, mut ttot) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            let (mut scored, mut exact, mut bounded, mut gb, mut gp, mut rec, mut worst) = (0u64, 0u64, 0u64, 0u64, 0u64, 0f64, 1f64);
            let mut floor_rows = 0u64;
            for (q, want) in qs.iter().zip(&truths) {
                let t = Instant::now();
                let pq = mlp.prepare(q);
                let mut s = PagedSearch::over_boxes(mlp, q, unit_boxes.clone(), SearchParams { k, budget, group_fanout: fanout, descend, anytime_order, distance_gate, centre_weight, ..Default::default() });
                let t1 = t.elapsed().as_secs_f64() * 1e3;
                s.run(&mut store, &pq);
                let t2 = t.elapsed().as_secs_f64() * 1e3;
                let got: Vec<i64> = (0..k).filter_map(|_| s.next(&mut store, &pq).map(|x| x.0)).collect();
                let t3 = t.elapsed().as_secs_f64() * 1e3;
                (ts.push(t1), trun.push(t2 - t1), temit.push(t3 - t2), ttot.push(t3));
                if budget.is_exact() {
                    assert_eq!(&got, want, "exact, fan-out {fanout}");
                }
                let truth: HashSet<i64> = want.iter().copied().collect();
                let r1 = got.iter().filter(|id| truth.contains(id)).count() as f64 / k as f64;
                rec += r1;
                worst = worst.min(r1);
                if per_query { eprintln!("recall {r1:.3}"); }
                let st = s.stats();
                if floor && budget.is_exact() {
                    // The least any order of these bounds scores: the leaves whose bound
                    // reaches the final k-th score.
                    let kth = s.top_k()[k - 1].similarity;
                    let mut bb = l2v_core::bounds::BoxBounds::new(&pq, &all.0, &all.1);
                    let (mut leaves, mut rows_in) = (0, 0);
                    let mut lr = l2v_core::search::store::LeafRows::default();
                    for (li, b) in boxes.iter().enumerate() {
                        if bb.upper_bound(&b.0 .0, &b.1 .0) >= kth {
                            lr.clear();
                            store.read_leaf(li, &mut lr);
                            (leaves += 1, rows_in += lr.embeddings.len());
                        }
                    }
                    eprintln!("floor: k-th score {kth}: {leaves} leaves ({rows_in} rows) have a bound reaching it; the search scored {} rows", st.rows_scored);
                    floor_rows += rows_in as u64;
                }
                if per_query {
                    eprintln!("{:?} fan-out {fanout}: {:.1} ms, {} rows scored, {} bounds ({} of groups), {} groups pruned, {:?}", budget.max_evaluations, t3, st.rows_scored, st.bounds_computed, st.groups_bounded, st.groups_pruned, st);
                }
                (scored += st.rows_scored, exact += st.rows_exact, bounded += st.bounds_computed, gb += st.groups_bounded, gp += st.groups_pruned);
            }
            let f = nq as f64;
            let mode = match budget.max_evaluations { None => "exact".to_string(), Some(m) => format!("anytime {m}") };
            let _ = writeln!(out, "| {mode} | {fanout} | {:.1} | {:.1} | {:.1} | {:.1} | {:.0} ({:.0}) | {:.0} ({:.0}) | {:.0} | {:.3} ({:.3}) |",
                med(&mut ts), med(&mut trun), med(&mut temit), med(&mut ttot), scored as f64 / f, exact as f64 / f, bounded as f64 / f, gb as f64 / f, gp as f64 / f, rec / f, worst);
            if floor && budget.is_exact() {
                floor_notes.push(format!("fan-out {fanout}: {:.0} rows a query in leaves whose bound reaches the k-th score, {:.0} scored", floor_rows as f64 / f, scored as f64 / f));
            }
        }
    }
    let _ = writeln!(out, "\n\"start\" copies the leaves' boxes and builds the bounder (group boxes and the query's IBP/CROWN preparation); exact answers were checked equal to brute force (ids, in order).");
    for n in floor_notes {
        let _ = writeln!(out, "\nFloor, {n}.");
    }
    print!("{out}");
    if write {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/results/paged.md");
        std::fs::write(&p, format!("# The index's evaluator in memory (`examples/paged_time.rs`)\n\n{out}")).expect("write docs/results/paged.md");
        println!("wrote {}", p.display());
    }
}
