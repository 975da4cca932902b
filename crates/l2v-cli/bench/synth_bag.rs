//! Writes a synthetic robot log for the streaming-ingest benchmark: LaserScan messages on
//! `/scan` (720 beams) and, after every 10th scan, one large `sensor_msgs/Image` on
//! `/camera/image_raw` (2 MB of incompressible bytes, as camera frames nearly are), until
//! the file reaches the size asked for.
//!
//! `cargo run --release -p l2v-cli --example synth_bag -- FORMAT OUT MEGABYTES`, FORMAT one
//! of `rosbag1` (v2.0, lz4 chunks), `rosbag1-unindexed` (the same without its index, as
//! a killed recording leaves it), `mcap` (zstd chunks) or `sqlite3` (a rosbag2 .db3).
//! The chunked writers close a chunk before and after each image (a message larger than
//! the chunk size gets a chunk of its own, as rosbag and the MCAP writer do with a full
//! chunk), so the camera's chunks hold no scan. Prints the number of scans written.

use std::io::{BufWriter, Seek, Write};

const IMAGE_BYTES: usize = 2_000_000;
const SCANS_PER_IMAGE: usize = 10;
const BEAMS: usize = 720;
const LASER_MD5: &str = "90c7ef2dc6895d81024acba2ac42f369";
const IMAGE_MD5: &str = "060021388200f6f0f447d0fcd9c64743";

struct Rng(u64);
impl Rng {
    fn fill(&mut self, b: &mut [u8]) {
        for c in b.chunks_mut(8) {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            let v = self.0.to_le_bytes();
            c.copy_from_slice(&v[..c.len()]);
        }
    }
}

/// The LaserScan fields after the header (the same bytes in ROS 1 and, 4-aligned, in CDR):
/// 270° of 720 beams, a smooth room-like profile that moves with `i`.
fn scan_body(m: &mut Vec<u8>, i: usize) {
    let inc = std::f32::consts::PI * 1.5 / (BEAMS - 1) as f32;
    for v in [-std::f32::consts::PI * 0.75, std::f32::consts::PI * 0.75, inc, 0.0, 0.025, 0.05, 30.0] {
        m.extend(v.to_le_bytes());
    }
    m.extend((BEAMS as u32).to_le_bytes());
    for k in 0..BEAMS {
        let r = 2.0 + ((k as f32 * 0.02 + i as f32 * 0.01).sin() + 1.0) * 3.0;
        m.extend(r.to_le_bytes());
    }
    m.extend(0u32.to_le_bytes());
}

/// sensor_msgs/LaserScan, ROS 1 serialization.
fn scan_ros1(i: usize, t: (u32, u32)) -> Vec<u8> {
    let mut m = Vec::new();
    m.extend((i as u32).to_le_bytes());
    m.extend(t.0.to_le_bytes());
    m.extend(t.1.to_le_bytes());
    m.extend(5u32.to_le_bytes());
    m.extend(b"laser");
    scan_body(&mut m, i);
    m
}

/// sensor_msgs/msg/LaserScan, CDR (little endian).
fn scan_cdr(i: usize, t: (u32, u32)) -> Vec<u8> {
    let mut m = vec![0, 1, 0, 0];
    m.extend((t.0 as i32).to_le_bytes());
    m.extend(t.1.to_le_bytes());
    m.extend(6u32.to_le_bytes());
    m.extend(b"laser\0");
    while (m.len() - 4) % 4 != 0 {
        m.push(0);
    }
    scan_body(&mut m, i);
    m
}

fn image(rng: &mut Rng) -> Vec<u8> {
    let mut m = vec![0u8; IMAGE_BYTES];
    rng.fill(&mut m);
    m
}

fn time(i: usize) -> (u32, u32) {
    (1_700_000_000 + (i / 40) as u32, ((i % 40) * 25_000_000) as u32)
}

fn field(out: &mut Vec<u8>, name: &str, value: &[u8]) {
    out.extend(((name.len() + 1 + value.len()) as u32).to_le_bytes());
    out.extend(name.as_bytes());
    out.push(b'=');
    out.extend(value);
}

fn record(out: &mut impl Write, fields: &[(&str, &[u8])], data: &[u8]) -> std::io::Result<u64> {
    let mut h = Vec::new();
    for (k, v) in fields {
        field(&mut h, k, v);
    }
    out.write_all(&(h.len() as u32).to_le_bytes())?;
    out.write_all(&h)?;
    out.write_all(&(data.len() as u32).to_le_bytes())?;
    out.write_all(data)?;
    Ok(8 + h.len() as u64 + data.len() as u64)
}

