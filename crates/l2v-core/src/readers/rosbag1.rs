//! ROS 1 bags: format 2.0 (`#ROSBAG V2.0`) and the legacy 1.2 (`#ROSRECORD V1.2`).
//!
//! Both are a magic line and then records `u32 header_len, header, u32 data_len, data`,
//! the header a list of `u32 len, name=value` fields with `op` the record kind.
//!
//! - 2.0: a bag header (op 3), then chunks (op 5, compression `none`, `bz2` or `lz4`) each
//!   holding connection (op 7) and message (op 2) records, each chunk followed by index
//!   data (op 4); at the end connections again and chunk infos (op 6).
//! - 1.2: a file header (op 3), then message definitions (op 1) and messages (op 2) that
//!   name their topic and type themselves, and an index at the end (op 4).
//!
//! The reader loop ([`pass`]) goes through the file in order, one chunk in memory at a time.
//! Where the bag has a usable index (connections and chunk infos at `index_pos`), a chunk
//! whose connections hold nothing the pass decodes is seeked past, its scans counted from
//! its chunk info, without reading or decompressing it; the survey takes the topics from the
//! index alone. An unindexed bag (a recording that was killed) reads chunk by chunk, and so
//! does a bag whose index data records carry a wrong data length (the shared
//! `laser_scan_matcher_demo.bag`, 20 bytes an entry claimed for the 12 there are): there the
//! length is taken from the entry count when `data_len` does not land on a record. A bag cut
//! short gives every complete record before the cut (of a cut chunk, those that decompress).
//! Messages come out in file order.
//!
//! [`read_with_pose_arrays`] also decodes `geometry_msgs/PoseArray` messages (the labels of
//! labelled bags, e.g. leg positions); [`read`] leaves them alone, so a bad label message
//! never stops the scans from being read.

use super::rosmsg::{self, decode_pose_array_ros1, decode_ros1, PoseArrayMsg, PoseMsgKind};
use super::{read_error, Log, LogFormat, Pass, PassEnd, Sink, TopicCounter, TopicInfo};
use crate::error::Result;
use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::Path;

const OP_MSG_DEF: u8 = 0x01;
const OP_MSG_DATA: u8 = 0x02;
const OP_CHUNK: u8 = 0x05;
const OP_INDEX_DATA: u8 = 0x04;
const OP_BAG_HEADER: u8 = 0x03;
const OP_CONNECTION: u8 = 0x07;
const OP_CHUNK_INFO: u8 = 0x06;

/// Bounds what one header may claim, so a corrupt length cannot make us allocate gigabytes.
const MAX_HEADER: u32 = 1 << 24;

struct Header(Vec<(String, Vec<u8>)>);

impl Header {
    fn parse(b: &[u8]) -> std::result::Result<Header, String> {
        let mut fields = Vec::new();
        let mut i = 0usize;
        while i < b.len() {
            let len = b.get(i..i + 4).ok_or("header field length cut short")?;
            let len = u32::from_le_bytes(len.try_into().expect("4 bytes")) as usize;
            i += 4;
            let f = b.get(i..i.saturating_add(len)).ok_or_else(|| format!("header field of {len} bytes runs past the header ({} bytes)", b.len()))?;
            i += len;
            let eq = f.iter().position(|&c| c == b'=').ok_or("header field without '='")?;
            fields.push((String::from_utf8_lossy(&f[..eq]).into_owned(), f[eq + 1..].to_vec()));
        }
        Ok(Header(fields))
    }
    fn get(&self, name: &str) -> Option<&[u8]> {
        self.0.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_slice())
    }
    fn op(&self) -> std::result::Result<u8, String> {
        match self.get("op") {
            Some([op]) => Ok(*op),
            Some(v) => Err(format!("op field of {} bytes", v.len())),
            None => Err("header has no op field".into()),
        }
    }
    fn u32(&self, name: &str) -> std::result::Result<u32, String> {
        match self.get(name) {
            Some(v) if v.len() == 4 => Ok(u32::from_le_bytes(v.try_into().expect("4 bytes"))),
            Some(v) => Err(format!("field {name} has {} bytes, not 4", v.len())),
            None => Err(format!("no field {name}")),
        }
    }
    fn string(&self, name: &str) -> std::result::Result<String, String> {
        self.get(name).map(|v| String::from_utf8_lossy(v).into_owned()).ok_or_else(|| format!("no field {name}"))
    }
    fn u64(&self, name: &str) -> std::result::Result<u64, String> {
        match self.get(name) {
            Some(v) if v.len() == 8 => Ok(u64::from_le_bytes(v.try_into().expect("8 bytes"))),
            Some(v) => Err(format!("field {name} has {} bytes, not 8", v.len())),
            None => Err(format!("no field {name}")),
        }
    }
    /// A `time` field (u32 sec, u32 nsec) as seconds.
    fn time(&self, name: &str) -> Option<f64> {
        let v = self.get(name).filter(|v| v.len() == 8)?;
        let sec = u32::from_le_bytes(v[..4].try_into().expect("4"));
        let nsec = u32::from_le_bytes(v[4..].try_into().expect("4"));
        Some(sec as f64 + nsec as f64 * 1e-9)
    }
}

#[derive(Clone)]
struct Connection {
    topic: String,
    kind: String,
    laser: bool,
    pose: Option<PoseMsgKind>,
}

