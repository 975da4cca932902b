//! Log readers: what robots write, as scans with time and pose.
//!
//! Every reader streams: [`open`] surveys a log (a file, or a rosbag2 folder) for its topics
//! (or CARMEN message kinds), from the file's index where it has one, and chooses the topics
//! asked for; [`Reader::scans`] then hands the chosen scans, in file order, to a sink, one at
//! a time, so memory is bounded by a chunk of the file and not by the file. [`read`] collects
//! them into a [`Log`] (small logs, tests). The format is picked by content ([`detect`]).
//!
//! Each format has one reader loop ([`Pass`] says what it decodes): the survey, the pose pass
//! and the scan pass are that loop with other settings, and where the file has an index
//! (ROS 1 chunk infos, MCAP chunk and message indexes) the loop seeks past the chunks that
//! hold nothing the pass decodes, counting their scans from the index, without
//! decompressing them. A file cut short (a recording that was killed) gives every complete
//! message before the cut, and [`End::stopped`] says at which byte it stopped.
//!
//! `seq` numbers a scan among *all* laser scans of the log, whatever the topic filter, so
//! it names the same scan however a log is read (the ingest's idempotency key).
//! A reader never panics on bad input: corrupt input is an [`Error::Read`] naming the file
//! and the line or byte where it went wrong.

pub mod breezy;
pub mod carmen;
pub mod dpslam;
pub mod poses;
pub mod rosbag1;
#[cfg(feature = "ros2")]
pub mod rosbag2;
pub mod rosmsg;
#[cfg(test)]
mod tests;

use crate::error::{Error, Result};
use crate::scan::{Pose, Scan};
use poses::PoseTracker;
use std::io::Read;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug)]
pub struct LoggedScan {
    /// 0-based position of the scan among the laser scans of its log (all topics).
    pub seq: usize,
    pub scan: Scan,
    /// Seconds (log time; Unix time where the log has it), when the format has it.
    pub stamp: Option<f64>,
    /// The (corrected, where the log has one) pose in the log's map frame.
    pub pose: Option<Pose>,
    /// The ROS topic, or the CARMEN message kind (`FLASER`, `ROBOTLASER1`, …).
    pub topic: Option<String>,
    /// The sensor's frame (ROS `header.frame_id`).
    pub frame: Option<String>,
    /// Readings below this are invalid (ROS `range_min`, a sensor's minimum), when known.
    pub range_min: Option<f64>,
}

impl LoggedScan {
    /// A scan with only the fields every format has; readers fill in the rest.
    pub fn new(seq: usize, scan: Scan) -> Self {
        LoggedScan { seq, scan, stamp: None, pose: None, topic: None, frame: None, range_min: None }
    }
}

/// The container formats [`read`] knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogFormat {
    /// CARMEN logs: `FLASER`, `RLASER`, `ROBOTLASER1/2`, `RAWLASER1..4` lines.
    Carmen,
    /// The shared data's full-rate text logs, `index n r… x y theta`.
    FullRate,
    /// BreezySLAM's `.dat` logs (Hokuyo URG-04LX, ranges in mm).
    Breezy,
    /// DP-SLAM logs: `Odometry x y theta` / `Laser n r…` lines.
    DpSlam,
    /// ROS 1 bags, `#ROSBAG V2.0` and the legacy `#ROSRECORD V1.2`.
    RosBag1,
    /// ROS 2 bags stored as MCAP (a `.mcap` file or a rosbag2 folder).
    Mcap,
    /// ROS 2 bags stored as sqlite3 (a `.db3` file or a rosbag2 folder).
    Rosbag2Sqlite,
}

impl LogFormat {
    pub const ALL: [LogFormat; 7] =
        [LogFormat::Carmen, LogFormat::FullRate, LogFormat::Breezy, LogFormat::DpSlam, LogFormat::RosBag1, LogFormat::Mcap, LogFormat::Rosbag2Sqlite];

    /// The name the CLI and the `l2v_logs.format` column use.
    pub fn name(self) -> &'static str {
        match self {
            LogFormat::Carmen => "carmen",
            LogFormat::FullRate => "fullrate",
            LogFormat::Breezy => "breezyslam",
            LogFormat::DpSlam => "dpslam",
            LogFormat::RosBag1 => "rosbag1",
            LogFormat::Mcap => "mcap",
            LogFormat::Rosbag2Sqlite => "rosbag2-sqlite3",
        }
    }

    pub fn from_name(s: &str) -> Option<LogFormat> {
        LogFormat::ALL.into_iter().find(|f| f.name() == s)
    }
}

