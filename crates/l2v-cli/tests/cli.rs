//! The `l2v` binary without a database: simulate, info, bitmaps, render, and how it fails.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn l2v(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_l2v")).args(args).output().expect("run l2v")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("l2v-cli-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
fn simulate_writes_a_carmen_log_with_place_labels() {
    let log = tmp("sim.log");
    let out = l2v(&["simulate", "--out", log.to_str().unwrap(), "--scans", "400", "--seed", "7"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let labels = std::fs::read_to_string(format!("{}.places.csv", log.display())).unwrap();
    assert_eq!(labels.lines().count(), 401, "a header and one row per scan");
    assert!(labels.lines().skip(1).all(|l| l.split(',').count() == 6 && !l.contains("outside")));
    // Same seed, same log.
    let again = tmp("sim2.log");
    assert!(l2v(&["simulate", "--out", again.to_str().unwrap(), "--scans", "400", "--seed", "7"]).status.success());
    let body = |p: &Path| std::fs::read_to_string(p).unwrap().lines().filter(|l| !l.starts_with('#')).map(String::from).collect::<Vec<_>>();
    assert!(body(&log) == body(&again), "the same seed gives the same scans");
    let info = l2v(&["info", log.to_str().unwrap()]);
    let info = text(&info.stdout);
    assert!(info.contains("carmen log, 400 laser scans, recorded on l2v-sim"), "{info}");
    assert!(info.contains("181 beams over 180.0°"), "{info}");
    let bitmaps = text(&l2v(&["bitmaps", "--log", log.to_str().unwrap(), "--limit", "3"]).stdout);
    let lines: Vec<&str> = bitmaps.lines().collect();
    assert_eq!(lines.len(), 3);
    assert!(lines[2].starts_with("{\"index\":2,\"pixels\":") && lines[2].contains("\"sha256\":\""), "{}", lines[2]);
}

#[test]
fn render_from_a_file_writes_a_png() {
    let log = tmp("render.log");
    assert!(l2v(&["simulate", "--out", log.to_str().unwrap(), "--scans", "50"]).status.success());
    let png = tmp("render.png");
    let out = l2v(&["render", "--log", log.to_str().unwrap(), "--seq", "0,10,20", "--out", png.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let img = image::load_from_memory(&bytes).unwrap();
    assert_eq!((img.width(), img.height()), (3 * (256 + 8) + 8, 256 + 16));
    let out = l2v(&["render", "--log", log.to_str().unwrap(), "--seq", "99", "--out", png.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stderr).contains("has no scan 99"));
}

#[test]
fn usage_mistakes_exit_2_and_failures_exit_1() {
    let out = l2v(&["bitmaps", "--lgo", "x"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("unexpected argument '--lgo'") && text(&out.stderr).contains("Usage:"));
    assert_eq!(l2v(&["ingest", "--db", "host=/nonexistent"]).status.code(), Some(2), "no FILE");
    assert_eq!(l2v(&["frobnicate"]).status.code(), Some(2));
    assert_eq!(l2v(&["info", "--format", "xml", "a"]).status.code(), Some(2));
    let bad = tmp("bad.log");
    std::fs::write(&bad, "FLASER 3 1.0 oops 3.0 0 0 0\n").unwrap();
    let out = l2v(&["bitmaps", "--log", bad.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    let err = text(&out.stderr);
    assert!(err.contains("bad.log: line 1: FLASER: range 1 \"oops\" is not a number") && !err.contains("Usage:"), "{err}");
    assert!(l2v(&["--help"]).status.success());
}

#[test]
fn an_unreachable_database_is_a_clear_error() {
    let log = tmp("unreach.log");
    assert!(l2v(&["simulate", "--out", log.to_str().unwrap(), "--scans", "5"]).status.success());
    let out = l2v(&["ingest", log.to_str().unwrap(), "--db", "host=127.0.0.1 port=1 user=nobody dbname=none connect_timeout=5"]);
    assert_eq!(out.status.code(), Some(1));
    let err = text(&out.stderr);
    assert!(err.contains("cannot connect to the database") && err.contains("port=1"), "{err}");
    let out = l2v(&["query", "--db", "not a url", "--like", "1:1"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stderr).contains("is not a connection string"), "{}", text(&out.stderr));
}

/// The shared data's files all read through the CLI (a smoke test of the dispatch; the
/// readers' own tests check the contents).
#[test]
fn info_reads_every_kind_of_shared_log() {
    let dir = std::env::var_os("L2V_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    if !dir.join("README.md").is_file() {
        eprintln!("SKIP: no shared data at {} (set L2V_DATA_DIR)", dir.display());
        return;
    }
    for (f, want) in [
        ("carmen-corrected/seattle-corrected.log.gz", "carmen log, 241 laser scans"),
        ("fullrate/mit_csail.scans.txt.gz", "fullrate log, 1988 laser scans"),
        ("misc/exp1.dat", "breezyslam log, 756 laser scans"),
        ("misc/loop5.log.gz", "dpslam log, 551 laser scans"),
        ("rosbag1/laser_scan_matcher_demo.bag", "rosbag1 log, 360 laser scans"),
        ("rosbag1/laser_scan_sparsifier_demo_v1.2.bag", "rosbag1 log, 123 laser scans"),
        ("rosbag2/obstacle_scans_demo_mcap", "mcap log, 661 laser scans"),
        ("rosbag2/obstacle_scans_demo_sqlite3", "rosbag2-sqlite3 log, 661 laser scans"),
    ] {
        let out = l2v(&["info", dir.join(f).to_str().unwrap()]);
        assert!(out.status.success(), "{f}: {}", text(&out.stderr));
        assert!(text(&out.stdout).contains(want), "{f}: {}", text(&out.stdout));
    }
    let out = l2v(&["info", dir.join("rosbag1/scans_demo.bag").to_str().unwrap(), "--topic", "/front_scan"]);
    assert!(text(&out.stdout).contains("rosbag1 log, 331 laser scans"), "{}", text(&out.stdout));
    let out = l2v(&["info", dir.join("rosbag1/scans_demo.bag").to_str().unwrap(), "--topic", "/nope"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stderr).contains("no topic /nope; it has /rear_scan (330 × sensor_msgs/LaserScan), /front_scan (331 × sensor_msgs/LaserScan)"), "{}", text(&out.stderr));
}

/// `export`: JSON lines of any log, a header then one line a scan; a cut bag is an error
/// naming the file and the byte.
#[test]
fn export_writes_json_lines_and_salvages_a_cut_bag_and_mcap_file() {
    let log = tmp("export.log");
    assert!(l2v(&["simulate", "--out", log.to_str().unwrap(), "--scans", "12"]).status.success());
    let out = l2v(&["export", "--log", log.to_str().unwrap(), "--every", "3"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let lines: Vec<serde_json::Value> = text(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 1 + 4);
    assert_eq!(lines[0]["format"], "carmen");
    assert_eq!(lines[0]["scans"], 12);
    assert_eq!(lines[2]["seq"], 3);
    assert!(lines[1]["pose"].as_array().is_some_and(|p| p.len() == 3), "{}", lines[1]);
    assert!(lines[1]["ranges"].as_array().is_some_and(|r| !r.is_empty()));

    let dir = std::env::var_os("L2V_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    if !dir.join("README.md").is_file() {
        eprintln!("SKIP: no shared data at {} (set L2V_DATA_DIR)", dir.display());
        return;
    }
    let bag = dir.join("rosbag1/scans_demo.bag");
    let out = l2v(&["export", "--log", bag.to_str().unwrap(), "--topic", "/front_scan", "--limit", "2"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let lines: Vec<serde_json::Value> = text(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!((lines.len(), &lines[0]["format"], &lines[0]["pose_source"], &lines[0]["posed"]), (3, &"rosbag1".into(), &serde_json::Value::Null, &0.into()));
    assert_eq!(lines[1]["topic"], "/front_scan");
    assert_eq!(lines[1]["ranges"].as_array().unwrap().len(), 726);
    let bytes = std::fs::read(&bag).unwrap();
    let cut = tmp("cut.bag");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    // A cut bag or MCAP file gives every complete scan before the cut, and says where it
    // stopped (on stderr and in the head line).
    let mcap = dir.join("rosbag2/obstacle_scans_demo_mcap/obstacle_scans_demo_mcap.mcap");
    let cut_mcap = tmp("cut.mcap");
    let mbytes = std::fs::read(&mcap).unwrap();
    std::fs::write(&cut_mcap, &mbytes[..mbytes.len() / 2]).unwrap();
    for (cut, len) in [(&cut, bytes.len() / 2), (&cut_mcap, mbytes.len() / 2)] {
        let out = l2v(&["export", "--log", cut.to_str().unwrap()]);
        assert!(out.status.success(), "{}", text(&out.stderr));
        let e = text(&out.stderr);
        let name = cut.file_name().unwrap().to_string_lossy().into_owned();
        assert!(e.contains(&name) && e.contains(&format!("ends at byte {len}")) && e.contains("truncated"), "{e}");
        let lines: Vec<serde_json::Value> = text(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        let scans = lines[0]["scans"].as_u64().unwrap();
        assert!(lines[0]["stopped"].as_str().is_some_and(|s| s.contains("byte")), "{}", lines[0]);
        assert!(scans > 200 && scans < 661, "{name}: {scans} of 661 scans from half the file");
        assert_eq!(lines.len() as u64, scans + 1);
    }
}
