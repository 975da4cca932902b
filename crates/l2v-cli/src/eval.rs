//! `l2v eval`: the paper's experiments on the shared real data, every method on the same
//! queries (crates/l2v-core/src/eval), written to Markdown, CSV and PNG in docs/results/.

use crate::simulate;
use l2v_core::bundle::Bundle;
use l2v_core::embedding::Embedding;
use l2v_core::encoder::Encoder;
use l2v_core::eval::episodes::{self, Clock};
use l2v_core::eval::experiments::{self as ex, EvalLog, Injection};
use l2v_core::eval::metrics::median;
use l2v_core::eval::templates::{self, Template};
use l2v_core::eval::{all_baselines, items, Baseline, Embedder};
use l2v_core::graph::SplitMix64;
use l2v_core::readers::carmen::{self, Format};
use l2v_core::scan::{Scan, Window};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub struct Settings {
    pub quick: bool,
    pub out: PathBuf,
    pub data: PathBuf,
    pub onnxruntime: Option<PathBuf>,
    pub models: Option<PathBuf>,
    pub seed: u64,
    pub command: String,
}

/// The sizes of a run: the paper's protocol, or a quick pass for CI.
struct Sizes {
    buildings: &'static [&'static str],
    revisit_queries: usize,
    calibration_queries: usize,
    episode_trials: usize,
    sim_scans: usize,
    rho_queries: usize,
    rho_db: usize,
    subset_db: usize,
    subset_injected: usize,
    subset_k: usize,
}

const ALL_BUILDINGS: &[&str] = &[
    "acapulco", "aces", "belgioioso", "csail", "edmonton", "fhw", "freiburg-079", "freiburg-101", "freiburg-campus", "infinite-corridor", "intel", "orebro", "seattle",
];

const FULL: Sizes = Sizes { buildings: ALL_BUILDINGS, revisit_queries: 300, calibration_queries: 1000, episode_trials: 11, sim_scans: 4000, rho_queries: 10, rho_db: 400, subset_db: 10_000, subset_injected: 500, subset_k: 200 };
const QUICK: Sizes = Sizes { buildings: &["csail", "orebro", "seattle"], revisit_queries: 40, calibration_queries: 60, episode_trials: 3, sim_scans: 1000, rho_queries: 2, rho_db: 200, subset_db: 800, subset_injected: 40, subset_k: 16 };

/// training/split.json, for which buildings the learned methods never saw.
const SPLIT: &str = include_str!("../../../training/split.json");

fn split_of(building: &str) -> String {
    let j: serde_json::Value = serde_json::from_str(SPLIT).unwrap_or_default();
    let name = if building == "freiburg-079" { "fr079" } else { building };
    for s in ["train", "validation", "test"] {
        if j["buildings"][s].as_array().is_some_and(|a| a.iter().any(|b| b == name)) {
            return s.to_string();
        }
    }
    "unknown".into()
}

struct OrtEmbedder {
    enc: Encoder,
    count: usize,
}

impl Embedder for OrtEmbedder {
    fn embed(&mut self, scans: &[(&Scan, Option<Window>)]) -> l2v_core::Result<Vec<Embedding>> {
        let mut out = Vec::with_capacity(scans.len());
        for chunk in scans.chunks(64) {
            let bms: Vec<_> = chunk.iter().map(|(s, w)| l2v_core::bitmap::rasterize(s, *w)).collect();
            out.extend(self.enc.encode(&bms.iter().collect::<Vec<_>>())?);
        }
        self.count += scans.len();
        Ok(out)
    }
}

/// A table: header, rows; rendered as Markdown and CSV.
struct Table {
    name: &'static str,
    title: String,
    note: String,
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Table {
    fn new(name: &'static str, title: impl Into<String>, header: &[&str]) -> Self {
        Table { name, title: title.into(), note: String::new(), header: header.iter().map(|s| s.to_string()).collect(), rows: Vec::new() }
    }
    fn markdown(&self, stamp: &str) -> String {
        let mut s = format!("\n## {}\n\n{stamp}\n\n{}\n\n| {} |\n|{}\n", self.title, self.note, self.header.join(" | "), "---|".repeat(self.header.len()));
        for r in &self.rows {
            let _ = writeln!(s, "| {} |", r.join(" | "));
        }
        s
    }
    fn csv(&self, stamp: &str) -> String {
        let q = |c: &String| if c.contains(',') || c.contains('"') { format!("\"{}\"", c.replace('"', "\"\"")) } else { c.clone() };
        let mut s = stamp.lines().map(|l| format!("# {}\n", l.trim_end_matches("  "))).collect::<String>();
        s += &(self.header.iter().map(q).collect::<Vec<_>>().join(",") + "\n");
        for r in &self.rows {
            s += &(r.iter().map(q).collect::<Vec<_>>().join(",") + "\n");
        }
        s
    }
}

fn f(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.3}")
    } else {
        "—".into()
    }
}