/// A topic (or CARMEN message kind) of a log, laser or not, with its message count.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TopicInfo {
    pub name: String,
    /// Message type (`sensor_msgs/LaserScan`, `FLASER`, …).
    pub kind: String,
    pub count: usize,
    /// Whether its messages are laser scans this crate reads.
    pub laser: bool,
}

/// One log, read.
#[derive(Clone, Debug)]
pub struct Log {
    pub format: LogFormat,
    pub scans: Vec<LoggedScan>,
    pub topics: Vec<TopicInfo>,
    /// The recording machine, where the log says (CARMEN's `ipc_hostname`).
    pub host: Option<String>,
    /// ROS bags: where the scans' poses came from (`/odom`, `/tf`: how many scans, which
    /// frames, see [`poses`]); None when the bag has no pose messages (and for text logs,
    /// whose poses are in their lines).
    pub pose_source: Option<String>,
    /// A file cut short: where reading stopped (every complete message before was read).
    pub stopped: Option<String>,
}

/// What to read.
#[derive(Clone, Debug, Default)]
pub struct Options {
    /// Topics (ROS) or message kinds (CARMEN) to keep; empty: the default choice (every
    /// laser topic; for CARMEN one message kind per laser, see [`carmen`]).
    pub topics: Vec<String>,
    /// The format, when not left to [`detect`].
    pub format: Option<LogFormat>,
}

pub(crate) fn read_error(path: &Path, msg: impl Into<String>) -> Error {
    Error::Read { path: path.display().to_string(), msg: msg.into() }
}

/// Opens a file, decompressing gzip when the file starts with the gzip magic bytes.
pub fn open_maybe_gz(path: &std::path::Path) -> crate::Result<Box<dyn std::io::BufRead>> {
    use std::io::BufReader;
    let mut f = std::fs::File::open(path).map_err(|e| read_error(path, e.to_string()))?;
    let mut magic = [0u8; 2];
    let n = f.read(&mut magic).map_err(|e| read_error(path, e.to_string()))?;
    let f = std::fs::File::open(path).map_err(|e| read_error(path, e.to_string()))?;
    if n == 2 && magic == [0x1f, 0x8b] {
        Ok(Box::new(BufReader::new(flate2::read::MultiGzDecoder::new(f))))
    } else {
        Ok(Box::new(BufReader::new(f)))
    }
}

/// The files that make up a log: the file itself, or a rosbag2 folder's storage files in
/// order (what a log's checksum covers).
pub fn source_files(path: &Path) -> Result<Vec<PathBuf>> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    #[cfg(feature = "ros2")]
    {
        rosbag2::storage_files(path).map(|(_, files)| files)
    }
    #[cfg(not(feature = "ros2"))]
    Err(read_error(path, "is a folder (a rosbag2?); this build reads no ROS 2 bags (feature ros2)"))
}

/// Guesses a log's format from its first bytes (after gunzip) and, for text, its first lines.
pub fn detect(path: &Path) -> Result<LogFormat> {
    if path.is_dir() {
        #[cfg(feature = "ros2")]
        return rosbag2::storage_files(path).map(|(f, _)| f);
        #[cfg(not(feature = "ros2"))]
        return Err(read_error(path, "is a folder (a rosbag2?); this build reads no ROS 2 bags (feature ros2)"));
    }
    let mut head = Vec::with_capacity(64 * 1024);
    if let Err(e) = open_maybe_gz(path)?.take(64 * 1024).read_to_end(&mut head) {
        // A cut or corrupt gzip: guess from what came out; the reader then names the line.
        if head.is_empty() {
            return Err(read_error(path, format!("reading the start: {e}")));
        }
    }
    if head.starts_with(b"#ROSBAG V2.0") || head.starts_with(b"#ROSRECORD V1.2") {
        return Ok(LogFormat::RosBag1);
    }
    if head.starts_with(b"#ROSBAG") || head.starts_with(b"#ROSRECORD") {
        let line = head.split(|&b| b == b'\n').next().unwrap_or_default();
        return Err(read_error(path, format!("unsupported ROS bag version {:?}", String::from_utf8_lossy(line))));
    }
    if head.starts_with(b"\x89MCAP") {
        return Ok(LogFormat::Mcap);
    }
    if head.starts_with(b"SQLite format 3\0") {
        return Ok(LogFormat::Rosbag2Sqlite);
    }
    let text = String::from_utf8_lossy(&head);
    // The last line may be cut by the 64 KiB window: look at complete lines only.
    let complete = text.rsplit_once('\n').map(|(a, _)| a).unwrap_or(&text);
    for line in complete.lines() {
        let toks: Vec<&str> = line.split_ascii_whitespace().collect();
        let Some(first) = toks.first() else { continue };
        if first.starts_with('#') {
            // CARMEN logs open with `# CARMEN Logfile`; full-rate ones may have a header.
            continue;
        }
        if *first == "Odometry" || *first == "Laser" {
            return Ok(LogFormat::DpSlam);
        }
        if carmen::is_keyword(first) {
            return Ok(LogFormat::Carmen);
        }
        let numeric = toks.iter().all(|t| t.parse::<f64>().is_ok());
        if numeric {
            if toks.get(1).and_then(|n| n.parse::<usize>().ok()).is_some_and(|n| toks.len() == n + 5) {
                return Ok(LogFormat::FullRate);
            }
            if toks.len() == breezy::TOKENS {
                return Ok(LogFormat::Breezy);
            }
        }
        break;
    }
    Err(read_error(
        path,
        "unknown log format (not a CARMEN, full-rate, BreezySLAM or DP-SLAM text log, ROS 1 bag, MCAP or rosbag2 sqlite3 file); name it with --format",
    ))
}

