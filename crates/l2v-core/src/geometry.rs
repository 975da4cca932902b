//! Axis-aligned boxes of embeddings: the leaves of the `l2v` index and of the in-memory
//! stores are runs of rows with tight boxes, and the bounds ([`crate::bounds`]) are taken
//! over those boxes.

use crate::embedding::DIM;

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