/// The messages in order: (is_image, index of the scan or image).
fn plan(megabytes: u64) -> impl Iterator<Item = (bool, usize)> {
    let images = (megabytes * 1_000_000 / IMAGE_BYTES as u64 + 1) as usize;
    (0..images).flat_map(|k| (0..SCANS_PER_IMAGE).map(move |j| (false, k * SCANS_PER_IMAGE + j)).chain(std::iter::once((true, k))))
}

fn rosbag1(out: &str, mb: u64, indexed: bool) -> std::io::Result<usize> {
    let f = std::fs::File::create(out)?;
    let mut w = BufWriter::with_capacity(1 << 20, f);
    w.write_all(b"#ROSBAG V2.0\n")?;
    let header_at = 13u64;
    let bag_header = |w: &mut BufWriter<std::fs::File>, index_pos: u64, chunks: u32| -> std::io::Result<()> {
        let mut rec = Vec::new();
        record(&mut rec, &[("op", &[3]), ("index_pos", &index_pos.to_le_bytes()), ("conn_count", &2u32.to_le_bytes()), ("chunk_count", &chunks.to_le_bytes())], &[])?;
        let pad = 4096 - rec.len();
        rec.truncate(rec.len() - 4);
        rec.extend((pad as u32).to_le_bytes());
        rec.extend(vec![b' '; pad]);
        w.write_all(&rec)
    };
    bag_header(&mut w, 0, 0)?;
    // The bag header record is padded to a fixed size, rewritten with the index position at the end.
    let mut pos = w.stream_position()?;
    let conns: [(&str, &str, &str); 2] = [("/scan", "sensor_msgs/LaserScan", LASER_MD5), ("/camera/image_raw", "sensor_msgs/Image", IMAGE_MD5)];
    let conn_data = |c: usize| {
        let mut d = Vec::new();
        field(&mut d, "topic", conns[c].0.as_bytes());
        field(&mut d, "type", conns[c].1.as_bytes());
        field(&mut d, "md5sum", conns[c].2.as_bytes());
        d
    };
    let mut rng = Rng(0x9E3779B97F4A7C15);
    let mut chunk: Vec<u8> = Vec::new();
    let mut chunk_counts = [0u32; 2];
    let mut declared = [false; 2];
    let mut infos: Vec<(u64, [u32; 2])> = Vec::new();
    let mut scans = 0;
    let flush = |w: &mut BufWriter<std::fs::File>, chunk: &mut Vec<u8>, counts: &mut [u32; 2], pos: &mut u64, infos: &mut Vec<(u64, [u32; 2])>| -> std::io::Result<()> {
        if chunk.is_empty() {
            return Ok(());
        }
        let mut e = lz4_flex::frame::FrameEncoder::new(Vec::new());
        e.write_all(chunk)?;
        let data = e.finish().map_err(std::io::Error::other)?;
        let at = *pos;
        *pos += record(w, &[("op", &[5]), ("compression", b"lz4"), ("size", &(chunk.len() as u32).to_le_bytes())], &data)?;
        infos.push((at, *counts));
        chunk.clear();
        *counts = [0; 2];
        Ok(())
    };
    for (is_image, i) in plan(mb) {
        let c = is_image as usize;
        if is_image {
            flush(&mut w, &mut chunk, &mut chunk_counts, &mut pos, &mut infos)?;
        }
        if !declared[c] || chunk_counts[c] == 0 {
            // Each chunk declares the connections it uses.
            record(&mut chunk, &[("op", &[7]), ("conn", &(c as u32).to_le_bytes()), ("topic", conns[c].0.as_bytes())], &conn_data(c))?;
            declared[c] = true;
        }
        let t = if is_image { time(i * SCANS_PER_IMAGE + SCANS_PER_IMAGE - 1) } else { time(i) };
        let tb = [t.0.to_le_bytes(), t.1.to_le_bytes()].concat();
        let data = if is_image { image(&mut rng) } else { scans += 1; scan_ros1(i, t) };
        record(&mut chunk, &[("op", &[2]), ("conn", &(c as u32).to_le_bytes()), ("time", &tb)], &data)?;
        chunk_counts[c] += 1;
        if is_image {
            flush(&mut w, &mut chunk, &mut chunk_counts, &mut pos, &mut infos)?;
        }
    }
    flush(&mut w, &mut chunk, &mut chunk_counts, &mut pos, &mut infos)?;
    if !indexed {
        // As a recording that was killed leaves it: index_pos 0, no index.
        w.flush()?;
        return Ok(scans);
    }
    let index_pos = pos;
    for c in 0..2 {
        record(&mut w, &[("op", &[7]), ("conn", &(c as u32).to_le_bytes()), ("topic", conns[c].0.as_bytes())], &conn_data(c))?;
    }
    for (at, counts) in &infos {
        let mut data = Vec::new();
        let mut n = 0u32;
        for (c, k) in counts.iter().enumerate().filter(|(_, k)| **k > 0) {
            data.extend((c as u32).to_le_bytes());
            data.extend(k.to_le_bytes());
            n += 1;
        }
        let z = [0u8; 8];
        record(&mut w, &[("op", &[6]), ("ver", &1u32.to_le_bytes()), ("chunk_pos", &at.to_le_bytes()), ("start_time", &z), ("end_time", &z), ("count", &n.to_le_bytes())], &data)?;
    }
    w.seek(std::io::SeekFrom::Start(header_at))?;
    bag_header(&mut w, index_pos, infos.len() as u32)?;
    w.flush()?;
    Ok(scans)
}

