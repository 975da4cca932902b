//! Axis-aligned boxes of embeddings: the leaves of the `l2v` index and of the in-memory
//! stores are runs of rows with tight boxes, and the bounds ([`crate::bounds`]) are taken
//! over those boxes.

use crate::embedding::{Embedding, DIM};

/// `pub fn $name` running `$portable` compiled for AVX2 where the CPU has it: the same IEEE
/// operations in the same order, so the same bits, in wider registers.
macro_rules! vectorised {
    ($(#[$doc:meta])* pub fn $name:ident($($a:ident: $t:ty),*) -> $r:ty = $portable:ident) => {
        $(#[$doc])*
        pub fn $name($($a: $t),*) -> $r {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                #[target_feature(enable = "avx2")]
                unsafe fn wide($($a: $t),*) -> $r {
                    $portable($($a),*)
                }
                // SAFETY: the feature was just detected.
                return unsafe { wide($($a),*) };
            }
            $portable($($a),*)
        }
    };
}

/// Orders `rows` so that consecutive runs of `leaf` rows have tight boxes: split on the
/// widest dimension at a multiple of `leaf` rows near the median, recursively.
pub fn order_into_leaves<T>(rows: &mut [T], leaf: usize, emb: fn(&T) -> &[f32; DIM]) {
    let leaf = leaf.max(1);
    if rows.len() <= leaf {
        return;
    }
    let (lo, hi) = bounding_box(rows.iter().map(emb));
    let dim = (0..DIM).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b]))).unwrap_or(0);
    let split = (rows.len().div_ceil(leaf) / 2) * leaf;
    rows.select_nth_unstable_by(split, |a, b| emb(a)[dim].total_cmp(&emb(b)[dim]));
    let (left, right) = rows.split_at_mut(split);
    order_into_leaves(left, leaf, emb);
    order_into_leaves(right, leaf, emb);
}

/// Box of a set of embeddings.
pub fn bounding_box<'a>(rows: impl Iterator<Item = &'a [f32; DIM]>) -> ([f32; DIM], [f32; DIM]) {
    let mut lo = [f32::INFINITY; DIM];
    let mut hi = [f32::NEG_INFINITY; DIM];
    for r in rows {
        for d in 0..DIM {
            lo[d] = lo[d].min(r[d]);
            hi[d] = hi[d].max(r[d]);
        }
    }
    (lo, hi)
}

/// Squared L2 distance from `q` to the nearest point of the box `lo..=hi` (0 inside it): a
/// lower bound of `q`'s distance to every row in the box; a box holding another is no farther
/// (so a group's is at most its children's). The reference [`coarse_squared_distance`] is
/// tested against (the search keys units by their coarse boxes).
#[cfg(test)]
fn box_squared_distance(q: &[f32; DIM], lo: &[f32; DIM], hi: &[f32; DIM]) -> f32 {
    let mut acc = [0f32; 8];
    for c in 0..DIM / 8 {
        for l in 0..8 {
            let d = c * 8 + l;
            let x = (lo[d] - q[d]).max(q[d] - hi[d]).max(0.0);
            acc[l] += x * x;
        }
    }
    acc.iter().sum()
}

vectorised!(
    /// `‖a − b‖²` in 8 lanes, vectorised where the CPU allows (the same bits either way).
    pub fn squared_distance(a: &Embedding, b: &Embedding) -> f32 = squared_distance_portable
);

#[inline(always)]
fn squared_distance_portable(a: &Embedding, b: &Embedding) -> f32 {
    let mut acc = [0f32; 8];
    for (ca, cb) in a.0.chunks_exact(8).zip(b.0.chunks_exact(8)) {
        for l in 0..8 {
            let d = ca[l] - cb[l];
            acc[l] += d * d;
        }
    }
    (acc[0] + acc[4]) + (acc[1] + acc[5]) + (acc[2] + acc[6]) + (acc[3] + acc[7])
}

/// Boxes on a grid of 255 steps per dimension over a frame (the box of them all): a unit's
/// box as `DIM` low then `DIM` high codes, 64 bytes instead of 256, each rounded outward, so a
/// coarse box holds its box and a group's coarse box its children's. A descent that keys units
/// by their distance to the query ([`coarse_squared_distance`]) meets thousands of boxes a
/// query, scattered over the units: a quarter of the bytes is a quarter of the cache misses.
#[derive(Debug, Clone)]
pub struct CoarseBoxes {
    origin: [f32; DIM],
    step: [f32; DIM],
    codes: Vec<u8>,
}

impl CoarseBoxes {
    /// The boxes `lo[i·DIM..]`, `hi[i·DIM..]` on the grid over `frame`.
    pub fn new(lo: &[f32], hi: &[f32], frame: &([f32; DIM], [f32; DIM])) -> CoarseBoxes {
        let origin = frame.0;
        let step: [f32; DIM] = std::array::from_fn(|d| {
            let w = (frame.1[d] - frame.0[d]) / 255.0;
            if w > 0.0 && w.is_finite() { w } else { 1.0 }
        });
        let mut codes = Vec::with_capacity(lo.len() * 2);
        for (l, h) in lo.chunks_exact(DIM).zip(hi.chunks_exact(DIM)) {
            codes.extend((0..DIM).map(|d| ((l[d] - origin[d]) / step[d]).floor().clamp(0.0, 255.0) as u8));
            codes.extend((0..DIM).map(|d| ((h[d] - origin[d]) / step[d]).ceil().clamp(0.0, 255.0) as u8));
        }
        CoarseBoxes { origin, step, codes }
    }

