//! Benchmark of the query evaluators, and the paper's NARD experiment.
//!
//!     nice -n 5 cargo bench -p l2v-core --bench evaluators -- [options]
//!
//! Options (defaults in brackets):
//!   --scenarios LIST   which (data, model) pairs to run [all available]:
//!                      `real` (real scans embedded by models/, scored by models/similarity.json),
//!                      `distance` (synthetic robot log, similarity-shaped model),
//!                      `random` (synthetic robot log, random model of the real shape)
//!   --rows LIST        database sizes [100000,1000000]; 0 runs none
//!   --queries N        timed queries per size [30]
//!   --k K              top-k [200]
//!   --leaf N           rows per bounds-tree leaf [32]
//!   --degree M         graph degree cap [16]
//!   --t N              Algorithm 1's sampling period [the library's default, 200]
//!   --nard-rows N      database size of the NARD experiment [100000]
//!   --nard-queries N   queries of the NARD experiment [100]; 0 skips it
//!   --out DIR          where results go [docs/results at the workspace root]
//!
//! Environment: `L2V_DATA_DIR` (real logs, default ../shared/data from the workspace root),
//! `L2V_BENCH_MODELS` (default models/), `ORT_DYLIB_PATH` (ONNX Runtime library, to embed the
//! real scans once; the embeddings are cached in the system temp dir by model id).
//!
//! Timings are per query on one thread: wall time and this thread's CPU time
//! (CLOCK_THREAD_CPUTIME_ID), which is the better number on a shared machine.

#[path = "../fixtures/synthetic.rs"]
mod synthetic;

use l2v_core::bounds::{BoundsTree, TreeParams};
use l2v_core::embedding::{Embedding, DIM};
use l2v_core::eval::metrics::residual_distance;
use l2v_core::search::Budget;
use l2v_core::evaluator::{reorder, Algorithm1Params, Anytime, Index};
use l2v_core::graph::{EpsilonGraph, GraphParams, SplitMix64};
use l2v_core::similarity::SimilarityMlp;
use l2v_core::topk::Scored;
use std::collections::HashSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

struct Options {
    scenarios: Option<Vec<String>>,
    rows: Vec<usize>,
    queries: usize,
    k: usize,
    leaf: usize,
    degree: usize,
    t: usize,
    nard_rows: usize,
    nard_queries: usize,
    out: PathBuf,
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn options() -> Options {
    let mut o = Options {
        scenarios: None,
        rows: vec![100_000, 1_000_000],
        queries: 30,
        k: 200,
        leaf: 32,
        degree: 16,
        t: Algorithm1Params::default().sample_period,
        nard_rows: 100_000,
        nard_queries: 100,
        out: workspace().join("docs/results"),
    };
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let mut i = 0;
    let list = |s: &str| -> Vec<usize> { s.split(',').map(|x| x.trim().replace('_', "").parse().expect("a number")).collect() };
    while i < args.len() {
        let v = args.get(i + 1).cloned().unwrap_or_default();
        match args[i].as_str() {
            "--scenarios" => o.scenarios = Some(v.split(',').map(str::to_string).collect()),
            "--rows" => o.rows = list(&v),
            "--queries" => o.queries = list(&v)[0],
            "--k" => o.k = list(&v)[0],
            "--leaf" => o.leaf = list(&v)[0],
            "--degree" => o.degree = list(&v)[0],
            "--t" => o.t = list(&v)[0],
            "--nard-rows" => o.nard_rows = list(&v)[0],
            "--nard-queries" => o.nard_queries = list(&v)[0],
            "--out" => o.out = PathBuf::from(v),
            other => panic!("unknown option {other} (see the header of benches/evaluators.rs)"),
        }
        i += 2;
    }
    o
}

/// Nanoseconds this thread has run on a CPU.
fn cpu_ns() -> u64 {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid pointer to a timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64
}

/// Runs `f`, returning its value and (wall ms, cpu ms).
fn timed<T>(f: impl FnOnce() -> T) -> (T, (f64, f64)) {
    let (w, c) = (Instant::now(), cpu_ns());
    let v = f();
    (v, (w.elapsed().as_secs_f64() * 1e3, (cpu_ns() - c) as f64 / 1e6))
}

fn percentile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * p).round() as usize]
}

