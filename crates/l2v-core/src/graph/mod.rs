//! The paper's ε-graph over embeddings (Query Evaluation): rows are nodes and row `i` links
//! to row `j` when `‖v_i − v_j‖₂ ≤ ε`, keeping at most M neighbours per row (the nearest
//! ones within ε), so the graph stays sparse where the data is dense.
//!
//! The graph only orders evaluation (Algorithm 1 expands the neighbours of rows that enter
//! the top k); no result depends on it being exact, so it is built approximately, in
//! `O(n · (trees · leaf + rounds · M²))` distance computations instead of `O(n²)`:
//!
//! 1. **Random-projection trees** (as in Annoy / PyNNDescent's initialisation): each tree
//!    splits the rows at the median of their projection on the line through two random rows
//!    of the node, down to leaves of `leaf_size`; every pair inside a leaf is a candidate.
//! 2. **Neighbour-of-neighbour refinement** (NN-descent's local join): a row's neighbours'
//!    neighbours are candidates; each round looks only at lists that changed in the last.
//!
//! What is approximate: a row may miss some of its true M nearest within ε (the benchmark
//! measures this as graph recall against brute force); every edge kept is a true edge
//! (distance ≤ ε) and each list is sorted nearest first. Lists are directed: `j` in `i`'s
//! list need not imply `i` in `j`'s (the cap M makes the relation asymmetric anyway).
//!
//! Storage is compressed sparse rows of `u32` ids: `4 · (n + 1) + 4 · edges` bytes, at most
//! `4 + 4M` bytes per row.

pub mod refs;

use crate::embedding::{Embedding, DIM};
use crate::geometry::squared_distance;

#[derive(Clone, Debug)]
pub struct GraphParams {
    /// ε, the edge radius (the bundle manifest's `epsilon`). `f32::INFINITY` keeps the M
    /// nearest whatever their distance.
    pub epsilon: f32,
    /// M: the most neighbours kept per row.
    pub max_degree: usize,
    /// Random-projection trees proposing the first candidates.
    pub trees: usize,
    /// Rows per random-projection leaf (each leaf costs `leaf_size² / 2` distances).
    pub leaf_size: usize,
    /// Neighbour-of-neighbour refinement rounds.
    pub refine_rounds: usize,
    pub seed: u64,
}

impl Default for GraphParams {
    fn default() -> Self {
        GraphParams { epsilon: f32::INFINITY, max_degree: 16, trees: 3, leaf_size: 32, refine_rounds: 2, seed: 0x1a5e_2fec }
    }
}

/// Rows of work (a leaf's pairs or a row's local join) between two calls of a build's poll.
pub const POLL_EVERY: usize = 4096;

/// A long build calls this on its own thread at least every [`POLL_EVERY`] rows of work: the
/// database's interrupt check, which may unwind out of the build to cancel it (CREATE INDEX
/// on 10M rows spends minutes here). The build holds nothing that unwinding can leave broken.
pub type Poll<'a> = &'a mut dyn FnMut();

/// Adjacency lists in compressed sparse rows, nearest neighbour first.
#[derive(Clone, Debug)]
pub struct EpsilonGraph {
    offsets: Vec<u32>,
    neighbours: Vec<u32>,
}

impl EpsilonGraph {
    /// The approximate graph (see the module notes).
    pub fn build(rows: &[Embedding], p: &GraphParams) -> EpsilonGraph {
        Self::build_polling(rows, p, &mut || {})
    }

    /// [`EpsilonGraph::build`], calling `poll` as [`Poll`] says.
    pub fn build_polling(rows: &[Embedding], p: &GraphParams, poll: Poll) -> EpsilonGraph {
        assert!(rows.len() < u32::MAX as usize, "row ids are u32");
        assert!(p.max_degree <= u8::MAX as usize, "degree is capped at 255");
        let n = rows.len();
        let mut lists = Lists::new(n, p.max_degree, p.epsilon);
        if n < 2 || p.max_degree == 0 {
            return lists.into_graph();
        }
        let mut rng = SplitMix64(p.seed);
        let leaf = p.leaf_size.max(2);
        let mut ids: Vec<u32> = (0..n as u32).collect();
        let mut keys: Vec<(f32, u32)> = Vec::with_capacity(n);
        let mut since_poll = 0usize;
        for _ in 0..p.trees {
            rp_leaves(rows, &mut ids, leaf, &mut rng, &mut keys, &mut |leaf_ids| {
                since_poll += leaf_ids.len();
                if since_poll >= POLL_EVERY {
                    since_poll = 0;
                    poll();
                }
                for (a, &i) in leaf_ids.iter().enumerate() {
                    for &j in &leaf_ids[a + 1..] {
                        let d = squared_distance(&rows[i as usize], &rows[j as usize]);
                        lists.insert(i, j, d);
                        lists.insert(j, i, d);
                    }
                }
            });
        }
        for _ in 0..p.refine_rounds {
            if lists.refine(rows, poll) == 0 {
                break;
            }
        }
        lists.into_graph()
    }