    /// The query in grid units and the squared step per dimension, for
    /// [`coarse_squared_distance`].
    pub fn query(&self, q: &[f32; DIM]) -> CoarseQuery {
        CoarseQuery { at: std::array::from_fn(|d| (q[d] - self.origin[d]) / self.step[d]), step2: self.step.map(|s| s * s) }
    }

    /// Unit `i`'s codes.
    pub fn unit(&self, i: usize) -> &[u8; 2 * DIM] {
        self.codes[i * 2 * DIM..(i + 1) * 2 * DIM].try_into().expect("2·DIM codes a unit")
    }

    pub fn heap_bytes(&self) -> usize {
        self.codes.capacity()
    }
}

/// A query prepared for [`coarse_squared_distance`].
#[derive(Debug, Clone)]
pub struct CoarseQuery {
    at: [f32; DIM],
    step2: [f32; DIM],
}

vectorised!(
    /// Squared L2 distance from the query to the nearest point of a coarse box (0 inside it):
    /// a lower bound of its distance to every row in the box, up to rounding, and a group's is
    /// at most its children's. Vectorised where the CPU allows (the same bits).
    pub fn coarse_squared_distance(q: &CoarseQuery, codes: &[u8; 2 * DIM]) -> f32 = coarse_squared_distance_portable
);

#[inline(always)]
fn coarse_squared_distance_portable(q: &CoarseQuery, codes: &[u8; 2 * DIM]) -> f32 {
    let (lo, hi) = codes.split_at(DIM);
    let mut acc = [0f32; 8];
    for c in 0..DIM / 8 {
        for l in 0..8 {
            let d = c * 8 + l;
            let x = (lo[d] as f32 - q.at[d]).max(q.at[d] - hi[d] as f32).max(0.0);
            acc[l] += x * x * q.step2[d];
        }
    }
    acc.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_distance_is_zero_inside_and_nearest_point_outside() {
        let (lo, hi) = ([0f32; DIM], [1f32; DIM]);
        assert_eq!(box_squared_distance(&[0.5; DIM], &lo, &hi), 0.0);
        let mut q = [0.5f32; DIM];
        (q[0], q[7]) = (3.0, -2.0);
        assert_eq!(box_squared_distance(&q, &lo, &hi), 4.0 + 4.0);
        // A box holding another is no farther.
        let (lo2, hi2) = ([-1f32; DIM], [1f32; DIM]);
        assert!(box_squared_distance(&q, &lo2, &hi2) <= box_squared_distance(&q, &lo, &hi));
    }

    #[test]
    fn coarse_boxes_hold_their_boxes_and_keep_the_distance_order() {
        let mut r = crate::graph::SplitMix64(5);
        let v = |r: &mut crate::graph::SplitMix64| std::array::from_fn::<f32, DIM, _>(|_| (r.below(2001) as f32 - 1000.0) * 1e-3);
        let boxes: Vec<([f32; DIM], [f32; DIM])> = (0..50).map(|_| {
            let (a, b) = (v(&mut r), v(&mut r));
            (std::array::from_fn(|d| a[d].min(b[d])), std::array::from_fn(|d| a[d].max(b[d])))
        }).collect();
        let lo: Vec<f32> = boxes.iter().flat_map(|b| b.0).collect();
        let hi: Vec<f32> = boxes.iter().flat_map(|b| b.1).collect();
        let frame = bounding_box(boxes.iter().flat_map(|b| [&b.0, &b.1]));
        let coarse = CoarseBoxes::new(&lo, &hi, &frame);
        for _ in 0..50 {
            let q = v(&mut r);
            let cq = coarse.query(&q);
            for (i, b) in boxes.iter().enumerate() {
                let (exact, grid) = (box_squared_distance(&q, &b.0, &b.1), coarse_squared_distance(&cq, coarse.unit(i)));
                // Widened by at most a step a side: no farther, and not much nearer.
                assert!(grid <= exact * (1.0 + 1e-4) + 1e-9, "{grid} > {exact}");
                let slack: f32 = (0..DIM).map(|d| { let s = (frame.1[d] - frame.0[d]) / 255.0; s * s }).sum::<f32>().sqrt();
                assert!(grid.sqrt() >= exact.sqrt() - slack * 1.01, "{grid} against {exact}");
                assert_eq!(grid.to_bits(), coarse_squared_distance_portable(&cq, coarse.unit(i)).to_bits());
            }
            // Inside a box: 0.
            let c = coarse.query(&std::array::from_fn(|d| 0.5 * (boxes[0].0[d] + boxes[0].1[d])));
            assert_eq!(coarse_squared_distance(&c, coarse.unit(0)), 0.0);
        }
    }

    #[test]
    fn vectorised_distances_have_the_portable_bits() {
        let mut r = crate::graph::SplitMix64(3);
        for _ in 0..200 {
            let v = |r: &mut crate::graph::SplitMix64| std::array::from_fn::<f32, DIM, _>(|_| (r.below(2001) as f32 - 1000.0) * 1e-3);
            let (q, a) = (v(&mut r), v(&mut r));
            assert_eq!(squared_distance(&Embedding(q), &Embedding(a)).to_bits(), squared_distance_portable(&Embedding(q), &Embedding(a)).to_bits());
        }
    }
}
