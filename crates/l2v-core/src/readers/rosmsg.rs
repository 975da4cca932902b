//! `sensor_msgs/LaserScan` as ROS 1 serializes it and as ROS 2 does (CDR), and the
//! `geometry_msgs/PoseArray` that labelled bags carry their labels in (ROS 1 only).
//!
//! ```text
//! std_msgs/Header header     ROS 1: uint32 seq, time stamp (uint32 sec, nsec), string frame_id
//!                            ROS 2: int32 sec, uint32 nanosec, string frame_id
//! float32 angle_min, angle_max, angle_increment, time_increment, scan_time, range_min, range_max
//! float32[] ranges
//! float32[] intensities
//! ```
//!
//! ROS 1 packs little-endian with no padding, strings as uint32 length + bytes. CDR (XCDR1)
//! starts with a 4-byte encapsulation header (byte 1 = 1 little-, 0 big-endian), aligns
//! each primitive to its size counted from after that header, and ends strings with a NUL
//! that the length includes.

use super::LoggedScan;
use crate::scan::Scan;

/// The ROS 1 type name and the md5sum of its definition (what a bag's connection names).
pub const ROS1_TYPE: &str = "sensor_msgs/LaserScan";
pub const ROS1_MD5: &str = "90c7ef2dc6895d81024acba2ac42f369";
/// ROS 2 type names (rosbag2 metadata writes the first, MCAP schemas either).
pub fn is_ros2_type(name: &str) -> bool {
    name == "sensor_msgs/msg/LaserScan" || name == ROS1_TYPE
}

/// `geometry_msgs/PoseArray` (header, then `Pose[]`: float64 position x, y, z and orientation
/// x, y, z, w each); e.g. the leg_tracker bags' hand-checked leg positions.
pub const POSE_ARRAY_TYPE: &str = "geometry_msgs/PoseArray";

#[derive(Clone, Debug, PartialEq)]
pub struct PoseArrayMsg {
    pub stamp_sec: i64,
    pub stamp_nsec: u32,
    pub frame_id: String,
    /// position (x, y, z) of each pose, in `frame_id`.
    pub positions: Vec<[f64; 3]>,
    /// orientation quaternion (x, y, z, w) of each pose.
    pub orientations: Vec<[f64; 4]>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct LaserScanMsg {
    pub stamp_sec: i64,
    pub stamp_nsec: u32,
    pub frame_id: String,
    pub angle_min: f32,
    pub angle_max: f32,
    pub angle_increment: f32,
    pub time_increment: f32,
    pub scan_time: f32,
    pub range_min: f32,
    pub range_max: f32,
    pub ranges: Vec<f32>,
}

/// A cursor that reports where a message ran out.
struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Where alignment counts from (CDR: after the encapsulation header).
    origin: usize,
    little: bool,
    align: bool,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        if self.align && n > 1 {
            let rel = self.pos - self.origin;
            self.pos += (n - rel % n) % n;
        }
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        match end {
            Some(e) => {
                let s = &self.buf[self.pos..e];
                self.pos = e;
                Ok(s)
            }
            None => Err(format!("message ends at byte {} inside {what} (needs {n} bytes at byte {})", self.buf.len(), self.pos)),
        }
    }
    fn u32(&mut self, what: &str) -> Result<u32, String> {
        let b: [u8; 4] = self.take(4, what)?.try_into().expect("4 bytes");
        Ok(if self.little { u32::from_le_bytes(b) } else { u32::from_be_bytes(b) })
    }
    fn f32(&mut self, what: &str) -> Result<f32, String> {
        Ok(f32::from_bits(self.u32(what)?))
    }
    fn f64(&mut self, what: &str) -> Result<f64, String> {
        let b: [u8; 8] = self.take(8, what)?.try_into().expect("8 bytes");
        Ok(f64::from_bits(if self.little { u64::from_le_bytes(b) } else { u64::from_be_bytes(b) }))
    }
    fn string(&mut self, what: &str, nul: bool) -> Result<String, String> {
        let n = self.u32(what)? as usize;
        if n > self.buf.len() {
            return Err(format!("{what} length {n} is longer than the message ({} bytes)", self.buf.len()));
        }
        let align = std::mem::replace(&mut self.align, false);
        let b = self.take(n, what);
        self.align = align;
        let b = b?;
        let b = if nul { b.strip_suffix(&[0]).unwrap_or(b) } else { b };
        Ok(String::from_utf8_lossy(b).into_owned())
    }
    fn f32_array(&mut self, what: &str) -> Result<Vec<f32>, String> {
        let n = self.u32(what)? as usize;
        if n.checked_mul(4).is_none_or(|b| b > self.buf.len()) {
            return Err(format!("{what} has {n} elements, more than the message ({} bytes) holds", self.buf.len()));
        }
        (0..n).map(|_| self.f32(what)).collect()
    }
}