/// Reads a log, keeping the scans of the topics asked for. A topic that the log does not
/// have, or whose messages are no laser scans, is an error naming the topics it has.
pub fn read(path: &Path, opts: &Options) -> Result<Log> {
    let r = open(path, opts)?;
    collect(&r)
}

/// Every laser scan of a log, all topics.
pub fn read_all(path: &Path, format: LogFormat) -> Result<Log> {
    collect(&open_all_lasers(path, format)?)
}

/// A log surveyed with every laser topic chosen.
pub fn open_all_lasers(path: &Path, format: LogFormat) -> Result<Reader> {
    open_with(path, format, Choice::AllLasers)
}

fn collect(r: &Reader) -> Result<Log> {
    let mut scans = Vec::new();
    let end = r.scans(0, &mut |s, _| {
        scans.push(s);
        Ok(())
    })?;
    Ok(Log { format: r.format, scans, topics: r.topics.clone(), host: r.host.clone(), pose_source: r.pose_source.clone(), stopped: end.stopped })
}

/// Where a pass's scans go, in seq order, with the bytes of the file read so far (for a
/// progress bar). An error from the sink stops the pass and is returned.
pub type Sink<'a> = dyn FnMut(LoggedScan, u64) -> Result<()> + 'a;

/// What one pass of a format's reader loop decodes.
pub(crate) struct Pass<'a> {
    /// Laser topics whose scans are decoded and handed to the sink (as the log spells
    /// them); None: every laser topic. Empty: none (the survey, which only counts).
    pub keep: Option<&'a [String]>,
    /// Scans with a lower seq are counted, not decoded (a resumed ingest holds them).
    pub skip_below: usize,
    /// Some: the pose pass. Pose messages go into it, and every laser scan's receive time.
    pub poses: Option<&'a mut PoseTracker>,
}

impl Pass<'_> {
    pub fn survey() -> Pass<'static> {
        Pass { keep: Some(&[]), skip_below: 0, poses: None }
    }
    /// Whether the scan `seq` of `topic` is decoded.
    pub fn wants(&self, topic: &str, seq: usize) -> bool {
        seq >= self.skip_below && self.keep.is_none_or(|k| k.iter().any(|t| t == topic))
    }
    /// Whether a run of `count` scans of `topic` starting at `seq` holds one to decode.
    pub fn wants_any(&self, topic: &str, seq: usize, count: usize) -> bool {
        seq + count > self.skip_below && self.keep.is_none_or(|k| k.iter().any(|t| t == topic))
    }
}

/// What a pass found: the topics with their message counts, and where it stopped.
#[derive(Default)]
pub(crate) struct PassEnd {
    pub topics: Vec<TopicInfo>,
    pub host: Option<String>,
    pub stopped: Option<String>,
}

/// The end of [`Reader::scans`].
#[derive(Clone, Debug, Default)]
pub struct End {
    /// A file cut short: where reading stopped, in words with the byte; every complete
    /// message before it was read.
    pub stopped: Option<String>,
}

enum Choice<'a> {
    Asked(&'a [String]),
    AllLasers,
}

