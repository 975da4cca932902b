//! The query evaluators (paper: Query Evaluation): which rows to score, in which order,
//! for a top-k query under the learned similarity.
//!
//! * [`brute_force`]: every row in storage order, in blocks — the fastest way to score all.
//! * [`LinearScan`]: every row in a random order, anytime — the paper's naive baseline.
//! * [`Algorithm1`]: the paper's evaluator — random sampling, then expanding the ε-graph
//!   neighbours of the top k while they enter it, then sampling again — anytime.
//!
//!   Both are the one Algorithm 1 of [`crate::search::algorithm1`] ([`PagedSearch`], which the `l2v`
//!   index runs over pages), here over the index's rows as leaves of one row each
//!   ([`RowLeaves`]) and without bounds; the random order is that search over rows without
//!   neighbours.
//! * [`Index::bounded`]: exact with pruning — visits the [`BoundsTree`] best upper bound
//!   first and skips every node whose certified bound (IBP and CROWN, see [`crate::bounds`])
//!   is below the current k-th score. Where the bounds do not pay (a model they cannot
//!   bound tightly), it stops refining after a quarter of a scan's work and scores the rest:
//!   never much slower than brute force, always exact.
//!
//! All of them score with [`PreparedQuery::score_block`], whose result for a row does not
//! depend on the block it is in, so every complete evaluator returns exactly (bit for bit)
//! what [`brute_force`] returns. Ties in similarity go to the smaller id, as in [`TopK`].
//! ([`brute_force`] goes through [`BlockScorer`]: with a fast kernel it computes the fp32
//! score only of rows that can enter the top k, and returns the same.)
//!
//! An [`Index`] holds the rows in the tree's storage order (leaves contiguous) with their
//! ids, the graph and the tree, and the similarity model the tree's bounds were built for.

use crate::bounds::{BestFirst, BoundsTree, TreeParams};
use crate::embedding::Embedding;
use crate::error::{Error, Result};
use crate::graph::{EpsilonGraph, GraphParams};
use crate::search::algorithm1::{PagedSearch, SearchParams, SearchStats};
use crate::search::budget::Budget;
use crate::search::store::{LeafRows, LeafStore};
use crate::similarity::{BlockScorer, PreparedQuery, SimilarityMlp};
use crate::topk::{Scored, TopK};

/// Rows scored per call of the kernel when the evaluator is free to choose.
pub const BLOCK: usize = 256;

/// The exact top-k of every row, best first: each block through
/// [`BlockScorer::offer_block`] with the process-wide kernel path, so with a fast kernel
/// only the rows that can enter the top k are scored in fp32 (same answer, bit for bit).
pub fn brute_force(pq: &PreparedQuery, ids: &[i64], rows: &[Embedding], k: usize) -> Vec<Scored> {
    brute_force_with(&mut BlockScorer::new(), pq, ids, rows, k)
}

/// [`brute_force`] with a given scorer (its kernel path; its stats count the work).
pub fn brute_force_with(scorer: &mut BlockScorer, pq: &PreparedQuery, ids: &[i64], rows: &[Embedding], k: usize) -> Vec<Scored> {
    assert_eq!(ids.len(), rows.len());
    let mut top = TopK::new(k);
    for (c, chunk) in rows.chunks(BLOCK).enumerate() {
        scorer.offer_block(pq, &ids[c * BLOCK..c * BLOCK + chunk.len()], chunk, &mut top);
    }
    top.into_sorted()
}

#[derive(Clone, Debug, Default)]
pub struct IndexParams {
    pub graph: GraphParams,
    pub tree: TreeParams,
}

/// Everything the evaluators need over one set of rows (see the module notes).
pub struct Index {
    mlp: SimilarityMlp,
    ids: Vec<i64>,
    rows: Vec<Embedding>,
    graph: EpsilonGraph,
    /// The graph's longest neighbour list.
    degree: usize,
    tree: BoundsTree,
}

/// Heap bytes of an index, by part.
#[derive(Clone, Copy, Debug)]
pub struct IndexBytes {
    pub embeddings: usize,
    pub ids: usize,
    pub graph: usize,
    pub tree: usize,
}