fn recall(got: &[Scored], truth: &[Scored]) -> f64 {
    if truth.is_empty() {
        return 1.0;
    }
    let t: HashSet<i64> = truth.iter().map(|s| s.id).collect();
    got.iter().filter(|s| t.contains(&s.id)).count() as f64 / truth.len() as f64
}

fn same(a: &[Scored], b: &[Scored]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.id == y.id && x.similarity.to_bits() == y.similarity.to_bits())
}

// ---------------------------------------------------------------------------------------
// Data and models
// ---------------------------------------------------------------------------------------

/// A benchmark's data source and model.
struct Scenario {
    name: &'static str,
    describe: String,
    mlp: SimilarityMlp,
    /// ε for the graph (the manifest's for real data; none for synthetic).
    epsilon: f32,
    /// Base rows; sizes above their number are reached by jittered copies (said in the output).
    base: Vec<Embedding>,
    /// Synthetic scenarios generate exactly n rows instead.
    synthetic: bool,
}

impl Scenario {
    fn rows(&self, n: usize, seed: u64) -> (Vec<Embedding>, String) {
        if self.synthetic {
            return (synthetic::robot_log(n, seed), format!("synthetic robot log, {n} rows"));
        }
        let m = self.base.len();
        if n <= m {
            return (self.base[..n].to_vec(), format!("{n} real embeddings"));
        }
        // Each copy after the first is the real row plus Gaussian noise at a quarter of the
        // typical nearest-neighbour distance: as dense as n real scans would be, with the
        // real data's shape.
        let sigma = 0.25 * median_nn_distance(&self.base) / (DIM as f64).sqrt();
        let mut r = SplitMix64(seed);
        let rows = (0..n).map(|i| if i < m { self.base[i] } else { jitter(&self.base[i % m], sigma, &mut r) }).collect();
        (rows, format!("{m} real embeddings, upsampled to {n} by jittered copies (σ = {sigma:.3e} per dim)"))
    }
}

fn jitter(e: &Embedding, sigma: f64, r: &mut SplitMix64) -> Embedding {
    Embedding(std::array::from_fn(|d| e.0[d] + (r.normal() * sigma) as f32))
}

fn median_nn_distance(rows: &[Embedding]) -> f64 {
    let mut r = SplitMix64(99);
    let mut d: Vec<f64> = (0..200.min(rows.len()))
        .map(|_| {
            let i = r.below(rows.len());
            // Exact duplicates (the CARMEN keyframes are also in the full-rate logs) say
            // nothing about spacing: the nearest *distinct* row.
            rows.iter().map(|v| rows[i].l2(v) as f64).filter(|&d| d > 0.0).fold(f64::INFINITY, f64::min)
        })
        .filter(|d| d.is_finite())
        .collect();
    d.sort_by(f64::total_cmp);
    d.get(d.len() / 2).copied().unwrap_or(0.0)
}

fn models_dir() -> PathBuf {
    std::env::var_os("L2V_BENCH_MODELS").map(PathBuf::from).unwrap_or_else(|| workspace().join("models"))
}

fn trained_model() -> Option<(SimilarityMlp, String, Option<f64>)> {
    let dir = models_dir();
    let bytes = std::fs::read(dir.join("similarity.json")).ok()?;
    let mlp = SimilarityMlp::from_json(&bytes).ok()?;
    let manifest: serde_json::Value = std::fs::read(dir.join("manifest.json")).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default();
    let id = manifest["model_id"].as_str().unwrap_or("unknown").to_string();
    Some((mlp, id, manifest["epsilon"].as_f64()))
}