    /// The exact graph by brute force, `O(n²)`: for tests and for measuring how close
    /// [`EpsilonGraph::build`] comes.
    pub fn exact(rows: &[Embedding], epsilon: f32, max_degree: usize) -> EpsilonGraph {
        let mut lists = Lists::new(rows.len(), max_degree, epsilon);
        for i in 0..rows.len() {
            for j in i + 1..rows.len() {
                let d = squared_distance(&rows[i], &rows[j]);
                lists.insert(i as u32, j as u32, d);
                lists.insert(j as u32, i as u32, d);
            }
        }
        lists.into_graph()
    }

    /// The exact neighbour list of one row (brute force over all rows, `O(n)`).
    pub fn exact_neighbours(rows: &[Embedding], i: usize, epsilon: f32, max_degree: usize) -> Vec<u32> {
        let eps2 = epsilon_squared(epsilon);
        let mut c: Vec<(f32, u32)> = (0..rows.len())
            .filter(|&j| j != i)
            .map(|j| (squared_distance(&rows[i], &rows[j]), j as u32))
            .filter(|&(d, _)| d <= eps2)
            .collect();
        c.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        c.truncate(max_degree);
        c.into_iter().map(|(_, j)| j).collect()
    }

    pub fn len(&self) -> usize {
        self.offsets.len() - 1
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Row `i`'s neighbours, nearest first.
    pub fn neighbours(&self, i: usize) -> &[u32] {
        &self.neighbours[self.offsets[i] as usize..self.offsets[i + 1] as usize]
    }

    pub fn edges(&self) -> usize {
        self.neighbours.len()
    }

    /// Heap bytes of the graph.
    pub fn bytes(&self) -> usize {
        4 * (self.offsets.len() + self.neighbours.len())
    }
}

fn epsilon_squared(epsilon: f32) -> f32 {
    if epsilon.is_finite() {
        epsilon * epsilon
    } else {
        f32::INFINITY
    }
}

/// The leaves of one random-projection tree over `ids`, handed to `visit` (reorders `ids`).
fn rp_leaves(
    rows: &[Embedding],
    ids: &mut [u32],
    leaf: usize,
    rng: &mut SplitMix64,
    keys: &mut Vec<(f32, u32)>,
    visit: &mut dyn FnMut(&[u32]),
) {
    // An explicit stack: depth is only log₂(n / leaf), but recursion with a `dyn` visitor
    // is no clearer.
    let mut stack = vec![(0usize, ids.len())];
    while let Some((lo, hi)) = stack.pop() {
        let node = &mut ids[lo..hi];
        if node.len() <= leaf {
            visit(node);
            continue;
        }
        let a = rows[node[rng.below(node.len())] as usize].0;
        let b = rows[node[rng.below(node.len())] as usize].0;
        let mut dir = [0f32; DIM];
        for d in 0..DIM {
            dir[d] = a[d] - b[d];
        }
        if dir.iter().all(|&x| x == 0.0) {
            // Two equal rows: any direction splits the node (at the median, so it halves).
            dir[rng.below(DIM)] = 1.0;
        }
        keys.clear();
        keys.extend(node.iter().map(|&i| (dot(&rows[i as usize].0, &dir), i)));
        let mid = node.len() / 2;
        keys.select_nth_unstable_by(mid, |x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        for (slot, k) in node.iter_mut().zip(keys.iter()) {
            *slot = k.1;
        }
        stack.push((lo, lo + mid));
        stack.push((lo + mid, hi));
    }
}

fn dot(a: &[f32; DIM], b: &[f32; DIM]) -> f32 {
    let mut acc = [0f32; 8];
    for (ca, cb) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += ca[l] * cb[l];
        }
    }
    acc.iter().sum()
}

/// Whether `j` is in a whole list (its unused slots hold `u32::MAX`, never a row id, as
/// `Lists::new` fills them and `Lists::insert` writes only at or below a list's length): a
/// compare of every slot without an early exit, which vectorises. Against `slice::contains`
/// on the used part, at 300K rows (paged_time's rows, timed by hand): a refinement round
/// 1.71 → 1.48 s, the trees 1.15 → 0.99 s, the same graph (edges hashed).
fn has(list: &[u32], j: u32) -> bool {
    list.iter().fold(false, |found, &x| found | (x == j))
}

