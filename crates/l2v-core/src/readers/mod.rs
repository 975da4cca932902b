//! Log readers: what robots write, as scans with time and pose.

pub mod carmen;

use crate::scan::{Pose, Scan};

#[derive(Clone, Debug)]
pub struct LoggedScan {
    /// 0-based position of the scan in its log.
    pub seq: usize,
    pub scan: Scan,
    /// Seconds (log time), when the format has it.
    pub stamp: Option<f64>,
    /// The (corrected, where the log has one) pose in the log's map frame.
    pub pose: Option<Pose>,
}

/// Opens a file, decompressing gzip when the file starts with the gzip magic bytes.
pub fn open_maybe_gz(path: &std::path::Path) -> crate::Result<Box<dyn std::io::BufRead>> {
    use std::io::{BufReader, Read};
    let mut f = std::fs::File::open(path).map_err(|e| crate::Error::Read { path: path.display().to_string(), msg: e.to_string() })?;
    let mut magic = [0u8; 2];
    let n = f.read(&mut magic)?;
    let f = std::fs::File::open(path)?;
    if n == 2 && magic == [0x1f, 0x8b] {
        Ok(Box::new(BufReader::new(flate2::read::MultiGzDecoder::new(f))))
    } else {
        Ok(Box::new(BufReader::new(f)))
    }
}
