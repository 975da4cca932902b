//! A 2D laser scan as robots log it: ranges over evenly spaced bearings.

use crate::error::{Error, Result};

/// The most beams a scan may have: far beyond any 2D LiDAR (a 0.01° scanner has 36,000),
/// small enough that a bad call cannot make the server allocate without bound.
pub const MAX_BEAMS: usize = 100_000;

#[derive(Clone, Debug, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

#[derive(Clone, Debug)]
pub struct Scan {
    /// Metres; NaN, ±inf, ≤ 0 or ≥ `range_max` mean "no return".
    pub ranges: Vec<f32>,
    /// Bearing of beam 0, radians, robot frame (x forward, y left).
    pub angle_min: f64,
    /// Radians between neighbouring beams, > 0.
    pub angle_increment: f64,
    /// Readings at or above this are "no return".
    pub range_max: f64,
}

/// A contiguous run of beams `first..=last` (0-based, inclusive): the paper's subset
/// selection, a partial scan.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub first: usize,
    pub last: usize,
}

impl Scan {
    /// A checked scan: the parameters every SQL entry point validates.
    pub fn new(ranges: Vec<f32>, angle_min: f64, angle_increment: f64, range_max: f64) -> Result<Self> {
        if ranges.is_empty() {
            return Err(Error::InvalidScan("ranges is empty".into()));
        }
        if ranges.len() > MAX_BEAMS {
            return Err(Error::InvalidScan(format!("{} beams is more than the limit of {MAX_BEAMS}", ranges.len())));
        }
        if !angle_min.is_finite() {
            return Err(Error::InvalidScan(format!("angle_min must be finite, got {angle_min}")));
        }
        if !(angle_increment.is_finite() && angle_increment > 0.0) {
            return Err(Error::InvalidScan(format!("angle_increment must be positive and finite, got {angle_increment}")));
        }
        if angle_increment * ranges.len() as f64 > 4.0 * std::f64::consts::PI {
            return Err(Error::InvalidScan(format!(
                "{} beams × angle_increment {angle_increment} spans more than two turns",
                ranges.len()
            )));
        }
        if range_max.is_nan() || range_max <= 0.0 {
            return Err(Error::InvalidScan(format!("range_max must be positive, got {range_max}")));
        }
        Ok(Scan { ranges, angle_min, angle_increment, range_max })
    }

    /// Checks a window against this scan.
    pub fn window(&self, first: i64, last: i64) -> Result<Window> {
        Window::within(first, last, self.ranges.len())
    }
}

impl Window {
    /// Checks a window against a scan of `beams` beams (for callers that know the count
    /// before they have the ranges, e.g. a viewer validating a form).
    pub fn within(first: i64, last: i64, beams: usize) -> Result<Window> {
        let n = beams as i64;
        if first < 0 || last < first || last >= n {
            return Err(Error::InvalidScan(format!(
                "beam window [{first}, {last}] must satisfy 0 <= first_beam <= last_beam < {n} (the number of beams)"
            )));
        }
        Ok(Window { first: first as usize, last: last as usize })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_parameters() {
        assert!(Scan::new(vec![], 0.0, 0.1, 10.0).is_err());
        assert!(Scan::new(vec![1.0], 0.0, 0.0, 10.0).is_err());
        assert!(Scan::new(vec![1.0], 0.0, -0.1, 10.0).is_err());
        assert!(Scan::new(vec![1.0], f64::NAN, 0.1, 10.0).is_err());
        assert!(Scan::new(vec![1.0], 0.0, f64::INFINITY, 10.0).is_err());
        assert!(Scan::new(vec![1.0], 0.0, 0.1, 0.0).is_err());
        assert!(Scan::new(vec![1.0], 0.0, 0.1, f64::NAN).is_err());
        assert!(Scan::new(vec![1.0; MAX_BEAMS + 1], 0.0, 1e-6, 10.0).is_err());
        assert!(Scan::new(vec![1.0; 10], 0.0, 2.0, 10.0).is_err(), "more than two turns");
        assert!(Scan::new(vec![1.0], 0.0, 0.1, f64::INFINITY).is_ok());
    }

    #[test]
    fn windows() {
        let s = Scan::new(vec![1.0; 10], 0.0, 0.1, 10.0).unwrap();
        assert_eq!(s.window(2, 5).unwrap(), Window { first: 2, last: 5 });
        assert!(s.window(-1, 5).is_err());
        assert!(s.window(5, 2).is_err());
        assert!(s.window(0, 10).is_err());
    }
}