/// The real scans of the shared data embedded by the bundle in models/ (cached per model).
fn real_embeddings(model_id: &str) -> Result<Vec<Embedding>, String> {
    let cache = std::env::temp_dir().join("l2v-bench").join(format!("real-{model_id}.f32"));
    if let Ok(b) = std::fs::read(&cache) {
        let v: Vec<f32> = b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        return Ok(v.chunks_exact(DIM).map(|c| Embedding::from_slice(c).unwrap()).collect());
    }
    use l2v_core::readers::carmen::{read, Format};
    let data = std::env::var_os("L2V_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| workspace().join("../shared/data"));
    let bundle = l2v_core::bundle::Bundle::from_dir(&models_dir()).map_err(|e| e.to_string())?;
    let lib = std::env::var_os("ORT_DYLIB_PATH")
        .map(PathBuf::from)
        .or_else(|| {
            let pip = glob_one("/root/.pyenv/versions", "lib/python3.11/site-packages/onnxruntime/capi", l2v_core::encoder::RUNTIME_FILE);
            [Some(PathBuf::from("/usr/lib/postgresql/15/lib/laser2vec").join(l2v_core::encoder::RUNTIME_FILE)), pip].into_iter().flatten().find(|p| p.is_file())
        })
        .ok_or("no ONNX Runtime library (set ORT_DYLIB_PATH)")?;
    let mut enc = l2v_core::encoder::Encoder::load(&lib, &bundle.encoder_onnx).map_err(|e| e.to_string())?;
    let mut logs: Vec<(PathBuf, Format)> = Vec::new();
    for (sub, suffix, f) in [("fullrate", ".scans.txt.gz", Format::FullRate), ("carmen-corrected", ".log.gz", Format::Carmen)] {
        let mut v: Vec<PathBuf> = std::fs::read_dir(data.join(sub)).map_err(|e| format!("{}: {e}", data.join(sub).display()))?.flatten().map(|e| e.path()).filter(|p| p.to_string_lossy().ends_with(suffix)).collect();
        v.sort();
        logs.extend(v.into_iter().map(|p| (p, f)));
    }
    let mut out = Vec::new();
    let t = Instant::now();
    for (path, f) in logs {
        let scans = read(&path, f).map_err(|e| format!("{}: {e}", path.display()))?;
        for chunk in scans.chunks(64) {
            let bms: Vec<_> = chunk.iter().map(|s| l2v_core::bitmap::rasterize(&s.scan, None)).collect();
            out.extend(enc.encode(&bms.iter().collect::<Vec<_>>()).map_err(|e| e.to_string())?);
        }
        eprintln!("  embedded {} ({} scans so far, {:.0} s)", path.display(), out.len(), t.elapsed().as_secs_f64());
    }
    let bytes: Vec<u8> = out.iter().flat_map(|e| e.to_le_bytes()).collect();
    std::fs::create_dir_all(cache.parent().unwrap()).ok();
    std::fs::write(&cache, bytes).ok();
    Ok(out)
}

fn glob_one(root: &str, sub: &str, file: &str) -> Option<PathBuf> {
    std::fs::read_dir(root).ok()?.flatten().map(|e| e.path().join(sub).join(file)).find(|p| p.is_file())
}

fn scenarios(o: &Options) -> Vec<Scenario> {
    let want = |n: &str| o.scenarios.as_ref().is_none_or(|v| v.iter().any(|s| s == n));
    let mut v = Vec::new();
    if want("real") {
        match trained_model() {
            Some((mlp, id, eps)) => match real_embeddings(&id) {
                Ok(base) => v.push(Scenario {
                    name: "real",
                    describe: format!("real scans of ../shared/data embedded and scored by the bundle in models/ (model_id {id}, ε = {eps:?})"),
                    mlp,
                    epsilon: eps.map(|e| e as f32).unwrap_or(f32::INFINITY),
                    base,
                    synthetic: false,
                }),
                Err(e) => eprintln!("skipping scenario real: {e}"),
            },
            None => eprintln!("skipping scenario real: no models/similarity.json"),
        }
    }
    if want("distance") {
        v.push(Scenario {
            name: "distance",
            describe: "synthetic robot log (fixtures/synthetic.rs robot_log), similarity-shaped model of the real shape (synthetic::distance_mlp)".into(),
            mlp: synthetic::distance_mlp(7),
            epsilon: f32::INFINITY,
            base: vec![],
            synthetic: true,
        });
    }
    if want("random") {
        v.push(Scenario {
            name: "random",
            describe: "synthetic robot log, random model of the real shape 64→128→64→1 (synthetic::random_mlp): a worst case for bounds".into(),
            mlp: synthetic::random_mlp(7, 128, 64),
            epsilon: f32::INFINITY,
            base: vec![],
            synthetic: true,
        });
    }
    v
}

// ---------------------------------------------------------------------------------------
// The measurements
// ---------------------------------------------------------------------------------------

struct Built {
    index: Index,
    tree_s: f64,
    graph_s: f64,
}

fn build(rows: Vec<Embedding>, s: &Scenario, o: &Options) -> Built {
    let n = rows.len();
    let t = Instant::now();
    let (tree, order) = BoundsTree::build(&rows, &s.mlp, &TreeParams { leaf_size: o.leaf, ..Default::default() });
    let (ids, rows) = reorder(&order, (0..n as i64).collect(), rows);
    let tree_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let graph = EpsilonGraph::build(&rows, &GraphParams { epsilon: s.epsilon, max_degree: o.degree, ..Default::default() });
    let graph_s = t.elapsed().as_secs_f64();
    Built { index: Index::from_parts(s.mlp.clone(), ids, rows, graph, tree).expect("consistent parts"), tree_s, graph_s }
}

/// Queries: database rows with a little noise (a new scan of a place already in the log).
fn queries(index: &Index, count: usize, seed: u64) -> Vec<Embedding> {
    let mut r = SplitMix64(seed);
    (0..count).map(|_| jitter(&index.rows()[r.below(index.len())], 0.02, &mut r)).collect()
}

#[derive(Default)]
struct Series {
    wall: Vec<f64>,
    cpu: Vec<f64>,
    rows: Vec<f64>,
    extra: Vec<f64>,
}

impl Series {
    fn push(&mut self, (wall, cpu): (f64, f64), rows: usize) {
        self.wall.push(wall);
        self.cpu.push(cpu);
        self.rows.push(rows as f64);
    }
}

fn graph_recall(index: &Index, epsilon: f32, degree: usize) -> f64 {
    let mut r = SplitMix64(5);
    let (mut hit, mut tot) = (0, 0);
    for _ in 0..100.min(index.len()) {
        let i = r.below(index.len());
        let want = EpsilonGraph::exact_neighbours(index.rows(), i, epsilon, degree);
        tot += want.len();
        hit += want.iter().filter(|j| index.graph().neighbours(i).contains(j)).count();
    }
    if tot == 0 {
        1.0
    } else {
        hit as f64 / tot as f64
    }
}

fn run_size(s: &Scenario, n: usize, o: &Options, report: &mut String) {
    let (rows, data) = s.rows(n, 11);
    let b = build(rows, s, o);
    let idx = &b.index;
    let bytes = idx.bytes();
    let g_recall = graph_recall(idx, s.epsilon, o.degree);
    let qs = queries(idx, o.queries, 23);
    let p1 = Algorithm1Params { sample_period: o.t, seed: 1 };
    let (mut brute, mut bounded, mut a1, mut a1_exact, mut any, mut lin99) = (Series::default(), Series::default(), Series::default(), Series::default(), Series::default(), Series::default());
    for (qi, q) in qs.iter().enumerate() {
        let pq = idx.prepare(q);
        let (truth, t) = timed(|| idx.brute_force(&pq, o.k));
        brute.push(t, n);
        let ((got, st), t) = timed(|| idx.bounded(&pq, o.k, Budget::EXACT));
        assert!(same(&got, &truth), "bounded evaluator differs from brute force");
        bounded.push(t, st.rows_scored as usize);
        bounded.extra.push(st.bounds_computed as f64);
        let p = Algorithm1Params { seed: qi as u64, ..p1.clone() };
        let (got, t) = timed(|| idx.algorithm1(&pq, o.k, &p).run(Budget::EXACT));
        assert!(same(&got, &truth), "Algorithm 1 differs from brute force");
        a1.push(t, n);
        // Checkpointed: first row count with recall ≥ 0.99, and with the exact answer.
        let mut e = idx.algorithm1(&pq, o.k, &p);
        let (mut at99, mut at_exact) = (None, None);
        while !e.is_complete() && at_exact.is_none() {
            let step = (e.evaluated() / 50).clamp(64, 1 << 16);
            e.advance(step);
            let top = e.top_k();
            if at99.is_none() && recall(&top, &truth) >= 0.99 {
                at99 = Some(e.evaluated());
            }
            if same(&top, &truth) {
                at_exact = Some(e.evaluated());
            }
        }
        let at99 = at99.unwrap_or(n);
        a1_exact.rows.push(at_exact.unwrap_or(n) as f64);
        let (got, t) = timed(|| idx.algorithm1(&pq, o.k, &p).run(Budget::at_most(Some(at99))));
        any.push(t, at99);
        any.extra.push(recall(&got, &truth));
        // Random order reaches recall 0.99 after ~99 % of the rows in expectation; measured on
        // a few queries only (it is the slow baseline).
        if qi < 5 {
            let mut l = idx.linear_scan(&pq, o.k, qi as u64);
            while recall(&l.top_k(), &truth) < 0.99 && !l.is_complete() {
                l.advance((n / 200).max(64));
            }
            lin99.rows.push(l.evaluated() as f64);
        }
    }
    let per_row = |b: usize| b as f64 / n as f64;
    let _ = writeln!(report, "\n### {} — {n} rows\n\nData: {data}.  \nModel: {}.\n", s.name, s.describe);
    let _ = writeln!(report, "Build (one core): bounds tree {:.1} s (leaf {} rows, {} nodes), ε-graph {:.1} s (M = {}, ε = {}, {} edges, recall of the exact M-nearest-within-ε lists {:.3}).  ", b.tree_s, o.leaf, idx.tree().node_count(), b.graph_s, o.degree, s.epsilon, idx.graph().edges(), g_recall);
    let _ = writeln!(report, "Bytes per row: embedding {:.0}, id {:.0}, graph {:.1}, tree {:.1} — index beyond the embedding {:.1}.\n", per_row(bytes.embeddings), per_row(bytes.ids), per_row(bytes.graph), per_row(bytes.tree), per_row(bytes.ids + bytes.graph + bytes.tree));
    let _ = writeln!(report, "| top-{} over {} queries | p50 ms wall | p95 ms wall | p50 ms CPU | p95 ms CPU | rows evaluated p50 (p95) | notes |", o.k, qs.len());
    let _ = writeln!(report, "|---|---:|---:|---:|---:|---:|---|");
    let line = |r: &mut String, name: &str, s: &Series, notes: String| {
        let _ = writeln!(r, "| {name} | {:.2} | {:.2} | {:.2} | {:.2} | {:.0} ({:.0}) | {notes} |", percentile(&s.wall, 0.5), percentile(&s.wall, 0.95), percentile(&s.cpu, 0.5), percentile(&s.cpu, 0.95), percentile(&s.rows, 0.5), percentile(&s.rows, 0.95));
    };
    line(report, "brute-force kernel (all rows, blocks of 256)", &brute, format!("{:.0} ns/row CPU", percentile(&brute.cpu, 0.5) * 1e6 / n as f64));
    line(report, "**exact bounded** (tree, best bound first)", &bounded, format!("exact (checked); {:.0} node bounds p50", percentile(&bounded.extra, 0.5)));
    line(report, "Algorithm 1 to completion", &a1, format!("exact (checked); its top-k was already exact after {:.0} rows p50 ({:.0} p95), uncertified", percentile(&a1_exact.rows, 0.5), percentile(&a1_exact.rows, 0.95)));
    line(report, "Algorithm 1 anytime, stopped at recall ≥ 0.99", &any, format!("mean recall {:.3}; random order needs {:.0} rows p50 for 0.99 ({} queries)", any.extra.iter().sum::<f64>() / any.extra.len().max(1) as f64, percentile(&lin99.rows, 0.5), lin99.rows.len()));
    println!("{report}");
}

// ---------------------------------------------------------------------------------------
// NARD (paper, Query and Representation Efficiency)
// ---------------------------------------------------------------------------------------

/// Evaluation counts at which NARD is sampled: dense early (log-spaced), then every 0.5 %.
fn checkpoints(k: usize, n: usize) -> Vec<usize> {
    let mut v: Vec<usize> = Vec::new();
    let mut x = k as f64;
    while x < n as f64 {
        v.push(x as usize);
        x *= 1.08;
    }
    v.extend((1..=200).map(|i| (n * i / 200).max(k)));
    v.push(n);
    v.sort();
    v.dedup();
    v
}

fn nard(s: &Scenario, o: &Options) -> Option<String> {
    if o.nard_queries == 0 {
        return None;
    }
    let n = o.nard_rows;
    let (rows, data) = s.rows(n, 31);
    let b = build(rows, s, o);
    let idx = &b.index;
    let cps = checkpoints(o.k, n);
    // Per method, per checkpoint: the NARD of each query.
    let mut curves = [vec![Vec::new(); cps.len()], vec![Vec::new(); cps.len()]];
    for (qi, q) in queries(idx, o.nard_queries, 41).iter().enumerate() {
        let pq = idx.prepare(q);
        let d_final = residual_distance(&idx.brute_force(&pq, o.k));
        let p = Algorithm1Params { sample_period: o.t, seed: 1000 + qi as u64 };
        let mut a1 = idx.algorithm1(&pq, o.k, &p);
        let mut lin = idx.linear_scan(&pq, o.k, 5000 + qi as u64);
        for (m, e) in [&mut a1 as &mut dyn Anytime, &mut lin].into_iter().enumerate() {
            let mut d = Vec::with_capacity(cps.len());
            for &c in &cps {
                e.advance(c - e.evaluated());
                d.push(residual_distance(&e.top_k()));
            }
            // NARD_t = (d_t − d_T) / (d_k − d_T), d_k after the first k evaluations.
            let denom = d[0] - d_final;
            if denom > 0.0 {
                for (j, x) in d.iter().enumerate() {
                    curves[m][j].push((x - d_final) / denom);
                }
            }
        }
    }
    let stats = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len().max(1) as f64;
        (m, v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len().max(1) as f64)
    };
    let mut csv = String::from("evaluated,fraction,algorithm1_mean,algorithm1_variance,random_order_mean,random_order_variance\n");
    let mut series = Vec::new();
    for (j, &c) in cps.iter().enumerate() {
        let (am, av) = stats(&curves[0][j]);
        let (lm, lv) = stats(&curves[1][j]);
        let _ = writeln!(csv, "{c},{:.6},{am:.6},{av:.6},{lm:.6},{lv:.6}", c as f64 / n as f64);
        series.push((c as f64 / n as f64, am, av, lm, lv));
    }
    std::fs::create_dir_all(&o.out).ok();
    let name = format!("nard-{}", s.name);
    std::fs::write(o.out.join(format!("{name}.csv")), csv).expect("write NARD csv");
    std::fs::write(o.out.join(format!("{name}.png")), plot(&series)).expect("write NARD png");
    let at = |f: f64| series.iter().find(|x| x.0 >= f).copied().unwrap_or((f, 0.0, 0.0, 0.0, 0.0));
    let mut r = format!(
        "\n### NARD — {}\n\nData: {data}; {} queries (database rows + noise), k = {}, Algorithm 1 with t = {}. Files: `{name}.csv`, `{name}.png` \
         (x: fraction of rows evaluated; left panel linear, right panel log scale from k/n; dark blue: Algorithm 1 mean, light blue: ± one standard \
         deviation; red: random order mean, pink: ± one standard deviation).\n\n| rows evaluated | Algorithm 1 mean (variance) | random order mean (variance) |\n|---:|---:|---:|\n",
        s.name,
        curves[0][0].len(),
        o.k,
        o.t
    );
    for f in [0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5] {
        let (x, am, av, lm, lv) = at(f);
        let _ = writeln!(r, "| {:.1} % | {am:.4} ({av:.4}) | {lm:.4} ({lv:.4}) |", x * 100.0);
    }
    println!("{r}");
    Some(r)
}