fn paper(x: Option<f64>) -> String {
    x.map(|v| format!("{v:.2}")).unwrap_or_else(|| "—".into())
}

/// A CARMEN corrected log as an evaluation log (poses: the corrected ones in the file).
fn carmen_log(path: &Path, name: &str, split: String, emb: &mut dyn Embedder) -> Result<EvalLog, String> {
    let scans = carmen::read(path, Format::Carmen).map_err(|e| e.to_string())?;
    let poses = scans.iter().map(|s| s.pose.clone().ok_or_else(|| format!("{}: scan {} has no pose", path.display(), s.seq))).collect::<Result<Vec<_>, _>>()?;
    let clock = Clock::new(&scans.iter().map(|s| s.stamp).collect::<Vec<_>>(), 30.0, 150);
    let items = items(emb, scans.into_iter().map(|s| (s.scan, None)).collect()).map_err(|e| e.to_string())?;
    Ok(EvalLog { name: name.to_string(), split, items, poses, clock })
}

/// A grouped bar chart (values in [0, 1]): one group per row, one bar per method, in the
/// colours listed in the Markdown under it; grid lines at 0.25 steps.
fn bars(groups: &[Vec<f64>], colours: &[[u8; 3]]) -> Vec<u8> {
    let m = groups.first().map_or(1, |g| g.len()).max(1);
    let (bw, gap, h, pad) = (8u32, 10u32, 240u32, 20u32);
    let width = pad * 2 + groups.len() as u32 * (m as u32 * bw + gap);
    let mut img = image::RgbImage::from_pixel(width.max(100), h + 2 * pad, image::Rgb([255, 255, 255]));
    for i in 0..=4 {
        let y = pad + h - h * i / 4;
        for x in pad..width - pad {
            img.put_pixel(x, y, image::Rgb(if i == 0 { [0, 0, 0] } else { [220, 220, 220] }));
        }
    }
    for (g, vals) in groups.iter().enumerate() {
        for (k, &v) in vals.iter().enumerate() {
            let x0 = pad + gap / 2 + g as u32 * (m as u32 * bw + gap) + k as u32 * bw;
            let top = (h as f64 * v.clamp(0.0, 1.0)).round() as u32;
            for x in x0..x0 + bw - 1 {
                for y in (pad + h - top)..(pad + h) {
                    img.put_pixel(x, y, image::Rgb(colours[k % colours.len()]));
                }
            }
        }
    }
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).expect("encode png");
    out.into_inner()
}

const COLOURS: [[u8; 3]; 5] = [[150, 150, 150], [230, 140, 30], [60, 160, 60], [90, 130, 220], [200, 30, 30]];
const COLOUR_NAMES: [&str; 5] = ["grey", "orange", "green", "blue", "red"];

fn legend(methods: &[Box<dyn Baseline>]) -> String {
    methods.iter().zip(COLOUR_NAMES).map(|(m, c)| format!("{c} = {}", m.name())).collect::<Vec<_>>().join(", ")
}

