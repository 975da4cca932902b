//! Axis-aligned boxes of embeddings: the leaves of the `l2v` index and of the in-memory
//! stores are runs of rows with tight boxes, and the bounds ([`crate::bounds`]) are taken
//! over those boxes.

use crate::embedding::{Embedding, DIM};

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
/// (so a group's is at most its children's). Vectorised where the CPU allows (the same IEEE
/// operations in the same order either way, so the same bits).
pub fn box_squared_distance(q: &[f32; DIM], lo: &[f32; DIM], hi: &[f32; DIM]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the feature was just detected.
        return unsafe { box_squared_distance_avx2(q, lo, hi) };
    }
    box_squared_distance_portable(q, lo, hi)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn box_squared_distance_avx2(q: &[f32; DIM], lo: &[f32; DIM], hi: &[f32; DIM]) -> f32 {
    box_squared_distance_portable(q, lo, hi)
}

#[inline(always)]
fn box_squared_distance_portable(q: &[f32; DIM], lo: &[f32; DIM], hi: &[f32; DIM]) -> f32 {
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

/// `‖a − b‖²` in 8 lanes, vectorised where the CPU allows (the same bits either way).
pub fn squared_distance(a: &Embedding, b: &Embedding) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the feature was just detected.
        return unsafe { squared_distance_avx2(a, b) };
    }
    squared_distance_portable(a, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn squared_distance_avx2(a: &Embedding, b: &Embedding) -> f32 {
    squared_distance_portable(a, b)
}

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
    fn vectorised_distances_have_the_portable_bits() {
        let mut r = crate::graph::SplitMix64(3);
        for _ in 0..200 {
            let v = |r: &mut crate::graph::SplitMix64| std::array::from_fn::<f32, DIM, _>(|_| (r.below(2001) as f32 - 1000.0) * 1e-3);
            let (q, a, b) = (v(&mut r), v(&mut r), v(&mut r));
            let (lo, hi) = (std::array::from_fn(|d| a[d].min(b[d])), std::array::from_fn(|d| a[d].max(b[d])));
            assert_eq!(box_squared_distance(&q, &lo, &hi).to_bits(), box_squared_distance_portable(&q, &lo, &hi).to_bits());
            assert_eq!(squared_distance(&Embedding(q), &Embedding(a)).to_bits(), squared_distance_portable(&Embedding(q), &Embedding(a)).to_bits());
        }
    }
}
