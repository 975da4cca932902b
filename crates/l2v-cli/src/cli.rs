//! The command line, declared with clap (derive): one variant of `Cmd` per subcommand, its
//! flags as fields. clap gives `--help`/`-h` and `--version`/`-V`, refuses an unknown or
//! misspelt flag and a one-value flag given twice (`--k 3 --k 7`), takes `--topic` as often as
//! given, and exits 2 with a usage line on any such mistake.

use clap::{Args, Parser, Subcommand};
use l2v_core::readers::LogFormat;
use std::path::PathBuf;

const AFTER_HELP: &str = "\
FILE: a CARMEN log (FLASER, ROBOTLASER1/2, RAWLASER1-4; .gz or plain), a full-rate log, a
BreezySLAM .dat, a DP-SLAM log, a ROS 1 bag (2.0 or 1.2), a ROS 2 bag (.mcap, .db3 or a
rosbag2 folder). The format is guessed from the content (--format overrides).
--topic: a ROS topic or a CARMEN message kind, repeatable (default: every laser topic; for
CARMEN one kind per laser). URL: a libpq connection string (\"host=/tmp port=5432 user=me
dbname=robots\" or postgresql://...).";

#[derive(Parser)]
#[command(name = "l2v", version, about = "laser2vec's command line: read robot logs, ingest them into PostgreSQL, query, render, simulate", after_help = AFTER_HELP, arg_required_else_help = true)]
pub struct Cli {
    #[command(subcommand)]
    pub cmd: Cmd,
}

#[derive(Subcommand)]
pub enum Cmd {
    /// What a log holds: format, topics, scans, beams, time span.
    Info {
        #[arg(required = true, value_name = "FILE")]
        files: Vec<PathBuf>,
        #[command(flatten)]
        read: ReadArgs,
    },
    /// Logs into l2v_logs / l2v_scans, each scan embedded, its ranges kept
    ///
    /// The tables (sql/schema.sql) are created on first use; each scan is embedded with
    /// l2v_encode and its ranges are kept (for l2v reencode and render). Idempotent: a log
    /// already ingested adds nothing but the ranges its scans lack (a log ingested with
    /// --no-ranges gets them on a re-run without it); an interrupted run resumes.
    Ingest(IngestArgs),
    /// Re-encodes a collection with another installed model, from its stored ranges
    ///
    /// The model defaults to the server's l2v.model. Re-encoding is batched and resumable,
    /// then one transaction writes the new embeddings, rebuilds its l2v indexes and records
    /// the model.
    Reencode(ReencodeArgs),
    /// The k scans most like scan SEQ of LOG, by l2v_topk.
    Query {
        #[arg(long, value_name = "URL")]
        db: String,
        /// LOG:SEQ, LOG a log id or part of its path
        #[arg(long, value_name = "LOG:SEQ")]
        like: String,
        #[arg(long, default_value_t = 20)]
        k: i32,
    },
    /// The bitmaps the encoder sees, side by side, as a PNG
    ///
    /// Of a scan and its best matches in the database (--db --like; the query first), or of
    /// scans of a log file (--log --seq).
    Render(RenderArgs),
    /// A CARMEN FLASER log from a laser in a generated floor plan
    ///
    /// Place labels go in FILE.places.csv.
    Simulate {
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        #[arg(long, default_value_t = 2000)]
        scans: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// One JSON line per scan: {"index", "pixels", "sha256"} of its 256x256 bitmap.
    Bitmaps {
        #[command(flatten)]
        log: LogArgs,
        /// only beams FIRST..LAST (a partial scan)
        #[arg(long, num_args = 2, value_names = ["FIRST", "LAST"], allow_negative_numbers = true)]
        window: Option<Vec<i64>>,
    },
    /// COPY text rows: seq, stamp, x, y, theta, angle_min, angle_increment, range_max, ranges.
    Copy(LogArgs),
    /// JSON lines of a log's scans, what training reads
    ///
    /// python3 -m training train --logs reads them: first {"file",
    /// "format", "pose_source", "topics", "scans"}, then one line a scan: {"seq", "topic",
    /// "frame", "stamp", "pose": [x, y, theta] or null, "angle_min", "angle_increment",
    /// "range_min", "range_max", "ranges"} (null: a NaN or infinite reading); ROS bags' poses
    /// from /odom or /tf.
    Export(LogArgs),
    /// The paper's experiments on the shared real data
    ///
    /// Episode recall, revisits, MNSS/SNMS, subset retrieval, bytes per scan, for Laser2Vec
    /// and four baselines: Markdown, CSV and PNG in DIR. Without the data it says SKIP and
    /// succeeds.
    Eval(EvalArgs),
    /// Checks a model bundle reproduces its reference.json
    ///
    /// Loads the bundle as the extension does and compares with its reference.json (PyTorch
    /// outputs), within 1e-4.
    CheckBundle {
        #[arg(value_name = "DIR")]
        dir: PathBuf,
        #[arg(long, env = "L2V_ONNXRUNTIME", value_name = "LIB")]
        onnxruntime: PathBuf,
    },
    /// A local read-only web viewer of the logs, scans and matches
    ///
    /// The logs, each log's trajectory and bitmaps, each scan's top-k and passes as images on
    /// their trajectories, with k and a beam window to choose. Read-only transactions; binds
    /// to 127.0.0.1 unless told otherwise.
    Serve {
        /// the database: a libpq connection string or postgresql:// URL
        #[arg(long, value_name = "URL")]
        db: String,
        /// the port to listen on
        #[arg(long, default_value_t = 8765)]
        port: u16,
        /// the address to listen on (any other than 127.0.0.1 exposes the viewer to the network)
        #[arg(long, default_value = "127.0.0.1", value_name = "ADDR")]
        bind: String,
    },
    // A new subcommand is a variant here and an arm in main.rs's run().
}

fn format_name(f: &str) -> Result<LogFormat, String> {
    LogFormat::from_name(f).ok_or_else(|| {
        let names: Vec<&str> = LogFormat::ALL.iter().map(|f| f.name()).collect();
        format!("unknown format (one of {})", names.join(", "))
    })
}

/// Which scans of a log are read: shared by every command that reads logs.
#[derive(Args)]
pub struct ReadArgs {
    /// the log's format instead of guessing it: carmen, fullrate, breezyslam, dpslam, rosbag1,
    /// mcap, rosbag2-sqlite3
    #[arg(long, value_name = "F", value_parser = format_name)]
    pub format: Option<LogFormat>,
    /// a ROS topic or CARMEN message kind to read (repeatable; default: every laser topic)
    #[arg(long, value_name = "T")]
    pub topic: Vec<String>,
}

/// One log file read for `bitmaps`, `copy`, `export`.
#[derive(Args)]
pub struct LogArgs {
    #[arg(long, value_name = "FILE")]
    pub log: PathBuf,
    #[command(flatten)]
    pub read: ReadArgs,
    /// at most N scans
    #[arg(long, value_name = "N")]
    pub limit: Option<i64>,
    /// every Nth scan only
    #[arg(long, value_name = "N")]
    pub every: Option<i64>,
}

impl LogArgs {
    pub fn limit(&self) -> usize {
        self.limit.map(|n| n.max(0) as usize).unwrap_or(usize::MAX)
    }
    pub fn every(&self) -> usize {
        self.every.unwrap_or(1).max(1) as usize
    }
}

#[derive(Args)]
pub struct IngestArgs {
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<PathBuf>,
    #[arg(long, value_name = "URL")]
    pub db: String,
    #[command(flatten)]
    pub read: ReadArgs,
    /// the robot's name, stored in l2v_logs
    #[arg(long, value_name = "NAME")]
    pub robot: Option<String>,
    /// store each scan's ranges (the default since 0.3; kept for old scripts)
    #[arg(long, conflicts_with = "no_ranges")]
    pub keep_ranges: bool,
    /// do not store the ranges (then the scans cannot be re-encoded for a new model)
    #[arg(long)]
    pub no_ranges: bool,
    /// store the scans without embeddings
    #[arg(long)]
    pub no_embed: bool,
    /// logs ingested at once, each on a connection of its own
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub jobs: usize,
    /// scans a transaction
    #[arg(long, default_value_t = 500, value_name = "N")]
    pub batch: usize,
    /// test hook: exit 75, as if killed, once N scans are committed
    #[arg(long, hide = true, value_name = "N")]
    pub fail_after: Option<usize>,
}

#[derive(Args)]
pub struct ReencodeArgs {
    #[arg(long, value_name = "URL")]
    pub db: String,
    /// the table to re-encode (a registered collection)
    #[arg(long, value_name = "T")]
    pub collection: String,
    /// the model to move to (default: the server's l2v.model)
    #[arg(long, value_name = "ID")]
    pub model: Option<String>,
    #[arg(long, default_value_t = 2000, value_name = "N")]
    pub batch: usize,
    #[arg(long, default_value = "ranges", value_name = "COL")]
    pub ranges: String,
    #[arg(long, default_value = "angle_min", value_name = "COL")]
    pub angle_min: String,
    #[arg(long, default_value = "angle_increment", value_name = "COL")]
    pub angle_increment: String,
    #[arg(long, default_value = "range_max", value_name = "COL")]
    pub range_max: String,
    /// test hook: exit 75, as if killed, after N batches
    #[arg(long, hide = true, value_name = "N")]
    pub fail_after: Option<usize>,
}

#[derive(Args)]
pub struct RenderArgs {
    /// the PNG to write
    #[arg(long, value_name = "FILE.png")]
    pub out: PathBuf,
    #[arg(long, value_name = "URL", required_unless_present = "log", conflicts_with = "log", requires = "like")]
    pub db: Option<String>,
    #[arg(long, value_name = "LOG:SEQ", requires = "db")]
    pub like: Option<String>,
    #[arg(long, default_value_t = 5)]
    pub k: i32,
    /// a log file instead of the database
    #[arg(long, value_name = "FILE", requires = "seq")]
    pub log: Option<PathBuf>,
    /// scans of --log, comma-separated
    #[arg(long, value_name = "N,...", value_delimiter = ',', requires = "log")]
    pub seq: Option<Vec<usize>>,
    #[command(flatten)]
    pub read: ReadArgs,
}

#[derive(Args)]
pub struct EvalArgs {
    /// a < 2 min pass
    #[arg(long)]
    pub quick: bool,
    #[arg(long, default_value = "docs/results", value_name = "DIR")]
    pub out: PathBuf,
    /// the shared data (default: ../shared/data beside the checkout)
    #[arg(long, env = "L2V_DATA_DIR", value_name = "DIR")]
    pub data: Option<PathBuf>,
    #[arg(long, env = "L2V_ONNXRUNTIME", value_name = "LIB")]
    pub onnxruntime: Option<PathBuf>,
    #[arg(long, value_name = "DIR")]
    pub models: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}