impl Connection {
    /// From a connection record (op 7): its header and data (the connection header).
    fn parse(h: &Header, data: &[u8]) -> std::result::Result<(u32, Connection), String> {
        let conn = h.u32("conn").map_err(|e| format!("connection record: {e}"))?;
        let topic = h.string("topic").map_err(|e| format!("connection record: {e}"))?;
        // The data is the connection header (type, md5sum, message_definition, …).
        let ch = Header::parse(data).map_err(|e| format!("connection {conn} ({topic}): {e}"))?;
        let kind = ch.string("type").unwrap_or_default();
        let laser = kind == rosmsg::ROS1_TYPE || ch.get("md5sum") == Some(rosmsg::ROS1_MD5.as_bytes());
        let pose = rosmsg::pose_msg_kind(&kind, ch.get("md5sum"));
        Ok((conn, Connection { topic, kind, laser, pose }))
    }
}

/// A `geometry_msgs/PoseArray` message of a bag, with its topic and bag receive time.
#[derive(Clone, Debug)]
pub struct LoggedPoseArray {
    pub topic: String,
    /// Seconds: the bag's receive time of the message, when the record has one.
    pub time: Option<f64>,
    pub msg: PoseArrayMsg,
    /// The laser scan (index into [`Log::scans`]) whose bag receive time is closest to
    /// `time`: labelled bags stamp labels only at receive time (the leg_tracker bags'
    /// headers are zero, their scans' header stamps a year older than the recording).
    pub nearest_scan: Option<usize>,
}

/// A v2.0 bag's index (the records at `index_pos`): its connections in order and, per
/// chunk (by file position), how many messages each connection has there.
struct Index {
    conns: Vec<(u32, Connection)>,
    chunks: HashMap<u64, Vec<(u32, u32)>>,
}

/// The bag's index, when it has a usable one: None for a 1.2 bag, an unindexed bag (a
/// recording that was killed: `index_pos` 0), a truncated one (`index_pos` past the end),
/// or an index that does not parse or does not hold the counts the bag header says.
fn read_index(path: &Path) -> Option<Index> {
    let f = std::fs::File::open(path).ok()?;
    let len = f.metadata().ok()?.len();
    let mut r = BufReader::with_capacity(1 << 16, f);
    let mut magic = [0u8; 13];
    r.read_exact(&mut magic).ok()?;
    if &magic != b"#ROSBAG V2.0\n" {
        return None;
    }
    let mut recs = Records { r, pos: 13, len };
    let Ok(Next::Record(head)) = recs.next(path) else { return None };
    if head.header.op() != Ok(OP_BAG_HEADER) {
        return None;
    }
    let index_pos = head.header.u64("index_pos").ok()?;
    let (conn_count, chunk_count) = (head.header.u32("conn_count").ok()?, head.header.u32("chunk_count").ok()?);
    if index_pos <= recs.pos || index_pos >= len {
        return None;
    }
    recs.r.seek(SeekFrom::Start(index_pos)).ok()?;
    recs.pos = index_pos;
    let mut index = Index { conns: Vec::new(), chunks: HashMap::new() };
    loop {
        let rec = match recs.next(path).ok()? {
            Next::Record(r) => r,
            Next::End => break,
            Next::Cut { .. } => return None,
        };
        let data = recs.data(rec.data_len, path).ok()?;
        match rec.header.op().ok()? {
            OP_CONNECTION => index.conns.push(Connection::parse(&rec.header, &data).ok()?),
            OP_CHUNK_INFO => {
                if rec.header.u32("ver") != Ok(1) {
                    return None;
                }
                let pos = rec.header.u64("chunk_pos").ok()?;
                let n = rec.header.u32("count").ok()? as usize;
                if data.len() != 8 * n {
                    return None;
                }
                let counts = data.chunks_exact(8).map(|c| (u32::from_le_bytes(c[..4].try_into().expect("4")), u32::from_le_bytes(c[4..].try_into().expect("4")))).collect();
                index.chunks.insert(pos, counts);
            }
            _ => return None,
        }
    }
    let known = |c: &u32| index.conns.iter().any(|(id, _)| id == c);
    let consistent = index.conns.len() == conn_count as usize
        && index.chunks.len() == chunk_count as usize
        && index.chunks.values().flatten().all(|(c, _)| known(c));
    consistent.then_some(index)
}

/// The topics of an indexed bag, from its index alone (connections in the order their
/// first chunk comes in the file, as a pass over the file declares them).
pub(crate) fn indexed_topics(path: &Path) -> Option<Vec<TopicInfo>> {
    let index = read_index(path)?;
    let mut chunks: Vec<(&u64, &Vec<(u32, u32)>)> = index.chunks.iter().collect();
    chunks.sort_by_key(|(pos, _)| **pos);
    let conn = |id: u32| index.conns.iter().find(|(c, _)| *c == id).map(|(_, c)| c).expect("checked in read_index");
    let mut topics = TopicCounter::default();
    for (_, counts) in &chunks {
        for &(id, _) in counts.iter() {
            let c = conn(id);
            topics.declare(&c.topic, &c.kind, c.laser);
        }
    }
    for (_, c) in &index.conns {
        topics.declare(&c.topic, &c.kind, c.laser);
    }
    for (_, counts) in &chunks {
        for &(id, n) in counts.iter() {
            let c = conn(id);
            topics.add_n(&c.topic, &c.kind, c.laser, n as usize);
        }
    }
    Some(topics.into_vec())
}

/// What the records seen so far add up to, and where the pass's scans go.
struct Bag<'a, 'p, 's> {
    path: &'a Path,
    connections: HashMap<u32, Connection>,
    topics: TopicCounter,
    /// Some: PoseArray messages are decoded into it.
    pose_arrays: Option<&'a mut Vec<LoggedPoseArray>>,
    /// Bag receive time of each scan (kept when decoding PoseArrays).
    scan_times: Vec<Option<f64>>,
    pass: &'a mut Pass<'p>,
    sink: &'a mut Sink<'s>,
    /// The next laser scan's seq.
    seq: usize,
    /// Bytes of the file read (for the sink's progress).
    pos: u64,
}

