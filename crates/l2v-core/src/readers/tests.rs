//! Every file of the shared data (`${L2V_DATA_DIR:-<repo>/../shared/data}`, README.md
//! there): scan counts, beams, first and last ranges, cross-checks between containers and
//! against the `.npz` arrays; and bad input. The data tests print SKIP and pass when the
//! data is absent, so the crate tests anywhere.

use super::*;
use std::io::Write;

fn data_dir() -> Option<PathBuf> {
    let d = std::env::var_os("L2V_DATA_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    if d.join("README.md").is_file() {
        Some(d)
    } else {
        eprintln!("SKIP: no shared data at {} (set L2V_DATA_DIR to the data folder)", d.display());
        None
    }
}

/// ROS 2 bags need the `ros2` feature (the CLI turns it on; `cargo test -p l2v-core` alone
/// builds without it).
fn needs_ros2(rel: &str) -> bool {
    !cfg!(feature = "ros2") && (rel.starts_with("rosbag2/") || rel.ends_with(".mcap") || rel.ends_with(".db3"))
}

fn read_topic(path: &Path, topics: &[&str]) -> Log {
    let opts = Options { topics: topics.iter().map(|t| t.to_string()).collect(), format: None };
    read(path, &opts).unwrap_or_else(|e| panic!("{e}"))
}

/// Golden values computed independently (Python `str.split` of the text lines).
struct Text {
    file: &'static str,
    scans: usize,
    beams: usize,
    first: [f64; 3],
    last: [f64; 3],
    sum_first: f64,
    sum_last: f64,
}

/// laserazosSM3's first scan has `nan` readings: its sum is over the finite ones.
const SUM_LASERAZOS_FIRST: f64 = 1480.367999999999;

const TEXT_LOGS: &[Text] = &[
    Text { file: "carmen-corrected/acapulco-corrected.log.gz", scans: 861, beams: 181, first: [3.3, 5.0, 5.05], last: [8.84, 8.64, 50.0], sum_first: 1620.19, sum_last: 1847.4300000000007 },
    Text { file: "carmen-corrected/aces-corrected.log.gz", scans: 440, beams: 180, first: [6.66, 6.86, 7.16], last: [1.0, 0.97, 1.02], sum_first: 1374.4299999999996, sum_last: 801.1500000000002 },
    Text { file: "carmen-corrected/belgioioso-corrected.log.gz", scans: 395, beams: 361, first: [4.66, 4.65, 4.74], last: [1.75, 1.75, 1.74], sum_first: 1922.4999999999993, sum_last: 1932.48 },
    Text { file: "carmen-corrected/csail-corrected.log.gz", scans: 406, beams: 361, first: [81.91, 81.91, 81.91], last: [2.24, 2.26, 2.27], sum_first: 4560.609999999997, sum_last: 3502.3100000000018 },
    Text { file: "carmen-corrected/edmonton-corrected.log.gz", scans: 340, beams: 180, first: [12.06, 12.11, 12.91], last: [2.05, 2.05, 1.75], sum_first: 2326.0900000000006, sum_last: 1166.5600000000002 },
    Text { file: "carmen-corrected/fhw-corrected.log.gz", scans: 488, beams: 180, first: [18.35, 9.35, 9.2], last: [3.05, 2.95, 2.95], sum_first: 387.02000000000004, sum_last: 1077.3 },
    Text { file: "carmen-corrected/freiburg-079-corrected.log.gz", scans: 4791, beams: 360, first: [1.65, 1.66, 1.63], last: [2.59, 2.68, 4.25], sum_first: 1373.16, sum_last: 1032.8800000000012 },
    Text { file: "carmen-corrected/freiburg-101-corrected.log.gz", scans: 292, beams: 360, first: [1.16, 1.18, 1.18], last: [10.09, 10.05, 9.95], sum_first: 870.8500000000015, sum_last: 7172.979999999994 },
    Text { file: "carmen-corrected/freiburg-campus-corrected.log.gz", scans: 2008, beams: 360, first: [19.56, 19.28, 19.26], last: [81.91, 81.91, 81.91], sum_first: 8719.929999999993, sum_last: 4374.370000000001 },
    Text { file: "carmen-corrected/infinite-corridor-corrected.log.gz", scans: 1941, beams: 180, first: [1.33, 1.38, 1.33], last: [6.31, 4.51, 4.31], sum_first: 716.3000000000003, sum_last: 396.24999999999994 },
    Text { file: "carmen-corrected/intel-corrected.log.gz", scans: 910, beams: 180, first: [1.09, 1.08, 1.08], last: [1.12, 1.12, 1.11], sum_first: 1614.2099999999996, sum_last: 1512.7000000000005 },
    Text { file: "carmen-corrected/orebro-corrected.log.gz", scans: 237, beams: 181, first: [3.46, 3.382, 3.319], last: [1.899, 1.89, 1.473], sum_first: 600.756, sum_last: 783.1419999999997 },
    Text { file: "carmen-corrected/seattle-corrected.log.gz", scans: 241, beams: 361, first: [6.4, 6.17, 5.72], last: [0.72, 0.71, 0.71], sum_first: 997.4100000000009, sum_last: 697.4500000000002 },
    Text { file: "misc/laserazosSM3.log.gz", scans: 778, beams: 361, first: [3.727, 3.721, 3.706], last: [1.457, 1.457, 1.465], sum_first: SUM_LASERAZOS_FIRST, sum_last: 1054.4289999999999 },
    Text { file: "fullrate/aces.scans.txt.gz", scans: 7374, beams: 180, first: [46.56, 47.31, 12.51], last: [1.02, 1.02, 1.02], sum_first: 1090.0699999999993, sum_last: 777.6700000000001 },
    Text { file: "fullrate/fr079.scans.txt.gz", scans: 4934, beams: 360, first: [1.67, 1.65, 1.64], last: [2.59, 2.68, 4.25], sum_first: 1294.319999999999, sum_last: 1032.8800000000012 },
    Text { file: "fullrate/intel.scans.txt.gz", scans: 13631, beams: 180, first: [1.07, 1.07, 1.08], last: [1.12, 1.12, 1.12], sum_first: 1599.349999999998, sum_last: 1593.9600000000005 },
    Text { file: "fullrate/mit_csail.scans.txt.gz", scans: 1988, beams: 361, first: [1.4, 1.39, 1.39], last: [2.18, 2.2, 2.21], sum_first: 7310.159999999994, sum_last: 2013.5700000000013 },
    Text { file: "misc/exp1.dat", scans: 756, beams: 682, first: [0.0, 0.0, 0.0], last: [0.0, 0.0, 0.0], sum_first: 379.37400000000014, sum_last: 479.75699999999983 },
    Text { file: "misc/exp2.dat", scans: 641, beams: 682, first: [0.0, 0.0, 0.0], last: [0.0, 0.0, 0.0], sum_first: 425.32099999999986, sum_last: 468.72099999999983 },
    Text { file: "misc/loop5.log.gz", scans: 551, beams: 181, first: [0.642, 0.645, 0.645], last: [0.806, 0.801, 0.8], sum_first: 401.64501099999984, sum_last: 416.9410139999998 },
];