fn body(c: &mut Cursor, stamp_sec: i64, stamp_nsec: u32, frame_id: String) -> Result<LaserScanMsg, String> {
    Ok(LaserScanMsg {
        stamp_sec,
        stamp_nsec,
        frame_id,
        angle_min: c.f32("angle_min")?,
        angle_max: c.f32("angle_max")?,
        angle_increment: c.f32("angle_increment")?,
        time_increment: c.f32("time_increment")?,
        scan_time: c.f32("scan_time")?,
        range_min: c.f32("range_min")?,
        range_max: c.f32("range_max")?,
        ranges: c.f32_array("ranges")?,
    })
    // intensities are not read: the embedding uses ranges only.
}

/// Decodes a ROS 1 serialized LaserScan.
pub fn decode_ros1(buf: &[u8]) -> Result<LaserScanMsg, String> {
    let mut c = Cursor { buf, pos: 0, origin: 0, little: true, align: false };
    let (sec, nsec, frame) = ros1_header(&mut c)?;
    body(&mut c, sec, nsec, frame)
}

/// A ROS 1 `std_msgs/Header`: (stamp sec, nsec, frame_id); the seq is dropped.
fn ros1_header(c: &mut Cursor) -> Result<(i64, u32, String), String> {
    let _seq = c.u32("header.seq")?;
    let sec = c.u32("header.stamp")?;
    let nsec = c.u32("header.stamp")?;
    Ok((sec as i64, nsec, c.string("header.frame_id", false)?))
}

/// Decodes a ROS 1 serialized PoseArray.
pub fn decode_pose_array_ros1(buf: &[u8]) -> Result<PoseArrayMsg, String> {
    let mut c = Cursor { buf, pos: 0, origin: 0, little: true, align: false };
    let (stamp_sec, stamp_nsec, frame_id) = ros1_header(&mut c)?;
    let n = c.u32("poses")? as usize;
    // 56 bytes a pose: refuse a count the message cannot hold before allocating for it.
    if n.checked_mul(56).is_none_or(|b| b > buf.len()) {
        return Err(format!("poses has {n} elements, more than the message ({} bytes) holds", buf.len()));
    }
    let (mut positions, mut orientations) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for _ in 0..n {
        positions.push([c.f64("pose.position")?, c.f64("pose.position")?, c.f64("pose.position")?]);
        orientations.push([c.f64("pose.orientation")?, c.f64("pose.orientation")?, c.f64("pose.orientation")?, c.f64("pose.orientation")?]);
    }
    Ok(PoseArrayMsg { stamp_sec, stamp_nsec, frame_id, positions, orientations })
}

/// Decodes a CDR (ROS 2) serialized LaserScan.
pub fn decode_cdr(buf: &[u8]) -> Result<LaserScanMsg, String> {
    let mut c = cursor(buf, false)?;
    let (sec, nsec, frame) = any_header(&mut c, false)?;
    body(&mut c, sec, nsec, frame)
}

