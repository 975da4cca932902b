//! A bag whose non-laser topic is huge reads in bounded memory (issue 17): `l2v export` of
//! synthetic bags (bench/synth_bag.rs: /scan and 2 MB camera images) of 160 MB, in each
//! container, stays under a generous peak RSS (a limit, not a timing). Its own test binary,
//! so the children's peak RSS (getrusage) is only these.

use std::path::PathBuf;
use std::process::Command;

const MEGABYTES: &str = "160";
/// Peak resident memory allowed to `l2v export` of a 160 MB bag (it needs a few MB: one
/// chunk and the scans; reading the file whole would need more than 160).
const LIMIT_MB: i64 = 64;

fn synth_bag() -> PathBuf {
    // cargo test builds the examples next to the test binaries' deps/ folder.
    let exe = std::env::current_exe().unwrap();
    let p = exe.parent().unwrap().parent().unwrap().join("examples").join("synth_bag");
    assert!(p.is_file(), "{} is missing: `cargo test` builds it (example synth_bag of l2v-cli)", p.display());
    p
}

fn peak_rss_mb_of_children() -> i64 {
    // SAFETY: getrusage writes one rusage struct into memory we own; zeroed is a valid rusage.
    unsafe {
        let mut u: libc::rusage = std::mem::zeroed();
        assert_eq!(libc::getrusage(libc::RUSAGE_CHILDREN, &mut u), 0);
        u.ru_maxrss / 1024
    }
}

#[test]
fn a_bag_with_a_huge_camera_topic_reads_in_bounded_memory() {
    let dir = std::env::temp_dir().join(format!("l2v-bounded-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (format, ext) in [("rosbag1", "bag"), ("rosbag1-unindexed", "bag"), ("mcap", "mcap"), ("sqlite3", "db3")] {
        let bag = dir.join(format!("{format}.{ext}"));
        let w = Command::new(synth_bag()).args([format, bag.to_str().unwrap(), MEGABYTES]).output().unwrap();
        assert!(w.status.success(), "{}", String::from_utf8_lossy(&w.stderr));
        let scans: usize = String::from_utf8_lossy(&w.stdout).trim().parse().unwrap();
        let before = peak_rss_mb_of_children();
        let out = Command::new(env!("CARGO_BIN_EXE_l2v")).args(["export", "--log", bag.to_str().unwrap()]).output().unwrap();
        assert!(out.status.success(), "{format}: {}", String::from_utf8_lossy(&out.stderr));
        let lines = String::from_utf8_lossy(&out.stdout).lines().count();
        assert_eq!(lines, scans + 1, "{format}: every scan, after the head line");
        let peak = peak_rss_mb_of_children();
        assert!(peak <= LIMIT_MB, "{format}: l2v export of a {MEGABYTES} MB bag peaked at {peak} MB resident (limit {LIMIT_MB}; before it {before})");
        eprintln!("{format}: {MEGABYTES} MB bag, {scans} scans, peak RSS of the children so far {peak} MB");
        std::fs::remove_file(&bag).unwrap();
    }
    let _ = std::fs::remove_dir_all(&dir);
}