struct Bag {
    file: &'static str,
    /// (topic, scans, beams)
    topics: &'static [(&'static str, usize, usize)],
}

const BAGS: &[Bag] = &[
    Bag { file: "rosbag1/demo_stationary_simple_environment.bag", topics: &[("/scan", 1265, 512)] },
    Bag { file: "rosbag1/laser_scan_matcher_demo.bag", topics: &[("/scan", 360, 681)] },
    Bag { file: "rosbag1/laser_scan_sparsifier_demo_v1.2.bag", topics: &[("scan", 123, 512)] },
    // The data README says 435 each; the bag's own chunk infos count 434 on /right_scan.
    Bag { file: "rosbag1/negative_2.bag", topics: &[("/left_scan", 435, 0), ("/rear_scan", 435, 0), ("/right_scan", 434, 0)] },
    Bag { file: "rosbag1/scans_demo.bag", topics: &[("/rear_scan", 330, 726), ("/front_scan", 331, 726)] },
    Bag { file: "rosbag2/obstacle_scans_demo_mcap", topics: &[("/rear_scan", 330, 726), ("/front_scan", 331, 726)] },
    Bag { file: "rosbag2/obstacle_scans_demo_sqlite3", topics: &[("/rear_scan", 330, 726), ("/front_scan", 331, 726)] },
    Bag { file: "rosbag2/leg_positive_2_extracted_mcap", topics: &[("/training_scan", 83, 768)] },
];

const POSITIVE_BAGS: [&str; 6] = ["1", "2", "3", "4", "6", "7"];

/// Files of the data that are not scan logs, and why.
fn not_a_log(rel: &str) -> bool {
    rel == "README.md" || rel.ends_with(".npz") || rel.ends_with("metadata.yaml") || rel.contains("_corrected_keyframes") || rel.contains("derived_corrected_poses")
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(1.0)
}

#[test]
fn every_file_of_the_shared_data_is_covered() {
    let Some(dir) = data_dir() else { return };
    let mut covered: Vec<String> = TEXT_LOGS.iter().map(|t| t.file.to_string()).collect();
    covered.extend(BAGS.iter().map(|b| b.file.to_string()));
    covered.extend(POSITIVE_BAGS.iter().map(|n| format!("rosbag1/positive_{n}_extracted.bag")));
    let mut missing = Vec::new();
    for top in std::fs::read_dir(&dir).unwrap() {
        let top = top.unwrap().path();
        let entries: Vec<PathBuf> = if top.is_dir() { std::fs::read_dir(&top).unwrap().map(|e| e.unwrap().path()).collect() } else { vec![top] };
        for p in entries {
            let rel = p.strip_prefix(&dir).unwrap().to_string_lossy().into_owned();
            if !not_a_log(&rel) && !covered.iter().any(|c| c == &rel) {
                missing.push(rel);
            }
        }
    }
    assert!(missing.is_empty(), "files of the shared data no test reads: {missing:?}");
}

#[test]
fn text_logs_counts_and_ranges() {
    let Some(dir) = data_dir() else { return };
    for t in TEXT_LOGS {
        let p = dir.join(t.file);
        let log = read(&p, &Options::default()).unwrap_or_else(|e| panic!("{e}"));
        let want = match () {
            _ if t.file.starts_with("fullrate/") => LogFormat::FullRate,
            _ if t.file.ends_with(".dat") => LogFormat::Breezy,
            _ if t.file.contains("loop5") => LogFormat::DpSlam,
            _ => LogFormat::Carmen,
        };
        assert_eq!(log.format, want, "{}", t.file);
        assert_eq!(log.scans.len(), t.scans, "{}", t.file);
        let (first, last) = (&log.scans[0].scan, &log.scans[t.scans - 1].scan);
        assert_eq!(first.ranges.len(), t.beams, "{}", t.file);
        assert_eq!(last.ranges.len(), t.beams, "{}", t.file);
        for (i, w) in t.first.iter().enumerate() {
            assert_eq!(first.ranges[i], *w as f32, "{} first scan beam {i}", t.file);
        }
        for (i, w) in t.last.iter().enumerate() {
            assert_eq!(last.ranges[t.beams - 3 + i], *w as f32, "{} last scan beam {}", t.file, t.beams - 3 + i);
        }
        let sum = |s: &Scan| s.ranges.iter().filter(|r| r.is_finite()).map(|&r| r as f64).sum::<f64>();
        assert!((sum(first) - t.sum_first).abs() < 1e-3, "{}: {} vs {}", t.file, sum(first), t.sum_first);
        assert!((sum(last) - t.sum_last).abs() < 1e-3, "{}: {} vs {}", t.file, sum(last), t.sum_last);
        let seqs: Vec<usize> = log.scans.iter().map(|s| s.seq).collect();
        assert_eq!(seqs, (0..t.scans).collect::<Vec<_>>(), "{}", t.file);
        match want {
            LogFormat::Carmen => {
                assert!(log.scans.iter().all(|s| s.pose.is_some()), "{}", t.file);
                if t.file.starts_with("carmen-corrected/") {
                    assert!(log.scans.iter().all(|s| s.stamp.is_some()), "{}", t.file);
                }
                assert!(close(first.angle_min, -std::f64::consts::FRAC_PI_2));
                assert_eq!(first.angle_increment, carmen::carmen_angle_increment(t.beams));
                let max = log.scans.iter().flat_map(|s| s.scan.ranges.iter()).filter(|r| r.is_finite()).fold(0f32, |a, &b| a.max(b));
                assert!((first.range_max - carmen::detect_range_max(max as f64)).abs() < 1e-6, "{}: range_max from the log's largest reading", t.file);
            }
            LogFormat::Breezy => {
                assert!(log.scans.iter().all(|s| s.stamp.is_some() && s.range_min == Some(breezy::RANGE_MIN_M)));
                assert!(log.scans.windows(2).all(|w| w[0].stamp < w[1].stamp), "{}: time goes forward", t.file);
            }
            LogFormat::DpSlam => {
                assert!(log.scans.iter().all(|s| s.pose.is_some()));
                assert_eq!(first.range_max, 8.183);
            }
            _ => assert!(log.scans.iter().all(|s| s.pose.is_some())),
        }
    }
}