fn mcap(out: &str, mb: u64) -> Result<usize, Box<dyn std::error::Error>> {
    use std::borrow::Cow;
    let f = BufWriter::with_capacity(1 << 20, std::fs::File::create(out)?);
    let mut w = mcap::WriteOptions::new().compression(Some(mcap::Compression::Zstd)).profile("ros2").create(f)?;
    let scan_schema = w.add_schema("sensor_msgs/msg/LaserScan", "ros2msg", b"")?;
    let img_schema = w.add_schema("sensor_msgs/msg/Image", "ros2msg", b"")?;
    let scan_ch = w.add_channel(scan_schema, "/scan", "cdr", &Default::default())?;
    let img_ch = w.add_channel(img_schema, "/camera/image_raw", "cdr", &Default::default())?;
    let mut rng = Rng(0x9E3779B97F4A7C15);
    let mut scans = 0;
    for (is_image, i) in plan(mb) {
        let t = if is_image { time(i * SCANS_PER_IMAGE + SCANS_PER_IMAGE - 1) } else { time(i) };
        let ns = t.0 as u64 * 1_000_000_000 + t.1 as u64;
        let (ch, data) = if is_image {
            w.flush()?;
            let mut d = vec![0, 1, 0, 0];
            d.extend(image(&mut rng));
            (img_ch, d)
        } else {
            scans += 1;
            (scan_ch, scan_cdr(i, t))
        };
        let header = mcap::records::MessageHeader { channel_id: ch, sequence: i as u32, log_time: ns, publish_time: ns };
        w.write_to_known_channel(&header, &Cow::from(data))?;
        if is_image {
            w.flush()?;
        }
    }
    w.finish()?;
    Ok(scans)
}

fn sqlite3(out: &str, mb: u64) -> Result<usize, Box<dyn std::error::Error>> {
    let _ = std::fs::remove_file(out);
    let mut db = rusqlite::Connection::open(out)?;
    db.execute_batch(
        "PRAGMA journal_mode = OFF; PRAGMA synchronous = OFF;
         CREATE TABLE topics (id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
         CREATE TABLE messages (id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, data BLOB NOT NULL);
         CREATE INDEX timestamp_idx ON messages (timestamp ASC);
         INSERT INTO topics VALUES (1, '/scan', 'sensor_msgs/msg/LaserScan', 'cdr', ''), (2, '/camera/image_raw', 'sensor_msgs/msg/Image', 'cdr', '');",
    )?;
    let tx = db.transaction()?;
    let mut rng = Rng(0x9E3779B97F4A7C15);
    let mut scans = 0;
    {
        let mut ins = tx.prepare("INSERT INTO messages (topic_id, timestamp, data) VALUES (?1, ?2, ?3)")?;
        for (is_image, i) in plan(mb) {
            let t = if is_image { time(i * SCANS_PER_IMAGE + SCANS_PER_IMAGE - 1) } else { time(i) };
            let ns = t.0 as i64 * 1_000_000_000 + t.1 as i64;
            let (topic, data) = if is_image {
                let mut d = vec![0, 1, 0, 0];
                d.extend(image(&mut rng));
                (2, d)
            } else {
                scans += 1;
                (1, scan_cdr(i, t))
            };
            ins.execute(rusqlite::params![topic, ns, data])?;
        }
    }
    tx.commit()?;
    Ok(scans)
}

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (Some(format), Some(out), Some(mb)) = (a.get(1), a.get(2), a.get(3).and_then(|m| m.parse::<u64>().ok())) else {
        eprintln!("usage: synth_bag rosbag1|rosbag1-unindexed|mcap|sqlite3 OUT MEGABYTES");
        std::process::exit(2);
    };
    let r: Result<usize, Box<dyn std::error::Error>> = match format.as_str() {
        "rosbag1" => rosbag1(out, mb, true).map_err(Into::into),
        "rosbag1-unindexed" => rosbag1(out, mb, false).map_err(Into::into),
        "mcap" => mcap(out, mb),
        "sqlite3" => sqlite3(out, mb),
        other => Err(format!("unknown format {other}").into()),
    };
    match r {
        Ok(n) => println!("{n}"),
        Err(e) => {
            eprintln!("synth_bag: {e}");
            std::process::exit(1);
        }
    }
}