impl Bag<'_, '_, '_> {
    fn connection(&mut self, h: &Header, data: &[u8], at: &str) -> Result<()> {
        let (conn, c) = Connection::parse(h, data).map_err(|e| read_error(self.path, format!("{at}: {e}")))?;
        self.topics.declare(&c.topic, &c.kind, c.laser);
        self.connections.insert(conn, c);
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn message(&mut self, topic: &str, kind: &str, laser: bool, pose: Option<PoseMsgKind>, time: Option<f64>, data: &[u8], at: &str) -> Result<()> {
        self.topics.add(topic, kind, laser);
        if let Some(pk) = pose {
            let Some(poses) = self.pass.poses.as_deref_mut() else { return Ok(()) };
            let msgs = match pk {
                PoseMsgKind::Odometry => rosmsg::decode_odometry(data, true).map(|m| vec![m]),
                PoseMsgKind::Tf => rosmsg::decode_tf(data, true),
            }
            .map_err(|e| read_error(self.path, format!("{at}: {kind} on {topic}: {e}")))?;
            poses.add(topic, pk, msgs, time);
            return Ok(());
        }
        if let Some(out) = self.pose_arrays.as_mut().filter(|_| kind == rosmsg::POSE_ARRAY_TYPE) {
            let msg = decode_pose_array_ros1(data).map_err(|e| read_error(self.path, format!("{at}: PoseArray on {topic}: {e}")))?;
            out.push(LoggedPoseArray { topic: topic.to_string(), time, msg, nearest_scan: None });
        }
        if !laser {
            return Ok(());
        }
        let seq = self.seq;
        self.seq += 1;
        if let Some(p) = self.pass.poses.as_deref_mut() {
            p.scan(time);
        }
        if self.pose_arrays.is_some() {
            self.scan_times.push(time);
        }
        if !self.pass.wants(topic, seq) {
            return Ok(());
        }
        let s = decode_ros1(data)
            .and_then(|m| m.into_logged(seq, topic, time))
            .map_err(|e| read_error(self.path, format!("{at}: LaserScan on {topic}: {e}")))?;
        (self.sink)(s, self.pos)
    }

    /// The records of a v2.0 chunk's (uncompressed) data. `salvage`: the chunk was cut by
    /// the end of the file, so a cut record ends it (returned: how many complete records)
    /// instead of being an error.
    fn chunk_records(&mut self, buf: &[u8], chunk_at: u64, salvage: bool) -> Result<usize> {
        let mut i = 0usize;
        let mut n = 0usize;
        while i < buf.len() {
            let at = format!("record at byte {i} of the chunk at byte {chunk_at}");
            let bad = |msg: String| read_error(self.path, format!("{at}: {msg}"));
            let u32_at = |j: usize| buf.get(j..j + 4).map(|b| u32::from_le_bytes(b.try_into().expect("4")) as usize);
            let dl_at = u32_at(i).map(|hl| i + 4 + hl);
            let data_end = dl_at.and_then(|d| u32_at(d).map(|dl| d + 4 + dl));
            if salvage && data_end.is_none_or(|e| e > buf.len()) {
                return Ok(n);
            }
            let hl = u32_at(i).ok_or_else(|| bad("cut short".into()))?;
            let header = buf.get(i + 4..(i + 4).saturating_add(hl)).ok_or_else(|| bad(format!("header of {hl} bytes runs past the chunk")))?;
            let h = Header::parse(header).map_err(bad)?;
            let dl_at = i + 4 + hl;
            let dl = u32_at(dl_at).ok_or_else(|| bad("data length cut short".into()))?;
            let data = buf.get(dl_at + 4..(dl_at + 4).saturating_add(dl)).ok_or_else(|| bad(format!("data of {dl} bytes runs past the chunk")))?;
            match h.op().map_err(bad)? {
                OP_CONNECTION => self.connection(&h, data, &at)?,
                OP_MSG_DATA => self.v2_message(&h, data, &at)?,
                _ => {}
            }
            i = dl_at + 4 + dl;
            n += 1;
        }
        Ok(n)
    }

    fn v2_message(&mut self, h: &Header, data: &[u8], at: &str) -> Result<()> {
        let conn = h.u32("conn").map_err(|e| read_error(self.path, format!("{at}: message: {e}")))?;
        let c = self
            .connections
            .get(&conn)
            .cloned()
            .ok_or_else(|| read_error(self.path, format!("{at}: message on connection {conn}, which no connection record declared")))?;
        self.message(&c.topic, &c.kind, c.laser, c.pose, h.time("time"), data, at)
    }

    /// A chunk the index describes, when nothing in it is decoded by this pass: its
    /// messages counted from the index (None: the chunk must be read).
    fn skip_by_index(&mut self, counts: &[(u32, u32)]) -> Option<()> {
        let mut seq = self.seq;
        for &(id, n) in counts {
            let c = self.connections.get(&id)?;
            let needed = (c.laser && self.pass.wants_any(&c.topic, seq, n as usize))
                || (c.pose.is_some() && self.pass.poses.is_some())
                || (self.pose_arrays.is_some() && (c.kind == rosmsg::POSE_ARRAY_TYPE || c.laser));
            if needed {
                return None;
            }
            if c.laser {
                seq += n as usize;
            }
        }
        if self.pass.poses.is_some() && seq != self.seq {
            return None; // the pose pass records every scan's receive time
        }
        for &(id, n) in counts {
            let c = self.connections[&id].clone();
            self.topics.add_n(&c.topic, &c.kind, c.laser, n as usize);
        }
        self.seq = seq;
        Some(())
    }
}