impl Index {
    /// Orders the rows for the tree, then builds the graph over them (row ids are storage
    /// positions inside the index; results carry `ids`).
    pub fn build(ids: Vec<i64>, rows: Vec<Embedding>, mlp: SimilarityMlp, p: &IndexParams) -> Result<Index> {
        check_rows(&ids, &rows)?;
        let (tree, order) = BoundsTree::build(&rows, &mlp, &p.tree);
        let (ids, rows) = reorder(&order, ids, rows);
        let graph = EpsilonGraph::build(&rows, &p.graph);
        Index::from_parts(mlp, ids, rows, graph, tree)
    }

    /// Assembles an index from parts built separately; `rows` must already be in the tree's
    /// storage order (see [`reorder`]) and the tree built for `mlp`.
    pub fn from_parts(mlp: SimilarityMlp, ids: Vec<i64>, rows: Vec<Embedding>, graph: EpsilonGraph, tree: BoundsTree) -> Result<Index> {
        check_rows(&ids, &rows)?;
        if graph.len() != rows.len() || tree.len() != rows.len() {
            return Err(Error::InvalidEmbedding(format!("index parts disagree: {} rows, graph over {}, tree over {}", rows.len(), graph.len(), tree.len())));
        }
        if !tree.built_for(&mlp) {
            return Err(Error::Model("the bounds tree was built for another similarity model".into()));
        }
        let degree = (0..graph.len()).map(|i| graph.neighbours(i).len()).max().unwrap_or(0);
        Ok(Index { mlp, ids, rows, graph, degree, tree })
    }

    pub fn prepare(&self, q: &Embedding) -> PreparedQuery<'_> {
        self.mlp.prepare(q)
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Rows in storage order, and their ids.
    pub fn rows(&self) -> &[Embedding] {
        &self.rows
    }

    pub fn ids(&self) -> &[i64] {
        &self.ids
    }

    pub fn graph(&self) -> &EpsilonGraph {
        &self.graph
    }

    pub fn tree(&self) -> &BoundsTree {
        &self.tree
    }

    pub fn bytes(&self) -> IndexBytes {
        IndexBytes { embeddings: self.rows.len() * crate::embedding::BYTES, ids: 8 * self.ids.len(), graph: self.graph.bytes(), tree: self.tree.bytes() }
    }

    pub fn brute_force(&self, pq: &PreparedQuery, k: usize) -> Vec<Scored> {
        brute_force(pq, &self.ids, &self.rows, k)
    }

    pub fn algorithm1<'a>(&'a self, pq: &'a PreparedQuery<'a>, k: usize, p: &Algorithm1Params) -> Algorithm1<'a> {
        Algorithm1::new(self, pq, k, p)
    }

    pub fn linear_scan<'a>(&'a self, pq: &'a PreparedQuery<'a>, k: usize, seed: u64) -> LinearScan<'a> {
        LinearScan::new(self, pq, k, seed)
    }

    /// Top-k with exact pruning (see [`BoundsTree`]): exact (equal to [`brute_force`]) unless
    /// the budget stops it first, which `stats.budget_stopped` reports. The stats are
    /// the index's ([`SearchStats`]): leaves are scored best bound first, as the index's
    /// emission does (`leaves_emission`); a walk that gives up scores the rest whole.
    pub fn bounded(&self, pq: &PreparedQuery, k: usize, budget: Budget) -> (Vec<Scored>, SearchStats) {
        let mut stats = SearchStats { leaves_total: self.tree.node_count().div_ceil(2) as u64, ..Default::default() };
        if k == 0 || self.is_empty() {
            return (Vec::new(), stats);
        }
        let mut top = TopK::new(k);
        let mut leaves = BestFirst::new(&self.tree, pq);
        let mut scores = vec![0f32; BLOCK];
        let mut score = |range: std::ops::Range<usize>, top: &mut TopK, stats: &mut SearchStats| -> bool {
            if !budget.allows(stats.rows_scored, range.len() as u64) {
                stats.budget_stopped = true;
                return false;
            }
            for chunk in range.clone().step_by(BLOCK) {
                let rows = &self.rows[chunk..(chunk + BLOCK).min(range.end)];
                pq.score_block(rows, &mut scores);
                for (i, s) in scores[..rows.len()].iter().enumerate() {
                    top.offer(self.ids[chunk + i], *s);
                }
            }
            stats.rows_scored += range.len() as u64;
            stats.rows_exact += range.len() as u64;
            true
        };
        while let Some((leaf, _bound)) = leaves.next_leaf(top.threshold()) {
            if !score(leaf.start..leaf.end, &mut top, &mut stats) {
                break;
            }
            stats.leaves_emission += 1;
            // When the bounds are not paying (the one rule, [`crate::bounds::bounding_pays`],
            // over the tree's nodes), stop refining and score what is left whole: still exact,
            // and not much slower than brute force on a model whose bounds are loose.
            if !leaves.pays() {
                stats.bounds_abandoned = true;
                for node in leaves.drain(top.threshold()) {
                    if !score(node.start..node.end, &mut top, &mut stats) {
                        break;
                    }
                }
                break;
            }
        }
        stats.bounds_computed = leaves.bounds_computed() as u64;
        let top = top.into_sorted();
        stats.rows_returned = top.len() as u64;
        (top, stats)
    }
}