/// A two-panel line plot (linear and log x) of the NARD curves, as PNG.
fn plot(series: &[(f64, f64, f64, f64, f64)]) -> Vec<u8> {
    let (pw, ph, pad) = (520u32, 380u32, 30u32);
    let mut img = image::RgbImage::from_pixel(2 * pw, ph, image::Rgb([255, 255, 255]));
    let x_min_log = series.first().map(|s| s.0.max(1e-6)).unwrap_or(1e-4).log10();
    for panel in 0..2u32 {
        let x0 = panel * pw + pad;
        let (w, h) = (pw - 2 * pad, ph - 2 * pad);
        let to_px = |f: f64, y: f64| -> (i64, i64) {
            let fx = if panel == 0 { f } else { (f.max(1e-9).log10() - x_min_log) / (0.0 - x_min_log) };
            (x0 as i64 + (fx.clamp(0.0, 1.0) * w as f64) as i64, (pad + h) as i64 - (y.clamp(0.0, 1.05) / 1.05 * h as f64) as i64)
        };
        // Axes and grid at 0.25 steps.
        for i in 0..=4 {
            let y = i as f64 * 0.25;
            line(&mut img, to_px(0.0, y), to_px(1.0, y), [225, 225, 225]);
            let f = if panel == 0 { y } else { 10f64.powf(x_min_log * (1.0 - y)) };
            line(&mut img, to_px(f, 0.0), to_px(f, 1.05), [225, 225, 225]);
        }
        line(&mut img, to_px(0.0, 0.0), to_px(1.0, 0.0), [0, 0, 0]);
        line(&mut img, to_px(if panel == 0 { 0.0 } else { 1e-9 }, 0.0), to_px(if panel == 0 { 0.0 } else { 1e-9 }, 1.05), [0, 0, 0]);
        for (mean, var, dark, light) in [(3usize, 4usize, [200, 30, 30], [250, 200, 200]), (1, 2, [20, 40, 150], [170, 190, 240])] {
            let get = |s: &(f64, f64, f64, f64, f64), i: usize| [s.0, s.1, s.2, s.3, s.4][i];
            for s in series {
                let sd = get(s, var).sqrt();
                line(&mut img, to_px(s.0, get(s, mean) - sd), to_px(s.0, get(s, mean) + sd), light);
            }
            for p in series.windows(2) {
                for dy in 0..2 {
                    let (a, b) = (to_px(p[0].0, get(&p[0], mean)), to_px(p[1].0, get(&p[1], mean)));
                    line(&mut img, (a.0, a.1 + dy), (b.0, b.1 + dy), dark);
                }
            }
        }
    }
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).expect("encode png");
    out.into_inner()
}

