//! The paper's preprocessing: a 2D scan becomes a 256×256 bitmap of its returns in
//! Cartesian coordinates, robot at the centre, 10 m range. The exact rules are the contract
//! `l2v-bitmap/1` in `docs/model-bundle.md`; `training/l2v_training/bitmap.py` implements the
//! same rules and a test checks both give identical bits on real scans.

use crate::scan::{Scan, Window};

pub const SIZE: usize = 256;
pub const RANGE_M: f64 = 10.0;
/// 20 m / 256 px = 0.078125 m, exact in binary (the paper's "8 cm pixels").
pub const PIXEL_M: f64 = 2.0 * RANGE_M / SIZE as f64;
pub const FORMAT: &str = "l2v-bitmap/1";

/// Row-major occupancy bitmap, one byte per pixel (0 or 1). Row 0 is furthest ahead of the
/// robot, column 0 furthest to its left.
#[derive(Clone, PartialEq, Eq)]
pub struct Bitmap(pub Box<[u8; SIZE * SIZE]>);

impl Bitmap {
    pub fn empty() -> Self {
        Bitmap(Box::new([0u8; SIZE * SIZE]))
    }
    pub fn get(&self, row: usize, col: usize) -> bool {
        self.0[row * SIZE + col] != 0
    }
    pub fn occupied(&self) -> usize {
        self.0.iter().filter(|&&p| p != 0).count()
    }
    pub fn as_bytes(&self) -> &[u8] {
        &self.0[..]
    }
    /// The network's input: 0.0/1.0 floats in the same layout.
    pub fn write_f32(&self, out: &mut [f32]) {
        for (o, &p) in out.iter_mut().zip(self.0.iter()) {
            *o = p as f32;
        }
    }
    pub fn sha256_hex(&self) -> String {
        crate::util::sha256_hex(self.as_bytes())
    }
}

/// Is this reading a laser return? NaN, ±inf, ≤ 0 and ≥ `range_max` mean "no return".
#[inline]
pub fn is_return(r: f64, range_max: f64) -> bool {
    r.is_finite() && r > 0.0 && r < range_max
}

/// Pixel of a return at range `r` (m) and bearing `a` (rad), if inside the bitmap.
#[inline]
pub fn pixel_of(r: f64, a: f64) -> Option<(usize, usize)> {
    let x = r * a.cos();
    let y = r * a.sin();
    let row = ((RANGE_M - x) / PIXEL_M).floor();
    let col = ((RANGE_M - y) / PIXEL_M).floor();
    if (0.0..SIZE as f64).contains(&row) && (0.0..SIZE as f64).contains(&col) {
        Some((row as usize, col as usize))
    } else {
        None
    }
}

/// Rasterize the beams of `window` (the whole scan when `None`).
pub fn rasterize(scan: &Scan, window: Option<Window>) -> Bitmap {
    let mut bm = Bitmap::empty();
    let w = window.unwrap_or(Window { first: 0, last: scan.ranges.len().saturating_sub(1) });
    if scan.ranges.is_empty() {
        return bm;
    }
    for i in w.first..=w.last.min(scan.ranges.len() - 1) {
        let r = scan.ranges[i] as f64;
        if !is_return(r, scan.range_max) {
            continue;
        }
        let a = scan.angle_min + (i as f64) * scan.angle_increment;
        if let Some((row, col)) = pixel_of(r, a) {
            bm.0[row * SIZE + col] = 1;
        }
    }
    bm
}

/// The bitmap as a greyscale PNG (returns white on black), so people can see what the
/// model sees.
pub fn to_png(bm: &Bitmap) -> Vec<u8> {
    let pixels: Vec<u8> = bm.0.iter().map(|&p| if p != 0 { 255 } else { 0 }).collect();
    let img = image::GrayImage::from_raw(SIZE as u32, SIZE as u32, pixels).expect("256x256 buffer");
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).expect("PNG encoding of an in-memory image");
    out.into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(ranges: Vec<f32>, angle_min: f64, inc: f64) -> Scan {
        Scan::new(ranges, angle_min, inc, 10.0).unwrap()
    }

    #[test]
    fn straight_ahead_one_metre() {
        let bm = rasterize(&scan(vec![1.0], 0.0, 0.01), None);
        // row = floor((10 - 1) / 0.078125) = 115, col = floor(10 / 0.078125) = 128
        assert!(bm.get(115, 128));
        assert_eq!(bm.occupied(), 1);
    }

    #[test]
    fn left_is_left() {
        let bm = rasterize(&scan(vec![2.0], std::f64::consts::FRAC_PI_2, 0.01), None);
        // y = 2 → col = floor(8 / 0.078125) = 102; x = 2·cos(π/2) ≈ 1e-16 vanishes in 10 − x
        assert_eq!(bm.occupied(), 1);
        assert!(bm.get(128, 102));
    }

    #[test]
    fn no_return_rules() {
        let s = Scan::new(vec![f32::NAN, f32::INFINITY, -1.0, 0.0, 10.0, 12.0, 3.0], 0.0, 0.1, 10.0).unwrap();
        let bm = rasterize(&s, None);
        assert_eq!(bm.occupied(), 1, "only the 3 m reading is a return");
    }

    #[test]
    fn window_keeps_angles() {
        let s = scan(vec![1.0, 1.0, 1.0], -0.5, 0.5);
        let full = rasterize(&s, None);
        let mid = rasterize(&s, Some(Window { first: 1, last: 1 }));
        assert_eq!(full.occupied(), 3);
        assert_eq!(mid.occupied(), 1);
        assert!(mid.get(115, 128), "beam 1 keeps bearing 0");
    }

    #[test]
    fn png_roundtrip() {
        let bm = rasterize(&scan(vec![1.0, 2.0, 3.0], -0.3, 0.3), None);
        let png = to_png(&bm);
        let img = image::load_from_memory(&png).unwrap().to_luma8();
        assert_eq!(img.dimensions(), (256, 256));
        assert_eq!(img.get_pixel(128, 102).0[0], 255, "beam 1: 2 m straight ahead");
        assert_eq!(img.pixels().filter(|p| p.0[0] == 255).count(), 3);
    }
}
