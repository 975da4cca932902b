//! The paper's experiments (Results section) and the baselines they compare against, all
//! behind one [`Baseline`] trait so every method answers exactly the same queries.
//!
//! Pure computation: the caller supplies scans with their embeddings (the CLI's `l2v eval`
//! embeds them with the shipped encoder) through [`Embedder`], so everything here is testable
//! without a model runtime.

pub mod baselines;
pub mod episodes;
pub mod experiments;
pub mod metrics;
pub mod templates;

use crate::embedding::Embedding;
use crate::scan::{Scan, Window};

/// A scan as every method sees it: the ranges (with the beam window of a partial query)
/// and the shipped encoder's embedding of the same beams.
#[derive(Clone, Debug)]
pub struct Item {
    pub scan: Scan,
    pub window: Option<Window>,
    pub embedding: Embedding,
}

impl Item {
    /// The beams the item consists of (all of them, or its window).
    pub fn beams(&self) -> std::ops::RangeInclusive<usize> {
        match self.window {
            Some(w) => w.first..=w.last.min(self.scan.ranges.len() - 1),
            None => 0..=self.scan.ranges.len() - 1,
        }
    }

    /// Bearing of beam `i` (radians, robot frame).
    pub fn bearing(&self, i: usize) -> f64 {
        self.scan.angle_min + i as f64 * self.scan.angle_increment
    }

    /// Returns of the item's beams as (x, y) points in the robot frame, in beam order,
    /// within the bitmap's 10 m (what every geometric baseline looks at).
    pub fn points(&self) -> Vec<(f64, f64)> {
        self.beams()
            .filter_map(|i| {
                let r = self.scan.ranges[i] as f64;
                (crate::bitmap::is_return(r, self.scan.range_max) && r < crate::bitmap::RANGE_M).then(|| {
                    let a = self.bearing(i);
                    (r * a.cos(), r * a.sin())
                })
            })
            .collect()
    }
}

/// Embeds scans (or beam windows of scans) the way the database does: bitmap, then encoder.
pub trait Embedder {
    fn embed(&mut self, scans: &[(&Scan, Option<Window>)]) -> crate::Result<Vec<Embedding>>;
}

/// Turns scans into [`Item`]s with one batched pass through the embedder.
pub fn items(embedder: &mut dyn Embedder, scans: Vec<(Scan, Option<Window>)>) -> crate::Result<Vec<Item>> {
    let refs: Vec<(&Scan, Option<Window>)> = scans.iter().map(|(s, w)| (s, *w)).collect();
    let e = embedder.embed(&refs)?;
    Ok(scans.into_iter().zip(e).map(|((scan, window), embedding)| Item { scan, window, embedding }).collect())
}

/// A retrieval method: what it stores per database scan and how it scores a query against
/// every stored scan (higher = more similar).
pub trait Baseline: Sync {
    /// Short name, used in tables and CSV.
    fn name(&self) -> &'static str;
    /// The row of the paper's tables it stands for, if any.
    fn paper_row(&self) -> Option<&'static str>;
    /// Builds the stored representation of a database.
    fn index<'a>(&'a self, db: &'a [Item]) -> Box<dyn Index + 'a>;
}

/// A database as one method stores it.
pub trait Index: Sync {
    /// The similarity of `query` to every database scan, in database order.
    fn scores(&self, query: &Item) -> Vec<f32>;
    /// Bytes of the stored representation of database scan `i`.
    fn bytes(&self, i: usize) -> usize;
}

/// The five methods of `l2v eval`, in table order.
pub fn all_baselines(mlp: crate::similarity::SimilarityMlp) -> Vec<Box<dyn Baseline>> {
    vec![
        Box::new(baselines::raw_scan::RawScan),
        Box::new(baselines::keypoints::Keypoints::default()),
        Box::new(baselines::scan_context::ScanContext::default()),
        Box::new(baselines::embedding_l2::EmbeddingL2),
        Box::new(baselines::laser2vec::Laser2Vec { mlp }),
    ]
}

/// Runs `f` over `items` on every available core (queries are independent), keeping order.
pub fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).min(items.len().max(1));
    if threads <= 1 {
        return items.iter().map(f).collect();
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut out: Vec<(usize, R)> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if i >= items.len() {
                            break mine;
                        }
                        mine.push((i, f(&items[i])));
                    }
                })
            })
            .collect();
        hs.into_iter().flat_map(|h| h.join().expect("a worker panicked")).collect()
    });
    out.sort_by_key(|(i, _)| *i);
    out.into_iter().map(|(_, r)| r).collect()
}

#[cfg(test)]
pub(crate) mod test_util {
    use super::*;

    /// A 181-beam, 180° scan with the given ranges function of the bearing.
    pub fn scan(f: impl Fn(f64) -> f32) -> Scan {
        let inc = std::f64::consts::PI / 180.0;
        let ranges = (0..181).map(|i| f(-std::f64::consts::FRAC_PI_2 + i as f64 * inc)).collect();
        Scan::new(ranges, -std::f64::consts::FRAC_PI_2, inc, 30.0).unwrap()
    }

    /// A room of half-width `w` and depth `d` ahead, seen from its back wall's middle.
    pub fn room(w: f64, d: f64) -> Scan {
        scan(|a| {
            let (c, s) = (a.cos(), a.sin());
            let to_front = if c > 1e-9 { d / c } else { f64::INFINITY };
            let to_side = if s.abs() > 1e-9 { w / s.abs() } else { f64::INFINITY };
            to_front.min(to_side) as f32
        })
    }

    /// An embedder for tests: the mean of occupied rows and columns of the bitmap, and
    /// the count, spread over the 32 values (deterministic, depends on the beams).
    pub struct FakeEmbedder;
    impl Embedder for FakeEmbedder {
        fn embed(&mut self, scans: &[(&Scan, Option<Window>)]) -> crate::Result<Vec<Embedding>> {
            Ok(scans
                .iter()
                .map(|(s, w)| {
                    let bm = crate::bitmap::rasterize(s, *w);
                    let mut e = [0f32; 32];
                    for (i, &p) in bm.0.iter().enumerate() {
                        if p != 0 {
                            e[(i / 256) / 8] += 0.01;
                        }
                    }
                    Embedding(e)
                })
                .collect())
        }
    }

    pub fn item(s: Scan) -> Item {
        items(&mut FakeEmbedder, vec![(s, None)]).unwrap().remove(0)
    }
}
