//! ROS 2 bags: a rosbag2 folder (`metadata.yaml` and its storage files) or one storage
//! file, MCAP (`.mcap`, read with the `mcap` crate) or sqlite3 (`.db3`, with `rusqlite`).
//! LaserScan messages are CDR (the ROS 2 serialization); MCAP files converted from ROS 1
//! may hold `ros1`-encoded ones, which are read too.

use super::poses::PoseTracker;
use super::rosmsg::{self, decode_cdr, decode_ros1, PoseMsgKind, TransformMsg};
use super::{read_error, Log, LogFormat, TopicCounter};
use crate::error::Result;
use std::path::{Path, PathBuf};

/// A rosbag2 folder's storage format and files, in order: those `metadata.yaml` lists
/// under `relative_file_paths`, else every `.mcap`/`.db3` in it by name.
pub fn storage_files(dir: &Path) -> Result<(LogFormat, Vec<PathBuf>)> {
    let mut files = Vec::new();
    if let Ok(meta) = std::fs::read_to_string(dir.join("metadata.yaml")) {
        // A two-line YAML pattern, not a YAML parser: rosbag2 writes this key the same way
        // in every version.
        let mut in_list = false;
        for line in meta.lines() {
            let t = line.trim();
            if t == "relative_file_paths:" {
                in_list = true;
            } else if in_list {
                match t.strip_prefix("- ") {
                    Some(f) => files.push(dir.join(f.trim().trim_matches(|c| c == '"' || c == '\''))),
                    None => in_list = false,
                }
            }
        }
    }
    if files.is_empty() {
        let rd = std::fs::read_dir(dir).map_err(|e| read_error(dir, e.to_string()))?;
        files = rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| matches!(p.extension().and_then(|e| e.to_str()), Some("mcap" | "db3"))).collect();
        files.sort();
    }
    if files.is_empty() {
        return Err(read_error(dir, "is a folder without a rosbag2 storage file (.mcap or .db3)"));
    }
    let format = |p: &Path| match p.extension().and_then(|e| e.to_str()) {
        Some("mcap") => Ok(LogFormat::Mcap),
        Some("db3") => Ok(LogFormat::Rosbag2Sqlite),
        _ => Err(read_error(p, "rosbag2 storage file is neither .mcap nor .db3 (compressed bags are not read; decompress with `ros2 bag decompress`)")),
    };
    let f = format(&files[0])?;
    for p in &files {
        if format(p)? != f {
            return Err(read_error(dir, "mixes MCAP and sqlite3 storage files"));
        }
        if !p.is_file() {
            return Err(read_error(p, "listed in metadata.yaml but missing"));
        }
    }
    Ok((f, files))
}

/// Reads a rosbag2 folder or storage file; the scans of several files are numbered on.
pub fn read(path: &Path, format: LogFormat) -> Result<Log> {
    let (format, files) = if path.is_dir() { storage_files(path)? } else { (format, vec![path.to_path_buf()]) };
    let mut log = Log { format, scans: Vec::new(), topics: Vec::new(), host: None, pose_source: None };
    let mut topics = TopicCounter::default();
    let mut poses = PoseTracker::default();
    for f in &files {
        match format {
            LogFormat::Mcap => read_mcap(f, &mut log, &mut topics, &mut poses)?,
            _ => read_sqlite(f, &mut log, &mut topics, &mut poses)?,
        }
    }
    log.topics = topics.into_vec();
    log.pose_source = poses.apply(&mut log.scans);
    Ok(log)
}

fn decode(encoding: &str, data: &[u8]) -> std::result::Result<rosmsg::LaserScanMsg, String> {
    match encoding {
        "cdr" => decode_cdr(data),
        "ros1" => decode_ros1(data),
        other => Err(format!("message encoding \"{other}\" is neither cdr nor ros1")),
    }
}

/// An Odometry or TFMessage, in either encoding, as transforms.
fn decode_pose(kind: PoseMsgKind, encoding: &str, data: &[u8]) -> std::result::Result<Vec<TransformMsg>, String> {
    let ros1 = match encoding {
        "cdr" => false,
        "ros1" => true,
        other => return Err(format!("message encoding \"{other}\" is neither cdr nor ros1")),
    };
    match kind {
        PoseMsgKind::Odometry => rosmsg::decode_odometry(data, ros1).map(|m| vec![m]),
        PoseMsgKind::Tf => rosmsg::decode_tf(data, ros1),
    }
}

