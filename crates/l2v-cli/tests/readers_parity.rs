//! The streaming readers give what the readers of l2v 0.4.0 (which read a log whole) gave,
//! on every log and bag of the shared data: `l2v export` of each, digested (sha256 of the
//! output without the head line's `file` path), against tests/data/export-0.4.0.sha256,
//! made with the 0.4.0 build (`l2v export --log FILE [--topic T]`). Skips without the data.

use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::process::Command;

fn data_dir() -> Option<PathBuf> {
    let d = std::env::var_os("L2V_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    if d.join("README.md").is_file() {
        Some(d)
    } else {
        eprintln!("SKIP: no shared data at {} (set L2V_DATA_DIR to the data folder)", d.display());
        None
    }
}

#[test]
fn export_of_every_shared_log_matches_0_4_0() {
    let Some(dir) = data_dir() else { return };
    let golden = include_str!("data/export-0.4.0.sha256");
    let mut failed = Vec::new();
    for line in golden.lines() {
        let [want, rel, topic] = line.split(' ').collect::<Vec<_>>()[..] else { panic!("bad line {line:?}") };
        let path = dir.join(rel);
        let mut args = vec!["export".to_string(), "--log".into(), path.display().to_string()];
        if topic != "-" {
            args.extend(["--topic".to_string(), topic.to_string()]);
        }
        let out = Command::new(env!("CARGO_BIN_EXE_l2v")).args(&args).output().unwrap();
        assert!(out.status.success(), "{rel}: {}", String::from_utf8_lossy(&out.stderr));
        let text = String::from_utf8(out.stdout).unwrap();
        let (head, rest) = text.split_once('\n').unwrap();
        let file = format!("\"file\":{},", serde_json::Value::from(path.display().to_string()));
        assert!(head.contains(&file), "{rel}: head line {head:?} lacks {file}");
        let mut h = Sha256::new();
        h.update(head.replacen(&file, "", 1).as_bytes());
        h.update(b"\n");
        h.update(rest.as_bytes());
        let got = format!("{:x}", h.finalize());
        if got != want {
            failed.push(format!("{rel} {topic}"));
        }
    }
    assert!(failed.is_empty(), "export differs from 0.4.0's for: {failed:?}");
}