/// Messages that carry poses: `nav_msgs/Odometry` (the robot's pose in the odometry
/// frame) and `tf2_msgs/TFMessage` (`/tf`, `/tf_static`; ROS 1's `tf/tfMessage` is the
/// same layout). Only what a 2D pose needs is decoded: header, child frame, position and
/// orientation (the Odometry's covariance and twist are left unread).
///
/// ```text
/// nav_msgs/Odometry:   Header header, string child_frame_id,
///                      geometry_msgs/PoseWithCovariance pose (Point position: float64 x y z;
///                      Quaternion orientation: float64 x y z w; float64[36] covariance), ...
/// tf2_msgs/TFMessage:  TransformStamped[] transforms (Header header, string child_frame_id,
///                      Transform transform: Vector3 translation, Quaternion rotation)
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseMsgKind {
    Odometry,
    Tf,
}

pub const ODOMETRY_MD5: &str = "cd5e73d190d741a2f92e81eda573aca7";
pub const TF_MD5: &str = "94810edda583a504dfda3829e70d7eec";

/// Which pose message a type name (ROS 1 or ROS 2 spelling) or ROS 1 md5sum is.
pub fn pose_msg_kind(kind: &str, md5: Option<&[u8]>) -> Option<PoseMsgKind> {
    match kind {
        "nav_msgs/Odometry" | "nav_msgs/msg/Odometry" => Some(PoseMsgKind::Odometry),
        "tf2_msgs/TFMessage" | "tf2_msgs/msg/TFMessage" | "tf/tfMessage" => Some(PoseMsgKind::Tf),
        _ => match md5 {
            Some(m) if m == ODOMETRY_MD5.as_bytes() => Some(PoseMsgKind::Odometry),
            Some(m) if m == TF_MD5.as_bytes() => Some(PoseMsgKind::Tf),
            _ => None,
        },
    }
}

/// One stamped transform: `child` in `parent` (an Odometry message: the robot's
/// `child_frame_id` in its `header.frame_id`).
#[derive(Clone, Debug, PartialEq)]
pub struct TransformMsg {
    pub stamp_sec: i64,
    pub stamp_nsec: u32,
    pub parent: String,
    pub child: String,
    pub translation: [f64; 3],
    /// Quaternion x, y, z, w.
    pub rotation: [f64; 4],
}

impl TransformMsg {
    /// Seconds, None for a zero stamp.
    pub fn stamp(&self) -> Option<f64> {
        (self.stamp_sec != 0 || self.stamp_nsec != 0).then(|| self.stamp_sec as f64 + self.stamp_nsec as f64 * 1e-9)
    }
}

/// A std_msgs/Header in either serialization: (sec, nsec, frame_id).
fn any_header(c: &mut Cursor, ros1: bool) -> Result<(i64, u32, String), String> {
    if ros1 {
        ros1_header(c)
    } else {
        let sec = c.u32("header.stamp.sec")? as i32;
        let nsec = c.u32("header.stamp.nanosec")?;
        Ok((sec as i64, nsec, c.string("header.frame_id", true)?))
    }
}

fn cursor(buf: &[u8], ros1: bool) -> Result<Cursor<'_>, String> {
    if ros1 {
        return Ok(Cursor { buf, pos: 0, origin: 0, little: true, align: false });
    }
    if buf.len() < 4 {
        return Err(format!("{} bytes: shorter than the CDR encapsulation header", buf.len()));
    }
    let little = match (buf[0], buf[1]) {
        (0, 1) => true,
        (0, 0) => false,
        (a, b) => return Err(format!("CDR encapsulation {a:#04x}{b:02x} is not plain CDR (0x0000 or 0x0001)")),
    };
    Ok(Cursor { buf, pos: 4, origin: 4, little, align: true })
}

fn transform_body(c: &mut Cursor, ros1: bool, what: &str) -> Result<TransformMsg, String> {
    let (stamp_sec, stamp_nsec, parent) = any_header(c, ros1)?;
    let child = c.string(&format!("{what}.child_frame_id"), !ros1)?;
    let mut t = [0.0; 3];
    for v in &mut t {
        *v = c.f64(&format!("{what} position"))?;
    }
    let mut q = [0.0; 4];
    for v in &mut q {
        *v = c.f64(&format!("{what} orientation"))?;
    }
    Ok(TransformMsg { stamp_sec, stamp_nsec, parent, child, translation: t, rotation: q })
}

