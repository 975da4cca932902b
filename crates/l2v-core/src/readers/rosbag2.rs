//! ROS 2 bags: a rosbag2 folder (`metadata.yaml` and its storage files) or one storage
//! file, MCAP (`.mcap`, read with the `mcap` crate) or sqlite3 (`.db3`, with `rusqlite`).
//! LaserScan messages are CDR (the ROS 2 serialization); MCAP files converted from ROS 1
//! may hold `ros1`-encoded ones, which are read too.
//!
//! MCAP files are read record by record, one chunk in memory at a time (records parsed by
//! the `mcap` crate, chunks decompressed here, zstd or lz4); where the file has a summary,
//! a chunk whose channels hold nothing the pass decodes is seeked past and its scans
//! counted from its message index records, and the survey takes the topics from the
//! summary's channels and statistics. A file cut short gives every complete record before
//! the cut. sqlite3 bags read only the laser topics' rows (`WHERE topic_id IN …`).

use super::rosmsg::{self, decode_cdr, decode_ros1, PoseMsgKind, TransformMsg};
use super::{read_error, LogFormat, Pass, PassEnd, Sink, TopicCounter, TopicInfo};
use crate::error::Result;
use mcap::records::Record;
use std::collections::{BTreeMap, HashMap};
use std::io::{BufReader, Read, Seek, SeekFrom};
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

/// The reader loop over a rosbag2 folder or storage file (see [`Pass`]); the scans of
/// several files are numbered on.
pub(crate) fn pass(path: &Path, format: LogFormat, pass: &mut Pass, sink: &mut Sink) -> Result<PassEnd> {
    let (format, files) = if path.is_dir() { storage_files(path)? } else { (format, vec![path.to_path_buf()]) };
    let mut st = State { topics: TopicCounter::default(), seq: 0, messages: 0 };
    let mut stopped = None;
    for f in &files {
        let cut = match format {
            LogFormat::Mcap => mcap_pass(f, pass, &mut st, sink)?,
            _ => {
                sqlite_pass(f, pass, &mut st, sink)?;
                None
            }
        };
        if let Some(c) = cut {
            stopped = Some(format!("{}: {c}", f.display()));
            break;
        }
    }
    Ok(PassEnd { topics: st.topics.into_vec(), host: None, stopped })
}

/// The topics from the files' indexes: an MCAP summary's channels and statistics, an
/// sqlite3 bag's topics table and counts; None when an MCAP file has no summary.
pub(crate) fn indexed_topics(path: &Path, format: LogFormat) -> Result<Option<Vec<TopicInfo>>> {
    let (format, files) = if path.is_dir() { storage_files(path)? } else { (format, vec![path.to_path_buf()]) };
    let mut topics = TopicCounter::default();
    for f in &files {
        if format == LogFormat::Mcap {
            let Some(sum) = Summary::read(f) else { return Ok(None) };
            let Some(counts) = &sum.counts else { return Ok(None) };
            for (id, ch) in &sum.channels {
                let n = counts.get(id).copied().unwrap_or(0) as usize;
                if n > 0 {
                    let kind = sum.schemas.get(&ch.schema_id).cloned().unwrap_or_default();
                    let laser = rosmsg::is_ros2_type(&kind);
                    topics.add_n(&ch.topic, &kind, laser, n);
                }
            }
        } else {
            let mut st = State { topics, seq: 0, messages: 0 };
            sqlite_pass(f, &mut Pass::survey(), &mut st, &mut |_, _| Ok(()))?;
            topics = st.topics;
        }
    }
    Ok(Some(topics.into_vec()))
}