pub fn run(s: &Settings) -> Result<(), String> {
    let t0 = Instant::now();
    if !s.data.join("carmen-corrected").is_dir() {
        println!("SKIP: l2v eval: no shared data at {} (set L2V_DATA_DIR or --data)", s.data.display());
        return Ok(());
    }
    let sizes = if s.quick { &QUICK } else { &FULL };
    let bundle = match &s.models {
        Some(d) => Bundle::from_dir(d).map_err(|e| e.to_string())?,
        None => Bundle::built_in().ok_or("this build has no built-in model bundle; pass --models DIR")?.map_err(|e| e.to_string())?,
    };
    let lib = s.onnxruntime.clone().ok_or("l2v eval needs --onnxruntime LIB or $L2V_ONNXRUNTIME (the ONNX Runtime library)")?;
    let mut emb = OrtEmbedder { enc: Encoder::load(&lib, &bundle.encoder_onnx).map_err(|e| e.to_string())?, count: 0 };
    let m = &bundle.manifest;
    let load = std::fs::read_to_string("/proc/loadavg").map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" ")).unwrap_or_default();
    let stamp = format!(
        "Command: `{}`  \nModel: model_id {}, encoder.onnx sha256 {}, similarity.json sha256 {} ({}).",
        s.command, m.model_id, m.files.encoder.sha256, m.files.similarity.sha256, bundle.source
    );
    let methods = all_baselines(bundle.similarity.clone());
    let names: Vec<&str> = methods.iter().map(|b| b.name()).collect();
    let paper_rows: Vec<String> = methods.iter().map(|b| b.paper_row().map_or(String::new(), |p| format!(" (paper: {p})"))).collect();
    let mut rng = SplitMix64(s.seed);
    let mut tables: Vec<Table> = Vec::new();
    let mut pngs: Vec<(String, Vec<u8>)> = Vec::new();
    let progress = |what: &str| eprintln!("l2v eval: {what} ({:.0} s)", t0.elapsed().as_secs_f64());

    // ---- real logs (CARMEN corrected: corrected poses and timestamps) ----
    let mut logs = Vec::new();
    for b in sizes.buildings {
        let p = s.data.join("carmen-corrected").join(format!("{b}-corrected.log.gz"));
        logs.push(carmen_log(&p, b, split_of(b), &mut emb)?);
    }
    progress(&format!("embedded {} real logs ({} scans)", logs.len(), logs.iter().map(|l| l.items.len()).sum::<usize>()));

    // ---- 1. whole-scan episode recall (Table I) ----
    let mut t1 = Table::new("episodes", "1. Whole-scan episode recall (paper Table I)", &["data", "location type", "episodes", "k", "trials", "method", "median recall", "paper"]);
    let paper_t1 = |row: &str, col: usize| -> Option<f64> {
        let v: &[(&str, [f64; 3])] = &[("Raw Scan", [0.3, 0.35, 0.38]), ("FALKO+NN", [0.9, 0.8, 0.91]), ("Laser2Vec", [0.9, 0.9, 0.96])];
        v.iter().find(|(n, _)| *n == row).map(|(_, x)| x[col])
    };
    let sim = std::env::temp_dir().join(format!("l2v-eval-sim-{}.log", std::process::id()));
    simulate::run(&sim, sizes.sim_scans, s.seed).map_err(|e| e.to_string())?;
    let sim_scans = carmen::read(&sim, Format::Carmen).map_err(|e| e.to_string())?;
    let labels = std::fs::read_to_string(simulate::labels_path(&sim)).map_err(|e| e.to_string())?;
    let (mut places, mut kinds) = (Vec::new(), Vec::new());
    for l in labels.lines().skip(1) {
        let c: Vec<&str> = l.split(',').collect();
        places.push(c.get(4).unwrap_or(&"").to_string());
        kinds.push(c.get(5).unwrap_or(&"").to_string());
    }
    std::fs::remove_file(&sim).ok();
    std::fs::remove_file(simulate::labels_path(&sim)).ok();
    let sim_items = items(&mut emb, sim_scans.into_iter().map(|x| (x.scan, None)).collect()).map_err(|e| e.to_string())?;
    for (col, (label, kind)) in [("T-junction", "t-junction"), ("Lobby", "lobby"), ("Hallway", "corridor")].into_iter().enumerate() {
        let eps = episodes::labelled(&places, &kinds, kind);
        let members: Vec<usize> = (0..kinds.len()).filter(|&i| kinds[i] == kind).collect();
        let qs: Vec<(usize, Vec<(usize, usize)>)> = ex::sample(members.len(), sizes.episode_trials, &mut rng).into_iter().map(|i| (members[i], eps.clone())).collect();
        if qs.is_empty() {
            continue;
        }
        let rec = ex::episode_recall_trials(&methods, &sim_items, &qs);
        for (mi, r) in rec.iter().enumerate() {
            t1.rows.push(vec![format!("simulated ({} scans)", sim_items.len()), label.into(), eps.len().to_string(), (10 * eps.len()).to_string(), qs.len().to_string(), format!("{}{}", names[mi], paper_rows[mi]), f(median(r)), paper(methods[mi].paper_row().and_then(|p| paper_t1(p, col)))]);
        }
    }
    for log in logs.iter().filter(|l| l.split == "test" || s.quick) {
        let qs = ex::place_queries(log, sizes.episode_trials, 1.5, &mut rng);
        if qs.is_empty() {
            continue;
        }
        let e_med = median(&qs.iter().map(|(_, e)| e.len() as f64).collect::<Vec<_>>());
        let rec = ex::episode_recall_trials(&methods, &log.items, &qs);
        for (mi, r) in rec.iter().enumerate() {
            t1.rows.push(vec![format!("{} ({}, {} scans)", log.name, log.split, log.items.len()), "revisited place (within 1.5 m)".into(), format!("{e_med} (median)"), "10 × episodes".into(), qs.len().to_string(), format!("{}{}", names[mi], paper_rows[mi]), f(median(r)), "—".into()]);
        }
    }
    t1.note = format!(
        "Simulated: `l2v simulate --scans {} --seed {}` (a generated floor plan, labelled places); an episode is a maximal run of scans in one place of that kind (FILE.places.csv), hallway = corridor. \
         Real: CARMEN corrected logs of the held-out TEST buildings; an episode is a maximal time interval within 1.5 m of the query's corrected position; queries are scans whose place was visited at least twice. \
         Recall = fraction of episodes with a scan in the top k, k = 10 × episodes; the query stays in the database (its own episode counts, as in the paper); median over the trials (distinct query scans). \
         The paper's FLIRT+RSC and FALKONet rows have no counterpart here; our `keypoints` stands in for FALKO+NN.",
        sizes.sim_scans, s.seed
    );
    tables.push(t1);
    progress("episode recall");

    // ---- 2. revisit retrieval per building ----
    let ks = [1usize, 10, 50];
    let mut t2 = Table::new("revisits", "2. Revisit retrieval on real data, per building", &["building", "split", "scans", "same place", "queries", "method", "recall@1", "recall@10", "recall@50"]);
    let mut groups = Vec::new();
    let plain = ex::Place { radius: 1.5, heading: None };
    let heading = ex::Place { radius: 1.5, heading: Some(45f64.to_radians()) };
    for log in &logs {
        for (what, place) in [("within 1.5 m", plain), ("within 1.5 m, heading < 45°", heading)] {
            let (nq, r) = ex::revisits(&methods, log, sizes.revisit_queries, place, &ks, &mut rng);
            if nq == 0 {
                continue;
            }
            for (mi, v) in r.iter().enumerate() {
                t2.rows.push(vec![log.name.clone(), log.split.clone(), log.items.len().to_string(), what.into(), nq.to_string(), names[mi].into(), f(v[0]), f(v[1]), f(v[2])]);
            }
            if place.heading.is_none() {
                groups.push(r.iter().map(|v| v[1]).collect::<Vec<_>>());
            }
        }
        progress(&format!("revisits {}", log.name));
    }
    t2.note = format!(
        "A query is a random scan that has a revisit: a scan at the same place (within 1.5 m by the corrected poses; heading-aware rows: and facing within 45°) taken more than 30 s apart (logs without a usable clock: more than 150 scans apart); candidates exclude every scan within 30 s of the query; recall@k = fraction of queries with a revisit among the top k. \
         Split = the building's place in training/split.json: the learned methods (embedding_l2, laser2vec) were trained on `train` buildings, selected on `validation`; only `test` buildings are held out. \
         The paper has no such table. Plot: `eval-revisits.png`, recall@10 per building in table order, plain rows ({}).",
        legend(&methods)
    );
    pngs.push(("eval-revisits.png".into(), bars(&groups, &COLOURS)));
    tables.push(t2);

    // ---- 3. MNSS / SNMS (Table II) ----
    let rho_ks = [50usize, 100, 200];
    let test_pool: Vec<Scan> = logs.iter().filter(|l| l.split == "test" || s.quick).flat_map(|l| l.items.iter().map(|i| i.scan.clone())).collect();
    let mn = ex::mnss(&methods, &mut emb, &test_pool, sizes.rho_queries, sizes.rho_db, &rho_ks, &mut rng).map_err(|e| e.to_string())?;
    let sn = ex::snms(&methods, &mut emb, &test_pool, sizes.rho_queries, sizes.rho_db, &rho_ks, &mut rng).map_err(|e| e.to_string())?;
    let paper_t2: &[(&str, [f64; 6])] = &[("FALKO+NN", [0.71, 0.68, 0.59, 0.89, 0.86, 0.81]), ("Raw Scan", [0.45, 0.39, 0.27, 1.0, 1.0, 1.0]), ("Laser2Vec", [0.84, 0.78, 0.69, 0.76, 0.71, 0.68])];
    let mut t3 = Table::new("rho", "3. Ordinal consistency: Spearman's ρ, MNSS and SNMS (paper Table II)", &["method", "MNSS 50", "MNSS 100", "MNSS 200", "SNMS 50", "SNMS 100", "SNMS 200"]);
    for (mi, name) in names.iter().enumerate() {
        let mut row = vec![format!("{name} (ours)")];
        row.extend(mn[mi].iter().chain(&sn[mi]).map(|&x| f(x)));
        t3.rows.push(row);
        if let Some(p) = methods[mi].paper_row().and_then(|p| paper_t2.iter().find(|(n, _)| *n == p)) {
            let mut row = vec![format!("{} (paper)", p.0)];
            row.extend(p.1.iter().map(|&x| format!("{x:.2}")));
            t3.rows.push(row);
        }
    }
    t3.note = format!(
        "Scans of the held-out TEST buildings{}. MNSS: the database is {} copies of one scan turned in place by a random k beams, |k| ≤ 45° (vacated beams: no return), the query the scan itself; ρ between score and −|k| over the top k. \
         SNMS: one rotation θ ~ U(0, π/4) added to every bearing of the query and of a database of {} scans; ρ between the original scores of the original top k and the scores of the same scans after the rotation \
         (raw ranges do not change under it, so raw_scan gets 1.0 by construction, as in the paper). Means of {} queries. Protocol of training/l2v_training/evaluate.py.",
        if s.quick { " (quick: the quick buildings)" } else { "" },
        sizes.rho_db,
        sizes.rho_db,
        sizes.rho_queries
    );
    tables.push(t3);
    progress("MNSS / SNMS");

    // ---- 4. subset retrieval (Table III) ----
    let tpl = find_templates(&s.data, &logs, s.quick)?;
    let mut base: Vec<l2v_core::eval::Item> = Vec::new();
    let mut base_desc = Vec::new();
    if s.quick {
        for l in &logs {
            base.extend(l.items.iter().cloned());
        }
        base.truncate(sizes.subset_db);
        base_desc.push(format!("{} scans of the quick logs", base.len()));
    } else {
        for rel in ["fullrate/fr079.scans.txt.gz", "fullrate/mit_csail.scans.txt.gz", "fullrate/aces.scans.txt.gz"] {
            let need = sizes.subset_db - base.len();
            if need == 0 {
                break;
            }
            let scans = carmen::read(&s.data.join(rel), Format::FullRate).map_err(|e| e.to_string())?;
            let take: Vec<(Scan, Option<Window>)> = scans.into_iter().take(need).map(|x| (x.scan, None)).collect();
            base_desc.push(format!("{} of {rel}", take.len()));
            base.extend(items(&mut emb, take).map_err(|e| e.to_string())?);
        }
    }
    progress(&format!("subset database of {} scans, {} templates", base.len(), tpl.len()));
    let paper_t3: &[(&str, [f64; 10], [f64; 10])] = &[
        ("FALKO+NN", [0.88, 0.80, 0.96, 0.75, 0.90, 0.95, 0.96, 0.76, 0.97, 0.98], [0.21, 0.17, 0.19, 0.09, 0.11, 0.16, 0.22, 0.11, 0.33, 0.34]),
        ("Raw Scan", [1.0; 10], [0.06, 0.07, 0.05, 0.05, 0.06, 0.04, 0.08, 0.05, 0.05, 0.07]),
        ("Laser2Vec", [0.71, 0.70, 0.73, 0.51, 0.61, 0.75, 0.56, 0.59, 0.72, 0.74], [0.61, 0.62, 0.69, 0.31, 0.52, 0.72, 0.42, 0.47, 0.68, 0.67]),
    ];
    const PAPER_COLS: [&str; 10] = ["Left", "Right", "Couch", "Human", "Elevator", "Hall", "Two Doors", "Fire Door", "Conv C.", "Conc C."];
    let mut header: Vec<String> = vec!["variant".into(), "method".into()];
    header.extend(tpl.iter().map(|t| t.name.to_string()));
    header.push("mean".into());
    let mut t4 = Table::new("subset", "4. Subset retrieval: precision of the top k (paper Table III)", &header.iter().map(String::as_str).collect::<Vec<_>>());
    let mut sub_groups = Vec::new();
    let (injected, k) = (sizes.subset_injected, sizes.subset_k);
    for (variant, how) in [("identical", Injection { injected, k, max_rotation: 0.0, sigma: 0.0 }), ("noised", Injection { injected, k, max_rotation: 30f64.to_radians(), sigma: 0.05 })] {
        let p = ex::subset(&methods, &mut emb, &base, &tpl, how, &mut rng).map_err(|e| e.to_string())?;
        for (mi, name) in names.iter().enumerate() {
            let vals: Vec<f64> = p.iter().map(|r| r[mi]).collect();
            let mut row = vec![variant.to_string(), format!("{name} (ours)")];
            row.extend(vals.iter().map(|&x| f(x)));
            row.push(f(l2v_core::eval::metrics::mean(&vals)));
            t4.rows.push(row);
            if let Some(pr) = methods[mi].paper_row().and_then(|n| paper_t3.iter().find(|(x, _, _)| *x == n)) {
                let src = if variant == "identical" { &pr.1 } else { &pr.2 };
                let vals: Vec<Option<f64>> = tpl.iter().map(|t| t.paper.and_then(|c| PAPER_COLS.iter().position(|x| *x == c)).map(|c| src[c])).collect();
                let mut row = vec![variant.to_string(), format!("{} (paper)", pr.0)];
                row.extend(vals.iter().map(|&v| paper(v)));
                row.push(format!("{:.2} (all 10)", src.iter().sum::<f64>() / 10.0));
                t4.rows.push(row);
            }
        }
        for r in p {
            sub_groups.push(r);
        }
        progress(&format!("subset retrieval, {variant}"));
    }
    t4.note = format!(
        "Database: {} scans ({}); for each template, {} random database scans get it injected (their readings over the template's bearings replaced by the template's), the query is the template alone (a partial scan: its beam window; \
         `l2v_encode(ranges, …, first_beam, last_beam)` for the learned methods), and the score is the fraction of the top {} that contain the template. \
         identical: same bearings, no noise; noised: turned by U(−30°, 30°) and N(0, 0.05 m²) range noise. raw_scan compares only the query's beams (as in the paper). \
         Templates (found by the geometric rules in crates/l2v-core/src/eval/templates.rs in TRAIN-building logs, the person from the hand-labelled leg positions of the leg_tracker bags): {}. \
         Paper column ← our template: {}; ours without a paper column (its paper cells show —): {}. The paper's `(all 10)` means are over its ten columns. Plot: `eval-subset.png`, one group per template, identical then noised ({}).",
        base.len(),
        base_desc.join(", "),
        sizes.subset_injected,
        sizes.subset_k,
        tpl.iter().map(|t| format!("{} = {} beams {}..={}", t.name, t.source, t.window.first, t.window.last)).collect::<Vec<_>>().join("; "),
        PAPER_COLS.iter().map(|c| format!("{c} ← {}", tpl.iter().find(|t| t.paper == Some(*c)).map_or("— (no such template)", |t| t.name))).collect::<Vec<_>>().join(", "),
        tpl.iter().filter(|t| t.paper.is_none()).map(|t| t.name).collect::<Vec<_>>().join(", "),
        legend(&methods)
    );
    pngs.push(("eval-subset.png".into(), bars(&sub_groups, &COLOURS)));
    tables.push(t4);

    // ---- 5. query-evaluator efficiency: linked, produced by the evaluator benchmark ----
    // ---- 6. bytes per scan ----
    let all_items: Vec<l2v_core::eval::Item> = logs.iter().flat_map(|l| l.items.iter().cloned()).collect();
    let b = ex::bytes_per_scan(&methods, &all_items);
    let mut t6 = Table::new("bytes", "6. Bytes per scan", &["method", "bytes per scan (mean)", "what is stored", "paper"]);
    let what = ["ranges, float32 per beam", "keypoints: x, y, orientation + 36-bin descriptor, float32", "20 × 60 occupancy bits", "32 × float32 embedding", "32 × float32 embedding (MLP weights shared)"];
    let paper_b = ["4324 (Raw scans)", "8384 (FALKO)", "—", "—", "128"];
    for (mi, name) in names.iter().enumerate() {
        t6.rows.push(vec![name.to_string(), format!("{:.1}", b[mi]), what[mi].into(), paper_b[mi].into()]);
    }
    t6.note = format!("Mean over the {} scans of the real logs above.", all_items.len());
    tables.push(t6);

    // ---- 7. calibration: is a scan its own best match, what do the scores mean ----
    const BINS: usize = 10;
    let mut header: Vec<String> = ["building", "split", "queries", "method", "self best", "worst self rank", "median s(q, q)", "median best revisit", "median > 10 m"].map(String::from).to_vec();
    header.extend((0..BINS).map(|b| format!("s ∈ [{:.1}, {:.1})", b as f64 / BINS as f64, (b + 1) as f64 / BINS as f64)));
    let mut t7 = Table::new("calibration", "7. Calibration: a scan is its own best match; what a score means", &header.iter().map(String::as_str).collect::<Vec<_>>());
    let mut pairs_note = Vec::new();
    for log in logs.iter().filter(|l| l.split != "train") {
        // The learned methods only: the hand-written ones score a scan by a distance that is 0
        // to itself (keypoints' matching alone would take minutes here).
        for m in methods.iter().filter(|m| matches!(m.name(), "embedding_l2" | "laser2vec")) {
            let c = ex::calibration(m.as_ref(), log, sizes.calibration_queries, heading, 10.0, BINS, &mut rng);
            let mut row = vec![log.name.clone(), log.split.clone(), c.queries.to_string(), m.name().into(), f(c.self_best), c.worst_self_rank.to_string()];
            if m.name() == "laser2vec" {
                row.extend([f(c.median_self), f(c.median_best_revisit), f(c.median_far)]);
                row.extend(c.bins.iter().map(|&(_, x)| if x.is_nan() { "—".into() } else { f(x) }));
                pairs_note.push(format!("{}: {}", log.name, c.bins.iter().map(|b| b.0.to_string()).collect::<Vec<_>>().join("/")));
            } else {
                // Other methods' scores are not in (0, 1): only the self-match columns mean something.
                row.extend(std::iter::repeat_n("—".to_string(), 3 + BINS));
            }
            t7.rows.push(row);
        }
        progress(&format!("calibration {}", log.name));
    }
    t7.note = format!(
        "Buildings the learned methods did not train on (validation: model selection; test: held out). Queries: up to {} random scans, each against every other scan of its log; the learned methods only (the others score a scan by a distance, 0 to itself). \
         self best: fraction of queries scoring themselves at least as high as every other scan (ties count: an exact copy scores the same); worst self rank: 1 + the most scans scoring above a query's own score. \
         laser2vec only (its scores are in (0, 1)): medians of s(q, q), of a query's best revisit (same place, > 30 s apart) and of every pair > 10 m apart; \
         then a reliability curve: per score bin (columns s ∈ [a, b)), the fraction of (query, scan) pairs at the same place (within 1.5 m and facing within 45°, any time apart). Pairs per bin: {}. \
         Issue 11's targets: self best ≥ 0.999, median s(q, q) ≥ 0.95, median > 10 m ≤ 0.05.",
        sizes.calibration_queries,
        pairs_note.join("; ")
    );
    tables.push(t7);

    // ---- write ----
    std::fs::create_dir_all(&s.out).map_err(|e| format!("{}: {e}", s.out.display()))?;
    let wall = t0.elapsed().as_secs_f64();
    let mut md = format!(
        "# Laser2Vec: the paper's experiments on real data\n\nGenerated by `l2v eval` (crates/l2v-cli/src/eval.rs; protocols in crates/l2v-core/src/eval/). Do not edit: rerun it.\n\n{stamp}  \n\
         Run: {wall:.0} s wall on {} CPUs, load average at start {load}; {} scans embedded.\n\n\
         Methods (one `Baseline` trait, identical queries): `raw_scan` (Euclidean on ranges), `keypoints` (corner keypoints + oriented polar descriptors + nearest-neighbour matching, in the spirit of FALKO+NN), \
         `scan_context` (ring/sector occupancy, in the spirit of Scan Context), `embedding_l2` (Euclidean on our embeddings), `laser2vec` (the learned similarity MLP on the embeddings).\n\n\
         5. Query-evaluator efficiency (the paper's NARD figure) is produced by `cargo bench -p l2v-core --bench evaluators`: see [evaluators.md](evaluators.md) and [nard-real.png](nard-real.png).\n",
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        emb.count
    );
    for t in &tables {
        md += &t.markdown(&stamp);
        let csv = format!("eval-{}.csv", t.name);
        let _ = writeln!(md, "\nCSV: [{csv}]({csv})");
        std::fs::write(s.out.join(&csv), t.csv(&stamp)).map_err(|e| e.to_string())?;
    }
    for (name, png) in &pngs {
        std::fs::write(s.out.join(name), png).map_err(|e| e.to_string())?;
    }
    std::fs::write(s.out.join("eval.md"), md).map_err(|e| e.to_string())?;
    println!("l2v eval: wrote {} ({} tables, {} plots) in {wall:.0} s", s.out.join("eval.md").display(), tables.len(), pngs.len());
    Ok(())
}