/// Decodes a `nav_msgs/Odometry` (ROS 1 serialization when `ros1`, else CDR) as one transform.
pub fn decode_odometry(buf: &[u8], ros1: bool) -> Result<TransformMsg, String> {
    let mut c = cursor(buf, ros1)?;
    transform_body(&mut c, ros1, "pose")
}

/// Decodes a `tf2_msgs/TFMessage` (ROS 1 serialization when `ros1`, else CDR).
pub fn decode_tf(buf: &[u8], ros1: bool) -> Result<Vec<TransformMsg>, String> {
    let mut c = cursor(buf, ros1)?;
    let n = c.u32("transforms")? as usize;
    // At least 76 bytes a transform (ROS 1: 16 header + 4 child + 56 numbers).
    if n.checked_mul(76).is_none_or(|b| b > buf.len()) {
        return Err(format!("transforms has {n} elements, more than the message ({} bytes) holds", buf.len()));
    }
    (0..n).map(|_| transform_body(&mut c, ros1, "transform")).collect()
}

impl LaserScanMsg {
    /// The scan as a [`LoggedScan`]. A negative angle_increment (an upside-down laser) is
    /// turned into the same beams in increasing-angle order, which is what [`Scan`] holds.
    /// `fallback_stamp` (the bag's receive time, seconds) stands in for a zero header stamp.
    pub fn into_logged(self, seq: usize, topic: &str, fallback_stamp: Option<f64>) -> Result<LoggedScan, String> {
        let (mut ranges, mut angle_min, mut inc) = (self.ranges, self.angle_min as f64, self.angle_increment as f64);
        if inc < 0.0 && !ranges.is_empty() {
            angle_min += inc * (ranges.len() - 1) as f64;
            inc = -inc;
            ranges.reverse();
        }
        let scan = Scan::new(ranges, angle_min, inc, self.range_max as f64).map_err(|e| e.to_string())?;
        let mut s = LoggedScan::new(seq, scan);
        s.stamp = if self.stamp_sec != 0 || self.stamp_nsec != 0 {
            Some(self.stamp_sec as f64 + self.stamp_nsec as f64 * 1e-9)
        } else {
            fallback_stamp
        };
        s.topic = Some(topic.to_string());
        s.frame = (!self.frame_id.is_empty()).then_some(self.frame_id);
        s.range_min = Some(self.range_min as f64);
        Ok(s)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub fn sample() -> LaserScanMsg {
        LaserScanMsg {
            stamp_sec: 1_600_000_000,
            stamp_nsec: 500_000_000,
            frame_id: "laser".into(),
            angle_min: -1.5,
            angle_max: 1.5,
            angle_increment: 1.0,
            time_increment: 0.0,
            scan_time: 0.1,
            range_min: 0.02,
            range_max: 30.0,
            ranges: vec![1.0, 2.0, f32::INFINITY, 4.0],
        }
    }

    /// A ROS 1 `std_msgs/Header`.
    fn ros1_header(seq: u32, sec: i64, nsec: u32, frame_id: &str) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend(seq.to_le_bytes());
        b.extend((sec as u32).to_le_bytes());
        b.extend(nsec.to_le_bytes());
        b.extend((frame_id.len() as u32).to_le_bytes());
        b.extend(frame_id.as_bytes());
        b
    }

    /// ROS 1 serialization, for building test bags.
    pub fn encode_ros1(m: &LaserScanMsg) -> Vec<u8> {
        let mut b = ros1_header(7, m.stamp_sec, m.stamp_nsec, &m.frame_id);
        for f in [m.angle_min, m.angle_max, m.angle_increment, m.time_increment, m.scan_time, m.range_min, m.range_max] {
            b.extend(f.to_le_bytes());
        }
        b.extend((m.ranges.len() as u32).to_le_bytes());
        for r in &m.ranges {
            b.extend(r.to_le_bytes());
        }
        b.extend(0u32.to_le_bytes());
        b
    }