/// The README: the keyframe files list, for each corrected CARMEN scan, the full-rate scan
/// with exactly the same ranges. Two readers, one answer.
#[test]
fn carmen_keyframes_match_the_full_rate_scans() {
    let Some(dir) = data_dir() else { return };
    for (name, carmen) in [("intel", "intel"), ("aces", "aces"), ("fr079", "freiburg-079"), ("mit_csail", "csail")] {
        let full = read(&dir.join(format!("fullrate/{name}.scans.txt.gz")), &Options::default()).unwrap();
        let corrected = read(&dir.join(format!("carmen-corrected/{carmen}-corrected.log.gz")), &Options::default()).unwrap();
        let kf_path = dir.join(format!("fullrate/{name}.ple_corrected_keyframes.txt"));
        let keyframes: Vec<usize> = std::fs::read_to_string(&kf_path)
            .unwrap()
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(|l| l.split_ascii_whitespace().next().unwrap().parse().unwrap())
            .collect();
        assert_eq!(keyframes.len(), corrected.scans.len(), "{name}");
        for (k, &i) in keyframes.iter().enumerate() {
            assert_eq!(corrected.scans[k].scan.ranges, full.scans[i].scan.ranges, "{name}: keyframe {k} = full-rate scan {i}");
        }
        // Not logs: the pose files are refused with a clear error.
        let e = detect(&kf_path).unwrap_err().to_string();
        assert!(e.contains("unknown log format"), "{e}");
    }
}

#[test]
fn ros_bags_counts_per_topic() {
    let Some(dir) = data_dir() else { return };
    for b in BAGS.iter().filter(|b| !needs_ros2(b.file)) {
        let p = dir.join(b.file);
        let all = read_topic(&p, &[]);
        let total: usize = b.topics.iter().map(|t| t.1).sum();
        assert_eq!(all.scans.len(), total, "{}", b.file);
        for &(topic, n, beams) in b.topics {
            let log = read_topic(&p, &[topic]);
            assert_eq!(log.scans.len(), n, "{} {topic}", b.file);
            assert!(log.scans.iter().all(|s| s.topic.as_deref() == Some(topic)));
            if beams > 0 {
                assert!(log.scans.iter().all(|s| s.scan.ranges.len() == beams), "{} {topic}", b.file);
            }
            assert!(log.scans.iter().all(|s| s.stamp.is_some_and(|t| t > 1e9) && s.range_min.is_some() && s.frame.is_some()));
        }
    }
    let mut labelled = 0;
    for n in POSITIVE_BAGS {
        let log = read_topic(&dir.join(format!("rosbag1/positive_{n}_extracted.bag")), &[]);
        assert!(log.scans.iter().all(|s| s.topic.as_deref() == Some("/training_scan") && s.scan.ranges.len() == 768));
        assert!(log.topics.iter().any(|t| t.name == "/leg_cluster_positions" && !t.laser));
        let span = log.scans[0].scan.angle_increment * 767.0;
        assert!((span.to_degrees() - 270.0).abs() < 1.0, "270° scans, got {}", span.to_degrees());
        labelled += log.scans.len();
    }
    assert_eq!(labelled, 1204);
}

#[cfg(feature = "ros2")]
fn same_scans(a: &Log, b: &Log, what: &str) {
    assert_eq!(a.scans.len(), b.scans.len(), "{what}");
    for (x, y) in a.scans.iter().zip(&b.scans) {
        assert_eq!(x.topic, y.topic, "{what}");
        assert_eq!(x.scan.ranges.len(), y.scan.ranges.len(), "{what}");
        assert!(x.scan.ranges.iter().zip(&y.scan.ranges).all(|(p, q)| p.to_bits() == q.to_bits() || (p.is_nan() && q.is_nan())), "{what} seq {}", x.seq);
        assert_eq!((x.scan.angle_min, x.scan.angle_increment, x.scan.range_max), (y.scan.angle_min, y.scan.angle_increment, y.scan.range_max));
        assert!((x.stamp.unwrap() - y.stamp.unwrap()).abs() < 1e-6, "{what}");
        assert_eq!(x.frame, y.frame);
    }
}

/// rosbag2/ holds the same data as the ROS 1 bags, in other containers.
#[cfg(feature = "ros2")]
#[test]
fn ros2_bags_equal_their_ros1_originals() {
    let Some(dir) = data_dir() else { return };
    let sorted = |mut l: Log| {
        // rosbag2 stores by receive time; ROS 1 chunks in write order: compare per topic.
        l.scans.sort_by_key(|s| (s.topic.clone(), s.stamp.unwrap().to_bits()));
        l
    };
    let bag = sorted(read_topic(&dir.join("rosbag1/scans_demo.bag"), &[]));
    for f in ["rosbag2/obstacle_scans_demo_mcap", "rosbag2/obstacle_scans_demo_sqlite3"] {
        let l = read_topic(&dir.join(f), &[]);
        assert_eq!(l.format, if f.ends_with("mcap") { LogFormat::Mcap } else { LogFormat::Rosbag2Sqlite });
        same_scans(&sorted(l), &bag, f);
    }
    // The storage file alone reads as the folder does.
    let file = read_topic(&dir.join("rosbag2/obstacle_scans_demo_sqlite3/obstacle_scans_demo_sqlite3.db3"), &[]);
    same_scans(&sorted(file), &bag, "db3 file");
    let legs = read_topic(&dir.join("rosbag2/leg_positive_2_extracted_mcap"), &["/training_scan"]);
    same_scans(&sorted(legs), &sorted(read_topic(&dir.join("rosbag1/positive_2_extracted.bag"), &["/training_scan"])), "legs");
}