fn check_rows(ids: &[i64], rows: &[Embedding]) -> Result<()> {
    if ids.len() != rows.len() {
        return Err(Error::InvalidEmbedding(format!("{} ids for {} embeddings", ids.len(), rows.len())));
    }
    if rows.len() >= u32::MAX as usize {
        return Err(Error::InvalidEmbedding(format!("{} rows: at most {} fit one index", rows.len(), u32::MAX - 1)));
    }
    if let Some(i) = rows.iter().position(|r| r.0.iter().any(|x| !x.is_finite())) {
        return Err(Error::InvalidEmbedding(format!("row {} (id {}) has a NaN or infinite value", i, ids[i])));
    }
    Ok(())
}

/// Puts ids and rows in storage order: position `p` gets input `order[p]`.
pub fn reorder(order: &[u32], ids: Vec<i64>, rows: Vec<Embedding>) -> (Vec<i64>, Vec<Embedding>) {
    (order.iter().map(|&i| ids[i as usize]).collect(), order.iter().map(|&i| rows[i as usize]).collect())
}

/// A node bound (IBP and CROWN) costs about as much as scoring this many rows (measured:
/// ~2.5 µs against ~0.35 µs per row).
#[cfg(test)]
const BOUND_COST_IN_ROWS: usize = 7;

/// An evaluator that can stop at any time with its best answer so far.
pub trait Anytime {
    /// Scores up to `budget` more rows; returns how many it scored (0 once complete).
    fn advance(&mut self, budget: usize) -> usize;
    /// Rows scored so far.
    fn evaluated(&self) -> usize;
    /// Whether every row has been scored (the answer is then exact).
    fn is_complete(&self) -> bool;
    /// The current top-k, best first.
    fn top_k(&self) -> Vec<Scored>;

    /// Runs to completion, or until the budget is spent.
    fn run(&mut self, budget: Budget) -> Vec<Scored> {
        // Steps short enough that a deadline is looked at often.
        let step = if budget.deadline.is_some() { 16 * BLOCK as u64 } else { 1 << 20 };
        while !self.is_complete() && !budget.spent(self.evaluated() as u64) {
            if self.advance(budget.rows_left(self.evaluated() as u64).min(step) as usize) == 0 {
                break;
            }
        }
        self.top_k()
    }
}

/// The rows of an [`Index`] as leaves of one row each, for [`PagedSearch`]: leaf `i` is
/// storage position `i`, a ref is a position, and a row's neighbours are its ε-graph
/// neighbours — or none, for the random order of [`LinearScan`].
pub struct RowLeaves<'a> {
    index: &'a Index,
    graph: bool,
}

impl LeafStore for RowLeaves<'_> {
    fn read_leaf(&mut self, leaf: usize, out: &mut LeafRows) {
        let nb = if self.graph { self.index.graph.neighbours(leaf) } else { &[] };
        out.push(self.index.rows[leaf], self.index.ids[leaf], nb);
    }

    fn leaf_of(&self, r: u32) -> Option<usize> {
        // Positions are below u32::MAX (`check_rows`), so none is NO_REF.
        ((r as usize) < self.index.len()).then_some(r as usize)
    }

    fn degree(&self) -> usize {
        if self.graph {
            self.index.degree
        } else {
            0
        }
    }
}

/// Algorithm 1 over an index's rows (see the module notes): the set K holds the top k, no
/// leaf is pruned, t rows are sampled a block at a time, on one thread so that what a
/// budget buys is fixed by the seed.
struct RowSearch<'a> {
    search: PagedSearch,
    store: RowLeaves<'a>,
    pq: &'a PreparedQuery<'a>,
    k: usize,
}