fn read_mcap(path: &Path, log: &mut Log, topics: &mut TopicCounter, poses: &mut PoseTracker) -> Result<()> {
    let buf = std::fs::read(path).map_err(|e| read_error(path, e.to_string()))?;
    let stream = mcap::MessageStream::new(&buf).map_err(|e| read_error(path, format!("MCAP: {e}")))?;
    for (i, msg) in stream.enumerate() {
        let msg = msg.map_err(|e| read_error(path, format!("MCAP, after {i} messages: {e}")))?;
        let ch = &msg.channel;
        let kind = ch.schema.as_ref().map(|s| s.name.as_str()).unwrap_or("");
        let laser = rosmsg::is_ros2_type(kind);
        topics.add(&ch.topic, kind, laser);
        let recv = Some(msg.log_time as f64 * 1e-9);
        if let Some(pk) = rosmsg::pose_msg_kind(kind, None) {
            let m = decode_pose(pk, &ch.message_encoding, &msg.data)
                .map_err(|e| read_error(path, format!("MCAP message {i} (sequence {}) on {}: {kind}: {e}", msg.sequence, ch.topic)))?;
            poses.add(&ch.topic, pk, m, recv);
            continue;
        }
        if !laser {
            continue;
        }
        poses.scan(recv);
        let seq = log.scans.len();
        let s = decode(&ch.message_encoding, &msg.data)
            .and_then(|m| m.into_logged(seq, &ch.topic, Some(msg.log_time as f64 * 1e-9)))
            .map_err(|e| read_error(path, format!("MCAP message {i} (sequence {}) on {}: {e}", msg.sequence, ch.topic)))?;
        log.scans.push(s);
    }
    Ok(())
}

fn read_sqlite(path: &Path, log: &mut Log, topics: &mut TopicCounter, poses: &mut PoseTracker) -> Result<()> {
    use rusqlite::{Connection, OpenFlags};
    let e = |e: rusqlite::Error| read_error(path, format!("sqlite3: {e}"));
    // immutable=1: read-only media (the shared data) cannot hold SQLite's lock files.
    let uri = format!("file:{}?immutable=1", path.display());
    let db = Connection::open_with_flags(uri, OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_URI | OpenFlags::SQLITE_OPEN_NO_MUTEX).map_err(e)?;
    let mut by_id = std::collections::HashMap::new();
    {
        let mut st = db.prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id").map_err(e)?;
        let rows = st.query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?, r.get::<_, String>(2)?, r.get::<_, String>(3)?))).map_err(e)?;
        for row in rows {
            let (id, name, kind, ser) = row.map_err(e)?;
            let laser = rosmsg::is_ros2_type(&kind);
            topics.declare(&name, &kind, laser);
            by_id.insert(id, (name, kind, ser, laser));
        }
    }
    let mut st = db.prepare("SELECT id, topic_id, timestamp, data FROM messages ORDER BY timestamp, id").map_err(e)?;
    let mut rows = st.query([]).map_err(e)?;
    while let Some(r) = rows.next().map_err(e)? {
        let (id, topic_id, stamp): (i64, i64, i64) = (r.get(0).map_err(e)?, r.get(1).map_err(e)?, r.get(2).map_err(e)?);
        let (name, kind, ser, laser) =
            by_id.get(&topic_id).ok_or_else(|| read_error(path, format!("sqlite3: message id {id} names topic id {topic_id}, which is not in the topics table")))?;
        topics.add(name, kind, *laser);
        let pose = rosmsg::pose_msg_kind(kind, None);
        if !*laser && pose.is_none() {
            continue;
        }
        let data = r.get_ref(3).map_err(e)?.as_blob().map_err(|x| read_error(path, format!("sqlite3: message id {id}: {x}")))?;
        let recv = Some(stamp as f64 * 1e-9);
        if let Some(pk) = pose {
            let m = decode_pose(pk, ser, data).map_err(|x| read_error(path, format!("sqlite3 message id {id} on {name}: {kind}: {x}")))?;
            poses.add(name, pk, m, recv);
            continue;
        }
        poses.scan(recv);
        let seq = log.scans.len();
        let s = decode(ser, data)
            .and_then(|m| m.into_logged(seq, name, Some(stamp as f64 * 1e-9)))
            .map_err(|x| read_error(path, format!("sqlite3 message id {id} on {name}: {x}")))?;
        log.scans.push(s);
    }
    Ok(())
}