fn line(img: &mut image::RgbImage, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3]) {
    let steps = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
    for i in 0..=steps {
        let (x, y) = (x0 + (x1 - x0) * i / steps, y0 + (y1 - y0) * i / steps);
        if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    }
}

fn main() {
    let o = options();
    let mut report = format!(
        "# Evaluator benchmark\n\nCommand: `nice -n 5 cargo bench -p l2v-core --bench evaluators -- {}`  \nMachine: {} ({} CPUs visible; one thread used). \
         Top-{}; tree leaves of {} rows; graph M = {}; Algorithm 1 t = {}.\n",
        std::env::args().skip(1).filter(|a| a != "--bench").collect::<Vec<_>>().join(" "),
        std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())).unwrap_or_default(),
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        o.k,
        o.leaf,
        o.degree,
        o.t
    );
    if let Ok(l) = std::fs::read_to_string("/proc/loadavg") {
        let _ = writeln!(report, "Load average at start: {}.", l.split_whitespace().take(3).collect::<Vec<_>>().join(" "));
    }
    println!("{report}");
    for s in scenarios(&o) {
        for &n in o.rows.iter().filter(|&&n| n > 0) {
            let mut r = String::new();
            run_size(&s, n, &o, &mut r);
            report.push_str(&r);
        }
        if let Some(r) = nard(&s, &o) {
            report.push_str(&r);
        }
    }
    std::fs::create_dir_all(&o.out).ok();
    std::fs::write(o.out.join("evaluators.md"), &report).expect("write report");
    eprintln!("wrote {}", o.out.join("evaluators.md").display());
}