/// What a pass over several files carries from one to the next.
struct State {
    topics: TopicCounter,
    /// The next laser scan's seq.
    seq: usize,
    /// Messages seen (for errors).
    messages: usize,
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

const MCAP_MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_DATA_END: u8 = 0x0F;
/// Bounds what one chunk may claim uncompressed, so a corrupt size cannot make us
/// allocate without limit.
const MAX_CHUNK: u64 = 1 << 32;

struct ChannelInfo {
    topic: String,
    encoding: String,
    schema_id: u16,
}

/// An MCAP file's summary section: schemas, channels, per-channel message counts, and for
/// each chunk (by file offset) where its message index records are, by channel.
#[derive(Default)]
struct Summary {
    schemas: HashMap<u16, String>,
    channels: BTreeMap<u16, ChannelInfo>,
    counts: Option<BTreeMap<u16, u64>>,
    chunks: HashMap<u64, BTreeMap<u16, u64>>,
}

impl Summary {
    /// None when the file has no summary (an unindexed or truncated file) or it does not
    /// parse.
    fn read(path: &Path) -> Option<Summary> {
        let mut f = std::fs::File::open(path).ok()?;
        let len = f.metadata().ok()?.len();
        // Footer record (1 + 8 + 20 bytes) and the closing magic.
        if len < 8 + 29 + 8 {
            return None;
        }
        f.seek(SeekFrom::Start(len - 37)).ok()?;
        let mut tail = [0u8; 37];
        f.read_exact(&mut tail).ok()?;
        if &tail[29..] != MCAP_MAGIC || tail[0] != OP_FOOTER {
            return None;
        }
        let summary_start = u64::from_le_bytes(tail[9..17].try_into().expect("8"));
        if summary_start == 0 || summary_start >= len - 37 {
            return None;
        }
        f.seek(SeekFrom::Start(summary_start)).ok()?;
        let mut buf = vec![0u8; (len - 37 - summary_start) as usize];
        f.read_exact(&mut buf).ok()?;
        let mut sum = Summary::default();
        let mut i = 0usize;
        while i < buf.len() {
            let op = buf[i];
            let n = u64::from_le_bytes(buf.get(i + 1..i + 9)?.try_into().expect("8")) as usize;
            let body = buf.get(i + 9..(i + 9).checked_add(n)?)?;
            match mcap::parse_record(op, body).ok()? {
                Record::Schema { header, .. } => {
                    sum.schemas.insert(header.id, header.name);
                }
                Record::Channel(c) => {
                    sum.channels.insert(c.id, ChannelInfo { topic: c.topic, encoding: c.message_encoding, schema_id: c.schema_id });
                }
                Record::ChunkIndex(c) => {
                    sum.chunks.insert(c.chunk_start_offset, c.message_index_offsets);
                }
                Record::Statistics(s) => sum.counts = Some(s.channel_message_counts),
                _ => {}
            }
            i += 9 + n;
        }
        Some(sum)
    }
}

/// The header of a chunk record's body, and where its records start.
struct ChunkHead {
    uncompressed_size: u64,
    compression: String,
    records_at: usize,
    records_len: u64,
}

fn chunk_head(b: &[u8]) -> Option<ChunkHead> {
    let u64_at = |i: usize| b.get(i..i + 8).map(|x| u64::from_le_bytes(x.try_into().expect("8")));
    let uncompressed_size = u64_at(16)?;
    let clen = u32::from_le_bytes(b.get(28..32)?.try_into().expect("4")) as usize;
    let compression = String::from_utf8_lossy(b.get(32..32 + clen)?).into_owned();
    let records_len = u64_at(32 + clen)?;
    Some(ChunkHead { uncompressed_size, compression, records_at: 40 + clen, records_len })
}

/// A chunk's records, uncompressed. `cut`: the file ends inside the chunk, so what
/// decompresses before the cut is returned.
fn mcap_decompress(h: &ChunkHead, data: &[u8], cut: bool) -> std::result::Result<Vec<u8>, String> {
    if h.uncompressed_size > MAX_CHUNK {
        return Err(format!("chunk claims {} bytes uncompressed", h.uncompressed_size));
    }
    let size = h.uncompressed_size as usize;
    let mut out = Vec::with_capacity(size.min(64 << 20));
    let r = match h.compression.as_str() {
        "" => {
            out.extend_from_slice(data);
            Ok(data.len())
        }
        "zstd" => match zstd::stream::read::Decoder::new(data) {
            Ok(d) => d.take(size as u64 + 1).read_to_end(&mut out),
            Err(e) => Err(e),
        },
        "lz4" => lz4_flex::frame::FrameDecoder::new(data).take(size as u64 + 1).read_to_end(&mut out),
        other => return Err(format!("unknown chunk compression \"{other}\"")),
    };
    if cut {
        return Ok(out);
    }
    r.map_err(|e| format!("{} chunk data is corrupt: {e}", h.compression))?;
    if out.len() != size {
        return Err(format!("chunk holds {} bytes uncompressed, its header says {size}", out.len()));
    }
    Ok(out)
}

/// One MCAP file's part of a pass: its records in file order, chunks decompressed one at
/// a time; a chunk whose channels (from the summary's chunk index) hold nothing the pass
/// decodes is seeked past, its scans counted from its message index records. Returns
/// where the file was cut, if it was.
fn mcap_pass(path: &Path, pass: &mut Pass, st: &mut State, sink: &mut Sink) -> Result<Option<String>> {
    let file = std::fs::File::open(path).map_err(|e| read_error(path, e.to_string()))?;
    let len = file.metadata().map_err(|e| read_error(path, e.to_string()))?.len();
    let mut r = BufReader::with_capacity(1 << 20, file);
    let mut magic = [0u8; 8];
    if r.read_exact(&mut magic).is_err() || &magic != MCAP_MAGIC {
        return Err(read_error(path, "MCAP: not an MCAP file (bad magic)"));
    }
    let summary = Summary::read(path);
    // Message index records are read through a handle of their own, so the main reader's
    // buffer is not refilled around each skipped chunk.
    let mut index_file = std::fs::File::open(path).map_err(|e| read_error(path, e.to_string()))?;
    let mut f = McapFile { path, schemas: HashMap::new(), channels: HashMap::new(), pass, st, sink, pos: 8 };
    if let Some(s) = &summary {
        for (id, ch) in &s.channels {
            f.channels.insert(*id, (ch.topic.clone(), ch.encoding.clone(), ch.schema_id));
        }
        f.schemas.extend(s.schemas.iter().map(|(k, v)| (*k, v.clone())));
    }
    let mut pos = 8u64;
    loop {
        f.pos = pos;
        if pos == len {
            return Ok(Some(format!("the file ends at byte {len} without its footer: every complete record before was read (the MCAP file is truncated)")));
        }
        let mut head = [0u8; 9];
        if len - pos < 9 {
            return Ok(Some(format!("the file ends at byte {len}, inside the record at byte {pos}: stopped there (the MCAP file is truncated)")));
        }
        r.read_exact(&mut head).map_err(|e| read_error(path, format!("MCAP, byte {pos}: {e}")))?;
        let op = head[0];
        let n = u64::from_le_bytes(head[1..].try_into().expect("8"));
        let body_at = pos + 9;
        if n > len - body_at {
            let mut what = String::new();
            if op == OP_CHUNK {
                // A chunk cut short: its complete records are read.
                let mut b = Vec::new();
                r.read_to_end(&mut b).map_err(|e| read_error(path, format!("MCAP, byte {body_at}: {e}")))?;
                if let Some(h) = chunk_head(&b) {
                    let data = &b[h.records_at.min(b.len())..];
                    let plain = mcap_decompress(&h, data, true).unwrap_or_default();
                    let k = f.records(&plain, pos, true)?;
                    what = format!(" after its first {k} complete records");
                }
            }
            let kind = if op == OP_CHUNK { "chunk" } else { "record" };
            return Ok(Some(format!("the file ends at byte {len}, inside the {kind} at byte {pos}: stopped there{what} (the MCAP file is truncated)")));
        }
        match op {
            OP_CHUNK => {
                let skip = summary.as_ref().and_then(|s| s.chunks.get(&pos)).is_some_and(|ix| f.skip_by_index(ix, &mut index_file));
                if skip {
                    r.seek(SeekFrom::Start(pos + 9 + n)).map_err(|e| read_error(path, format!("MCAP, byte {pos}: {e}")))?;
                } else {
                    let mut b = vec![0u8; n as usize];
                    r.read_exact(&mut b).map_err(|e| read_error(path, format!("MCAP, byte {body_at}: {e}")))?;
                    let bad = |m: String| read_error(path, format!("MCAP chunk at byte {pos}: {m}"));
                    let h = chunk_head(&b).ok_or_else(|| bad("header cut short".into()))?;
                    let data = b.get(h.records_at..(h.records_at as u64).saturating_add(h.records_len) as usize).ok_or_else(|| bad("records run past the chunk".into()))?;
                    let plain = mcap_decompress(&h, data, false).map_err(bad)?;
                    f.records(&plain, pos, false)?;
                }
            }
            OP_SCHEMA | OP_CHANNEL | OP_MESSAGE => {
                let mut b = vec![0u8; n as usize];
                r.read_exact(&mut b).map_err(|e| read_error(path, format!("MCAP, byte {body_at}: {e}")))?;
                f.record(op, &b, &format!("record at byte {pos}"))?;
            }
            OP_DATA_END | OP_FOOTER => return Ok(None),
            _ => {
                r.seek_relative(n as i64).map_err(|e| read_error(path, format!("MCAP, byte {pos}: {e}")))?;
            }
        }
        pos = body_at + n;
    }
}

struct McapFile<'a, 'p, 's> {
    path: &'a Path,
    schemas: HashMap<u16, String>,
    /// id → (topic, message encoding, schema id)
    channels: HashMap<u16, (String, String, u16)>,
    pass: &'a mut Pass<'p>,
    st: &'a mut State,
    sink: &'a mut Sink<'s>,
    pos: u64,
}