/// A `.npz` array: the zip's central directory, a deflated or stored member, the npy header.
fn npz(path: &Path, name: &str) -> (Vec<usize>, Vec<f64>) {
    let z = std::fs::read(path).unwrap();
    let u16_at = |i: usize| u16::from_le_bytes([z[i], z[i + 1]]) as usize;
    let u32_at = |i: usize| u32::from_le_bytes(z[i..i + 4].try_into().unwrap()) as usize;
    let eocd = (0..z.len() - 21).rev().find(|&i| z[i..i + 4] == [0x50, 0x4b, 5, 6]).expect("zip end record");
    let (entries, mut cd) = (u16_at(eocd + 10), u32_at(eocd + 16));
    for _ in 0..entries {
        let (method, csize, nlen, elen, clen, local) = (u16_at(cd + 10), u32_at(cd + 20), u16_at(cd + 28), u16_at(cd + 30), u16_at(cd + 32), u32_at(cd + 42));
        let member = String::from_utf8_lossy(&z[cd + 46..cd + 46 + nlen]).into_owned();
        cd += 46 + nlen + elen + clen;
        if member != format!("{name}.npy") {
            continue;
        }
        let start = local + 30 + u16_at(local + 26) + u16_at(local + 28);
        let raw = &z[start..start + csize];
        let mut npy = Vec::new();
        match method {
            0 => npy.extend_from_slice(raw),
            8 => {
                std::io::Read::read_to_end(&mut flate2::read::DeflateDecoder::new(raw), &mut npy).unwrap();
            }
            m => panic!("zip method {m}"),
        }
        let hlen = u16::from_le_bytes([npy[8], npy[9]]) as usize;
        let header = String::from_utf8_lossy(&npy[10..10 + hlen]).into_owned();
        let shape: Vec<usize> = header.split("'shape': (").nth(1).unwrap().split(')').next().unwrap().split(',').filter_map(|s| s.trim().parse().ok()).collect();
        let body = &npy[10 + hlen..];
        let values = if header.contains("'<f4'") {
            body.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect()
        } else if header.contains("'<f8'") {
            body.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
        } else {
            panic!("npy dtype in {header}")
        };
        return (shape, values);
    }
    panic!("{name}.npy not in {}", path.display())
}

#[test]
fn ros1_bags_match_their_npz_arrays() {
    let Some(dir) = data_dir() else { return };
    for (bag, npz_file) in [
        ("rosbag1/laser_scan_matcher_demo.bag", "rosbag1/laser_scan_matcher_demo.npz"),
        ("rosbag1/laser_scan_sparsifier_demo_v1.2.bag", "rosbag1/laser_scan_sparsifier_demo.npz"),
    ] {
        let log = read_topic(&dir.join(bag), &[]);
        let z = dir.join(npz_file);
        let (shape, ranges) = npz(&z, "ranges");
        assert_eq!(shape, [log.scans.len(), log.scans[0].scan.ranges.len()], "{bag}");
        let (_, stamps) = npz(&z, "stamp");
        let one = |n: &str| npz(&z, n).1[0];
        let beams = shape[1];
        for (i, s) in log.scans.iter().enumerate() {
            let want = &ranges[i * beams..(i + 1) * beams];
            assert!(s.scan.ranges.iter().zip(want).all(|(&a, &b)| a as f64 == b || (a.is_nan() && b.is_nan())), "{bag} scan {i}");
            assert!((s.stamp.unwrap() - stamps[i]).abs() < 1e-6, "{bag} scan {i}: stamp {} vs {}", s.stamp.unwrap(), stamps[i]);
            assert_eq!(s.scan.angle_min, one("angle_min"), "{bag}");
            assert_eq!(s.scan.angle_increment, one("angle_increment"), "{bag}");
            assert_eq!(s.scan.range_max, one("range_max"), "{bag}");
            assert_eq!(s.range_min, Some(one("range_min")), "{bag}");
        }
    }
}

// ---- bad input -------------------------------------------------------------------------

fn tmp(name: &str, bytes: &[u8]) -> PathBuf {
    let p = std::env::temp_dir().join(format!("l2v-readers-{}-{name}", std::process::id()));
    std::fs::write(&p, bytes).unwrap();
    p
}

fn gzip(body: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    e.write_all(body).unwrap();
    e.finish().unwrap()
}

#[test]
fn truncated_gzip_is_an_error_with_the_line() {
    let body: String = (0..20000).map(|i| format!("FLASER 3 1.0 2.0 {i}.5 0 0 0 0 0 0 {i} host {i}\n")).collect();
    let gz = gzip(body.as_bytes());
    let p = tmp("cut.log.gz", &gz[..gz.len() * 2 / 3]);
    let e = read(&p, &Options::default()).unwrap_err().to_string();
    assert!(e.contains("cut.log.gz") && e.contains("line "), "{e}");
    let p = tmp("whole.log.gz", &gz);
    assert_eq!(read(&p, &Options::default()).unwrap().scans.len(), 20000);
    // Cut inside the first 64 KiB, where the format is guessed.
    let p = tmp("cut-early.log.gz", &gz[..2000]);
    let e = read(&p, &Options::default()).unwrap_err().to_string();
    assert!(e.contains("line ") && e.contains("deflate"), "{e}");
}

