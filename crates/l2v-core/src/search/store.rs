//! Where Algorithm 1's leaves live: a [`LeafStore`] reads a leaf's rows ([`LeafRows`]) —
//! index pages in the extension, [`MemoryLeaves`] in tests and benchmarks, the rows of an
//! in-memory index as one-row leaves in [`super::evaluators::RowLeaves`].

use crate::embedding::{Embedding, DIM};
use crate::geometry::{bounding_box, order_into_leaves, Axes};
use crate::graph::refs::{graph_refs, split_ref, MAX_DEGREE, NO_REF};
use crate::graph::GraphParams;

/// One leaf's rows as read from storage.
pub struct LeafRows {
    pub embeddings: Vec<Embedding>,
    /// The row's key (the index: its heap TID as a number); ties go to the smaller key.
    pub keys: Vec<i64>,
    /// `degree` refs per row, nearest first, [`NO_REF`]-padded.
    neighbours: Vec<u32>,
    degree: usize,
}

impl Default for LeafRows {
    fn default() -> Self {
        LeafRows::new(MAX_DEGREE)
    }
}

impl LeafRows {
    /// Rows with up to `degree` neighbours each (the store's [`LeafStore::degree`]).
    pub fn new(degree: usize) -> Self {
        LeafRows { embeddings: Vec::new(), keys: Vec::new(), neighbours: Vec::new(), degree }
    }

    pub fn clear(&mut self) {
        self.embeddings.clear();
        self.keys.clear();
        self.neighbours.clear();
    }

    /// Appends a row; its neighbour refs beyond `degree` are dropped, missing ones padded.
    pub fn push(&mut self, embedding: Embedding, key: i64, neighbours: &[u32]) {
        self.embeddings.push(embedding);
        self.keys.push(key);
        let n = neighbours.len().min(self.degree);
        self.neighbours.extend_from_slice(&neighbours[..n]);
        self.neighbours.extend(std::iter::repeat_n(NO_REF, self.degree - n));
    }

    /// Neighbour refs kept per row.
    pub fn degree(&self) -> usize {
        self.degree
    }

    /// Row `r`'s neighbour refs ([`NO_REF`]-padded).
    pub fn neighbours(&self, r: usize) -> &[u32] {
        &self.neighbours[r * self.degree..(r + 1) * self.degree]
    }
}

/// Where the leaves live (index pages, or memory in tests and benchmarks).
pub trait LeafStore {
    /// Appends the rows of leaf `leaf` (0-based, in the order the bounds were given) to `out`.
    fn read_leaf(&mut self, leaf: usize, out: &mut LeafRows);
    /// Appends only the rows of leaf `leaf` that `keep` accepts; returns the rows the leaf
    /// has. A store reading pages tests them where they lie, so rows left out are not
    /// copied (the distance gate leaves out most rows a descent reads).
    fn read_leaf_where(&mut self, leaf: usize, out: &mut LeafRows, keep: &mut dyn FnMut(&[f32; DIM]) -> bool) -> usize {
        let start = out.embeddings.len();
        self.read_leaf(leaf, out);
        let n = out.embeddings.len() - start;
        let degree = out.degree;
        let mut w = start;
        for r in start..start + n {
            if keep(&out.embeddings[r].0) {
                out.embeddings[w] = out.embeddings[r];
                out.keys[w] = out.keys[r];
                out.neighbours.copy_within(r * degree..(r + 1) * degree, w * degree);
                w += 1;
            }
        }
        out.embeddings.truncate(w);
        out.keys.truncate(w);
        out.neighbours.truncate(w * degree);
        n
    }
    /// The leaf holding the row `r` names, if any.
    fn leaf_of(&self, r: u32) -> Option<usize>;
    /// Neighbour refs per row ([`LeafRows::new`]).
    fn degree(&self) -> usize {
        MAX_DEGREE
    }
}

/// Leaves in memory, for tests and benchmarks; a ref's unit is the leaf's position.
pub struct MemoryLeaves {
    pub leaves: Vec<LeafRows>,
    /// The rows' principal axes, along which the leaves were split, and each leaf's box there
    /// (low, high), as the index keeps them ([`Self::unit_boxes`]).
    pub axes: Axes,
    pub boxes_in_axes: Vec<([f32; DIM], [f32; DIM])>,
}

impl MemoryLeaves {
    /// Leaves of `leaf` rows over `rows` (ids in `ids`), ordered and linked as the index
    /// builds them; returns the store and each leaf's box.
    pub fn build(ids: &[i64], rows: &[Embedding], leaf: usize, graph: &GraphParams) -> (MemoryLeaves, Vec<(Embedding, Embedding)>) {
        MemoryLeaves::build_in(ids, rows, leaf, graph, Axes::principal(rows, |r| &r.0))
    }

    /// [`Self::build`] with the leaves split along `axes` (the identity: the index before
    /// principal axes, for comparison).
    pub fn build_in(ids: &[i64], rows: &[Embedding], leaf: usize, graph: &GraphParams, axes: Axes) -> (MemoryLeaves, Vec<(Embedding, Embedding)>) {
        let mut order: Vec<(Embedding, i64)> = rows.iter().copied().zip(ids.iter().copied()).collect();
        let boxes_in_axes = order_into_leaves(&mut order, leaf, &axes, |r| &r.0 .0);
        let embs: Vec<Embedding> = order.iter().map(|r| r.0).collect();
        let refs = graph_refs(&embs, leaf, graph, |i| i as u32, &mut || {});
        let mut leaves = Vec::new();
        let mut boxes = Vec::new();
        for (c, chunk) in order.chunks(leaf).enumerate() {
            let (lo, hi) = bounding_box(chunk.iter().map(|r| &r.0 .0));
            boxes.push((Embedding(lo), Embedding(hi)));
            let mut rows = LeafRows::default();
            for (i, r) in chunk.iter().enumerate() {
                rows.push(r.0, r.1, &refs[c * leaf + i]);
            }
            leaves.push(rows);
        }
        (MemoryLeaves { leaves, axes, boxes_in_axes }, boxes)
    }

    /// The descent's keys as the index keeps them: the principal axes and the leaves' boxes
    /// there, lows and highs (`UnitBoxes::with_keys`).
    pub fn keys(&self) -> (Axes, Vec<f32>, Vec<f32>) {
        (self.axes.clone(), self.boxes_in_axes.iter().flat_map(|b| b.0).collect(), self.boxes_in_axes.iter().flat_map(|b| b.1).collect())
    }
}

impl LeafStore for MemoryLeaves {
    fn read_leaf(&mut self, leaf: usize, out: &mut LeafRows) {
        let l = &self.leaves[leaf];
        out.embeddings.extend_from_slice(&l.embeddings);
        out.keys.extend_from_slice(&l.keys);
        out.neighbours.extend_from_slice(&l.neighbours);
        debug_assert_eq!(out.degree, l.degree);
    }

    fn leaf_of(&self, r: u32) -> Option<usize> {
        let (unit, slot) = split_ref(r);
        self.leaves.get(unit as usize).filter(|l| slot < l.keys.len()).map(|_| unit as usize)
    }
}
