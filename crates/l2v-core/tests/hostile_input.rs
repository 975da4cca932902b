//! Hostile input on stable Rust: every fuzz target's body (fuzz/src/lib.rs, included here by
//! path) over its seed inputs and a few thousand deterministic mutations of them
//! (truncations, bit flips, inserted and deleted bytes, lengths overwritten with extreme
//! values, number tokens replaced by hostile ones). Each call must come back without a panic.
//! Seeds from the real logs of ../shared/data (L2V_DATA_DIR) are used where present; without
//! them the binary formats have no seed and are skipped with a message.
//! L2V_HOSTILE_MUTATIONS sets the mutations per seed (default 1000).

#[path = "../../../fuzz/src/lib.rs"]
mod bodies;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

/// xorshift64*: deterministic, so a failure reproduces from its number.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

const HOSTILE_TOKENS: [&str; 12] =
    ["nan", "NaN", "inf", "-inf", "-1", "0", "1e309", "-1e309", "4294967296", "18446744073709551615", "99999999999", ""];

/// The `i`-th mutation of `seed`.
fn mutate(seed: &[u8], i: u64) -> Vec<u8> {
    let mut r = Rng(0x9E37_79B9_7F4A_7C15 ^ i.wrapping_mul(0x1000_0000_01B3).wrapping_add(seed.len() as u64));
    let mut d = seed.to_vec();
    match i % 7 {
        0 => d.truncate(r.below(d.len() + 1)),
        1 => {
            for _ in 0..1 + r.below(8) {
                if !d.is_empty() {
                    let p = r.below(d.len());
                    d[p] ^= 1 << r.below(8);
                }
            }
        }
        2 => {
            let p = r.below(d.len() + 1);
            let bytes: Vec<u8> = (0..1 + r.below(16)).map(|_| r.next() as u8).collect();
            d.splice(p..p, bytes);
        }
        3 => {
            // a length or count field set to an extreme value
            if d.len() >= 4 {
                let p = r.below(d.len() - 3);
                let v: [u8; 4] = [[0xff; 4], [0x7f, 0xff, 0xff, 0xff], [0xff, 0xff, 0xff, 0x7f], [0; 4]][r.below(4)];
                d[p..p + 4].copy_from_slice(&v);
            }
        }
        4 => {
            let a = r.below(d.len() + 1);
            let b = (a + r.below(4096)).min(d.len());
            let copy = d[a..b].to_vec();
            let p = r.below(d.len() + 1);
            d.splice(p..p, copy);
        }
        5 => {
            let a = r.below(d.len() + 1);
            let b = (a + 1 + r.below(256)).min(d.len());
            d.drain(a..b);
        }
        _ => {
            // text: a whitespace- or comma-separated token replaced by a hostile one
            let cuts: Vec<usize> = (0..d.len()).filter(|&k| matches!(d[k], b' ' | b',' | b'\n' | b'\t' | b'[')).collect();
            if cuts.len() >= 2 {
                let k = r.below(cuts.len() - 1);
                let (a, b) = (cuts[k] + 1, cuts[k + 1]);
                d.splice(a..b, HOSTILE_TOKENS[r.below(HOSTILE_TOKENS.len())].bytes());
            }
        }
    }
    d
}

fn data_dir() -> PathBuf {
    std::env::var_os("L2V_DATA_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"))
}

fn mutations_per_seed(seed_len: usize) -> u64 {
    let n: u64 = std::env::var("L2V_HOSTILE_MUTATIONS").ok().and_then(|v| v.parse().ok()).unwrap_or(1000);
    // Big binary seeds (whole bags) are written to a file per call: fewer of them.
    if seed_len > 1 << 20 {
        (n / 5).max(1)
    } else {
        n
    }
}

/// Runs `body` over the seeds and their mutations; returns (calls, accepted) and fails on
/// any panic, saving the input under target/hostile-input-failures/.
fn exercise(name: &str, seeds: &[Vec<u8>], body: impl Fn(&[u8]) -> bool) -> (usize, usize) {
    let (mut calls, mut accepted, mut failures) = (0, 0, Vec::new());
    for (s, seed) in seeds.iter().enumerate() {
        let inputs = std::iter::once(seed.clone()).chain((0..mutations_per_seed(seed.len())).map(|i| mutate(seed, i)));
        for (i, input) in inputs.enumerate() {
            calls += 1;
            match catch_unwind(AssertUnwindSafe(|| body(&input))) {
                Ok(ok) => accepted += ok as usize,
                Err(_) => {
                    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target/hostile-input-failures");
                    std::fs::create_dir_all(&dir).unwrap();
                    let f = dir.join(format!("{name}-seed{s}-input{i}.bin"));
                    std::fs::write(&f, &input).unwrap();
                    failures.push(f.display().to_string());
                }
            }
        }
    }
    assert!(failures.is_empty(), "{name}: {} inputs panicked (saved: {failures:?})", failures.len());
    (calls, accepted)
}

#[test]
fn embedding_text_parser_survives_hostile_input() {
    let seeds = bodies::embedding_seeds();
    let (calls, accepted) = exercise("embedding_text", &seeds, bodies::embedding_text);
    eprintln!("embedding_text: {calls} inputs, {accepted} accepted, no panic");
    assert!(accepted >= 4, "the valid seeds parse");
}

#[test]
fn log_readers_survive_hostile_input() {
    use l2v_core::readers::LogFormat;
    let dir = data_dir();
    // one fuzz target per format, named like it (fuzz/fuzz_targets/, with _ for -)
    for format in LogFormat::ALL {
        let name = format.name();
        if matches!(format, LogFormat::Mcap | LogFormat::Rosbag2Sqlite) && !cfg!(feature = "ros2") {
            eprintln!("{name}: skipped, this build of l2v-core has no ROS 2 readers (feature ros2)");
            continue;
        }
        let seeds = bodies::seeds(format, &dir);
        if seeds.is_empty() {
            eprintln!("{name}: skipped, no seed (no real data at {})", dir.display());
            continue;
        }
        let (calls, accepted) = exercise(name, &seeds, |d| bodies::log(format, d));
        eprintln!("{name}: {calls} inputs from {} seeds, {accepted} read, no panic", seeds.len());
    }
}