/// The file, read record by record, with the byte offsets errors name.
struct Records<R> {
    r: R,
    pos: u64,
    len: u64,
}

struct RecordHead {
    at: u64,
    header: Header,
    data_len: u64,
}

/// What comes next in the file.
enum Next {
    Record(RecordHead),
    End,
    /// The file ends inside the record at `at` (the bag is truncated); `head` when its
    /// header was whole (its data is cut).
    Cut { at: u64, what: String, head: Option<RecordHead> },
}

impl<R: Read + Seek> Records<R> {
    fn u32(&mut self) -> std::io::Result<u32> {
        let mut b = [0u8; 4];
        self.r.read_exact(&mut b)?;
        self.pos += 4;
        Ok(u32::from_le_bytes(b))
    }

    /// The next record's header.
    fn next(&mut self, path: &Path) -> Result<Next> {
        if self.pos == self.len {
            return Ok(Next::End);
        }
        let (at, len) = (self.pos, self.len);
        let cut = |what: &str, need: u64, head: Option<RecordHead>| Next::Cut {
            at,
            what: format!("record at byte {at}: {what} needs {need} bytes but the file ends at byte {len}: the bag is truncated"),
            head,
        };
        if self.len - self.pos < 4 {
            return Ok(cut("header length", 4, None));
        }
        let hl = self.u32().map_err(|e| read_error(path, format!("byte {at}: {e}")))?;
        if hl > MAX_HEADER {
            return Err(read_error(path, format!("record at byte {at}: header length {hl} is not plausible: the bag is corrupt here")));
        }
        if self.pos + hl as u64 + 4 > self.len {
            return Ok(cut("header and data length", hl as u64 + 4, None));
        }
        let mut hb = vec![0u8; hl as usize];
        self.r.read_exact(&mut hb).map_err(|e| read_error(path, format!("byte {at}: {e}")))?;
        self.pos += hl as u64;
        let header = Header::parse(&hb).map_err(|e| read_error(path, format!("record at byte {at}: {e}")))?;
        let data_len = self.u32().map_err(|e| read_error(path, format!("byte {at}: {e}")))? as u64;
        // An index data record's data_len may be wrong (see the module doc): the caller
        // checks where it ends.
        if self.pos + data_len > self.len && header.op() != Ok(OP_INDEX_DATA) {
            return Ok(cut("data", data_len, Some(RecordHead { at, header, data_len })));
        }
        Ok(Next::Record(RecordHead { at, header, data_len }))
    }

    fn data(&mut self, n: u64, path: &Path) -> Result<Vec<u8>> {
        let mut b = vec![0u8; n as usize];
        self.r.read_exact(&mut b).map_err(|e| read_error(path, format!("byte {}: {e}", self.pos)))?;
        self.pos += n;
        Ok(b)
    }

    fn skip(&mut self, n: u64, path: &Path) -> Result<()> {
        self.r.seek_relative(n as i64).map_err(|e| read_error(path, format!("byte {}: {e}", self.pos)))?;
        self.pos += n;
        Ok(())
    }

    /// Whether a record header starts at `pos` (or the file ends there); the reader is left
    /// where it was.
    fn record_at(&mut self, pos: u64) -> bool {
        if pos == self.len {
            return true;
        }
        if pos > self.len || self.len - pos < 8 {
            return false;
        }
        let back = self.pos;
        let ok = (|| -> std::io::Result<bool> {
            self.r.seek(SeekFrom::Start(pos))?;
            let mut b = [0u8; 4];
            self.r.read_exact(&mut b)?;
            let hl = u32::from_le_bytes(b) as u64;
            if hl == 0 || hl > MAX_HEADER as u64 || pos + 8 + hl > self.len {
                return Ok(false);
            }
            let mut hb = vec![0u8; hl as usize];
            self.r.read_exact(&mut hb)?;
            Ok(Header::parse(&hb).is_ok_and(|h| h.op().is_ok()))
        })()
        .unwrap_or(false);
        let _ = self.r.seek(SeekFrom::Start(back));
        ok
    }
}

/// A chunk's data, uncompressed. `cut`: the file ends inside it, so what decompresses
/// before the cut is returned (the caller salvages its complete records).
fn decompress(compression: &str, data: Vec<u8>, size: usize, cut: bool) -> std::result::Result<Vec<u8>, String> {
    // The size comes from the (maybe corrupt) header: reserve a bounded amount up front.
    let mut out = Vec::with_capacity(size.min(64 << 20));
    let r = match compression {
        "none" => return Ok(data),
        "bz2" => bzip2::read::BzDecoder::new(data.as_slice()).take(size as u64 + 1).read_to_end(&mut out),
        "lz4" => lz4_flex::frame::FrameDecoder::new(data.as_slice()).take(size as u64 + 1).read_to_end(&mut out),
        other => return Err(format!("unknown compression \"{other}\"")),
    };
    if cut {
        // read_to_end keeps what came out before the error.
        return Ok(out);
    }
    r.map_err(|e| format!("{compression} data is corrupt: {e}"))?;
    if out.len() != size {
        return Err(format!("{compression} data holds {} bytes, the chunk header says {size}", out.len()));
    }
    Ok(out)
}

pub fn read(path: &Path) -> Result<Log> {
    super::read_all(path, LogFormat::RosBag1)
}

/// The log (every laser topic) and every `geometry_msgs/PoseArray` message of the bag (all
/// topics, file order).
pub fn read_with_pose_arrays(path: &Path) -> Result<(Log, Vec<LoggedPoseArray>)> {
    let r = super::open_all_lasers(path, LogFormat::RosBag1)?;
    let mut labels = Vec::new();
    let mut scans = Vec::new();
    let end = r.scans_with(0, Some(&mut labels), &mut |s, _| {
        scans.push(s);
        Ok(())
    })?;
    let log = Log { format: LogFormat::RosBag1, scans, topics: r.topics.clone(), host: None, pose_source: r.pose_source.clone(), stopped: end.stopped };
    Ok((log, labels))
}