impl<'a> RowSearch<'a> {
    fn new(index: &'a Index, pq: &'a PreparedQuery<'a>, k: usize, sample_period: usize, seed: u64, graph: bool) -> Self {
        let kk = k.max(1);
        let params = SearchParams { k: kk, expansion: kk, sample_period, sample_block: BLOCK, budget: Budget::EXACT, seed, group_fanout: 1, descend: false, ..Default::default() };
        let mut search = PagedSearch::unbounded(index.len(), params);
        search.set_threads(1);
        // With k = 0 nothing enters K, so nothing is expanded: the random order.
        RowSearch { search, store: RowLeaves { index, graph: graph && k > 0 }, pq, k }
    }

    fn advance(&mut self, budget: usize) -> usize {
        self.search.advance(&mut self.store, self.pq, budget as u64) as usize
    }

    fn evaluated(&self) -> usize {
        self.search.stats().rows_scored as usize
    }

    fn is_complete(&self) -> bool {
        self.evaluated() == self.store.index.len()
    }

    fn top_k(&self) -> Vec<Scored> {
        let mut v = self.search.top_k();
        v.truncate(self.k);
        v
    }
}

/// The paper's naive evaluator: every row once, in a random order, anytime.
pub struct LinearScan<'a>(RowSearch<'a>);

impl<'a> LinearScan<'a> {
    pub fn new(index: &'a Index, pq: &'a PreparedQuery<'a>, k: usize, seed: u64) -> Self {
        LinearScan(RowSearch::new(index, pq, k, BLOCK, seed, false))
    }
}

#[derive(Clone, Debug)]
pub struct Algorithm1Params {
    /// t: random samples per sampling period (lines 5–9).
    pub sample_period: usize,
    pub seed: u64,
}

impl Default for Algorithm1Params {
    /// The search's defaults ([`SearchParams`]), defined once.
    fn default() -> Self {
        let p = SearchParams::default();
        Algorithm1Params { sample_period: p.sample_period, seed: p.seed }
    }
}

/// The paper's Algorithm 1 (Laser2Vec Query Evaluator) over an index's rows, anytime.
///
/// ```text
///  3  K ← ∅; E ← ∅                               K: the top k so far; E: scored, not in K
///  5  for t iterations: v ← getNewRandNode; K ← K ∪ (v, s(v))
/// 10  E ← E ∪ notTopK(K); K ← topK(K)
/// 12  while some v_i ∈ K has an unexpanded neighbour:
/// 13      v_j ← getUnexpandedNeighbor(v_i); s ← s(v_j)
/// 15      if s > minVal(K): K ← K ∪ (v_j, s) minus its minimum, which joins E
/// 21  if G ∖ (K ∪ E) ≠ ∅: go to 5
/// ```
///
/// Readings of the pseudo-code, where it is silent (the one implementation is
/// [`PagedSearch`], whose unit here is a row):
/// * "unexpanded neighbour" of `v_i`: a graph neighbour not yet scored (not in K ∪ E);
///   neighbours are taken nearest first.
/// * Line 12 picks the **best-scoring** `v_i` in K that has one ("the neighbors of
///   top-scoring nodes are immediately evaluated"), re-chosen after every evaluation, so a
///   neighbour that enters K above `v_i` is expanded next (greedy, depth first).
/// * A neighbour that does not enter K joins E (else line 21 would sample it again).
/// * `getNewRandNode` is uniform over the unscored rows; a sampling period ends early if
///   none is left. "s > minVal(K)" uses [`TopK`]'s order (ties: the smaller id is better),
///   and any row enters while K holds fewer than k.
/// * Lines 5–9 score their t rows as one block (the rows are chosen before any is scored,
///   so this is the same algorithm, only faster).
pub struct Algorithm1<'a>(RowSearch<'a>);

impl<'a> Algorithm1<'a> {
    pub fn new(index: &'a Index, pq: &'a PreparedQuery<'a>, k: usize, p: &Algorithm1Params) -> Self {
        Algorithm1(RowSearch::new(index, pq, k, p.sample_period.max(1), p.seed, true))
    }

    /// Rows scored by expansion (lines 12–20) rather than sampling.
    pub fn expanded(&self) -> usize {
        self.0.search.stats().leaves_expanded as usize
    }
}