    /// Writes ROS 1 (no padding) or little-endian CDR (aligned, NUL-ended strings).
    struct W {
        b: Vec<u8>,
        cdr: bool,
    }

    impl W {
        fn new(cdr: bool) -> Self {
            W { b: if cdr { vec![0, 1, 0, 0] } else { Vec::new() }, cdr }
        }
        fn align(&mut self, n: usize) {
            if self.cdr {
                while (self.b.len() - 4) % n != 0 {
                    self.b.push(0);
                }
            }
        }
        fn u32(&mut self, v: u32) {
            self.align(4);
            self.b.extend(v.to_le_bytes());
        }
        fn f64(&mut self, v: f64) {
            self.align(8);
            self.b.extend(v.to_le_bytes());
        }
        fn string(&mut self, s: &str) {
            self.u32(s.len() as u32 + self.cdr as u32);
            self.b.extend(s.as_bytes());
            if self.cdr {
                self.b.push(0);
            }
        }
        fn transform(&mut self, m: &TransformMsg) {
            if !self.cdr {
                self.u32(1); // header.seq
            }
            self.u32(m.stamp_sec as u32);
            self.u32(m.stamp_nsec);
            self.string(&m.parent);
            self.string(&m.child);
            for v in m.translation.iter().chain(&m.rotation) {
                self.f64(*v);
            }
        }
    }

    /// A `nav_msgs/Odometry` (covariance and twist zero), ROS 1 or CDR.
    pub fn encode_odometry(m: &TransformMsg, cdr: bool) -> Vec<u8> {
        let mut w = W::new(cdr);
        w.transform(m);
        for _ in 0..36 + 6 + 36 {
            w.f64(0.0);
        }
        w.b
    }

    /// A `tf2_msgs/TFMessage`, ROS 1 or CDR.
    pub fn encode_tf(ms: &[TransformMsg], cdr: bool) -> Vec<u8> {
        let mut w = W::new(cdr);
        w.u32(ms.len() as u32);
        for m in ms {
            w.transform(m);
        }
        w.b
    }

    pub fn transform(t: f64, parent: &str, child: &str, x: f64, y: f64, yaw: f64) -> TransformMsg {
        TransformMsg {
            stamp_sec: t.floor() as i64,
            stamp_nsec: ((t - t.floor()) * 1e9).round() as u32,
            parent: parent.into(),
            child: child.into(),
            translation: [x, y, 0.25],
            rotation: [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()],
        }
    }

    #[test]
    fn pose_messages_round_trip_and_truncation_is_an_error() {
        let a = transform(12.5, "odom", "base_link", 1.0, -2.0, 0.3);
        let b = transform(12.5, "map", "odom", 0.5, 0.25, -1.0);
        for cdr in [false, true] {
            assert_eq!(decode_odometry(&encode_odometry(&a, cdr), !cdr).unwrap(), a);
            let tf = encode_tf(&[a.clone(), b.clone()], cdr);
            assert_eq!(decode_tf(&tf, !cdr).unwrap(), [a.clone(), b.clone()]);
            for cut in [0, 9, 30, tf.len() - 1] {
                let e = decode_tf(&tf[..cut], !cdr).unwrap_err();
                assert!(e.contains("message ends at byte") || e.contains("shorter than") || e.contains("more than the message"), "{cut}: {e}");
            }
        }
        assert_eq!(pose_msg_kind("nav_msgs/msg/Odometry", None), Some(PoseMsgKind::Odometry));
        assert_eq!(pose_msg_kind("tf/tfMessage", None), Some(PoseMsgKind::Tf));
        assert_eq!(pose_msg_kind("x", Some(TF_MD5.as_bytes())), Some(PoseMsgKind::Tf));
        assert_eq!(pose_msg_kind("sensor_msgs/LaserScan", None), None);
    }