impl McapFile<'_, '_, '_> {
    /// The records of a chunk. `salvage`: a cut record ends them (returned: how many
    /// complete records) instead of being an error.
    fn records(&mut self, buf: &[u8], chunk_at: u64, salvage: bool) -> Result<usize> {
        let (mut i, mut k) = (0usize, 0usize);
        while i < buf.len() {
            let n = buf.get(i + 1..i + 9).map(|b| u64::from_le_bytes(b.try_into().expect("8")) as usize);
            let body = n.and_then(|n| buf.get(i + 9..(i + 9).checked_add(n)?));
            let Some(body) = body else {
                if salvage {
                    return Ok(k);
                }
                return Err(read_error(self.path, format!("MCAP chunk at byte {chunk_at}: record at byte {i} of its data runs past the chunk")));
            };
            self.record(buf[i], body, &format!("record at byte {i} of the chunk at byte {chunk_at}"))?;
            i += 9 + body.len();
            k += 1;
        }
        Ok(k)
    }

    fn record(&mut self, op: u8, body: &[u8], at: &str) -> Result<()> {
        let path = self.path;
        let rec = mcap::parse_record(op, body).map_err(|e| read_error(path, format!("MCAP {at}: {e}")))?;
        match rec {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name);
            }
            Record::Channel(c) => {
                self.channels.insert(c.id, (c.topic, c.message_encoding, c.schema_id));
            }
            Record::Message { header, data } => {
                let i = self.st.messages;
                self.st.messages += 1;
                let (topic, enc, schema) = self
                    .channels
                    .get(&header.channel_id)
                    .ok_or_else(|| read_error(path, format!("MCAP message {i} ({at}): channel {} was never declared", header.channel_id)))?;
                let kind = self.schemas.get(schema).map(String::as_str).unwrap_or("");
                let laser = rosmsg::is_ros2_type(kind);
                self.st.topics.add(topic, kind, laser);
                let recv = Some(header.log_time as f64 * 1e-9);
                if let Some(pk) = rosmsg::pose_msg_kind(kind, None) {
                    if let Some(poses) = self.pass.poses.as_deref_mut() {
                        let m = decode_pose(pk, enc, &data)
                            .map_err(|e| read_error(path, format!("MCAP message {i} (sequence {}) on {topic}: {kind}: {e}", header.sequence)))?;
                        poses.add(topic, pk, m, recv);
                    }
                    return Ok(());
                }
                if !laser {
                    return Ok(());
                }
                let seq = self.st.seq;
                self.st.seq += 1;
                if let Some(p) = self.pass.poses.as_deref_mut() {
                    p.scan(recv);
                }
                if !self.pass.wants(topic, seq) {
                    return Ok(());
                }
                let s = decode(enc, &data)
                    .and_then(|m| m.into_logged(seq, topic, recv))
                    .map_err(|e| read_error(path, format!("MCAP message {i} (sequence {}) on {topic}: {e}", header.sequence)))?;
                (self.sink)(s, self.pos)?;
            }
            _ => {}
        }
        Ok(())
    }

    /// Whether the chunk (its message index records by channel) holds nothing this pass
    /// decodes; if so its messages are counted from the index and true is returned.
    fn skip_by_index(&mut self, ix: &BTreeMap<u16, u64>, index_file: &mut std::fs::File) -> bool {
        let mut counts = Vec::new();
        let mut seq = self.st.seq;
        for (&id, &at) in ix {
            let Some((topic, _, schema)) = self.channels.get(&id) else { return false };
            let kind = self.schemas.get(schema).cloned().unwrap_or_default();
            let laser = rosmsg::is_ros2_type(&kind);
            if rosmsg::pose_msg_kind(&kind, None).is_some() && self.pass.poses.is_some() {
                return false;
            }
            // A message index record: opcode, length, channel id (u16), entries' byte
            // length (u32), entries of 16 bytes.
            let mut h = [0u8; 15];
            if index_file.seek(SeekFrom::Start(at)).is_err() || index_file.read_exact(&mut h).is_err() || h[0] != 0x07 || u16::from_le_bytes([h[9], h[10]]) != id {
                return false;
            }
            let n = u32::from_le_bytes(h[11..15].try_into().expect("4")) as usize / 16;
            if laser && (self.pass.wants_any(topic, seq, n) || self.pass.poses.is_some()) {
                return false;
            }
            if laser {
                seq += n;
            }
            counts.push((topic.clone(), kind, laser, n));
        }
        for (topic, kind, laser, n) in counts {
            self.st.topics.add_n(&topic, &kind, laser, n);
            self.st.messages += n;
        }
        self.st.seq = seq;
        true
    }
}