/// Fixed-capacity neighbour lists during the build: per row, up to M (distance², id) pairs
/// sorted nearest first, each flagged new until a refinement round has used it.
struct Lists {
    m: usize,
    eps2: f32,
    dist: Vec<f32>,
    id: Vec<u32>,
    len: Vec<u8>,
    new: Vec<bool>,
}

impl Lists {
    fn new(n: usize, m: usize, epsilon: f32) -> Self {
        Lists { m, eps2: epsilon_squared(epsilon), dist: vec![f32::INFINITY; n * m], id: vec![u32::MAX; n * m], len: vec![0; n], new: vec![false; n * m] }
    }

    fn contains(&self, i: u32, j: u32) -> bool {
        let b = i as usize * self.m;
        has(&self.id[b..b + self.m], j)
    }

    /// Offers `j` at squared distance `d` to row `i`'s list; true if it was added.
    fn insert(&mut self, i: u32, j: u32, d: f32) -> bool {
        let (iu, m) = (i as usize, self.m);
        if i == j || d > self.eps2 {
            return false;
        }
        let b = iu * m;
        let len = self.len[iu] as usize;
        // Ties in distance keep the smaller id, so the lists do not depend on visit order.
        let worse = |k: usize, dist: &[f32], id: &[u32]| dist[b + k] > d || (dist[b + k] == d && id[b + k] > j);
        if len == m && !worse(m - 1, &self.dist, &self.id) {
            return false;
        }
        if has(&self.id[b..b + m], j) {
            return false;
        }
        let mut k = len.min(m - 1);
        while k > 0 && worse(k - 1, &self.dist, &self.id) {
            self.dist[b + k] = self.dist[b + k - 1];
            self.id[b + k] = self.id[b + k - 1];
            self.new[b + k] = self.new[b + k - 1];
            k -= 1;
        }
        self.dist[b + k] = d;
        self.id[b + k] = j;
        self.new[b + k] = true;
        self.len[iu] = (len + 1).min(m) as u8;
        true
    }

    /// One local join: for every row `i` and every neighbour `j` of it, `j`'s neighbours
    /// become candidates for `i`, where `j` is new in `i`'s list or the neighbour is new in
    /// `j`'s (old–old pairs were already tried). Returns how many lists changed.
    fn refine(&mut self, rows: &[Embedding], poll: Poll) -> usize {
        let n = self.len.len();
        let m = self.m;
        // Snapshot the lists and their flags, then clear the flags: what this round adds is
        // what the next round looks at.
        let snap_id = self.id.clone();
        let snap_len = self.len.clone();
        let snap_new = std::mem::replace(&mut self.new, vec![false; n * m]);
        let mut changed = 0usize;
        for i in 0..n {
            if i % POLL_EVERY == POLL_EVERY - 1 {
                poll();
            }
            let bi = i * m;
            let mut any = false;
            for a in 0..snap_len[i] as usize {
                let j = snap_id[bi + a] as usize;
                let j_new = snap_new[bi + a];
                let bj = j * m;
                for c in 0..snap_len[j] as usize {
                    if !(j_new || snap_new[bj + c]) {
                        continue;
                    }
                    let l = snap_id[bj + c];
                    if l as usize == i || self.contains(i as u32, l) {
                        continue;
                    }
                    let d = squared_distance(&rows[i], &rows[l as usize]);
                    any |= self.insert(i as u32, l, d);
                    self.insert(l, i as u32, d);
                }
            }
            changed += any as usize;
        }
        changed
    }

    fn into_graph(self) -> EpsilonGraph {
        let n = self.len.len();
        let mut offsets = Vec::with_capacity(n + 1);
        let mut neighbours = Vec::with_capacity(self.len.iter().map(|&l| l as usize).sum());
        offsets.push(0u32);
        for i in 0..n {
            let b = i * self.m;
            neighbours.extend_from_slice(&self.id[b..b + self.len[i] as usize]);
            offsets.push(neighbours.len() as u32);
        }
        EpsilonGraph { offsets, neighbours }
    }
}

/// The generator the graph build and the evaluators share (kept where it was first used).
pub use crate::util::SplitMix64;

#[cfg(test)]
mod tests {
    use super::*;

    fn clustered(n: usize, seed: u64) -> Vec<Embedding> {
        crate::search::evaluators::tests::clustered_around(n, seed, 20, 2.0)
    }

    #[test]
    fn squared_distance_matches_l2() {
        let rows = clustered(50, 1);
        for a in &rows[..10] {
            for b in &rows[10..20] {
                let want = a.l2(b) * a.l2(b);
                assert!((squared_distance(a, b) - want).abs() <= 1e-4 * want.max(1.0));
            }
        }
    }

