//! What the paged examples share: the command line, the shipped bundle, and the real
//! embeddings the evaluator benchmark caches, tiled to N rows with the benchmarks' jitter.
use l2v_core::bundle::Bundle;
use l2v_core::embedding::{Embedding, DIM};
use l2v_core::graph::SplitMix64;
use std::path::Path;

/// σ per dimension of the copies (as in the evaluator and SQL benchmarks).
pub const JITTER: f64 = 0.0228;

pub fn arg(i: usize, default: usize) -> usize {
    std::env::args().nth(i).map(|s| s.parse().expect("a number")).unwrap_or(default)
}

pub fn jitter(e: &Embedding, r: &mut SplitMix64) -> Embedding {
    Embedding(std::array::from_fn(|d| e.0[d] + (r.normal() * JITTER) as f32))
}

/// Prints the command, model and load; the bundle and `n` rows, or None (with a message)
/// when the cache is missing.
pub fn setup(example: &str, n: usize, r: &mut SplitMix64) -> Option<(Bundle, Vec<Embedding>)> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    println!("Command: `cargo run --release -p l2v-core --example {example} -- {}`  \n", args.join(" "));
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    let bundle = Bundle::from_dir(&models).expect("models/");
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "Model {} (similarity.json sha256 {}); load average at start {}  \n",
        bundle.manifest.model_id,
        bundle.manifest.files.similarity.sha256,
        load.split(' ').take(3).collect::<Vec<_>>().join(" ")
    );
    let cache = std::env::temp_dir().join("l2v-bench").join(format!("real-{}.f32", bundle.manifest.model_id));
    let Ok(b) = std::fs::read(&cache) else {
        eprintln!("SKIP: no cached real embeddings at {} (run cargo bench -p l2v-core --bench evaluators)", cache.display());
        return None;
    };
    let v: Vec<f32> = b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    let base: Vec<Embedding> = v.chunks_exact(DIM).map(|c| Embedding::from_slice(c).unwrap()).collect();
    let rows = (0..n).map(|i| if i < base.len() { base[i] } else { jitter(&base[i % base.len()], r) }).collect();
    Some((bundle, rows))
}