#[test]
fn garbage_lines_are_errors_with_the_line() {
    let cases: &[(&str, &[u8], &str)] = &[
        ("g1.log", b"# CARMEN\nFLASER 3 1 2 3 0 0 0\nFLASER 3 1 zz 3\n", "line 3: FLASER: range 1 \"zz\" is not a number"),
        ("g2.log", b"ROBOTLASER1 0 -1 2 1 20 0.01 0 3 1 2\n", "line 1: ROBOTLASER1: missing range 2"),
        ("g3.txt", b"0 2 1.0 2.0 0 0 0\n1 2 1.0\n", "line 2: missing range 1"),
        ("g4.dat", &[b'1'; 10], "unknown log format"),
        ("g5.log", b"Odometry 1 2 3\nLaser 181 1 2\n", "line 2: missing range 2"),
        ("g6.log", b"Odometry 1 2 3\nSonar 1 2\n", "line 2: unknown line kind \"Sonar\""),
        ("g7.bin", &[0xff, 0xfe, 0, 1, 2, 3, 0x80], "unknown log format"),
    ];
    for (name, body, want) in cases {
        let e = read(&tmp(name, body), &Options::default()).unwrap_err().to_string();
        assert!(e.contains(want), "{name}: {e}");
    }
    let mut dat: Vec<String> = (0..707).map(|i| i.to_string()).collect();
    let good = dat.join(" ");
    dat[300] = "x".into();
    let e = read(&tmp("g8.dat", format!("{good}\n{}\n", dat.join(" ")).as_bytes()), &Options::default()).unwrap_err().to_string();
    assert!(e.contains("line 2: value 301 \"x\" is not a number"), "{e}");
    let e = read(&tmp("g9.dat", format!("{good}\n{good} 1\n").as_bytes()), &Options::default()).unwrap_err().to_string();
    assert!(e.contains("line 2: 708 values"), "{e}");
}

/// A file cut at `cut` reads as every complete scan before the cut: a prefix of the whole
/// file's scans, identical, and says at which byte it stopped.
fn salvaged(path: &Path, whole: &Log, cut: usize, what: &str) -> usize {
    let bytes = std::fs::read(path).unwrap();
    let p = tmp(&format!("cut-{cut}-{}", path.file_name().unwrap().to_string_lossy()), &bytes[..cut]);
    let log = read(&p, &Options::default()).unwrap_or_else(|e| panic!("{what} cut at {cut}: {e}"));
    let stop = log.stopped.clone().unwrap_or_else(|| panic!("{what} cut at {cut}: no stop reported"));
    assert!(stop.contains(&format!("ends at byte {cut}")) && stop.contains("truncated"), "{what}: {stop}");
    assert!(log.scans.len() <= whole.scans.len(), "{what}");
    for (a, b) in log.scans.iter().zip(&whole.scans) {
        let bits = |s: &LoggedScan| s.scan.ranges.iter().map(|r| r.to_bits()).collect::<Vec<_>>();
        assert_eq!((a.seq, &a.topic, a.stamp, bits(a)), (b.seq, &b.topic, b.stamp, bits(b)), "{what} cut at {cut}");
    }
    log.scans.len()
}

#[test]
fn a_real_bag_or_mcap_file_cut_short_gives_every_complete_scan_before_the_cut() {
    let Some(dir) = data_dir() else { return };
    let mut files = vec!["rosbag1/scans_demo.bag", "rosbag1/laser_scan_matcher_demo.bag", "rosbag1/laser_scan_sparsifier_demo_v1.2.bag"];
    if !needs_ros2("x.mcap") {
        files.push("rosbag2/obstacle_scans_demo_mcap/obstacle_scans_demo_mcap.mcap");
    }
    for rel in files {
        let path = dir.join(rel);
        let whole = read(&path, &Options::default()).unwrap();
        assert!(whole.stopped.is_none(), "{rel}");
        let len = std::fs::metadata(&path).unwrap().len() as usize;
        let mut last = 0;
        for k in 1..10 {
            let n = salvaged(&path, &whole, len * k / 10, rel);
            assert!(n >= last, "{rel}: a longer prefix gives no fewer scans");
            last = n;
        }
        // Cut a third of the way in, nearly a third of the scans are there (the scans are
        // spread through the file; an uncompressed cut chunk gives its complete records).
        let third = salvaged(&path, &whole, len / 3, rel);
        assert!(third * 4 >= whole.scans.len(), "{rel}: {third} of {} scans from the first third", whole.scans.len());
    }
    if needs_ros2("x.db3") {
        return;
    }
    // SQLite cannot be salvaged this way: a cut database is an error naming it.
    let db = std::fs::read(dir.join("rosbag2/obstacle_scans_demo_sqlite3/obstacle_scans_demo_sqlite3.db3")).unwrap();
    let e = read(&tmp("cut.db3", &db[..db.len() / 2]), &Options::default()).unwrap_err().to_string();
    assert!(e.contains("sqlite3"), "{e}");
}

