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
    fn create(admin_url: &str) -> TestDb {
        let name = format!("l2v_e2e_{}_{}", std::process::id(), std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() % 1_000_000);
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
    let Some(admin) = std::env::var("L2V_TEST_DB_URL").ok().filter(|u| !u.trim().is_empty()) else {
        eprintln!("SKIP: L2V_TEST_DB_URL is not set (a libpq connection string to a cluster with laser2vec installed)");
        return;
    };
    let db = TestDb::create(&admin);
    let url = db.url.as_str();
    let tmp = std::env::temp_dir().join(format!("l2v-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();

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