    #[test]
    fn edges_respect_epsilon_and_degree_and_are_sorted() {
        let rows = clustered(2000, 2);
        let eps = 1.6;
        let p = GraphParams { epsilon: eps, max_degree: 8, ..Default::default() };
        let g = EpsilonGraph::build(&rows, &p);
        assert_eq!(g.len(), rows.len());
        for i in 0..rows.len() {
            let nb = g.neighbours(i);
            assert!(nb.len() <= 8);
            let mut last = 0f32;
            for &j in nb {
                assert_ne!(j as usize, i);
                let d = squared_distance(&rows[i], &rows[j as usize]);
                assert!(d <= eps * eps, "edge longer than ε");
                assert!(d >= last, "sorted nearest first");
                last = d;
            }
            let mut u = nb.to_vec();
            u.sort();
            u.dedup();
            assert_eq!(u.len(), nb.len(), "no duplicate edges");
        }
        assert!(g.bytes() <= 4 * (rows.len() + 1) + 4 * 8 * rows.len());
    }

    #[test]
    fn approximate_graph_is_close_to_exact() {
        let rows = clustered(crate::search::evaluators::tests::scaled(3000), 3);
        let p = GraphParams { max_degree: 10, ..Default::default() };
        let g = EpsilonGraph::build(&rows, &p);
        let e = EpsilonGraph::exact(&rows, f32::INFINITY, 10);
        let (mut hit, mut tot) = (0usize, 0usize);
        for i in 0..rows.len() {
            let want = e.neighbours(i);
            tot += want.len();
            hit += want.iter().filter(|j| g.neighbours(i).contains(j)).count();
            assert_eq!(want, &EpsilonGraph::exact_neighbours(&rows, i, f32::INFINITY, 10)[..]);
        }
        let recall = hit as f64 / tot as f64;
        assert!(recall > 0.9, "graph recall {recall}");
    }

    #[test]
    fn duplicates_tiny_and_empty_inputs() {
        let rows = vec![Embedding([0.5; DIM]); 100];
        let g = EpsilonGraph::build(&rows, &GraphParams { max_degree: 4, ..Default::default() });
        for i in 0..100 {
            assert_eq!(g.neighbours(i).len(), 4, "equal rows are within any ε");
        }
        assert!(EpsilonGraph::build(&[], &GraphParams::default()).is_empty());
        let one = EpsilonGraph::build(&rows[..1], &GraphParams::default());
        assert_eq!(one.len(), 1);
        assert!(one.neighbours(0).is_empty());
        let zero_eps = EpsilonGraph::build(&clustered(50, 4), &GraphParams { epsilon: 0.0, ..Default::default() });
        assert_eq!(zero_eps.edges(), 0);
    }

    #[test]
    fn build_polls_often_and_a_poll_can_cancel_it() {
        // The index build's interrupt check runs through `poll`: it must come every
        // POLL_EVERY rows of work in each phase, and unwinding out of it must end the build.
        let rows = clustered(6 * POLL_EVERY, 6);
        let p = GraphParams { max_degree: 8, ..Default::default() };
        let mut calls = 0usize;
        let polled = EpsilonGraph::build_polling(&rows, &p, &mut || calls += 1);
        let rounds = p.trees + 1; // at least one refinement round runs on clustered rows
        assert!(calls >= rounds * (rows.len() / POLL_EVERY - 1), "{calls} polls");
        let plain = EpsilonGraph::build(&rows, &p);
        assert_eq!((polled.offsets, polled.neighbours), (plain.offsets, plain.neighbours));
        for stop_at in [1, calls / 2, calls] {
            let mut k = 0usize;
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                EpsilonGraph::build_polling(&rows, &p, &mut || {
                    k += 1;
                    if k == stop_at {
                        panic!("cancelled");
                    }
                })
            }));
            assert!(r.is_err(), "the build went on after poll {stop_at} unwound");
            assert_eq!(k, stop_at);
        }
        let mut ref_calls = 0usize;
        crate::graph::refs::graph_refs(&rows, 16, &p, |i| i as u32, &mut || ref_calls += 1);
        assert!(ref_calls >= rounds * (rows.len() / POLL_EVERY - 1) + rows.len() / POLL_EVERY - 1, "{ref_calls} polls");
    }

    #[test]
    fn build_is_deterministic() {
        let rows = clustered(1500, 5);
        let p = GraphParams::default();
        let a = EpsilonGraph::build(&rows, &p);
        let b = EpsilonGraph::build(&rows, &p);
        assert_eq!(a.offsets, b.offsets);
        assert_eq!(a.neighbours, b.neighbours);
    }
}
