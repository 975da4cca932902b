//! End to end against a real PostgreSQL with the laser2vec extension: ingest a real log,
//! interrupt it two ways and resume, re-ingest; the scan count must equal the file's
//! exactly. Needs `L2V_TEST_DB_URL` (a libpq key=value string of a database on a cluster
//! where laser2vec is installed, as a role that may CREATE DATABASE); without it the test
//! prints SKIP and passes. Each run works in a database of its own, dropped at the end.

use postgres::{Client, NoTls};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn l2v(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_l2v")).args(args).output().expect("run l2v")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// A fresh database for this run; dropped when the guard goes.
struct TestDb {
    admin_url: String,
    name: String,
    url: String,
}

impl TestDb {
    /// A fresh database on L2V_TEST_DB_URL's cluster; None (the test says SKIP) without it.
    fn from_env() -> Option<TestDb> {
        let Some(admin) = std::env::var("L2V_TEST_DB_URL").ok().filter(|u| !u.trim().is_empty()) else {
            eprintln!("SKIP: L2V_TEST_DB_URL is not set (a libpq connection string to a cluster with laser2vec installed)");
            return None;
        };
        Some(TestDb::create(&admin))
    }
    fn create(admin_url: &str) -> TestDb {
        // tests run in parallel threads: a counter keeps their databases apart
        static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let name = format!("l2v_e2e_{}_{}_{n}", std::process::id(), std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() % 1_000_000);
        let mut c = Client::connect(admin_url, NoTls).unwrap_or_else(|e| panic!("L2V_TEST_DB_URL {admin_url:?}: {e}"));
        c.batch_execute(&format!("CREATE DATABASE {name}")).expect("CREATE DATABASE (the test role needs CREATEDB)");
        // A later dbname overrides the first: appended as a key=value pair, or as a query
        // parameter of a postgresql:// URL.
        let url = if admin_url.contains("://") {
            format!("{admin_url}{}dbname={name}", if admin_url.contains('?') { '&' } else { '?' })
        } else {
            format!("{admin_url} dbname={name}")
        };
        TestDb { admin_url: admin_url.to_string(), url, name }
    }
    fn client(&self) -> Client {
        Client::connect(&self.url, NoTls).unwrap()
    }
}

impl Drop for TestDb {
    fn drop(&mut self) {
        if let Ok(mut c) = Client::connect(&self.admin_url, NoTls) {
            let _ = c.batch_execute(&format!("DROP DATABASE IF EXISTS {} WITH (FORCE)", self.name));
        }
    }
}

/// A directory of this test process for the files a test writes.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn data_file(rel: &str) -> Option<PathBuf> {
    let dir = std::env::var_os("L2V_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    let p = dir.join(rel);
    p.exists().then_some(p)
}

fn counts(c: &mut Client, file_name: &str) -> (i64, i64, i64, Option<i32>, Option<i32>) {
    let r = c
        .query_one(
            "SELECT count(*), count(DISTINCT s.seq), count(s.embedding), min(s.seq), max(s.seq)
             FROM l2v_scans s JOIN l2v_logs l ON l.id = s.log_id WHERE l.path LIKE '%' || $1",
            &[&file_name],
        )
        .unwrap();
    (r.get(0), r.get(1), r.get(2), r.get(3), r.get(4))
}

fn status(c: &mut Client, file_name: &str) -> Option<(String, i32)> {
    c.query_opt("SELECT status, scan_count FROM l2v_logs WHERE path LIKE '%' || $1", &[&file_name]).unwrap().map(|r| (r.get(0), r.get(1)))
}

#[test]
fn ingest_interrupt_resume_reingest() {
    let Some(db) = TestDb::from_env() else { return };
    let url = db.url.as_str();
    let tmp = scratch("l2v-e2e");

    // A real CARMEN log (910 scans) where the shared data is; else a simulated one.
    let (log, scans) = match data_file("carmen-corrected/intel-corrected.log.gz") {
        Some(p) => (p, 910i64),
        None => {
            eprintln!("note: no shared data; using a simulated log");
            let p = tmp.join("sim-intel.log");
            assert!(l2v(&["simulate", "--out", p.to_str().unwrap(), "--scans", "910"]).status.success());
            (p, 910)
        }
    };
    let name = log.file_name().unwrap().to_str().unwrap().to_string();
    let log_s = log.to_str().unwrap();

    // 1. Interrupted by the test hook after 300 scans (3 committed batches of 100).
    let out = l2v(&["ingest", log_s, "--db", url, "--batch", "100", "--fail-after", "300"]);
    assert_eq!(out.status.code(), Some(75), "{}", text(&out.stderr));
    let mut c = db.client();
    assert_eq!(counts(&mut c, &name).0, 300);
    assert_eq!(status(&mut c, &name), Some(("ingesting".into(), 300)));

    // 2. Resumed, then killed for real mid-run (whole batches survive a kill).
    let mut child = Command::new(env!("CARGO_BIN_EXE_l2v"))
        .args(["ingest", log_s, "--db", url, "--batch", "20"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while counts(&mut c, &name).0 < 340 && Instant::now() < deadline && child.try_wait().unwrap().is_none() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
    let after_kill = counts(&mut c, &name);
    assert!(after_kill.0 >= 300 && after_kill.0 <= scans, "{after_kill:?}");
    assert_eq!(after_kill.0, after_kill.1, "no duplicates after a kill");

    // 3. Resumed to the end: exactly the file's scans, seqs 0..n-1, all embedded.
    let out = l2v(&["ingest", log_s, "--db", url, "--batch", "200"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("complete"), "{}", text(&out.stdout));
    assert_eq!(counts(&mut c, &name), (scans, scans, scans, Some(0), Some(scans as i32 - 1)));
    assert_eq!(status(&mut c, &name), Some(("complete".into(), scans as i32)));

    // 4. Re-ingesting, also under another name, adds nothing.
    let out = l2v(&["ingest", log_s, "--db", url]);
    assert!(out.status.success() && text(&out.stdout).contains("already ingested"), "{}", text(&out.stdout));
    let copy = tmp.join("same-bytes.log.gz");
    std::fs::copy(&log, &copy).unwrap();
    let out = l2v(&["ingest", copy.to_str().unwrap(), "--db", url]);
    assert!(out.status.success() && text(&out.stdout).contains("already ingested"), "{}", text(&out.stdout));
    assert_eq!(counts(&mut c, &name).0, scans);
    let total: i64 = c.query_one("SELECT count(*) FROM l2v_scans", &[]).unwrap().get(0);
    assert_eq!(total, scans);

    // 5. A corrupt log fails with its line, exit 1, and leaves no trace.
    let bytes = std::fs::read(&log).unwrap();
    let cut = tmp.join("cut.log.gz");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = l2v(&["ingest", cut.to_str().unwrap(), "--db", url]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stderr).contains("cut.log.gz: line "), "{}", text(&out.stderr));
    assert_eq!(status(&mut c, "cut.log.gz"), None);

    // 6. A ROS bag, two jobs at once, one topic; --keep-ranges stores the ranges.
    if let (Some(bag), Some(v12)) = (data_file("rosbag1/scans_demo.bag"), data_file("rosbag1/laser_scan_sparsifier_demo_v1.2.bag")) {
        let out = l2v(&["ingest", bag.to_str().unwrap(), v12.to_str().unwrap(), "--db", url, "--jobs", "2", "--keep-ranges", "--topic", "/front_scan"]);
        // The v1.2 bag has no /front_scan: that log fails, the other completes.
        assert_eq!(out.status.code(), Some(1), "{}", text(&out.stdout));
        assert!(text(&out.stderr).contains("no topic /front_scan"), "{}", text(&out.stderr));
        assert_eq!(counts(&mut c, "scans_demo.bag").0, 331);
        let beams: i64 = c.query_one("SELECT count(*) FROM l2v_scans s JOIN l2v_logs l ON l.id = s.log_id WHERE l.path LIKE '%scans_demo.bag' AND cardinality(s.ranges) = 726", &[]).unwrap().get(0);
        assert_eq!(beams, 331);
        // The other topic later adds its scans to the same log.
        let out = l2v(&["ingest", bag.to_str().unwrap(), "--db", url, "--topic", "/rear_scan"]);
        assert!(out.status.success(), "{}", text(&out.stderr));
        assert_eq!(counts(&mut c, "scans_demo.bag").0, 661);
        let out = l2v(&["ingest", v12.to_str().unwrap(), "--db", url, "--no-embed"]);
        assert!(out.status.success(), "{}", text(&out.stderr));
        assert_eq!(counts(&mut c, v12.file_name().unwrap().to_str().unwrap()), (123, 123, 0, Some(0), Some(122)));
        let out = l2v(&["query", "--db", url, "--like", "sparsifier:5"]);
        assert_eq!(out.status.code(), Some(1));
        assert!(text(&out.stderr).contains("has no embedding"), "{}", text(&out.stderr));
    }

    // 7. Query and render.
    let like = format!("{}:120", name.trim_end_matches(".gz"));
    let out = l2v(&["query", "--db", url, "--like", &like, "--k", "5"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let table = text(&out.stdout);
    assert_eq!(table.lines().count(), 7, "header, the query and 5 matches:\n{table}");
    assert!(table.lines().nth(1).unwrap().starts_with("query"), "{table}");
    let png = tmp.join("matches.png");
    let out = l2v(&["render", "--db", url, "--like", &like, "--k", "3", "--out", png.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
}

/// A ROS 1 record: header fields, then data.
fn bag_record(out: &mut Vec<u8>, fields: &[(&str, &[u8])], data: &[u8]) {
    let mut h = Vec::new();
    for (k, v) in fields {
        h.extend(((k.len() + 1 + v.len()) as u32).to_le_bytes());
        h.extend(k.as_bytes());
        h.push(b'=');
        h.extend(*v);
    }
    out.extend((h.len() as u32).to_le_bytes());
    out.extend(h);
    out.extend((data.len() as u32).to_le_bytes());
    out.extend(data);
}

fn ros1_header(seq: u32, t: f64, frame: &str) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend(seq.to_le_bytes());
    b.extend((t.floor() as u32).to_le_bytes());
    b.extend((((t - t.floor()) * 1e9).round() as u32).to_le_bytes());
    b.extend((frame.len() as u32).to_le_bytes());
    b.extend(frame.as_bytes());
    b
}

/// A ROS 1 v2.0 bag (no chunks, no index): 20 scans on /scan (frame laser) and /odom
/// (base_link in odom) 0.05 s before each, the robot at (k, 2k) heading 0.1 k.
fn odom_bag() -> Vec<u8> {
    let mut bag = b"#ROSBAG V2.0\n".to_vec();
    bag_record(&mut bag, &[("op", &[3]), ("index_pos", &[0; 8]), ("conn_count", &2u32.to_le_bytes()), ("chunk_count", &[0; 4])], &[b' '; 16]);
    for (c, topic, kind, md5) in [(0u32, "/scan", "sensor_msgs/LaserScan", "90c7ef2dc6895d81024acba2ac42f369"), (1, "/odom", "nav_msgs/Odometry", "cd5e73d190d741a2f92e81eda573aca7")] {
        let mut d = Vec::new();
        for (k, v) in [("topic", topic), ("type", kind), ("md5sum", md5)] {
            d.extend(((k.len() + 1 + v.len()) as u32).to_le_bytes());
            d.extend(k.as_bytes());
            d.push(b'=');
            d.extend(v.as_bytes());
        }
        bag_record(&mut bag, &[("op", &[7]), ("conn", &c.to_le_bytes()), ("topic", topic.as_bytes())], &d);
    }
    for k in 0..20u32 {
        let t = 100.0 + k as f64 * 0.5;
        let th = 0.1 * k as f64;
        let mut odo = ros1_header(k, t - 0.05, "odom");
        odo.extend(9u32.to_le_bytes());
        odo.extend(b"base_link");
        for v in [k as f64, 2.0 * k as f64, 0.0, 0.0, 0.0, (th / 2.0).sin(), (th / 2.0).cos()] {
            odo.extend(v.to_le_bytes());
        }
        odo.extend(vec![0u8; 8 * (36 + 6 + 36)]);
        let time = [((t - 0.05).floor() as u32).to_le_bytes(), ((((t - 0.05) - (t - 0.05).floor()) * 1e9).round() as u32).to_le_bytes()].concat();
        bag_record(&mut bag, &[("op", &[2]), ("conn", &1u32.to_le_bytes()), ("time", &time)], &odo);
        let mut scan = ros1_header(k, t, "laser");
        for f in [-1.5f32, 1.5, 0.01, 0.0, 0.1, 0.02, 30.0] {
            scan.extend(f.to_le_bytes());
        }
        scan.extend(301u32.to_le_bytes());
        for i in 0..301 {
            scan.extend((2.0f32 + (i as f32 * 0.05 + k as f32).sin()).to_le_bytes());
        }
        scan.extend(0u32.to_le_bytes());
        let time = [(t.floor() as u32).to_le_bytes(), (((t - t.floor()) * 1e9).round() as u32).to_le_bytes()].concat();
        bag_record(&mut bag, &[("op", &[2]), ("conn", &0u32.to_le_bytes()), ("time", &time)], &scan);
    }
    bag
}

/// Issue 14: the poses of a bag's scans (here from /odom) land in l2v_scans.x, y, theta.
#[test]
fn ingest_stores_the_poses_of_a_bag_with_odom() {
    let Some(db) = TestDb::from_env() else { return };
    let bag = std::env::temp_dir().join(format!("l2v-e2e-{}-odom.bag", std::process::id()));
    std::fs::write(&bag, odom_bag()).unwrap();
    let out = l2v(&["ingest", bag.to_str().unwrap(), "--db", &db.url]);
    assert!(out.status.success(), "{}{}", text(&out.stdout), text(&out.stderr));
    assert!(text(&out.stdout).contains("poses of l2v-e2e-"), "{}", text(&out.stdout));
    assert!(text(&out.stdout).contains("/odom: 20 of 20 scans posed as base_link in odom"), "{}", text(&out.stdout));
    let mut c = db.client();
    let rows = c.query("SELECT seq, x, y, theta FROM l2v_scans ORDER BY seq", &[]).unwrap();
    assert_eq!(rows.len(), 20);
    for r in &rows {
        let (k, x, y, th): (i32, Option<f64>, Option<f64>, Option<f64>) = (r.get(0), r.get(1), r.get(2), r.get(3));
        let (x, y, th) = (x.expect("x"), y.expect("y"), th.expect("theta"));
        // 0.05 s after an odometry sample, 0.45 s before the next: interpolated (the last: nearest)
        let f = if k < 19 { 0.1 } else { 0.0 };
        let k = k as f64;
        assert!((x - (k + f)).abs() < 1e-4 && (y - 2.0 * (k + f)).abs() < 1e-4 && (th - 0.1 * (k + f)).abs() < 1e-4, "scan {k}: {x} {y} {th}");
    }
}

/// A fresh database and a file of the shared data; None (after saying SKIP) without either.
fn db_and_data(rel: &str) -> Option<(TestDb, PathBuf)> {
    let Some(admin) = std::env::var("L2V_TEST_DB_URL").ok().filter(|u| !u.trim().is_empty()) else {
        eprintln!("SKIP: L2V_TEST_DB_URL is not set (a libpq connection string to a cluster with laser2vec installed)");
        return None;
    };
    let Some(path) = data_file(rel) else {
        eprintln!("SKIP: no shared data ({rel})");
        return None;
    };
    Some((TestDb::create(&admin), path))
}

/// Resume of a bag with several laser topics under topic choices that change between runs:
/// the streaming reader starts after the last scan of the chosen topics already there, so
/// it must neither skip a scan of a topic a previous run left out nor duplicate one.
#[test]
fn resume_of_a_multi_laser_bag_under_changing_topics_is_exact() {
    let Some((db, bag)) = db_and_data("rosbag1/negative_2.bag") else { return };
    let url = db.url.as_str();
    let bag_s = bag.to_str().unwrap();
    let per_topic = |c: &mut Client| -> Vec<(String, i64, i64)> {
        c.query("SELECT topic, count(*), count(DISTINCT seq) FROM l2v_scans GROUP BY topic ORDER BY topic", &[])
            .unwrap()
            .iter()
            .map(|r| (r.get(0), r.get(1), r.get(2)))
            .collect()
    };
    // /left_scan whole; then /rear_scan interrupted after 200 (its seqs interleave with
    // /left_scan's, which reach higher); then /rear_scan resumed.
    assert!(l2v(&["ingest", bag_s, "--db", url, "--no-embed", "--topic", "/left_scan"]).status.success());
    let out = l2v(&["ingest", bag_s, "--db", url, "--no-embed", "--topic", "/rear_scan", "--batch", "100", "--fail-after", "200"]);
    assert_eq!(out.status.code(), Some(75), "{}", text(&out.stderr));
    let mut c = db.client();
    assert_eq!(per_topic(&mut c), [("/left_scan".to_string(), 435, 435), ("/rear_scan".to_string(), 200, 200)]);
    let out = l2v(&["ingest", bag_s, "--db", url, "--no-embed", "--topic", "/rear_scan", "--batch", "100"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let summary = text(&out.stdout);
    assert!(summary.contains("complete"), "{summary}");
    assert_eq!(per_topic(&mut c), [("/left_scan".to_string(), 435, 435), ("/rear_scan".to_string(), 435, 435)]);
    // The seqs are those of a whole read: every scan of the bag numbered among all lasers.
    let max: i32 = c.query_one("SELECT max(seq) FROM l2v_scans", &[]).unwrap().get(0);
    assert!(max < 435 * 2 + 434, "{max}");
}

/// A bag cut in half (a killed recording, a partial copy) ingests every complete scan
/// before the cut, and the summary says at which byte it stopped (issue 14).
#[test]
fn a_truncated_bag_ingests_its_complete_scans_and_names_the_byte() {
    let Some((db, bag)) = db_and_data("rosbag1/scans_demo.bag") else { return };
    let bytes = std::fs::read(&bag).unwrap();
    let dir = std::env::temp_dir().join(format!("l2v-e2e-cut-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cut = dir.join("cut_scans_demo.bag");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let exported = l2v(&["export", "--log", cut.to_str().unwrap()]);
    assert!(exported.status.success(), "{}", text(&exported.stderr));
    let head: serde_json::Value = serde_json::from_str(text(&exported.stdout).lines().next().unwrap()).unwrap();
    let scans = head["scans"].as_i64().unwrap();
    assert!(scans > 0 && scans < 661, "{head}");
    let out = l2v(&["ingest", cut.to_str().unwrap(), "--db", &db.url, "--no-embed"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let summary = text(&out.stdout);
    assert!(summary.contains("complete (truncated file)") && summary.contains(&format!("ends at byte {}", bytes.len() / 2)), "{summary}");
    let mut c = db.client();
    assert_eq!(counts(&mut c, "cut_scans_demo.bag").0, scans);
    assert_eq!(status(&mut c, "cut_scans_demo.bag"), Some(("complete".into(), scans as i32)));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A log ingested with --no-ranges, re-run with --keep-ranges (the default): the ranges are
/// filled in, nothing else changes, and the summary says so. Was: "already ingested", and
/// the ranges stayed NULL, so `l2v reencode` and `l2v render` needed the original file.
#[test]
fn keep_ranges_on_a_rerun_fills_the_ranges_in() {
    let Some(db) = TestDb::from_env() else { return };
    let url = db.url.as_str();
    let tmp = scratch("l2v-e2e-ranges");
    let log = tmp.join("ranges.log");
    assert!(l2v(&["simulate", "--out", log.to_str().unwrap(), "--scans", "150"]).status.success());
    let log = log.to_str().unwrap();
    let mut c = db.client();
    let state = |c: &mut Client| -> (i64, i64, i64, String) {
        let r = c
            .query_one(
                "SELECT count(*), count(ranges), count(*) FILTER (WHERE cardinality(ranges) = beams),
                        md5(string_agg(embedding::text || stamp::text || angle_min::text, '|' ORDER BY seq))
                 FROM l2v_scans",
                &[],
            )
            .unwrap();
        (r.get(0), r.get(1), r.get(2), r.get(3))
    };

    let out = l2v(&["ingest", log, "--db", url, "--no-ranges", "--batch", "40"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("warning: --no-ranges"), "{}", text(&out.stdout));
    let before = state(&mut c);
    assert_eq!((before.0, before.1), (150, 0));
    let out = l2v(&["ingest", log, "--db", url, "--no-ranges"]);
    assert!(text(&out.stdout).contains("already ingested"), "{}", text(&out.stdout));

    let out = l2v(&["ingest", log, "--db", url, "--keep-ranges", "--batch", "40"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let summary = text(&out.stdout);
    assert!(summary.contains("complete, ranges of 150 scans filled in") && summary.contains("150 scans, 0 added"), "{summary}");
    let after = state(&mut c);
    assert_eq!((after.0, after.1, after.2), (150, 150, 150));
    assert_eq!(after.3, before.3, "only the ranges changed");
    assert_eq!(status(&mut c, "ranges.log"), Some(("complete".into(), 150)));
    // the stored ranges are the file's
    let copy = l2v(&["copy", "--log", log, "--limit", "1"]);
    let first: Vec<f32> = text(&copy.stdout).trim().rsplit('\t').next().unwrap().trim_matches(|c| c == '{' || c == '}').split(',').map(|x| x.parse().unwrap()).collect();
    let stored: Vec<f32> = c.query_one("SELECT ranges FROM l2v_scans WHERE seq = 0", &[]).unwrap().get(0);
    assert_eq!(stored, first);

    let out = l2v(&["ingest", log, "--db", url]);
    assert!(text(&out.stdout).contains("already ingested"), "{}", text(&out.stdout));
}