/// An MCAP file (zstd or lz4 chunks) of /scan chunks around a /camera chunk whose data is
/// then corrupted: the summary's chunk index says the chunk holds no laser channel, so it is
/// skipped unread, its messages counted from its message index.
#[cfg(feature = "ros2")]
#[test]
fn mcap_chunks_of_other_topics_are_skipped_by_the_index() {
    use crate::readers::rosmsg::tests::{encode_ros1, sample};
    for compression in [mcap::Compression::Zstd, mcap::Compression::Lz4] {
        let path = std::env::temp_dir().join(format!("l2v-readers-{}-skip-{compression:?}.mcap", std::process::id()));
        let (scan_ch, cam_ch);
        {
            let f = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
            let mut w = mcap::WriteOptions::new().compression(Some(compression)).create(f).unwrap();
            let s = w.add_schema("sensor_msgs/msg/LaserScan", "ros2msg", b"").unwrap();
            // ros1-encoded LaserScans, as MCAP files converted from ROS 1 bags hold.
            scan_ch = w.add_channel(s, "/scan", "ros1", &Default::default()).unwrap();
            let c = w.add_schema("sensor_msgs/msg/Image", "ros2msg", b"").unwrap();
            cam_ch = w.add_channel(c, "/camera", "cdr", &Default::default()).unwrap();
            let mut k = 0u32;
            let mut put = |w: &mut mcap::Writer<_>, ch: u16, data: Vec<u8>| {
                let h = mcap::records::MessageHeader { channel_id: ch, sequence: k, log_time: 1_000_000_000 + k as u64, publish_time: 0 };
                w.write_to_known_channel(&h, &data).unwrap();
                k += 1;
            };
            for i in 0..6 {
                if i == 3 {
                    w.flush().unwrap();
                    for j in 0..4u8 {
                        put(&mut w, cam_ch, vec![j; 50_000]);
                    }
                    w.flush().unwrap();
                }
                let mut m = sample();
                m.ranges[0] = i as f32;
                put(&mut w, scan_ch, encode_ros1(&m));
            }
            w.finish().unwrap();
        }
        let whole = std::fs::read(&path).unwrap();
        let sum = mcap::Summary::read(&whole).unwrap().unwrap();
        let chunk_of = |ch: u16| sum.chunk_indexes.iter().find(|c| c.message_index_offsets.keys().eq([&ch])).unwrap().clone();
        let corrupt = |c: &mcap::records::ChunkIndex| {
            let mut b = whole.clone();
            let end = (c.chunk_start_offset + c.chunk_length) as usize;
            for x in &mut b[end - 60..end - 8] {
                *x ^= 0x5A;
            }
            b
        };
        let p = tmp(&format!("skip-{compression:?}.mcap"), &corrupt(&chunk_of(cam_ch)));
        let log = read(&p, &Options::default()).unwrap_or_else(|e| panic!("{compression:?}: the camera chunk was read: {e}"));
        assert_eq!(log.scans.iter().map(|s| (s.seq, s.scan.ranges[0])).collect::<Vec<_>>(), (0..6).map(|i| (i, i as f32)).collect::<Vec<_>>());
        let t: Vec<(&str, usize)> = log.topics.iter().map(|t| (t.name.as_str(), t.count)).collect();
        assert_eq!(t, [("/scan", 6), ("/camera", 4)], "{compression:?}");
        // The same corruption in a chunk of scans is read, and is an error.
        let scans_chunk = sum.chunk_indexes.iter().find(|c| c.message_index_offsets.contains_key(&scan_ch)).unwrap().clone();
        let p = tmp(&format!("bad-scans-{compression:?}.mcap"), &corrupt(&scans_chunk));
        assert!(read(&p, &Options::default()).is_err(), "{compression:?}: a corrupt chunk of scans reads");
    }
}

#[test]
fn a_wrong_topic_is_an_error_naming_the_topics() {
    let Some(dir) = data_dir() else { return };
    let opts = |t: &str| Options { topics: vec![t.into()], format: None };
    let p = dir.join("rosbag1/positive_2_extracted.bag");
    let e = read(&p, &opts("/scan")).unwrap_err().to_string();
    assert!(e.contains("no topic /scan") && e.contains("/training_scan (83 × sensor_msgs/LaserScan)"), "{e}");
    let e = read(&p, &opts("/leg_cluster_positions")).unwrap_err().to_string();
    assert!(e.contains("holds geometry_msgs/PoseArray messages, not laser scans"), "{e}");
    // ROS 1 tools write `scan` and `/scan` for one topic.
    assert_eq!(read(&dir.join("rosbag1/laser_scan_sparsifier_demo_v1.2.bag"), &opts("/scan")).unwrap().scans.len(), 123);
    let e = read(&dir.join("carmen-corrected/intel-corrected.log.gz"), &opts("RAWLASER1")).unwrap_err().to_string();
    assert!(e.contains("no topic RAWLASER1") && e.contains("FLASER (910 × FLASER)"), "{e}");
}

#[test]
fn detects_each_format() {
    let Some(dir) = data_dir() else { return };
    for (f, want) in [
        ("carmen-corrected/orebro-corrected.log.gz", LogFormat::Carmen),
        ("fullrate/mit_csail.scans.txt.gz", LogFormat::FullRate),
        ("misc/exp2.dat", LogFormat::Breezy),
        ("misc/loop5.log.gz", LogFormat::DpSlam),
        ("rosbag1/negative_2.bag", LogFormat::RosBag1),
        ("rosbag1/laser_scan_sparsifier_demo_v1.2.bag", LogFormat::RosBag1),
        ("rosbag2/obstacle_scans_demo_mcap", LogFormat::Mcap),
        ("rosbag2/obstacle_scans_demo_mcap/obstacle_scans_demo_mcap.mcap", LogFormat::Mcap),
        ("rosbag2/obstacle_scans_demo_sqlite3", LogFormat::Rosbag2Sqlite),
    ] {
        if needs_ros2(f) {
            continue;
        }
        assert_eq!(detect(&dir.join(f)).unwrap(), want, "{f}");
        assert_eq!(LogFormat::from_name(want.name()), Some(want));
    }
    #[cfg(feature = "ros2")]
    assert_eq!(source_files(&dir.join("rosbag2/obstacle_scans_demo_mcap")).unwrap(), [dir.join("rosbag2/obstacle_scans_demo_mcap/obstacle_scans_demo_mcap.mcap")]);
}