/// The reader loop: one pass over the bag, in file order (see [`Pass`]). Chunks the index
/// describes are skipped unread when the pass decodes nothing in them; a bag without a
/// usable index is read chunk by chunk. A bag cut short ends the pass at the cut, with
/// every complete message before it.
pub(crate) fn pass(path: &Path, pass: &mut Pass, pose_arrays: Option<&mut Vec<LoggedPoseArray>>, sink: &mut Sink) -> Result<PassEnd> {
    let f = std::fs::File::open(path).map_err(|e| read_error(path, e.to_string()))?;
    let len = f.metadata().map_err(|e| read_error(path, e.to_string()))?.len();
    let mut r = BufReader::with_capacity(1 << 16, f);
    let mut magic = Vec::new();
    (&mut r).take(64).read_until(b'\n', &mut magic).map_err(|e| read_error(path, e.to_string()))?;
    let v12 = match magic.as_slice() {
        b"#ROSBAG V2.0\n" => false,
        b"#ROSRECORD V1.2\n" => true,
        other => {
            return Err(read_error(path, format!("not a ROS 1 bag of version 2.0 or 1.2 (starts with {:?})", String::from_utf8_lossy(other))))
        }
    };
    let index = if v12 { None } else { read_index(path) };
    let mut recs = Records { r, pos: magic.len() as u64, len };
    let mut bag = Bag { path, connections: HashMap::new(), topics: TopicCounter::default(), pose_arrays, scan_times: Vec::new(), pass, sink, seq: 0, pos: 0 };
    if let Some(ix) = &index {
        // Skipped chunks' messages need their connections; they declare nothing yet
        // (counts come with the chunks, in file order).
        bag.connections.extend(ix.conns.iter().cloned());
    }
    let mut stopped = None;
    loop {
        bag.pos = recs.pos;
        let rec = match recs.next(path)? {
            Next::Record(r) => r,
            Next::End => break,
            Next::Cut { at, what, head } => {
                stopped = Some(match head.filter(|h| !v12 && h.header.op() == Ok(OP_CHUNK)) {
                    // A chunk cut short: its complete records are read.
                    Some(h) => {
                        let compression = h.header.string("compression").unwrap_or_default();
                        let size = h.header.u32("size").unwrap_or(0) as usize;
                        let data = recs.data(len - recs.pos, path)?;
                        let plain = decompress(&compression, data, size, true).unwrap_or_default();
                        let n = bag.chunk_records(&plain, h.at, true)?;
                        format!("the file ends at byte {len}, inside the chunk at byte {at}: stopped there after its first {n} complete records (the bag is truncated)")
                    }
                    None => what,
                });
                break;
            }
        };
        let at = format!("record at byte {}", rec.at);
        let op = rec.header.op().map_err(|e| read_error(path, format!("{at}: {e}")))?;
        let h = &rec.header;
        match (v12, op) {
            (false, OP_CHUNK) => {
                if index.as_ref().and_then(|ix| ix.chunks.get(&rec.at)).is_some_and(|c| bag.skip_by_index(c).is_some()) {
                    recs.skip(rec.data_len, path)?;
                    continue;
                }
                let compression = h.string("compression").map_err(|e| read_error(path, format!("chunk at byte {}: {e}", rec.at)))?;
                let size = h.u32("size").map_err(|e| read_error(path, format!("chunk at byte {}: {e}", rec.at)))? as usize;
                let data = recs.data(rec.data_len, path)?;
                let plain = decompress(&compression, data, size, false).map_err(|e| read_error(path, format!("chunk at byte {}: {e}", rec.at)))?;
                bag.chunk_records(&plain, rec.at, false)?;
            }
            (false, OP_CONNECTION) => {
                let data = recs.data(rec.data_len, path)?;
                bag.connection(h, &data, &at)?;
            }
            (false, OP_MSG_DATA) => {
                let data = recs.data(rec.data_len, path)?;
                bag.v2_message(h, &data, &at)?;
            }
            (false, OP_INDEX_DATA) => {
                // Index data is 12 bytes an entry (ver 1); some writers put a wrong data_len.
                let claimed = recs.pos + rec.data_len;
                let by_count = h.u32("count").ok().filter(|_| h.u32("ver") == Ok(1)).map(|c| recs.pos + 12 * c as u64);
                let next = match by_count {
                    Some(p) if p != claimed && !recs.record_at(claimed) && recs.record_at(p) => p,
                    _ => claimed,
                };
                if next > recs.len {
                    stopped = Some(format!("{at}: index data runs past the end of the file (byte {}): the bag is truncated", recs.len));
                    break;
                }
                let n = next - recs.pos;
                recs.skip(n, path)?;
            }
            (false, OP_CHUNK_INFO) if index.is_some() => {
                // The index at the end: everything before it is read.
                break;
            }
            (true, OP_MSG_DEF) => {
                let topic = h.string("topic").map_err(|e| read_error(path, format!("{at}: {e}")))?;
                let kind = h.string("type").unwrap_or_default();
                bag.topics.declare(&topic, &kind, kind == rosmsg::ROS1_TYPE);
                recs.skip(rec.data_len, path)?;
            }
            (true, OP_MSG_DATA) => {
                let topic = h.string("topic").map_err(|e| read_error(path, format!("{at}: {e}")))?;
                let kind = h.string("type").unwrap_or_default();
                let laser = kind == rosmsg::ROS1_TYPE || h.get("md5") == Some(rosmsg::ROS1_MD5.as_bytes());
                let time = match (h.u32("sec"), h.u32("nsec")) {
                    (Ok(s), Ok(n)) => Some(s as f64 + n as f64 * 1e-9),
                    _ => None,
                };
                let pose = rosmsg::pose_msg_kind(&kind, h.get("md5"));
                let data = recs.data(rec.data_len, path)?;
                bag.message(&topic, &kind, laser, pose, time, &data, &at)?;
            }
            _ => recs.skip(rec.data_len, path)?,
        }
    }
    if let Some(labels) = bag.pose_arrays.as_deref_mut() {
        for l in labels.iter_mut() {
            let Some(t) = l.time else { continue };
            l.nearest_scan = bag.scan_times.iter().enumerate().filter_map(|(i, s)| s.map(|s| (i, (s - t).abs()))).min_by(|a, b| a.1.total_cmp(&b.1)).map(|(i, _)| i);
        }
    }
    if let Some(ix) = &index {
        // Connections the index declares that no chunk read here did (skipped chunks).
        for (_, c) in &ix.conns {
            bag.topics.declare(&c.topic, &c.kind, c.laser);
        }
    }
    Ok(PassEnd { topics: bag.topics.into_vec(), host: None, stopped })
}