/// A log, surveyed: its format, topics and the topics chosen; [`Self::scans`] streams it.
pub struct Reader {
    path: PathBuf,
    pub format: LogFormat,
    pub topics: Vec<TopicInfo>,
    /// The topics whose scans [`Self::scans`] gives.
    pub keep: Vec<String>,
    pub host: Option<String>,
    pub pose_source: Option<String>,
    /// The bytes of the log's files (what the sink's progress counts up to).
    pub bytes: u64,
    /// ROS bags with pose topics: each scan's pose, by seq (from the pose pass).
    poses: Vec<Option<Pose>>,
    /// Text logs: what the scan pass needs from the survey (CARMEN's range maxima; the
    /// whole log for the small BreezySLAM and DP-SLAM formats).
    text: Option<TextSurvey>,
}

pub(crate) enum TextSurvey {
    Carmen(carmen::Survey),
    Whole(Vec<LoggedScan>),
}

/// Surveys a log and chooses its topics (see [`read`] for the errors).
pub fn open(path: &Path, opts: &Options) -> Result<Reader> {
    let format = match opts.format {
        Some(f) => f,
        None => detect(path)?,
    };
    open_with(path, format, Choice::Asked(&opts.topics))
}

fn open_with(path: &Path, format: LogFormat, choice: Choice) -> Result<Reader> {
    let bytes = source_files(path)?.iter().map(|f| std::fs::metadata(f).map(|m| m.len()).unwrap_or(0)).sum();
    let mut r = Reader { path: path.to_path_buf(), format, topics: Vec::new(), keep: Vec::new(), host: None, pose_source: None, bytes, poses: Vec::new(), text: None };
    match format {
        LogFormat::Carmen | LogFormat::FullRate => {
            let f = if format == LogFormat::Carmen { carmen::Format::Carmen } else { carmen::Format::FullRate };
            let (end, survey) = carmen::survey(path, f)?;
            r.topics = end.topics;
            r.host = end.host;
            r.text = Some(TextSurvey::Carmen(survey));
        }
        LogFormat::Breezy | LogFormat::DpSlam => {
            // Small fixed-format logs of a few hundred scans: read whole.
            let log = if format == LogFormat::Breezy { breezy::read(path)? } else { dpslam::read(path)? };
            r.topics = log.topics;
            r.text = Some(TextSurvey::Whole(log.scans));
        }
        _ => {
            let end = match r.indexed_topics()? {
                Some(t) => PassEnd { topics: t, ..Default::default() },
                None => r.pass(&mut Pass::survey(), None, &mut |_, _| Ok(()))?,
            };
            r.topics = end.topics;
        }
    }
    let lasers: Vec<&TopicInfo> = r.topics.iter().filter(|t| t.laser && t.count > 0).collect();
    r.keep = match choice {
        Choice::AllLasers => lasers.iter().map(|t| t.name.clone()).collect(),
        Choice::Asked(asked) => choose_topics(path, format, &r.topics, asked)?,
    };
    let has_poses = r.topics.iter().any(|t| t.count > 0 && rosmsg::pose_msg_kind(&t.kind, None).is_some());
    if has_poses && r.text.is_none() {
        // The pose pass: every laser scan's frame and times, and every transform, so each
        // scan is posed as it would be with the whole bag in memory (see `poses`).
        let mut tracker = PoseTracker::default();
        let mut frames: Vec<(Option<String>, Option<f64>)> = Vec::new();
        let mut pass = Pass { keep: None, skip_below: 0, poses: Some(&mut tracker) };
        r.pass(&mut pass, None, &mut |s, _| {
            frames.push((s.frame, s.stamp));
            Ok(())
        })?;
        let (poses, source) = tracker.solve(&frames);
        r.poses = poses;
        r.pose_source = source;
    }
    Ok(r)
}

impl Reader {
    /// Hands the chosen scans with `seq >= skip_below` to the sink, in seq order.
    pub fn scans(&self, skip_below: usize, sink: &mut Sink) -> Result<End> {
        self.scans_with(skip_below, None, sink)
    }

    /// [`Self::scans`], and a ROS 1 bag's PoseArray messages into `pose_arrays`.
    pub(crate) fn scans_with(&self, skip_below: usize, pose_arrays: Option<&mut Vec<rosbag1::LoggedPoseArray>>, sink: &mut Sink) -> Result<End> {
        let keep = self.keep.clone();
        let in_keep = |s: &LoggedScan| s.topic.as_deref().is_none_or(|t| keep.iter().any(|k| k == t));
        match &self.text {
            Some(TextSurvey::Whole(scans)) => {
                for s in scans.iter().filter(|s| s.seq >= skip_below && in_keep(s)) {
                    sink(s.clone(), self.bytes)?;
                }
                Ok(End::default())
            }
            Some(TextSurvey::Carmen(survey)) => {
                carmen::scans(&self.path, survey, &keep, skip_below, sink)?;
                Ok(End::default())
            }
            None => {
                let mut pass = Pass { keep: Some(&keep), skip_below, poses: None };
                let poses = &self.poses;
                let end = self.pass(&mut pass, pose_arrays, &mut |mut s, at| {
                    if let Some(p) = poses.get(s.seq).cloned().flatten() {
                        s.pose = Some(p);
                    }
                    sink(s, at)
                })?;
                Ok(End { stopped: end.stopped })
            }
        }
    }