#[test]
fn leg_labels_of_the_positive_bags() {
    let Some(dir) = data_dir() else { return };
    // (bag, label messages, leg positions in all of them)
    let want = [(1, 197, 324), (2, 83, 116), (3, 175, 309), (4, 295, 415), (6, 187, 303), (7, 267, 385)];
    for (n, msgs, legs) in want {
        let (log, labels) = rosbag1::read_with_pose_arrays(&dir.join(format!("rosbag1/positive_{n}_extracted.bag"))).unwrap();
        assert_eq!((labels.len(), log.scans.len()), (msgs, msgs), "positive_{n}");
        assert_eq!(labels.iter().map(|l| l.msg.positions.len()).sum::<usize>(), legs, "positive_{n}");
        assert!(labels.iter().all(|l| l.topic == "/leg_cluster_positions"));
        // One label a scan, each right after its scan.
        assert!(labels.iter().enumerate().all(|(i, l)| l.nearest_scan == Some(i)), "positive_{n}");
    }
    let (log, labels) = rosbag1::read_with_pose_arrays(&dir.join("rosbag1/positive_2_extracted.bag")).unwrap();
    let first = &labels[0].msg;
    assert_eq!(first.frame_id, "right_laser");
    assert_eq!(first.positions, [[1.8198952674865723, -0.1904856115579605, 0.0], [1.6064690351486206, -0.06417302042245865, 0.0]]);
    // The labels are in the laser frame: each leg of the first label has a return of its
    // scan within 0.15 m.
    let s = &log.scans[0].scan;
    for p in &first.positions {
        let d = (0..s.ranges.len())
            .filter(|&i| s.ranges[i].is_finite())
            .map(|i| {
                let (r, a) = (s.ranges[i] as f64, s.angle_min + i as f64 * s.angle_increment);
                (r * a.cos() - p[0]).hypot(r * a.sin() - p[1])
            })
            .fold(f64::INFINITY, f64::min);
        assert!(d < 0.15, "leg {p:?}: nearest return {d} m away");
    }
    // Scans alone: the labels are not decoded, the scans are the same.
    assert_eq!(rosbag1::read(&dir.join("rosbag1/positive_2_extracted.bag")).unwrap().scans.len(), log.scans.len());
}

// ------------------------------------------------------------------ poses from /odom, /tf

mod poses_from_bags {
    use super::*;
    use crate::readers::rosmsg::tests::{encode_odometry, encode_ros1, encode_tf, sample, transform};
    use crate::readers::rosmsg::{self, ODOMETRY_MD5, TF_MD5};
    use std::f64::consts::FRAC_PI_2;

    /// A LaserScan in frame `laser` stamped `t` (ROS 1 serialization).
    fn scan_at(t: f64, frame: &str) -> Vec<u8> {
        let mut m = sample();
        m.stamp_sec = t.floor() as i64;
        m.stamp_nsec = ((t - t.floor()) * 1e9).round() as u32;
        m.frame_id = frame.into();
        encode_ros1(&m)
    }

    fn close_pose(p: Option<&crate::scan::Pose>, want: (f64, f64, f64), what: &str) {
        let p = p.unwrap_or_else(|| panic!("{what}: no pose"));
        assert!((p.x - want.0).abs() < 1e-6 && (p.y - want.1).abs() < 1e-6 && (p.theta - want.2).abs() < 1e-6, "{what}: {p:?}, want {want:?}");
    }

    /// The robot drives along x at 1 m/s from t = 100 (odometry at 10 Hz), its laser 0.2 m
    /// ahead of base_link; map → odom a fixed turn of 90° and (5, 0).
    #[test]
    fn ros1_v2_bag_with_odom_tf_and_tf_static() {
        let conns = [
            ("/scan", rosmsg::ROS1_TYPE, rosmsg::ROS1_MD5),
            ("/odom", "nav_msgs/Odometry", ODOMETRY_MD5),
            ("/tf", "tf2_msgs/TFMessage", TF_MD5),
            ("/tf_static", "tf2_msgs/TFMessage", TF_MD5),
        ];
        let mut msgs = vec![(3, 99.0, encode_tf(&[transform(99.0, "base_link", "laser", 0.2, 0.0, 0.0)], false))];
        for k in 0..=20 {
            let t = 100.0 + k as f64 * 0.1;
            msgs.push((1, t, encode_odometry(&transform(t, "odom", "base_link", t - 100.0, 0.0, 0.0), false)));
            if k % 10 == 0 {
                msgs.push((2, t, encode_tf(&[transform(t, "map", "odom", 5.0, 0.0, FRAC_PI_2)], false)));
            }
            if k % 4 == 1 {
                msgs.push((0, t + 0.05, scan_at(t + 0.05, "laser")));
            }
        }
        msgs.push((0, 200.0, scan_at(200.0, "laser")));
        let p = tmp("poses-v2.bag", &rosbag1::write::bag_of(&conns, &msgs));
        let log = read(&p, &Options::default()).unwrap();
        assert_eq!(log.scans.len(), 6);
        // scan at t = 100.15: base at x = 0.15 in odom, laser at 0.35; in map (5, 0.35), 90°
        close_pose(log.scans[0].pose.as_ref(), (5.0, 0.35, FRAC_PI_2), "first scan");
        close_pose(log.scans[4].pose.as_ref(), (5.0, 1.95, FRAC_PI_2), "scan at 101.75");
        assert!(log.scans[5].pose.is_none(), "a scan 98 s after the last odometry has no pose");
        let src = log.pose_source.as_deref().unwrap();
        assert!(src.contains("/odom") && src.contains("/tf") && src.contains("5 of 6 scans posed as laser in map (3 transforms)"), "{src}");
        // the pose topics are listed, not read as lasers
        assert!(log.topics.iter().any(|t| t.name == "/odom" && t.count == 21 && !t.laser));
    }

    #[test]
    fn ros1_v12_bag_with_odom_only() {
        let mut msgs = Vec::new();
        for k in 0..10 {
            let t = 50.0 + k as f64 * 0.2;
            msgs.push(("odom", "nav_msgs/Odometry", ODOMETRY_MD5, t, encode_odometry(&transform(t, "/odom", "/base_footprint", 1.0, k as f64, 0.5), false)));
            msgs.push(("scan", rosmsg::ROS1_TYPE, rosmsg::ROS1_MD5, t + 0.1, scan_at(t + 0.1, "/laser")));
        }
        let p = tmp("poses-v12.bag", &rosbag1::write::bag_v12(&msgs));
        let log = read(&p, &Options::default()).unwrap();
        assert_eq!(log.scans.len(), 10);
        // no /tf: the laser's frame is unknown, the robot's (base_footprint) pose is used
        close_pose(log.scans[3].pose.as_ref(), (1.0, 3.5, 0.5), "scan 3");
        assert!(log.scans[9].pose.is_some(), "the last scan, 0.1 s after the last odometry: nearest");
        let src = log.pose_source.as_deref().unwrap();
        assert!(src.starts_with("odom: 10 of 10 scans posed as base_footprint in odom"), "{src}");
    }