/// Writes small v2.0 bags, for the tests of this reader and of the CLI.
#[cfg(test)]
pub(crate) mod write {
    pub fn field(out: &mut Vec<u8>, name: &str, value: &[u8]) {
        out.extend(((name.len() + 1 + value.len()) as u32).to_le_bytes());
        out.extend(name.as_bytes());
        out.push(b'=');
        out.extend(value);
    }

    pub fn record(out: &mut Vec<u8>, fields: &[(&str, &[u8])], data: &[u8]) {
        let mut h = Vec::new();
        for (k, v) in fields {
            field(&mut h, k, v);
        }
        out.extend((h.len() as u32).to_le_bytes());
        out.extend(h);
        out.extend((data.len() as u32).to_le_bytes());
        out.extend(data);
    }

    /// A v2.0 bag of one uncompressed chunk: connections `(topic, type, md5sum)` numbered
    /// in order, and messages `(connection, receive time, data)`.
    pub fn bag_of(conns: &[(&str, &str, &str)], msgs: &[(u32, f64, Vec<u8>)]) -> Vec<u8> {
        let mut chunk = Vec::new();
        for (i, (topic, kind, md5)) in conns.iter().enumerate() {
            let mut conn = Vec::new();
            field(&mut conn, "topic", topic.as_bytes());
            field(&mut conn, "type", kind.as_bytes());
            field(&mut conn, "md5sum", md5.as_bytes());
            record(&mut chunk, &[("op", &[7]), ("conn", &(i as u32).to_le_bytes()), ("topic", topic.as_bytes())], &conn);
        }
        for (c, t, m) in msgs {
            let time = [(t.floor() as u32).to_le_bytes(), (((t - t.floor()) * 1e9).round() as u32).to_le_bytes()].concat();
            record(&mut chunk, &[("op", &[2]), ("conn", &c.to_le_bytes()), ("time", &time)], m);
        }
        let mut bag = b"#ROSBAG V2.0\n".to_vec();
        record(&mut bag, &[("op", &[3]), ("index_pos", &0u64.to_le_bytes()), ("conn_count", &(conns.len() as u32).to_le_bytes()), ("chunk_count", &1u32.to_le_bytes())], &[b' '; 16]);
        let size = chunk.len() as u32;
        record(&mut bag, &[("op", &[5]), ("compression", b"none"), ("size", &size.to_le_bytes())], &chunk);
        bag
    }

    /// A legacy `#ROSRECORD V1.2` bag: messages `(topic, type, md5sum, receive time, data)`.
    pub fn bag_v12(msgs: &[(&str, &str, &str, f64, Vec<u8>)]) -> Vec<u8> {
        let mut bag = b"#ROSRECORD V1.2\n".to_vec();
        record(&mut bag, &[("op", &[3]), ("index_pos", &0u64.to_le_bytes())], &[b' '; 16]);
        let mut defined: Vec<&str> = Vec::new();
        for (topic, kind, md5, t, m) in msgs {
            if !defined.contains(topic) {
                record(&mut bag, &[("op", &[1]), ("topic", topic.as_bytes()), ("md5", md5.as_bytes()), ("type", kind.as_bytes()), ("def", b"")], &[]);
                defined.push(topic);
            }
            let (sec, nsec) = (t.floor() as u32, ((t - t.floor()) * 1e9).round() as u32);
            record(
                &mut bag,
                &[("op", &[2]), ("topic", topic.as_bytes()), ("md5", md5.as_bytes()), ("type", kind.as_bytes()), ("sec", &sec.to_le_bytes()), ("nsec", &nsec.to_le_bytes())],
                m,
            );
        }
        bag
    }