    fn encode_cdr(m: &LaserScanMsg, little: bool) -> Vec<u8> {
        let w = |v: u32| if little { v.to_le_bytes() } else { v.to_be_bytes() };
        let mut b = vec![0u8, little as u8, 0, 0];
        b.extend(w(m.stamp_sec as u32));
        b.extend(w(m.stamp_nsec));
        b.extend(w(m.frame_id.len() as u32 + 1));
        b.extend(m.frame_id.as_bytes());
        b.push(0);
        while (b.len() - 4) % 4 != 0 {
            b.push(0xAA);
        }
        for f in [m.angle_min, m.angle_max, m.angle_increment, m.time_increment, m.scan_time, m.range_min, m.range_max] {
            b.extend(w(f.to_bits()));
        }
        b.extend(w(m.ranges.len() as u32));
        for r in &m.ranges {
            b.extend(w(r.to_bits()));
        }
        b.extend(w(0));
        b
    }

    #[test]
    fn round_trips() {
        let m = sample();
        assert_eq!(decode_ros1(&encode_ros1(&m)).unwrap(), m);
        assert_eq!(decode_cdr(&encode_cdr(&m, true)).unwrap(), m);
        assert_eq!(decode_cdr(&encode_cdr(&m, false)).unwrap(), m);
    }

    #[test]
    fn truncated_messages_are_errors() {
        let m = sample();
        let b = encode_ros1(&m);
        for cut in [0, 3, 10, 30, b.len() - 8] {
            let e = decode_ros1(&b[..cut]).unwrap_err();
            assert!(e.contains("message ends at byte"), "{cut}: {e}");
        }
        let mut huge = encode_ros1(&m);
        let at = 4 * 3 + 4 + 5 + 28;
        huge[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_ros1(&huge).unwrap_err().contains("more than the message"));
        assert!(decode_cdr(&[0, 9, 0, 0, 1, 2, 3, 4]).unwrap_err().contains("not plain CDR"));
    }

    fn encode_pose_array_ros1(m: &PoseArrayMsg) -> Vec<u8> {
        let mut b = ros1_header(3, m.stamp_sec, m.stamp_nsec, &m.frame_id);
        b.extend((m.positions.len() as u32).to_le_bytes());
        for (p, o) in m.positions.iter().zip(&m.orientations) {
            for v in p.iter().chain(o) {
                b.extend(v.to_le_bytes());
            }
        }
        b
    }

    fn sample_poses() -> PoseArrayMsg {
        PoseArrayMsg {
            stamp_sec: 1_400_000_000,
            stamp_nsec: 7,
            frame_id: "laser".into(),
            positions: vec![[1.5, -0.25, 0.0], [1.75, 0.125, 0.0]],
            orientations: vec![[0.0, 0.0, 0.0, 1.0]; 2],
        }
    }

    #[test]
    fn pose_arrays_round_trip_and_truncation_is_an_error() {
        let m = sample_poses();
        let b = encode_pose_array_ros1(&m);
        assert_eq!(decode_pose_array_ros1(&b).unwrap(), m);
        for cut in [0, 10, 24, b.len() - 1] {
            let e = decode_pose_array_ros1(&b[..cut]).unwrap_err();
            assert!(e.contains("message ends at byte"), "{cut}: {e}");
        }
        let mut huge = b.clone();
        let at = 12 + 4 + 5;
        huge[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_pose_array_ros1(&huge).unwrap_err().contains("more than the message"));
    }

    #[test]
    fn negative_increment_is_flipped() {
        let mut m = sample();
        m.angle_min = 1.5;
        m.angle_increment = -1.0;
        let s = m.into_logged(3, "/scan", None).unwrap();
        assert_eq!(s.scan.angle_min, -1.5);
        assert_eq!(s.scan.angle_increment, 1.0);
        assert_eq!(s.scan.ranges[0], 4.0);
        assert_eq!(s.stamp, Some(1_600_000_000.5));
        assert_eq!(s.frame.as_deref(), Some("laser"));
    }
}