    /// The topics from the file's index, when it has a usable one.
    fn indexed_topics(&self) -> Result<Option<Vec<TopicInfo>>> {
        match self.format {
            LogFormat::RosBag1 => Ok(rosbag1::indexed_topics(&self.path)),
            #[cfg(feature = "ros2")]
            LogFormat::Mcap | LogFormat::Rosbag2Sqlite => rosbag2::indexed_topics(&self.path, self.format),
            _ => Ok(None),
        }
    }

    /// One pass of the format's reader loop over the whole log.
    fn pass(&self, pass: &mut Pass, pose_arrays: Option<&mut Vec<rosbag1::LoggedPoseArray>>, sink: &mut Sink) -> Result<PassEnd> {
        match self.format {
            LogFormat::RosBag1 => rosbag1::pass(&self.path, pass, pose_arrays, sink),
            #[cfg(feature = "ros2")]
            LogFormat::Mcap | LogFormat::Rosbag2Sqlite => rosbag2::pass(&self.path, self.format, pass, sink),
            #[cfg(not(feature = "ros2"))]
            LogFormat::Mcap | LogFormat::Rosbag2Sqlite => Err(read_error(&self.path, "this build reads no ROS 2 bags (feature ros2)")),
            _ => Err(read_error(&self.path, "text logs have no record pass")),
        }
    }
}

/// ROS 1 writes `scan` and `/scan` for one topic in different tools: compare without the
/// leading slash.
fn same_topic(a: &str, b: &str) -> bool {
    a.trim_start_matches('/') == b.trim_start_matches('/')
}

/// The topic names (as the log spells them) to keep.
fn choose_topics(path: &Path, format: LogFormat, topics: &[TopicInfo], asked: &[String]) -> Result<Vec<String>> {
    let lasers: Vec<&TopicInfo> = topics.iter().filter(|t| t.laser && t.count > 0).collect();
    if asked.is_empty() {
        return Ok(match format {
            LogFormat::Carmen => carmen::default_kinds(&lasers),
            _ => lasers.iter().map(|t| t.name.clone()).collect(),
        });
    }
    let describe = || {
        if topics.is_empty() {
            "it has no messages".to_string()
        } else {
            let all: Vec<String> = topics.iter().map(|t| format!("{} ({} × {})", t.name, t.count, t.kind)).collect();
            format!("it has {}", all.join(", "))
        }
    };
    let mut keep = Vec::new();
    for want in asked {
        match topics.iter().find(|t| same_topic(&t.name, want)) {
            Some(t) if t.laser => keep.push(t.name.clone()),
            Some(t) => return Err(read_error(path, format!("topic {want} holds {} messages, not laser scans; {}", t.kind, describe()))),
            None => return Err(read_error(path, format!("no topic {want}; {}", describe()))),
        }
    }
    Ok(keep)
}

/// Counts messages per topic in first-seen order, for [`Log::topics`].
#[derive(Default)]
pub(crate) struct TopicCounter(Vec<TopicInfo>);

impl TopicCounter {
    pub fn add(&mut self, name: &str, kind: &str, laser: bool) {
        self.add_n(name, kind, laser, 1);
    }
    /// `n` messages at once (a chunk skipped by its index).
    pub fn add_n(&mut self, name: &str, kind: &str, laser: bool, n: usize) {
        match self.0.iter_mut().find(|t| t.name == name) {
            Some(t) => t.count += n,
            None => self.0.push(TopicInfo { name: name.to_string(), kind: kind.to_string(), count: n, laser }),
        }
    }
    /// A topic known from its declaration (a bag's connection), perhaps without messages.
    pub fn declare(&mut self, name: &str, kind: &str, laser: bool) {
        if !self.0.iter().any(|t| t.name == name) {
            self.0.push(TopicInfo { name: name.to_string(), kind: kind.to_string(), count: 0, laser });
        }
    }
    pub fn into_vec(self) -> Vec<TopicInfo> {
        self.0
    }
}