    /// A bag of one chunk with `msgs` on `/scan` (LaserScan) and one `/chatter` message.
    pub fn bag(msgs: &[Vec<u8>], compression: &str) -> Vec<u8> {
        let mut chunk = Vec::new();
        let mut conn = Vec::new();
        field(&mut conn, "topic", b"/scan");
        field(&mut conn, "type", super::rosmsg::ROS1_TYPE.as_bytes());
        field(&mut conn, "md5sum", super::rosmsg::ROS1_MD5.as_bytes());
        record(&mut chunk, &[("op", &[7]), ("conn", &0u32.to_le_bytes()), ("topic", b"/scan")], &conn);
        let mut conn = Vec::new();
        field(&mut conn, "topic", b"/chatter");
        field(&mut conn, "type", b"std_msgs/String");
        record(&mut chunk, &[("op", &[7]), ("conn", &1u32.to_le_bytes()), ("topic", b"/chatter")], &conn);
        for (i, m) in msgs.iter().enumerate() {
            let t = [(100 + i as u32).to_le_bytes(), 0u32.to_le_bytes()].concat();
            record(&mut chunk, &[("op", &[2]), ("conn", &0u32.to_le_bytes()), ("time", &t)], m);
        }
        record(&mut chunk, &[("op", &[2]), ("conn", &1u32.to_le_bytes()), ("time", &[0; 8])], b"\x02\0\0\0hi");
        let size = chunk.len() as u32;
        let data = match compression {
            "none" => chunk,
            "bz2" => {
                use std::io::Read;
                let mut out = Vec::new();
                bzip2::read::BzEncoder::new(chunk.as_slice(), bzip2::Compression::default()).read_to_end(&mut out).unwrap();
                out
            }
            "lz4" => {
                use std::io::Write;
                let mut e = lz4_flex::frame::FrameEncoder::new(Vec::new());
                e.write_all(&chunk).unwrap();
                e.finish().unwrap()
            }
            _ => unreachable!(),
        };
        let mut bag = b"#ROSBAG V2.0\n".to_vec();
        record(&mut bag, &[("op", &[3]), ("index_pos", &0u64.to_le_bytes()), ("conn_count", &2u32.to_le_bytes()), ("chunk_count", &1u32.to_le_bytes())], &[b' '; 16]);
        record(&mut bag, &[("op", &[5]), ("compression", compression.as_bytes()), ("size", &size.to_le_bytes())], &data);
        // Index data with a wrong length, like the shared laser_scan_matcher_demo.bag.
        let n = msgs.len() as u32;
        let entries = vec![0u8; 12 * n as usize];
        let mut rec = Vec::new();
        record(&mut rec, &[("op", &[4]), ("ver", &1u32.to_le_bytes()), ("conn", &0u32.to_le_bytes()), ("count", &n.to_le_bytes())], &entries);
        let hl = u32::from_le_bytes(rec[..4].try_into().unwrap()) as usize;
        rec[4 + hl..8 + hl].copy_from_slice(&(20 * n).to_le_bytes());
        bag.extend(rec);
        bag
    }
}

#[cfg(test)]
mod tests {
    use super::write::{field, record};
    use super::*;
    use crate::readers::rosmsg::tests::{encode_ros1, sample};

    fn tmp(name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let p = std::env::temp_dir().join(format!("l2v-bag-{}-{name}", std::process::id()));
        std::fs::write(&p, bytes).unwrap();
        p
    }

    /// `n` LaserScans (ROS 1), scan i with `ranges[0] = i`.
    fn numbered(n: usize) -> Vec<Vec<u8>> {
        (0..n)
            .map(|i| {
                let mut m = sample();
                m.ranges[0] = i as f32;
                encode_ros1(&m)
            })
            .collect()
    }

    #[test]
    fn reads_every_compression_and_survives_a_wrong_index_length() {
        let msgs = numbered(3);
        for c in ["none", "bz2", "lz4"] {
            let p = tmp(&format!("{c}.bag"), &write::bag(&msgs, c));
            let log = read(&p).unwrap_or_else(|e| panic!("{c}: {e}"));
            assert_eq!(log.scans.len(), 3, "{c}");
            assert_eq!(log.scans[2].scan.ranges[0], 2.0);
            assert_eq!(log.scans[1].topic.as_deref(), Some("/scan"));
            let t: Vec<(&str, usize, bool)> = log.topics.iter().map(|t| (t.name.as_str(), t.count, t.laser)).collect();
            assert_eq!(t, [("/scan", 3, true), ("/chatter", 1, false)]);
        }
    }

    #[test]
    fn a_bag_cut_mid_chunk_gives_the_complete_messages_and_the_byte() {
        let msgs = numbered(5);
        for c in ["none", "lz4"] {
            let bag = write::bag(&msgs, c);
            let cut = bag.len() * 2 / 3;
            let p = tmp(&format!("cut-{c}.bag"), &bag[..cut]);
            let log = read(&p).unwrap_or_else(|e| panic!("{c}: {e}"));
            let stop = log.stopped.unwrap();
            assert!(stop.contains(&format!("the file ends at byte {cut}, inside the chunk at byte")) && stop.contains("truncated"), "{stop}");
            let got: Vec<f32> = log.scans.iter().map(|s| s.scan.ranges[0]).collect();
            assert_eq!(got, (0..got.len()).map(|i| i as f32).collect::<Vec<_>>(), "{c}: a prefix, in order");
            if c == "none" {
                assert!(got.len() >= 2, "an uncompressed chunk gives its complete records: {got:?}");
            }
        }
    }

    /// A v2.0 bag of two chunks, `/scan` scans in the first and `/camera` in the second
    /// (whose lz4 data is garbage), with its index, or without (index_pos 0).
    fn bag_with_a_bad_camera_chunk(indexed: bool) -> Vec<u8> {
        two_chunk_bag(false, indexed)
    }