    #[test]
    fn a_cut_odometry_message_is_an_error_with_the_byte() {
        let conns = [("/scan", rosmsg::ROS1_TYPE, rosmsg::ROS1_MD5), ("/odom", "nav_msgs/Odometry", ODOMETRY_MD5)];
        let odo = encode_odometry(&transform(1.0, "odom", "base_link", 0.0, 0.0, 0.0), false);
        let msgs = vec![(0, 1.0, scan_at(1.0, "laser")), (1, 1.0, odo[..40].to_vec())];
        let p = tmp("poses-cut.bag", &rosbag1::write::bag_of(&conns, &msgs));
        let e = read(&p, &Options::default()).unwrap_err().to_string();
        assert!(e.contains("poses-cut.bag") && e.contains("of the chunk at byte") && e.contains("nav_msgs/Odometry on /odom") && e.contains("message ends at byte"), "{e}");
    }

    #[cfg(feature = "ros2")]
    fn cdr_scan(t: f64, frame: &str) -> Vec<u8> {
        // the LaserScan as CDR: header, then the ROS 1 body's bytes (7 floats, ranges, intensities)
        let ros1 = scan_at(t, frame);
        let body = &ros1[4 + 8 + 4 + frame.len()..];
        let mut b = vec![0u8, 1, 0, 0];
        b.extend((t.floor() as u32).to_le_bytes());
        b.extend((((t - t.floor()) * 1e9).round() as u32).to_le_bytes());
        b.extend((frame.len() as u32 + 1).to_le_bytes());
        b.extend(frame.as_bytes());
        b.push(0);
        while (b.len() - 4) % 4 != 0 {
            b.push(0);
        }
        b.extend(body);
        b
    }

    /// Messages of a ROS 2 test bag: (topic, type, receive time, CDR data), tf only: the
    /// robot turns in place at 1 rad/s at (2, 3) in odom; laser mounted on base_link.
    #[cfg(feature = "ros2")]
    fn ros2_messages() -> Vec<(&'static str, &'static str, f64, Vec<u8>)> {
        let mut m = vec![("/tf_static", "tf2_msgs/msg/TFMessage", 9.0, encode_tf(&[transform(9.0, "base_link", "laser", 0.0, 0.0, 0.0)], true))];
        for k in 0..=10 {
            let t = 10.0 + k as f64 * 0.1;
            m.push(("/tf", "tf2_msgs/msg/TFMessage", t, encode_tf(&[transform(t, "odom", "base_link", 2.0, 3.0, t - 10.0)], true)));
            if k < 10 {
                m.push(("/scan", "sensor_msgs/msg/LaserScan", t + 0.05, cdr_scan(t + 0.05, "laser")));
            }
        }
        m
    }

    #[cfg(feature = "ros2")]
    fn check_ros2(log: &Log, what: &str) {
        assert_eq!(log.scans.len(), 10, "{what}");
        for (k, s) in log.scans.iter().enumerate() {
            close_pose(s.pose.as_ref(), (2.0, 3.0, k as f64 * 0.1 + 0.05), &format!("{what} scan {k}"));
        }
        let src = log.pose_source.as_deref().unwrap();
        assert!(src.contains("10 of 10 scans posed as laser in odom (2 transforms)"), "{what}: {src}");
    }

    #[cfg(feature = "ros2")]
    #[test]
    fn mcap_bag_with_tf() {
        let path = std::env::temp_dir().join(format!("l2v-readers-{}-poses.mcap", std::process::id()));
        {
            let f = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
            let mut w = mcap::Writer::new(f).unwrap();
            let mut chans = std::collections::HashMap::new();
            for (seq, (topic, kind, t, data)) in ros2_messages().into_iter().enumerate() {
                let ch = *chans.entry(topic).or_insert_with(|| {
                    let s = w.add_schema(kind, "ros2msg", b"").unwrap();
                    w.add_channel(s, topic, "cdr", &Default::default()).unwrap()
                });
                let ns = (t * 1e9).round() as u64;
                w.write_to_known_channel(&mcap::records::MessageHeader { channel_id: ch, sequence: seq as u32, log_time: ns, publish_time: ns }, &data).unwrap();
            }
            w.finish().unwrap();
        }
        check_ros2(&read(&path, &Options::default()).unwrap(), "mcap");
    }

    #[cfg(feature = "ros2")]
    #[test]
    fn sqlite3_bag_with_tf() {
        let path = std::env::temp_dir().join(format!("l2v-readers-{}-poses.db3", std::process::id()));
        let _ = std::fs::remove_file(&path);
        {
            let db = rusqlite::Connection::open(&path).unwrap();
            db.execute_batch(
                "CREATE TABLE topics (id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
                 CREATE TABLE messages (id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, data BLOB NOT NULL);",
            )
            .unwrap();
            let mut ids: Vec<&str> = Vec::new();
            for (topic, kind, t, data) in ros2_messages() {
                let id = match ids.iter().position(|x| *x == topic) {
                    Some(i) => i + 1,
                    None => {
                        ids.push(topic);
                        db.execute("INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr', '')", rusqlite::params![ids.len() as i64, topic, kind]).unwrap();
                        ids.len()
                    }
                };
                db.execute("INSERT INTO messages (topic_id, timestamp, data) VALUES (?1, ?2, ?3)", rusqlite::params![id as i64, (t * 1e9).round() as i64, data]).unwrap();
            }
        }
        check_ros2(&read(&path, &Options::default()).unwrap(), "sqlite3");
    }

    /// The shared bags hold no /odom or /tf (the data README lists their topics): their
    /// scans have no pose and the log says nothing about poses.
    #[test]
    fn shared_bags_have_no_pose_topics() {
        let Some(dir) = data_dir() else { return };
        for b in BAGS {
            if needs_ros2(b.file) {
                continue;
            }
            let log = read(&dir.join(b.file), &Options::default()).unwrap();
            assert!(log.pose_source.is_none() && log.scans.iter().all(|s| s.pose.is_none()), "{}", b.file);
            eprintln!("{}: {} scans, no /odom or /tf: poses NULL", b.file, log.scans.len());
        }
    }
}
