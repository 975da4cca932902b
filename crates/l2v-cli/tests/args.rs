//! The command line as users type it (clap): repeatable `--topic`, a one-value flag given
//! twice is an error (it was silently the first), `--help`/`--version`, usage mistakes exit 2
//! before anything runs. No database needed.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn l2v(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_l2v")).args(args).output().expect("run l2v")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn sim_log(name: &str, scans: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("l2v-args-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    // --flag=value works as well as --flag value
    let out = l2v(&["simulate", &format!("--out={}", p.display()), "--scans", scans]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    p
}

#[test]
fn a_repeated_one_value_flag_is_an_error() {
    // was: the second --k was taken for a positional argument and ignored: the query ran with k = 3
    let out = l2v(&["query", "--db", "host=/nonexistent", "--like", "run:1", "--k", "3", "--k", "7"]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(err.contains("'--k <K>' cannot be used multiple times") && err.contains("Usage: l2v query"), "{err}");
    let out = l2v(&["simulate", "--out", "/tmp/x.log", "--out", "/tmp/y.log"]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
}

#[test]
fn topic_is_repeatable() {
    let dir = std::env::var_os("L2V_DATA_DIR").map(PathBuf::from).unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    let bag = dir.join("rosbag1/scans_demo.bag");
    if !bag.is_file() {
        eprintln!("SKIP: no shared data at {} (set L2V_DATA_DIR)", dir.display());
        return;
    }
    let bag = bag.to_str().unwrap();
    // was: "l2v: /rear_scan: No such file or directory" (the second topic taken for a FILE)
    let out = l2v(&["info", bag, "--topic", "/front_scan", "--topic", "/rear_scan"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("rosbag1 log, 661 laser scans"), "{}", text(&out.stdout));
    let out = l2v(&["info", bag, "--topic", "/front_scan"]);
    assert!(text(&out.stdout).contains("rosbag1 log, 331 laser scans"), "{}", text(&out.stdout));
    let out = l2v(&["export", "--log", bag, "--topic", "/rear_scan", "--topic", "/front_scan", "--limit", "0"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("\"scans\":661"), "{}", text(&out.stdout));
}

#[test]
fn help_and_version() {
    let out = l2v(&["--version"]);
    assert!(out.status.success());
    assert_eq!(text(&out.stdout).trim(), format!("l2v {}", env!("CARGO_PKG_VERSION")));
    let out = l2v(&["--help"]);
    assert!(out.status.success());
    let help = text(&out.stdout);
    for cmd in ["info", "ingest", "reencode", "query", "render", "simulate", "bitmaps", "copy", "export", "eval", "check-bundle"] {
        assert!(help.contains(&format!("\n  {cmd} ")), "{cmd} missing from --help:\n{help}");
    }
    let out = l2v(&["ingest", "--help"]);
    assert!(out.status.success());
    let help = text(&out.stdout);
    assert!(help.contains("--topic <T>") && help.contains("repeatable") && help.contains("--no-ranges") && !help.contains("--fail-after"), "{help}");
    let out = l2v(&["help", "query"]);
    assert!(out.status.success() && text(&out.stdout).contains("--like <LOG:SEQ>"));
    // no command: the help, as a usage mistake
    let out = l2v(&[]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("Usage: l2v <COMMAND>"), "{}", text(&out.stderr));
}

#[test]
fn usage_mistakes_exit_2_before_anything_runs() {
    let log = sim_log("usage.log", "5");
    let log = log.to_str().unwrap();
    for (args, says) in [
        (vec!["bitmaps", "--lgo", "x"], "unexpected argument '--lgo'"),
        (vec!["info", "--format", "xml", log], "unknown format (one of carmen"),
        (vec!["ingest", log, "--db", "host=/nonexistent", "--keep-ranges", "--no-ranges"], "cannot be used with"),
        (vec!["ingest", "--db", "host=/nonexistent"], "<FILE>..."),
        (vec!["bitmaps", "--log", log, "--window", "10"], "--window <FIRST> <LAST>"),
        (vec!["render", "--log", log, "--out", "/tmp/x.png"], "--seq"),
        (vec!["render", "--out", "/tmp/x.png"], "--db"),
        (vec!["simulate", "--out", "/tmp/x.log", "--scans", "many"], "invalid value 'many' for '--scans <SCANS>'"),
        (vec!["frobnicate"], "unrecognized subcommand 'frobnicate'"),
    ] {
        let out = l2v(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", text(&out.stderr));
        assert!(text(&out.stderr).contains(says), "{args:?}: {}", text(&out.stderr));
    }
    // and the flags still work: --window, --seq lists, --every/--limit
    let out = l2v(&["bitmaps", "--log", log, "--window", "10", "60", "--limit", "2"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(text(&out.stdout).lines().count(), 2);
    let out = l2v(&["copy", "--log", log, "--every", "2"]);
    assert_eq!(text(&out.stdout).lines().count(), 3);
}