/// The subset templates: each kind's first match in the TRAIN-building logs (CARMEN
/// corrected, in a fixed order), and a person from the leg-labelled leg_tracker bags.
fn find_templates(data: &Path, logs: &[EvalLog], quick: bool) -> Result<Vec<Template>, String> {
    let mut sources: Vec<(String, Vec<Scan>)> = Vec::new();
    if quick {
        sources.extend(logs.iter().map(|l| (format!("carmen-corrected/{}", l.name), l.items.iter().map(|i| i.scan.clone()).collect())));
    } else {
        for b in ["intel", "acapulco", "belgioioso", "edmonton", "fhw", "freiburg-101", "infinite-corridor", "orebro", "seattle"] {
            let p = data.join("carmen-corrected").join(format!("{b}-corrected.log.gz"));
            let scans = carmen::read(&p, Format::Carmen).map_err(|e| e.to_string())?;
            sources.push((format!("carmen-corrected/{b}"), scans.into_iter().map(|s| s.scan).collect()));
        }
    }
    let mut out = Vec::new();
    for kind in templates::KINDS {
        'found: for (name, scans) in &sources {
            for (i, sc) in scans.iter().enumerate() {
                if let Some(w) = templates::find(kind, sc) {
                    out.push(Template { name: kind, paper: templates::paper_column(kind), source: format!("{name} scan {i}"), scan: sc.clone(), window: w });
                    break 'found;
                }
            }
        }
    }
    // The person: the first leg-labelled scan of the leg_tracker bags with a whole person
    // (two legs) in view, cut around the labelled legs.
    'person: for n in ["1", "2", "3", "4", "6", "7"] {
        let rel = format!("rosbag1/positive_{n}_extracted.bag");
        let Ok((log, labels)) = l2v_core::readers::rosbag1::read_with_pose_arrays(&data.join(&rel)) else { continue };
        for l in labels.iter().filter(|l| l.topic == "/leg_cluster_positions") {
            let Some(si) = l.nearest_scan else { continue };
            if let Some(w) = templates::person_from_legs(&log.scans[si].scan, &l.msg.positions) {
                let legs: Vec<String> = l.msg.positions.iter().map(|p| format!("({:.2}, {:.2})", p[0], p[1])).collect();
                let source = format!("{rel} scan {si} (legs labelled at {} m)", legs.join(", "));
                out.push(Template { name: "person", paper: templates::paper_column("person"), source, scan: log.scans[si].scan.clone(), window: w });
                break 'person;
            }
        }
    }
    if out.is_empty() {
        return Err("no subset template found in the data".into());
    }
    Ok(out)
}
