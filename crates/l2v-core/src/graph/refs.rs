//! The ε-graph as the `l2v` index stores it: each row's neighbours as *refs* (leaf unit and
//! slot, [`make_ref`]) to rows of any leaf, at most [`MAX_DEGREE`] per row.

use crate::geometry::squared_distance;
use crate::graph::{EpsilonGraph, GraphParams, Poll, POLL_EVERY};
use crate::embedding::Embedding;

/// Neighbours kept per row (the ε-graph's degree cap in the index).
pub const MAX_DEGREE: usize = 8;
/// Nearest rows within ε considered for them (see [`graph_refs`]).
const CANDIDATES: usize = 24;
/// An empty neighbour slot.
pub const NO_REF: u32 = u32::MAX;
/// Bits of a ref that hold the slot within its leaf: leaves hold at most 64 rows.
pub const SLOT_BITS: u32 = 6;
pub const MAX_LEAF_ROWS: usize = 1 << SLOT_BITS;
/// The largest leaf unit a ref can name.
pub const MAX_UNIT: u32 = (u32::MAX >> SLOT_BITS) - 1;

/// A row's address as its neighbours store it: the leaf's unit (the index uses the block
/// number) and the row's slot (0-based) in it; [`NO_REF`] if either is out of range.
pub fn make_ref(unit: u32, slot: usize) -> u32 {
    if unit > MAX_UNIT || slot >= MAX_LEAF_ROWS {
        NO_REF
    } else {
        (unit << SLOT_BITS) | slot as u32
    }
}

/// `(unit, slot)` of a ref.
pub fn split_ref(r: u32) -> (u32, usize) {
    (r >> SLOT_BITS, (r & (MAX_LEAF_ROWS as u32 - 1)) as usize)
}

/// The ε-graph of rows already in leaf order (runs of `leaf` rows), as refs: leaf `i` is
/// unit `unit_of_leaf(i)`. Nearest neighbours first, [`NO_REF`]-padded.
///
/// Each row keeps [`MAX_DEGREE`] of its `CANDIDATES` nearest rows within ε, chosen for
/// diversity (HNSW's neighbour heuristic): a candidate is skipped when it is nearer to a
/// neighbour already kept than to the row. Without it the M nearest of a row that has many
/// near-duplicates (a robot standing still, or a tiled benchmark) are all duplicates, the
/// graph falls apart into cliques, and Algorithm 1 cannot walk from one place to the next.
///
/// `poll` is called as [`Poll`] says (the index build passes the interrupt check).
pub fn graph_refs(rows: &[Embedding], leaf: usize, params: &GraphParams, unit_of_leaf: impl Fn(usize) -> u32, poll: Poll) -> Vec<[u32; MAX_DEGREE]> {
    assert!(leaf >= 1 && leaf <= MAX_LEAF_ROWS, "leaves hold 1 to {MAX_LEAF_ROWS} rows");
    let p = GraphParams { max_degree: CANDIDATES, ..params.clone() };
    let g = EpsilonGraph::build_polling(rows, &p, &mut *poll);
    let keep = params.max_degree.min(MAX_DEGREE);
    (0..rows.len())
        .map(|i| {
            if i % POLL_EVERY == POLL_EVERY - 1 {
                poll();
            }
            let mut out = [NO_REF; MAX_DEGREE];
            let mut kept: Vec<usize> = Vec::with_capacity(keep);
            let cands = g.neighbours(i);
            for &j in cands {
                let j = j as usize;
                let d = squared_distance(&rows[i], &rows[j]);
                if kept.iter().all(|&s| squared_distance(&rows[s], &rows[j]) > d) {
                    kept.push(j);
                    if kept.len() == keep {
                        break;
                    }
                }
            }
            // Fill up with the nearest skipped ones: a full list is never worse.
            for &j in cands {
                if kept.len() == keep {
                    break;
                }
                if !kept.contains(&(j as usize)) {
                    kept.push(j as usize);
                }
            }
            for (o, j) in out.iter_mut().zip(kept) {
                *o = make_ref(unit_of_leaf(j / leaf), j % leaf);
            }
            out
        })
        .collect()
}

/// Neighbours of a new row among `candidates` (embedding, ref): those within ε, nearest
/// first, at most [`MAX_DEGREE`] — how a row inserted after the build joins the graph.
pub fn neighbours_among(row: &Embedding, candidates: &[(Embedding, u32)], epsilon: f32) -> [u32; MAX_DEGREE] {
    let eps2 = if epsilon.is_finite() { epsilon * epsilon } else { f32::INFINITY };
    let mut c: Vec<(f32, u32)> = candidates.iter().map(|(e, r)| (squared_distance(row, e), *r)).filter(|(d, _)| *d <= eps2).collect();
    c.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut out = [NO_REF; MAX_DEGREE];
    for (o, (_, r)) in out.iter_mut().zip(c) {
        *o = r;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::embedding::DIM;

    #[test]
    fn refs_round_trip_and_saturate() {
        assert_eq!(split_ref(make_ref(12345, 63)), (12345, 63));
        assert_eq!(make_ref(MAX_UNIT + 1, 0), NO_REF);
        assert_eq!(make_ref(7, MAX_LEAF_ROWS), NO_REF);
    }

    #[test]
    fn new_rows_link_to_near_candidates_only() {
        let a = Embedding([0.0; DIM]);
        let mut b = a;
        b.0[0] = 0.5;
        let mut c = a;
        c.0[0] = 2.0;
        let got = neighbours_among(&a, &[(c, 3), (b, 7)], 1.0);
        assert_eq!(got[0], 7);
        assert_eq!(got[1], NO_REF);
    }
}
