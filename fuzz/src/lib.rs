//! Bodies of the fuzz targets: each takes arbitrary bytes and must come back (the input
//! accepted or refused with an error) without panicking. The cargo-fuzz targets in
//! fuzz_targets/ call them; crates/l2v-core/tests/hostile_input.rs includes this file by
//! path and runs them on stable Rust over seeds and deterministic mutations, so CI
//! exercises the same code.

use l2v_core::embedding::Embedding;
use l2v_core::readers::{self, LogFormat};
use std::path::{Path, PathBuf};

/// The text input of `l2v_embedding` (what `l2v_embedding_in` parses). What parses is 32
/// finite values and prints back to itself. Returns whether the input was accepted.
pub fn embedding_text(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else { return false };
    match Embedding::parse(text) {
        Ok(e) => {
            assert!(e.0.iter().all(|x| x.is_finite()), "parsed a non-finite value from {text:?}");
            assert_eq!(Embedding::parse(&e.to_text()).ok(), Some(e), "text form of {text:?} does not round-trip");
            true
        }
        Err(_) => false,
    }
}

/// A log of `format` holding `data` (the readers read files: it is written to a scratch
/// file of this thread first), read whole, then sniffed by `detect`. Every scan read must be
/// a valid scan. Returns whether the reader accepted it.
pub fn log(format: LogFormat, data: &[u8]) -> bool {
    let path = scratch_file(format);
    std::fs::write(&path, data).expect("scratch file is writable");
    let read = readers::read_all(&path, format);
    let _ = readers::detect(&path);
    let ok = match read {
        Ok(log) => {
            for s in &log.scans {
                assert!(s.scan.angle_increment.is_finite(), "{format:?}: scan {} with angle_increment {}", s.seq, s.scan.angle_increment);
            }
            true
        }
        Err(_) => false,
    };
    let _ = std::fs::remove_file(&path);
    ok
}

fn scratch_file(format: LogFormat) -> PathBuf {
    let ext = match format {
        LogFormat::Mcap => "mcap",
        LogFormat::Rosbag2Sqlite => "db3",
        LogFormat::RosBag1 => "bag",
        _ => "log",
    };
    let thread = format!("{:?}", std::thread::current().id()).replace(|c: char| !c.is_ascii_alphanumeric(), "");
    std::env::temp_dir().join(format!("l2v-fuzz-{}-{thread}.{ext}", std::process::id()))
}

/// Seed inputs: a few hand-written lines per text format, and pieces of the real logs of
/// `data_dir` (../shared/data) where present: text logs cut to their first lines
/// (decompressed), the smallest bag of each kind whole.
pub fn seeds(format: LogFormat, data_dir: &Path) -> Vec<Vec<u8>> {
    let mut out: Vec<Vec<u8>> = match format {
        LogFormat::Carmen => vec![
            b"# CARMEN Logfile\nPARAM robot_front_laser_max 50.0 nohost 0\nODOM 1 2 0.1 0 0 0 1.0 host 1.0\nFLASER 4 1.0 2.0 81.9 0.5 1 2 0.1 1 2 0.1 1.0 host 1.0\n".to_vec(),
            b"ROBOTLASER1 0 -1.5 3.14 0.0174 20.0 0.1 0 3 1.0 2.0 3.0 0 1 2 0.1 1 2 0.1 0 0 0 0 0 1.0 host 1.0\nRAWLASER1 0 -1.5 3.14 0.0174 20.0 0.1 0 2 1.0 2.0 0 1.0 host 1.0\n".to_vec(),
        ],
        LogFormat::FullRate => vec![b"0 3 1.0 2.0 3.0 0.5 0.25 0.1\n1 3 1.5 2.5 3.5 0.6 0.3 0.2\n".to_vec()],
        LogFormat::Breezy => vec![],
        LogFormat::DpSlam => vec![b"Odometry 1.0 2.0 0.1\nLaser 3 1.0 2.0 3.0\nOdometry 1.1 2.0 0.1\nLaser 3 1.1 2.1 3.1\n".to_vec()],
        _ => vec![],
    };
    let first_lines = |p: &Path, n: usize| -> Option<Vec<u8>> {
        use std::io::BufRead;
        let r = readers::open_maybe_gz(p).ok()?;
        let lines: Vec<String> = r.lines().take(n).collect::<std::io::Result<_>>().ok()?;
        Some((lines.join("\n") + "\n").into_bytes())
    };
    let d = data_dir;
    let real: Vec<Option<Vec<u8>>> = match format {
        LogFormat::Carmen => vec![first_lines(&d.join("carmen-corrected/intel-corrected.log.gz"), 40), first_lines(&d.join("misc/laserazosSM3.log.gz"), 20)],
        LogFormat::FullRate => vec![first_lines(&d.join("fullrate/intel.scans.txt.gz"), 20)],
        LogFormat::Breezy => vec![first_lines(&d.join("misc/exp1.dat"), 10)],
        LogFormat::DpSlam => vec![first_lines(&d.join("misc/loop5.log.gz"), 20)],
        LogFormat::RosBag1 => vec![std::fs::read(d.join("rosbag1/laser_scan_sparsifier_demo_v1.2.bag")).ok(), std::fs::read(d.join("rosbag1/positive_2_extracted.bag")).ok()],
        LogFormat::Mcap => vec![std::fs::read(d.join("rosbag2/leg_positive_2_extracted_mcap/leg_positive_2_extracted_mcap.mcap")).ok()],
        LogFormat::Rosbag2Sqlite => vec![std::fs::read(d.join("rosbag2/obstacle_scans_demo_sqlite3/obstacle_scans_demo_sqlite3.db3")).ok()],
    };
    out.extend(real.into_iter().flatten());
    out
}

/// Seeds for the embedding text parser.
pub fn embedding_seeds() -> Vec<Vec<u8>> {
    let ones = vec!["1"; 32].join(",");
    vec![
        format!("[{ones}]").into_bytes(),
        format!(" [ {} ] ", (0..32).map(|i| format!("{:e}", (i as f32 - 15.5) / 7.0)).collect::<Vec<_>>().join(" , ")).into_bytes(),
        format!("[{}]", vec!["-0.000001"; 32].join(",")).into_bytes(),
        format!("[{}]", vec!["3.4028235e38"; 32].join(",")).into_bytes(),
        b"[1,2,3]".to_vec(),
    ]
}