    /// Two chunks: 3 good `/scan` scans and 2 messages of garbage lz4 data, on `/camera`
    /// after them, or (`bad_scans_first`) on `/scan` before them.
    fn two_chunk_bag(bad_scans_first: bool, indexed: bool) -> Vec<u8> {
        let conn = |id: u32, topic: &str, kind: &str, md5: &str| {
            let mut c = Vec::new();
            field(&mut c, "topic", topic.as_bytes());
            field(&mut c, "type", kind.as_bytes());
            field(&mut c, "md5sum", md5.as_bytes());
            let mut r = Vec::new();
            record(&mut r, &[("op", &[7]), ("conn", &id.to_le_bytes()), ("topic", topic.as_bytes())], &c);
            r
        };
        let scan_conn = conn(0, "/scan", rosmsg::ROS1_TYPE, rosmsg::ROS1_MD5);
        let cam_conn = conn(1, "/camera", "sensor_msgs/Image", "060021388200f6f0f447d0fcd9c64743");
        let mut chunk = scan_conn.clone();
        for (i, m) in numbered(3).iter().enumerate() {
            record(&mut chunk, &[("op", &[2]), ("conn", &0u32.to_le_bytes()), ("time", &[(100 + i as u32).to_le_bytes(), 0u32.to_le_bytes()].concat())], m);
        }
        let header_len = {
            let mut h = Vec::new();
            record(&mut h, &[("op", &[3]), ("index_pos", &0u64.to_le_bytes()), ("conn_count", &2u32.to_le_bytes()), ("chunk_count", &2u32.to_le_bytes())], &[b' '; 16]);
            h.len()
        };
        let mut body = Vec::new();
        let chunk1_at = (13 + header_len) as u64;
        let good = |body: &mut Vec<u8>| record(body, &[("op", &[5]), ("compression", b"none"), ("size", &(chunk.len() as u32).to_le_bytes())], &chunk);
        let bad = |body: &mut Vec<u8>| record(body, &[("op", &[5]), ("compression", b"lz4"), ("size", &4000u32.to_le_bytes())], &[0x5A; 300]);
        // Chunk infos: (connection, messages) of each chunk.
        let infos = if bad_scans_first { [(0u32, 2u32), (0, 3)] } else { [(0, 3), (1, 2)] };
        if bad_scans_first {
            bad(&mut body);
        } else {
            good(&mut body);
        }
        let chunk2_at = chunk1_at + body.len() as u64;
        if bad_scans_first {
            good(&mut body);
        } else {
            bad(&mut body);
        }
        let index_pos = chunk1_at + body.len() as u64;
        body.extend(&scan_conn);
        body.extend(&cam_conn);
        for (at, (c, n)) in [chunk1_at, chunk2_at].into_iter().zip(infos) {
            let z = [0u8; 8];
            let data = [c.to_le_bytes(), n.to_le_bytes()].concat();
            record(&mut body, &[("op", &[6]), ("ver", &1u32.to_le_bytes()), ("chunk_pos", &at.to_le_bytes()), ("start_time", &z), ("end_time", &z), ("count", &1u32.to_le_bytes())], &data);
        }
        let mut bag = b"#ROSBAG V2.0\n".to_vec();
        let ip = if indexed { index_pos } else { 0 };
        record(&mut bag, &[("op", &[3]), ("index_pos", &ip.to_le_bytes()), ("conn_count", &2u32.to_le_bytes()), ("chunk_count", &2u32.to_le_bytes())], &[b' '; 16]);
        bag.extend(body);
        bag
    }

    #[test]
    fn the_index_skips_other_topics_chunks_without_decompressing_them() {
        let p = tmp("bad-camera.bag", &bag_with_a_bad_camera_chunk(true));
        let log = read(&p).unwrap_or_else(|e| panic!("the camera chunk was decompressed: {e}"));
        assert_eq!(log.scans.iter().map(|s| s.scan.ranges[0]).collect::<Vec<_>>(), [0.0, 1.0, 2.0]);
        let t: Vec<(&str, usize, bool)> = log.topics.iter().map(|t| (t.name.as_str(), t.count, t.laser)).collect();
        assert_eq!(t, [("/scan", 3, true), ("/camera", 2, false)], "counts of the skipped chunk from its chunk info");
        // Without the index the reader must decompress every chunk, and says which is bad.
        let p = tmp("bad-camera-unindexed.bag", &bag_with_a_bad_camera_chunk(false));
        let e = read(&p).unwrap_err().to_string();
        assert!(e.contains("lz4 data is corrupt"), "{e}");
    }

    #[test]
    fn a_resumed_read_skips_the_chunks_of_the_scans_already_committed() {
        // The first chunk's two scans are committed (skip_below 2): its (corrupt) data is
        // never read; the second chunk's scans come out numbered after them.
        let p = tmp("resume.bag", &two_chunk_bag(true, true));
        let r = super::super::open_all_lasers(&p, LogFormat::RosBag1).unwrap();
        let mut seqs = Vec::new();
        r.scans(2, &mut |s, _| {
            seqs.push((s.seq, s.scan.ranges[0]));
            Ok(())
        })
        .unwrap_or_else(|e| panic!("the committed chunk was read: {e}"));
        assert_eq!(seqs, [(2, 0.0), (3, 1.0), (4, 2.0)]);
        let e = r.scans(1, &mut |_, _| Ok(())).unwrap_err().to_string();
        assert!(e.contains("lz4 data is corrupt"), "a scan of the first chunk still to send: it is read: {e}");
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        let msgs = vec![encode_ros1(&sample()); 2];
        let bag = write::bag(&msgs, "none");
        // Flip bytes all through the bag: every outcome must be Ok or Err, never a panic.
        for i in (13..bag.len()).step_by(7) {
            let mut b = bag.clone();
            b[i] ^= 0xA5;
            let p = tmp("flip.bag", &b);
            let _ = read(&p);
        }
        let p = tmp("magic.bag", b"#ROSBAG V3.0\nxxxx");
        assert!(read(&p).unwrap_err().to_string().contains("not a ROS 1 bag"));
        for c in ["bz2", "lz4"] {
            let mut b = write::bag(&msgs, c);
            let mid = 13 + 100 + 40;
            for x in &mut b[mid..mid + 20] {
                *x = 0x5A;
            }
            let _ = read(&tmp("bad-compressed.bag", &b));
        }
    }
}