/// [`Anytime`] for the wrappers of [`RowSearch`].
macro_rules! anytime_row_search {
    ($t:ident) => {
        impl Anytime for $t<'_> {
            fn advance(&mut self, budget: usize) -> usize {
                self.0.advance(budget)
            }

            fn evaluated(&self) -> usize {
                self.0.evaluated()
            }

            fn is_complete(&self) -> bool {
                self.0.is_complete()
            }

            fn top_k(&self) -> Vec<Scored> {
                self.0.top_k()
            }
        }
    };
}
anytime_row_search!(LinearScan);
anytime_row_search!(Algorithm1);

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::synthetic;
    use crate::eval::metrics::residual_distance;
    use crate::util::SplitMix64;
    use crate::bounds::{FirstLayer, Split};
    use crate::embedding::DIM;
    use crate::similarity::tests::test_mlp;
    use crate::sampling::RandomOrder;

    /// Test sizes: as given under `--release`, a third in debug builds (the kernel is slow
    /// unoptimised), so `cargo test` stays quick and `cargo test --release` is thorough.
    pub(crate) fn scaled(n: usize) -> usize {
        if cfg!(debug_assertions) {
            n / 3
        } else {
            n
        }
    }

    fn clustered(n: usize, seed: u64) -> Vec<Embedding> {
        clustered_around(n, seed, 12, 1.5)
    }

    /// `n` embeddings in Gaussian clusters (σ 0.3) around `centres` random centres of spread
    /// `spread`: rows that come in groups, like the scans of a log.
    pub(crate) fn clustered_around(n: usize, seed: u64, centres: usize, spread: f64) -> Vec<Embedding> {
        let mut r = SplitMix64(seed);
        let centres: Vec<[f32; DIM]> = (0..centres).map(|_| std::array::from_fn(|_| r.normal() as f32 * spread as f32)).collect();
        (0..n)
            .map(|_| {
                let c = centres[r.below(centres.len())];
                Embedding(std::array::from_fn(|d| c[d] + r.normal() as f32 * 0.3))
            })
            .collect()
    }

    fn params(leaf: usize) -> IndexParams {
        IndexParams { graph: GraphParams { max_degree: 8, ..Default::default() }, tree: TreeParams { leaf_size: leaf, ..Default::default() } }
    }

    fn index(rows: Vec<Embedding>, mlp: SimilarityMlp, leaf: usize) -> Index {
        // Ids deliberately not in row order, with gaps, so id ties and reordering are tested.
        let ids: Vec<i64> = (0..rows.len() as i64).map(|i| (i * 7919) % 100_003 - 50_000).collect();
        Index::build(ids, rows, mlp, &params(leaf)).unwrap()
    }

    fn bits(v: &[Scored]) -> Vec<(i64, u32)> {
        v.iter().map(|s| (s.id, s.similarity.to_bits())).collect()
    }

    #[test]
    fn kset_agrees_with_topk() {
        let mut r = SplitMix64(1);
        for k in [0usize, 1, 3, 10] {
            let mut a = TopK::<u32>::new(k);
            let mut b = TopK::new(k);
            for slot in 0..300u32 {
                // Coarse scores so that ties are frequent.
                let s = (r.below(20) as f32) / 20.0;
                let id = r.below(50) as i64;
                a.offer_with(id, s, slot);
                b.offer(id, s);
            }
            assert_eq!(bits(&a.sorted()), bits(&b.into_sorted()));
        }
    }

    #[test]
    fn random_order_is_a_permutation() {
        for n in [0usize, 1, 2, 3, 17, 1000, 4097] {
            let mut v: Vec<u32> = RandomOrder::new(n, 9).collect();
            let first: Vec<u32> = v.iter().take(10).copied().collect();
            v.sort();
            assert_eq!(v, (0..n as u32).collect::<Vec<_>>(), "n={n}");
            if n >= 1000 {
                assert_ne!(first, (0..10).collect::<Vec<u32>>(), "not the identity");
                let again: Vec<u32> = RandomOrder::new(n, 9).take(10).collect();
                assert_eq!(first, again, "deterministic");
                let other: Vec<u32> = RandomOrder::new(n, 10).take(10).collect();
                assert_ne!(first, other, "seed matters");
            }
        }
    }

    #[test]
    fn every_evaluator_is_exact_against_brute_force() {
        let rows = clustered(scaled(4000), 2);
        for (mi, mlp) in [synthetic::random_mlp(3, 128, 64), test_mlp(), synthetic::random_mlp(4, 32, 16), synthetic::distance_mlp(5)].into_iter().enumerate() {
            let idx = index(rows.clone(), mlp, 64);
            let mut r = SplitMix64(5 + mi as u64);
            for qi in 0..scaled(30) {
                // Queries near rows and far from everything.
                let q = if qi % 3 == 2 {
                    Embedding(std::array::from_fn(|_| r.normal() as f32 * 3.0))
                } else {
                    let b = rows[r.below(rows.len())];
                    Embedding(std::array::from_fn(|d| b.0[d] + r.normal() as f32 * 0.1))
                };
                let pq = idx.prepare(&q);
                let k = [1usize, 10, 200, 5000][qi % 4];
                let want = idx.brute_force(&pq, k);
                assert_eq!(want.len(), k.min(rows.len()));
                let (got, stats) = idx.bounded(&pq, k, Budget::EXACT);
                assert!(!stats.budget_stopped);
                assert_eq!(bits(&got), bits(&want), "bounded, model {mi} query {qi} k {k}");
                let mut a1 = idx.algorithm1(&pq, k, &Algorithm1Params { sample_period: 100, seed: qi as u64 });
                assert_eq!(bits(&a1.run(Budget::EXACT)), bits(&want), "Algorithm 1");
                assert!(a1.is_complete() && a1.evaluated() == rows.len());
                let mut ls = idx.linear_scan(&pq, k, qi as u64);
                assert_eq!(bits(&ls.run(Budget::EXACT)), bits(&want), "linear scan");
            }
        }
    }

    #[test]
    fn bounded_gives_up_exactly_when_bounds_do_not_pay() {
        // A random model's bounds are loose: the walk must stop refining and still be exact.
        // Large enough for the give-up rule's minimum (128 node bounds against a threshold).
        let rows = synthetic::robot_log(if cfg!(debug_assertions) { 17_000 } else { 30_000 }, 17);
        let idx = index(rows.clone(), synthetic::random_mlp(18, 128, 64), 32);
        for qi in 0..scaled(3).max(1) {
            let pq = idx.prepare(&rows[qi * 7777]);
            let (got, st) = idx.bounded(&pq, 200, Budget::EXACT);
            assert!(st.bounds_abandoned && !st.budget_stopped, "{st:?}");
            assert_eq!(bits(&got), bits(&idx.brute_force(&pq, 200)));
            assert!(st.bounds_computed as usize * BOUND_COST_IN_ROWS < rows.len() / 2, "gave up early: {st:?}");
        }
    }

    #[test]
    fn bounded_prunes_on_a_distance_like_model() {
        // A model whose score falls with distance (as a trained one does) must let the tree
        // skip most leaves. The walk itself, without the give-up rule (tested above).
        let rows = synthetic::robot_log(20_000, 3);
        let idx = index(rows.clone(), synthetic::distance_mlp(42), 32);
        let pq = idx.prepare(&rows[17]);
        let mut top = TopK::new(50);
        let mut walk = BestFirst::new(idx.tree(), &pq);
        let mut evaluated = 0;
        while let Some((leaf, _)) = walk.next_leaf(top.threshold()) {
            let mut s = vec![0f32; leaf.end - leaf.start];
            pq.score_block(&idx.rows()[leaf.start..leaf.end], &mut s);
            for (i, x) in s.iter().enumerate() {
                top.offer(idx.ids()[leaf.start + i], *x);
            }
            evaluated += s.len();
        }
        assert_eq!(bits(&top.into_sorted()), bits(&idx.brute_force(&pq, 50)));
        assert!(evaluated < rows.len() / 4, "evaluated {evaluated} of {}", rows.len());
    }

    #[test]
    fn duplicates_ties_and_small_inputs() {
        let mlp = synthetic::random_mlp(6, 128, 64);
        // 300 copies of 3 distinct rows: ties everywhere, broken by id.
        let base = clustered(3, 7);
        let rows: Vec<Embedding> = (0..300).map(|i| base[i % 3]).collect();
        let idx = index(rows, mlp.clone(), 16);
        let pq = idx.prepare(&base[0]);
        for k in [1usize, 5, 99, 100, 101, 299, 300, 301, 1000] {
            let want = idx.brute_force(&pq, k);
            assert_eq!(bits(&idx.bounded(&pq, k, Budget::EXACT).0), bits(&want), "k={k}");
            assert_eq!(bits(&idx.algorithm1(&pq, k, &Algorithm1Params::default()).run(Budget::EXACT)), bits(&want));
        }
        for n in [0usize, 1, 2, 5] {
            let idx = index(clustered(n, 8), mlp.clone(), 4);
            let pq = idx.prepare(&base[1]);
            for k in [0usize, 1, 3, 10] {
                let want = idx.brute_force(&pq, k);
                assert_eq!(want.len(), k.min(n));
                assert_eq!(bits(&idx.bounded(&pq, k, Budget::EXACT).0), bits(&want));
                assert_eq!(bits(&idx.algorithm1(&pq, k, &Algorithm1Params::default()).run(Budget::EXACT)), bits(&want));
                assert_eq!(bits(&idx.linear_scan(&pq, k, 1).run(Budget::EXACT)), bits(&want));
            }
        }
    }

    #[test]
    fn box_bounds_tree_is_exact_too() {
        let rows = clustered(scaled(3000), 9);
        let mlp = synthetic::random_mlp(10, 128, 64);
        for split in [Split::Embedding, Split::FirstLayer] {
            let p = IndexParams { graph: GraphParams::default(), tree: TreeParams { leaf_size: 32, split, first_layer: FirstLayer::Box } };
            let idx = Index::build((0..rows.len() as i64).collect(), rows.clone(), mlp.clone(), &p).unwrap();
            for qi in 0..scaled(10) {
                let pq = idx.prepare(&rows[qi * 97]);
                assert_eq!(bits(&idx.bounded(&pq, 20, Budget::EXACT).0), bits(&idx.brute_force(&pq, 20)));
            }
        }
    }

    #[test]
    fn anytime_modes_stop_at_the_budget_and_are_deterministic() {
        let rows = clustered(5000, 11);
        let idx = index(rows, synthetic::random_mlp(12, 128, 64), 64);
        let pq = idx.prepare(&idx.rows()[3]);
        let p = Algorithm1Params { sample_period: 200, seed: 3 };
        let mut a = idx.algorithm1(&pq, 20, &p);
        let first = a.run(Budget::evaluations(1234));
        assert_eq!(a.evaluated(), 1234);
        assert!(!a.is_complete());
        let mut b = idx.algorithm1(&pq, 20, &p);
        let mut steps = 0;
        while b.evaluated() < 1234 {
            steps += b.advance(37.min(1234 - b.evaluated()));
        }
        assert_eq!(steps, 1234);
        assert_eq!(bits(&b.top_k()), bits(&first), "same state whatever the step sizes");
        assert!(a.expanded() > 0, "the graph was used");
        let (_, st) = idx.bounded(&pq, 20, Budget::evaluations(100));
        assert!(st.budget_stopped && st.rows_scored <= 100);
        let mut ls = idx.linear_scan(&pq, 20, 1);
        ls.run(Budget::evaluations(999));
        assert_eq!(ls.evaluated(), 999);
    }

    #[test]
    fn algorithm1_beats_random_order_early_on_a_robot_log() {
        let rows = synthetic::robot_log(scaled(20_000), 13);
        let idx = index(rows.clone(), synthetic::distance_mlp(42), 128);
        let (mut a1_sum, mut ls_sum) = (0.0, 0.0);
        for qi in 0..10 {
            let pq = idx.prepare(&rows[qi * rows.len() / 10]);
            let truth = idx.brute_force(&pq, 20);
            let d_t = residual_distance(&truth);
            let mut a1 = idx.algorithm1(&pq, 20, &Algorithm1Params { sample_period: 200, seed: qi as u64 });
            let mut ls = idx.linear_scan(&pq, 20, qi as u64);
            a1_sum += residual_distance(&a1.run(Budget::at_most(Some(rows.len() / 10)))) - d_t;
            ls_sum += residual_distance(&ls.run(Budget::at_most(Some(rows.len() / 10)))) - d_t;
        }
        assert!(a1_sum < 0.5 * ls_sum, "Algorithm 1 residual {a1_sum} vs random order {ls_sum}");
    }

    #[test]
    fn index_checks_its_input() {
        let mlp = test_mlp();
        assert!(Index::build(vec![1, 2], vec![Embedding([0.0; DIM])], mlp.clone(), &IndexParams::default()).is_err());
        let mut bad = Embedding([0.0; DIM]);
        bad.0[3] = f32::NAN;
        assert!(Index::build(vec![1], vec![bad], mlp, &IndexParams::default()).is_err());
    }
}