fn sqlite_pass(path: &Path, pass: &mut Pass, st: &mut State, sink: &mut Sink) -> Result<()> {
    use rusqlite::{Connection, OpenFlags};
    let e = |e: rusqlite::Error| read_error(path, format!("sqlite3: {e}"));
    // immutable=1: read-only media (the shared data) cannot hold SQLite's lock files.
    let uri = format!("file:{}?immutable=1", path.display());
    let db = Connection::open_with_flags(uri, OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_URI | OpenFlags::SQLITE_OPEN_NO_MUTEX).map_err(e)?;
    let mut by_id = HashMap::new();
    {
        let mut q = db.prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id").map_err(e)?;
        let rows = q.query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?, r.get::<_, String>(2)?, r.get::<_, String>(3)?))).map_err(e)?;
        for row in rows {
            let (id, name, kind, ser) = row.map_err(e)?;
            let laser = rosmsg::is_ros2_type(&kind);
            st.topics.declare(&name, &kind, laser);
            by_id.insert(id, (name, kind, ser, laser));
        }
    }
    // Counts of every topic, from the table, without reading a message's data.
    {
        let mut q = db.prepare("SELECT topic_id, count(*) FROM messages GROUP BY topic_id ORDER BY topic_id").map_err(e)?;
        let mut rows = q.query([]).map_err(e)?;
        while let Some(r) = rows.next().map_err(e)? {
            let (topic_id, n): (i64, i64) = (r.get(0).map_err(e)?, r.get(1).map_err(e)?);
            let (name, kind, _, laser) =
                by_id.get(&topic_id).ok_or_else(|| read_error(path, format!("sqlite3: messages name topic id {topic_id}, which is not in the topics table")))?;
            st.topics.add_n(name, kind, *laser, n as usize);
        }
    }
    if pass.keep.is_some_and(|k| k.is_empty()) && pass.poses.is_none() {
        return Ok(()); // the survey: counts only
    }
    // Only the laser topics (and, for the pose pass, the pose topics) are read: seq counts
    // every laser topic's messages in (timestamp, id) order, as the bag plays them.
    let ids: Vec<String> = by_id
        .iter()
        .filter(|(_, (_, kind, _, laser))| *laser || (pass.poses.is_some() && rosmsg::pose_msg_kind(kind, None).is_some()))
        .map(|(id, _)| id.to_string())
        .collect();
    if ids.is_empty() {
        return Ok(());
    }
    let sql = format!("SELECT id, topic_id, timestamp, data FROM messages WHERE topic_id IN ({}) ORDER BY timestamp, id", ids.join(", "));
    let mut q = db.prepare(&sql).map_err(e)?;
    let mut rows = q.query([]).map_err(e)?;
    while let Some(r) = rows.next().map_err(e)? {
        let (id, topic_id, stamp): (i64, i64, i64) = (r.get(0).map_err(e)?, r.get(1).map_err(e)?, r.get(2).map_err(e)?);
        let (name, kind, ser, laser) = &by_id[&topic_id];
        let recv = Some(stamp as f64 * 1e-9);
        let blob = |r: &rusqlite::Row| -> Result<Vec<u8>> {
            Ok(r.get_ref(3).map_err(e)?.as_blob().map_err(|x| read_error(path, format!("sqlite3: message id {id}: {x}")))?.to_vec())
        };
        if let Some(pk) = rosmsg::pose_msg_kind(kind, None) {
            if let Some(poses) = pass.poses.as_deref_mut() {
                let m = decode_pose(pk, ser, &blob(r)?).map_err(|x| read_error(path, format!("sqlite3 message id {id} on {name}: {kind}: {x}")))?;
                poses.add(name, pk, m, recv);
            }
            continue;
        }
        if !*laser {
            continue;
        }
        let seq = st.seq;
        st.seq += 1;
        if let Some(p) = pass.poses.as_deref_mut() {
            p.scan(recv);
        }
        if !pass.wants(name, seq) {
            continue;
        }
        let s = decode(ser, &blob(r)?)
            .and_then(|m| m.into_logged(seq, name, recv))
            .map_err(|x| read_error(path, format!("sqlite3 message id {id} on {name}: {x}")))?;
        sink(s, 0)?;
    }
    Ok(())
}
