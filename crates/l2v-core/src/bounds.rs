//! Certified upper bounds on the learned similarity over sets of rows, for exact pruning.
//!
//! The paper says no pruning is possible because the similarity network is not a metric.
//! It does not need to be one: the network is a small ReLU MLP, and **interval bound
//! propagation** (IBP) turns an interval on each first-layer unit into an interval on the
//! output. With the first layer split as `W1q · q + b1` (exact, once per query) plus
//! `W1v · v` (a linear image of the row), a set of rows only needs an interval of `W1v · v`
//! per hidden unit:
//!
//! * from an axis-aligned **box** `[lo, hi]` of embeddings: centre `c`, radius `r`, then
//!   `W1v · c ± |W1v| · r` (the positive/negative-part formula) — [`box_first_layer`];
//! * or, tighter, from the rows themselves: the per-unit **hull** `min/max_v (W1v · v)`,
//!   which is the best any box in first-layer space can do and what [`BoundsTree`] stores.
//!
//! Then `relu`, the second layer by IBP (again centre ± |W|·radius), `relu`, the last layer
//! taking the upper end where a weight is positive and the lower end where it is negative,
//! and the sigmoid, which is monotone.
//!
//! IBP treats the 64 second-layer units as independent, which on trained weights (mixed
//! signs, compressed scores) leaves it nearly useless: measured on the shipped model, a
//! leaf's IBP bound is ~0.5 above its best row. So every bound is also computed by
//! **CROWN** (linear relaxation, backward; see `crown()` below) on IBP's intervals, ~4× tighter
//! there, and the smaller of the two is used; CROWN runs only where IBP has not already
//! pruned the node, and for the index's box bounds only while it prunes ([`CrownUse`]).
//! A model with a *monotone* head (layer-2 weights ≥ 0, layer-3 ≤ 0, as v3's) needs neither
//! past the first layer: its largest logit over the box is the network's at the box's lowest
//! layer-1 activations, one forward pass ([`corner`]).
//!
//! **Floating point.** The kernel ([`PreparedQuery::score_block`]) computes in f32, and so
//! do the bounds; a bound that is right in real arithmetic could still fall a few ulps
//! under a computed score. Every layer's interval is therefore widened by
//! `SAFETY · γ(n) · Σ|w|·|x|max`, where `γ(n) = n·u / (1 − n·u)`, `u = 2⁻²⁴`, is the classic
//! bound on the rounding error of an n-term dot product computed in any order (so it covers
//! the kernel's FMA chains and the bound's own sums), and `|x|max` is a bound on the layer's
//! input over *all* rows (from the tree's root), so the widening is one vector per query.
//! The sigmoid is taken in f64 and raised by a relative `1e-6` (f32's `exp`, add and divide
//! are each within a few ulps). With these, `bound ≥ computed score` holds for every row, so
//! the bounded evaluator's answer is bit-for-bit the brute-force answer.
//!
//! **The tree.** [`BoundsTree`] splits the rows at the median of their projection on the
//! principal axis (of the embeddings, or of the first-layer image `W1v · v`, see [`Split`]),
//! down to leaves of `leaf_size` rows, and gives the caller the order that makes every node a
//! contiguous range, so scoring a leaf reads memory sequentially. Each node stores its
//! first-layer interval, which depends on the model but not on the query, as one byte per
//! end and unit: a code on a 255-step grid over its *parent's* interval, lower ends rounded
//! down and upper ends up, checked against the very f32 decoding the query uses, so the
//! decoded interval always contains the node's (a quarter of f32's bytes; the loosening is
//! under 1/255 of the parent's width). [`BestFirst`] walks the tree from the root,
//! decoding as it goes.

// Index loops here mirror the formulas: several arrays indexed by the same unit.
#![allow(clippy::needless_range_loop)]

use crate::embedding::{Embedding, DIM};
use crate::similarity::{affine, MlpWeights, PreparedQuery, SimilarityMlp};
use crate::topk::Ranked;

/// Widening factor over the textbook error bound: the bound itself is computed in f32 too,
/// and a tighter accounting would save nothing measurable (the widening is ~1e-5 relative).
const SAFETY: f64 = 4.0;
const UNIT_ROUNDOFF: f64 = 1.0 / (1u64 << 24) as f64;

fn gamma(n: usize) -> f64 {
    let nu = n as f64 * UNIT_ROUNDOFF;
    nu / (1.0 - nu)
}

/// When certified bounds stop paying, for every search that bounds units (the index's
/// leaves, the tree's nodes) before scoring them: a bound costs a fraction of scoring what
/// it covers (a leaf's: about a fifth of scoring its rows, measured 4 µs against 22 µs for
/// 47 rows with IBP alone), so bounds pay only while they prune more than `GIVE_UP_SHARE` of
/// those computed against a threshold. Once `GIVE_UP_AFTER` of the units (at least
/// `GIVE_UP_MIN`) were checked with a lower share pruned, the search stops bounding and
/// scores the rest: still exact, and about as fast as scoring everything on a model whose
/// bounds are loose.
const GIVE_UP_SHARE: f64 = 0.2;
const GIVE_UP_AFTER: f64 = 0.05;
const GIVE_UP_MIN: u64 = 128;

/// The one "give up bounding" rule (see [`GIVE_UP_SHARE`]): whether bounding still pays
/// after `checked` of `total` units were bounded against a threshold and `pruned` of them
/// fell below it.
pub fn bounding_pays(total: u64, checked: u64, pruned: u64) -> bool {
    !bounding_decided(total, checked) || pruned as f64 >= GIVE_UP_SHARE * checked as f64
}

/// Whether enough units were checked for [`bounding_pays`] to judge (before that it says
/// yes whatever was pruned).
pub fn bounding_decided(total: u64, checked: u64) -> bool {
    checked >= GIVE_UP_MIN.max((total as f64 * GIVE_UP_AFTER) as u64)
}

/// How the tree chooses a node's split axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    /// Principal axis of the embeddings.
    Embedding,
    /// Principal axis of `W1v · v`, the space the bounds live in (model-aware).
    FirstLayer,
}

/// Where a node's first-layer interval comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FirstLayer {
    /// Per-unit min/max of `W1v · v` over the node's rows (tight).
    Hull,
    /// IBP of the node's bounding box in embedding space (the textbook bound; for comparison).
    Box,
}

#[derive(Clone, Debug)]
pub struct TreeParams {
    pub leaf_size: usize,
    pub split: Split,
    pub first_layer: FirstLayer,
}

impl Default for TreeParams {
    fn default() -> Self {
        TreeParams { leaf_size: 32, split: Split::FirstLayer, first_layer: FirstLayer::Hull }
    }
}

#[derive(Clone, Copy, Debug)]
struct Node {
    start: u32,
    end: u32,
    /// Index of the first child (the second is next to it); 0 for a leaf (the root is
    /// never a child).
    child: u32,
}

/// A binary tree of contiguous row ranges, each with a certified first-layer interval.
#[derive(Clone, Debug)]
pub struct BoundsTree {
    nodes: Vec<Node>,
    h1: usize,
    /// The root's interval of `W1v · v` (without `W1q · q + b1`): `h1` lower ends, then `h1`
    /// upper ends.
    root: Vec<f32>,
    /// `nodes × 2·h1`: per node its lower codes, then its upper codes, on its parent's
    /// interval (see [`decode`]); the root's are unused.
    codes: Vec<u8>,
    /// Per dimension, the largest `|v_d|` of any row: bounds rounding errors (see module).
    abs_max: [f32; DIM],
    /// `|W1v|` (`[DIM][h1]`) and `|W2|` (`[h1][h2]`), for radii and error bounds.
    abs_w1v_t: Vec<f32>,
    abs_w2_t: Vec<f32>,
    /// `W2` itself (`[h2][h1]`), for CROWN's backward product.
    w2: Vec<f32>,
    /// The model the intervals were computed with.
    fingerprint: u64,
}

/// A node, as the evaluators see it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NodeRef {
    pub index: u32,
    /// Row range in storage order.
    pub start: usize,
    pub end: usize,
    pub is_leaf: bool,
}

impl BoundsTree {
    pub const ROOT: u32 = 0;

    /// Builds the tree over `rows` for `mlp`. Returns it with the storage order: `order[p]`
    /// is the index in `rows` of the row that must be stored at position `p`; node ranges
    /// refer to positions.
    pub fn build(rows: &[Embedding], mlp: &SimilarityMlp, p: &TreeParams) -> (BoundsTree, Vec<u32>) {
        assert!(rows.len() < u32::MAX as usize);
        let w = mlp.weights();
        let leaf = p.leaf_size.max(1);
        let metric = match p.split {
            Split::Embedding => None,
            Split::FirstLayer => Some(gram(&w)),
        };
        let mut order: Vec<u32> = (0..rows.len() as u32).collect();
        let mut nodes = vec![Node { start: 0, end: rows.len() as u32, child: 0 }];
        let mut keys: Vec<(f32, u32)> = Vec::new();
        // Breadth-first, so children are appended in pairs after their parent.
        let mut next = 0;
        while next < nodes.len() {
            let Node { start, end, .. } = nodes[next];
            let len = (end - start) as usize;
            if len > leaf {
                let ids = &mut order[start as usize..end as usize];
                let axis = principal_axis(rows, ids, metric.as_ref());
                keys.clear();
                keys.extend(ids.iter().map(|&i| (dot(&rows[i as usize].0, &axis), i)));
                let mid = len / 2;
                keys.select_nth_unstable_by(mid, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                for (slot, k) in ids.iter_mut().zip(&keys) {
                    *slot = k.1;
                }
                let child = nodes.len() as u32;
                nodes[next].child = child;
                let m = start + mid as u32;
                nodes.push(Node { start, end: m, child: 0 });
                nodes.push(Node { start: m, end, child: 0 });
            }
            next += 1;
        }
        let mut abs_max = [0f32; DIM];
        for r in rows {
            for d in 0..DIM {
                abs_max[d] = abs_max[d].max(r.0[d].abs());
            }
        }
        let abs_w1v_t: Vec<f32> = w.w1v_t.iter().map(|x| x.abs()).collect();
        let mut iv = intervals(&nodes, rows, &order, &w, &abs_w1v_t, p.first_layer);
        let codes = encode(&nodes, w.h1, &mut iv);
        let t = BoundsTree {
            h1: w.h1,
            root: iv[..2 * w.h1].to_vec(),
            codes,
            nodes,
            abs_max,
            abs_w1v_t,
            abs_w2_t: w.w2_t.iter().map(|x| x.abs()).collect(),
            w2: transpose(w.w2_t, w.h1, w.h2),
            fingerprint: fingerprint(&w),
        };
        (t, order)
    }

    pub fn len(&self) -> usize {
        self.nodes[0].end as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    pub fn node(&self, index: u32) -> NodeRef {
        let n = self.nodes[index as usize];
        NodeRef { index, start: n.start as usize, end: n.end as usize, is_leaf: n.child == 0 }
    }

    /// The two children of an inner node.
    pub fn children(&self, index: u32) -> [u32; 2] {
        let c = self.nodes[index as usize].child;
        debug_assert!(c != 0, "a leaf has no children");
        [c, c + 1]
    }

    /// Heap bytes of the tree (nodes, intervals, the `|W|` copies).
    pub fn bytes(&self) -> usize {
        self.nodes.len() * std::mem::size_of::<Node>() + self.codes.len() + 4 * (self.root.len() + self.abs_w1v_t.len() + self.abs_w2_t.len() + self.w2.len())
    }

    /// Whether the tree's intervals were computed for this model.
    pub fn built_for(&self, mlp: &SimilarityMlp) -> bool {
        fingerprint(&mlp.weights()) == self.fingerprint
    }

    /// The decoded interval of `child` (a child of the node whose decoded interval is
    /// `parent`) into `out` (`2·h1`: lower ends, then upper ends).
    pub fn child_interval(&self, child: u32, parent: &[f32], out: &mut [f32]) {
        let h1 = self.h1;
        let codes = &self.codes[child as usize * 2 * h1..(child as usize + 1) * 2 * h1];
        let (plo, phi) = parent.split_at(h1);
        let (lo, hi) = out.split_at_mut(h1);
        decode_all(&codes[..h1], plo, phi, lo);
        decode_all(&codes[h1..], plo, phi, hi);
    }

    /// The decoded interval of any node, from the root down (for tests and tools; the
    /// traversal decodes incrementally).
    pub fn interval(&self, node: u32) -> Vec<f32> {
        let target = self.nodes[node as usize];
        let mut cur = self.root.clone();
        let mut next = vec![0f32; cur.len()];
        let mut k = Self::ROOT;
        while k != node {
            let [a, b] = self.children(k);
            k = if target.end <= self.nodes[a as usize].end { a } else { b };
            self.child_interval(k, &cur, &mut next);
            std::mem::swap(&mut cur, &mut next);
        }
        cur
    }

    /// Per-query state for bounds; panics if `pq` is for another model than the tree.
    pub fn query<'t, 'q>(&'t self, pq: &'q PreparedQuery<'q>) -> QueryBounds<'t, 'q> {
        let w = pq.mlp().weights();
        assert_eq!(fingerprint(&w), self.fingerprint, "bounds tree was built for another similarity model");
        let base = pq.first_layer_base();
        let slack = Slack::new(&w, &self.abs_w1v_t, &self.abs_w2_t, base, &self.abs_max, &self.root[self.h1..]);
        let lower: Vec<f32> = (0..self.h1).map(|u| base[u] - slack.s1[u]).collect();
        let upper: Vec<f32> = (0..self.h1).map(|u| base[u] + slack.s1[u]).collect();
        QueryBounds { tree: self, w, slack, lower, upper, scratch: Scratch::default() }
    }
}

/// Per-query bounds over a tree's nodes.
pub struct QueryBounds<'t, 'q> {
    tree: &'t BoundsTree,
    w: MlpWeights<'q>,
    slack: Slack,
    /// Per unit: `base ∓ s1`, added to a node's interval to get its widened pre-activations.
    lower: Vec<f32>,
    upper: Vec<f32>,
    scratch: Scratch,
}

impl QueryBounds<'_, '_> {
    /// Certified upper bounds on the similarity of every row whose first-layer image lies
    /// in each decoded interval (`intervals[i]`, `2·h1`), into `out`.
    pub fn upper_bounds(&mut self, intervals: &[&[f32]], out: &mut [f32]) {
        self.upper_bounds_against(intervals, out, None)
    }

    /// As [`QueryBounds::upper_bounds`], but only bounds that could be `≥ threshold` are
    /// refined by CROWN: a node IBP already puts below the threshold is pruned either way.
    pub fn upper_bounds_against(&mut self, intervals: &[&[f32]], out: &mut [f32], threshold: Option<f32>) {
        let h1 = self.tree.h1;
        let s = &mut self.scratch;
        for v in [&mut s.centre, &mut s.radius, &mut s.pre_lo, &mut s.pre_hi] {
            v.resize(intervals.len() * h1, 0.0);
        }
        for (i, iv) in intervals.iter().enumerate() {
            let k = i * h1..(i + 1) * h1;
            let (lo, hi) = iv.split_at(h1);
            centre_radius(lo, hi, &self.lower, &self.upper, &mut s.pre_lo[k.clone()], &mut s.pre_hi[k.clone()], &mut s.centre[k.clone()], &mut s.radius[k]);
        }
        propagate(&self.w, &self.tree.abs_w2_t, &self.tree.w2, &self.slack, intervals.len(), s, out, threshold, None);
    }

    /// The bound of one node (decoding its path from the root).
    pub fn upper_bound(&mut self, node: u32) -> f32 {
        let iv = self.tree.interval(node);
        let mut out = [0f32];
        self.upper_bounds(&[&iv], &mut out);
        out[0]
    }
}

/// The tree's leaves in order of decreasing upper bound, skipping every subtree whose bound
/// is below the caller's threshold: the traversal of the exact bounded evaluator.
pub struct BestFirst<'t, 'q> {
    tree: &'t BoundsTree,
    bounds: QueryBounds<'t, 'q>,
    heap: std::collections::BinaryHeap<ByBound>,
    /// Decoded intervals of the nodes in the heap, `2·h1` per slot; freed slots are reused.
    arena: Vec<f32>,
    free: Vec<u32>,
    /// The inner nodes being expanded together, with their slots, and their children's.
    batch: Vec<(u32, u32)>,
    children: Vec<(u32, u32)>,
    bounds_out: Vec<f32>,
    computed: usize,
    /// Bounds computed against a threshold, and of those the ones below it (pruned).
    checked: usize,
    pruned: usize,
    /// Rows under the nodes in the heap.
    waiting: usize,
}

/// Inner nodes expanded per batch: their children's bounds are computed in one call of the
/// kernel (8 intervals fill its 4-row tiles). Expanding the few best inner nodes together
/// reorders the walk slightly, never what it prunes: nodes are only skipped against the
/// threshold, which changes only when a leaf is scored, and batches end at leaves.
const BATCH: usize = 4;

/// A node waiting in the heap is ranked by its bound, its id being minus its index (the
/// item is its arena slot): larger bound first, then larger index, i.e. deeper (nodes are
/// numbered breadth first): where bounds tie, as when they all saturate at 1 for a model
/// they cannot bound, the walk dives to a leaf instead of bounding a whole level.
type ByBound = Ranked<u32>;

fn by_bound(bound: f32, node: u32, slot: u32) -> ByBound {
    Ranked::new(-(node as i64), bound, slot)
}

fn node_of(e: &ByBound) -> u32 {
    (-e.id) as u32
}

impl<'t, 'q> BestFirst<'t, 'q> {
    pub fn new(tree: &'t BoundsTree, pq: &'q PreparedQuery<'q>) -> Self {
        let mut bounds = tree.query(pq);
        let mut b = [0f32];
        bounds.upper_bounds(&[&tree.root], &mut b);
        let w = 2 * tree.h1;
        let mut bf = BestFirst {
            tree,
            bounds,
            heap: std::collections::BinaryHeap::new(),
            arena: Vec::new(),
            free: Vec::new(),
            batch: Vec::new(),
            children: Vec::new(),
            bounds_out: Vec::new(),
            computed: 1,
            checked: 0,
            pruned: 0,
            waiting: tree.len(),
        };
        let slot = bf.alloc();
        bf.arena[..w].copy_from_slice(&tree.root);
        bf.heap.push(by_bound(b[0], BoundsTree::ROOT, slot));
        bf
    }

    fn alloc(&mut self) -> u32 {
        self.free.pop().unwrap_or_else(|| {
            self.arena.resize(self.arena.len() + 2 * self.tree.h1, 0.0);
            (self.arena.len() / (2 * self.tree.h1) - 1) as u32
        })
    }

    /// The next leaf with its bound, or None once every remaining node's bound is below
    /// `threshold` (a row can join a full top-k only with a similarity ≥ the k-th; ties at
    /// the threshold are visited, since a smaller id wins them). The threshold may only
    /// rise between calls.
    pub fn next_leaf(&mut self, threshold: Option<f32>) -> Option<(NodeRef, f32)> {
        let below = |b: f32| threshold.is_some_and(|th| b < th);
        let w = 2 * self.tree.h1;
        while let Some(top) = self.heap.pop() {
            if below(top.similarity) {
                // Every node left has a bound ≤ this one.
                self.heap.clear();
                self.waiting = 0;
                return None;
            }
            let n = self.tree.node(node_of(&top));
            self.waiting -= n.end - n.start;
            if n.is_leaf {
                self.free.push(top.item);
                return Some((n, top.similarity));
            }
            self.batch.clear();
            self.batch.push((node_of(&top), top.item));
            while self.batch.len() < BATCH {
                match self.heap.peek() {
                    Some(next) if !below(next.similarity) && !self.tree.node(node_of(next)).is_leaf => {
                        let next = self.heap.pop().expect("peeked");
                        let nn = self.tree.node(node_of(&next));
                        self.waiting -= nn.end - nn.start;
                        self.batch.push((node_of(&next), next.item));
                    }
                    _ => break,
                }
            }
            self.children.clear();
            for i in 0..self.batch.len() {
                let (node, slot) = self.batch[i];
                for c in self.tree.children(node) {
                    let s = self.alloc();
                    // Parent and child slots are distinct; split the arena to borrow both.
                    let (ps, cs) = (slot as usize * w, s as usize * w);
                    let (parent, out) = if ps < cs {
                        let (a, b) = self.arena.split_at_mut(cs);
                        (&a[ps..ps + w], &mut b[..w])
                    } else {
                        let (a, b) = self.arena.split_at_mut(ps);
                        (&b[..w], &mut a[cs..cs + w])
                    };
                    self.tree.child_interval(c, parent, out);
                    self.children.push((c, s));
                }
                self.free.push(slot);
            }
            let ivs: Vec<&[f32]> = self.children.iter().map(|&(_, s)| &self.arena[s as usize * w..(s as usize + 1) * w]).collect();
            self.bounds_out.resize(ivs.len(), 0.0);
            self.bounds.upper_bounds_against(&ivs, &mut self.bounds_out, threshold);
            self.computed += ivs.len();
            if threshold.is_some() {
                self.checked += ivs.len();
            }
            for (&(c, s), &bound) in self.children.iter().zip(&self.bounds_out) {
                if below(bound) {
                    self.pruned += 1;
                    self.free.push(s);
                } else {
                    let cn = self.tree.node(c);
                    self.waiting += cn.end - cn.start;
                    self.heap.push(by_bound(bound, c, s));
                }
            }
        }
        None
    }

    /// Node bounds computed so far.
    pub fn bounds_computed(&self) -> usize {
        self.computed
    }

    /// Whether bounding still pays ([`bounding_pays`] over the tree's nodes).
    pub fn pays(&self) -> bool {
        bounding_pays(self.tree.node_count() as u64, self.checked as u64, self.pruned as u64)
    }

    /// Rows under the nodes still waiting (neither scored nor pruned yet).
    pub fn rows_waiting(&self) -> usize {
        self.waiting
    }

    /// Rows under the waiting nodes whose bound is not below `threshold`: those a walk
    /// would still have to refine or score (`O(waiting nodes)`).
    pub fn rows_live(&self, threshold: Option<f32>) -> usize {
        self.heap.iter().filter(|e| !threshold.is_some_and(|th| e.similarity < th)).map(|e| self.tree.node(node_of(e))).map(|n| n.end - n.start).sum()
    }

    /// Ends the walk: every waiting node whose bound is not below `threshold`, in storage
    /// order (for a caller that stops refining and scores them whole).
    pub fn drain(&mut self, threshold: Option<f32>) -> Vec<NodeRef> {
        self.waiting = 0;
        let mut v: Vec<NodeRef> = self.heap.drain().filter(|e| !threshold.is_some_and(|th| e.similarity < th)).map(|e| self.tree.node(node_of(&e))).collect();
        v.sort_by_key(|n| n.start);
        v
    }
}

/// Every node's first-layer interval in f32 (per node `h1` lower ends, then `h1` upper).
fn intervals(nodes: &[Node], rows: &[Embedding], order: &[u32], w: &MlpWeights, abs_w1v_t: &[f32], how: FirstLayer) -> Vec<f32> {
    let h1 = w.h1;
    let mut all = vec![0f32; nodes.len() * 2 * h1];
    let zero = vec![0f32; h1];
    let mut buf: Vec<Embedding> = Vec::new();
    let mut proj: Vec<f32> = Vec::new();
    let (mut lo, mut hi) = (vec![0f32; h1], vec![0f32; h1]);
    // Children come after their parent, so a reverse sweep sees children first.
    for k in (0..nodes.len()).rev() {
        let node = nodes[k];
        if node.child != 0 && how == FirstLayer::Hull {
            // The hull of a union is the union of the hulls.
            let (a, b) = (node.child as usize * 2 * h1, (node.child as usize + 1) * 2 * h1);
            for u in 0..h1 {
                lo[u] = all[a + u].min(all[b + u]);
                hi[u] = all[a + h1 + u].max(all[b + h1 + u]);
            }
        } else {
            buf.clear();
            buf.extend(order[node.start as usize..node.end as usize].iter().map(|&i| rows[i as usize]));
            lo.fill(f32::INFINITY);
            hi.fill(f32::NEG_INFINITY);
            if buf.is_empty() {
                // Only an empty root: nothing to bound.
            } else if how == FirstLayer::Hull {
                proj.resize(buf.len() * h1, 0.0);
                affine(crate::similarity::embeddings_as_f32(&buf), buf.len(), w.w1v_t, DIM, h1, &zero, &mut proj, false);
                for p in proj.chunks_exact(h1) {
                    for u in 0..h1 {
                        lo[u] = lo[u].min(p[u]);
                        hi[u] = hi[u].max(p[u]);
                    }
                }
            } else {
                // Every node gets the IBP of its own bounding box (looser than the union of
                // its children's intervals: that is the textbook bound being compared).
                let (blo, bhi) = crate::geometry::bounding_box(buf.iter().map(|r| &r.0));
                (lo, hi) = box_first_layer_with(w, abs_w1v_t, &blo, &bhi);
            }
        }
        all[k * 2 * h1..k * 2 * h1 + h1].copy_from_slice(&lo);
        all[k * 2 * h1 + h1..(k + 1) * 2 * h1].copy_from_slice(&hi);
    }
    if nodes[0].end == 0 {
        // No rows: a zero interval, so the root's bound is finite (nothing is ever scored).
        all[..2 * h1].fill(0.0);
    }
    all
}

/// A code's value on the grid of 255 steps over `[lo, hi]`: the ends exactly, and in
/// between `lo + c · (hi − lo) / 255` in f32 (monotone in `c`). The one decoding, used by the
/// build to choose codes and by the traversal.
#[inline(always)]
fn decode(c: u8, lo: f32, hi: f32) -> f32 {
    // Selects, not branches, so the loops over units vectorise.
    let v = lo + c as f32 * ((hi - lo) * (1.0 / 255.0));
    let v = if c == 0 { lo } else { v };
    if c == 255 {
        hi
    } else {
        v
    }
}

/// The post-ReLU interval `[max(lo + add_lo, 0), max(hi + add_hi, 0)]` as centre and
/// radius, vectorised where the CPU allows (same bits either way).
#[allow(clippy::too_many_arguments)]
fn centre_radius(lo: &[f32], hi: &[f32], add_lo: &[f32], add_hi: &[f32], pl: &mut [f32], pu: &mut [f32], c: &mut [f32], r: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the feature was just detected.
        return unsafe { centre_radius_avx2(lo, hi, add_lo, add_hi, pl, pu, c, r) };
    }
    centre_radius_portable(lo, hi, add_lo, add_hi, pl, pu, c, r)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn centre_radius_avx2(lo: &[f32], hi: &[f32], add_lo: &[f32], add_hi: &[f32], pl: &mut [f32], pu: &mut [f32], c: &mut [f32], r: &mut [f32]) {
    centre_radius_portable(lo, hi, add_lo, add_hi, pl, pu, c, r)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn centre_radius_portable(lo: &[f32], hi: &[f32], add_lo: &[f32], add_hi: &[f32], pl: &mut [f32], pu: &mut [f32], c: &mut [f32], r: &mut [f32]) {
    let n = c.len();
    let (lo, hi, add_lo, add_hi, pl, pu, r) = (&lo[..n], &hi[..n], &add_lo[..n], &add_hi[..n], &mut pl[..n], &mut pu[..n], &mut r[..n]);
    for u in 0..n {
        pl[u] = lo[u] + add_lo[u];
        pu[u] = hi[u] + add_hi[u];
        let (la, ua) = (pl[u].max(0.0), pu[u].max(0.0));
        c[u] = 0.5 * (la + ua);
        r[u] = 0.5 * (ua - la);
    }
}

/// `out[u] = decode(codes[u], lo[u], hi[u])`, vectorised where the CPU allows (the same
/// IEEE operations either way, so the same bits).
fn decode_all(codes: &[u8], lo: &[f32], hi: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the feature was just detected.
        return unsafe { decode_all_avx2(codes, lo, hi, out) };
    }
    decode_all_portable(codes, lo, hi, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn decode_all_avx2(codes: &[u8], lo: &[f32], hi: &[f32], out: &mut [f32]) {
    decode_all_portable(codes, lo, hi, out)
}

#[inline(always)]
fn decode_all_portable(codes: &[u8], lo: &[f32], hi: &[f32], out: &mut [f32]) {
    for (((o, &c), &l), &h) in out.iter_mut().zip(codes).zip(lo).zip(hi) {
        *o = decode(c, l, h);
    }
}

/// Codes for every node below the root (`iv`: f32 intervals per node, `2·h1` each,
/// overwritten with the decoded ones, which the children's codes are relative to).
fn encode(nodes: &[Node], h1: usize, iv: &mut [f32]) -> Vec<u8> {
    let w = 2 * h1;
    let mut codes = vec![0u8; nodes.len() * w];
    let mut parent = vec![0f32; w];
    // Parents come before their children.
    for k in 0..nodes.len() {
        if nodes[k].child == 0 {
            continue;
        }
        parent.copy_from_slice(&iv[k * w..(k + 1) * w]);
        for c in [nodes[k].child as usize, nodes[k].child as usize + 1] {
            for u in 0..h1 {
                let (plo, phi) = (parent[u], parent[h1 + u]);
                // A child's interval lies inside its parent's (hulls exactly; box bounds up
                // to rounding, and an enclosure intersected with the parent's is one too).
                let (lo, hi) = (iv[c * w + u].max(plo), iv[c * w + h1 + u].min(phi));
                let guess = |x: f32| if phi > plo { ((x as f64 - plo as f64) / (phi as f64 - plo as f64) * 255.0).clamp(0.0, 255.0) } else { 0.0 };
                let mut cl = guess(lo).floor() as u8;
                while cl > 0 && decode(cl, plo, phi) > lo {
                    cl -= 1;
                }
                let mut ch = guess(hi).ceil() as u8;
                while ch < 255 && decode(ch, plo, phi) < hi {
                    ch += 1;
                }
                codes[c * w + u] = cl;
                codes[c * w + h1 + u] = ch;
                iv[c * w + u] = decode(cl, plo, phi);
                iv[c * w + h1 + u] = decode(ch, plo, phi);
            }
        }
    }
    codes
}

/// The first-layer interval (`W1v · v` for `v` in the box, without `W1q · q + b1`) of an
/// axis-aligned box, by the positive/negative-part (centre ± |W|·radius) formula.
pub fn box_first_layer(mlp: &SimilarityMlp, lo: &Embedding, hi: &Embedding) -> (Vec<f32>, Vec<f32>) {
    let w = mlp.weights();
    let abs: Vec<f32> = w.w1v_t.iter().map(|x| x.abs()).collect();
    box_first_layer_with(&w, &abs, &lo.0, &hi.0)
}

fn box_first_layer_with(w: &MlpWeights, abs_w1v_t: &[f32], lo: &[f32; DIM], hi: &[f32; DIM]) -> (Vec<f32>, Vec<f32>) {
    let (mut cw, mut rw) = (vec![0f32; w.h1], vec![0f32; w.h1]);
    let (mut cs, mut rs) = (Vec::new(), Vec::new());
    box_centre_radius(w, abs_w1v_t, &[(lo, hi)], &vec![0f32; w.h1], &mut cs, &mut rs, &mut cw, &mut rw);
    (cw.iter().zip(&rw).map(|(c, r)| c - r).collect(), cw.iter().zip(&rw).map(|(c, r)| c + r).collect())
}

/// `W1v · c` and `|W1v| · r` (`h1` each a box, box after box) for the boxes' centres `c` and
/// radii `r`, all boxes in one product per half (a block of boxes reads the weights once,
/// and the weights, not the multiply-adds, are what a box bound waits for); `zero`: `h1`
/// zeros; `cs`, `rs`: scratch.
#[allow(clippy::too_many_arguments)]
fn box_centre_radius(w: &MlpWeights, abs_w1v_t: &[f32], boxes: &[(&[f32; DIM], &[f32; DIM])], zero: &[f32], cs: &mut Vec<f32>, rs: &mut Vec<f32>, cw: &mut Vec<f32>, rw: &mut Vec<f32>) {
    let n = boxes.len();
    (cs.clear(), rs.clear());
    for (lo, hi) in boxes {
        let c: [f32; DIM] = std::array::from_fn(|d| 0.5 * (lo[d] + hi[d]));
        // The radius is rounded up so [c − r, c + r] ⊇ [lo, hi] despite the rounding of c.
        rs.extend((0..DIM).map(|d| (hi[d] - c[d]).max(c[d] - lo[d]).next_up().max(0.0)));
        cs.extend(c);
    }
    cw.resize(n * w.h1, 0.0);
    rw.resize(n * w.h1, 0.0);
    affine(cs, n, w.w1v_t, DIM, w.h1, zero, cw, false);
    affine(rs, n, abs_w1v_t, DIM, w.h1, zero, rw, false);
}

/// A certified upper bound on `pq`'s similarity to every embedding in the box `[lo, hi]`.
pub fn box_upper_bound(pq: &PreparedQuery, lo: &Embedding, hi: &Embedding) -> f32 {
    BoxBounds::new(pq, &lo.0, &hi.0).upper_bound(&lo.0, &hi.0)
}

/// One query's certified bounds over axis-aligned boxes of embeddings (the `l2v` index's
/// leaves): a box's first-layer interval by IBP ([`box_first_layer`]), widened for rounding,
/// then IBP and CROWN through the rest of the network as for tree nodes (the smaller bound).
/// The rounding slack is taken for every row inside `all_lo ≤ v ≤ all_hi` (a box around
/// all rows), with `γ(n)` of each layer's actual width, so it holds for any layer sizes.
pub struct BoxBounds {
    mlp: SimilarityMlp,
    base: Vec<f32>,
    abs_w1v_t: Vec<f32>,
    abs_w2_t: Vec<f32>,
    /// `W2` itself (`[h2][h1]`), for CROWN (empty for a monotone head, which never reaches it).
    w2: Vec<f32>,
    slack: Slack,
    scratch: Scratch,
    cw: Vec<f32>,
    rw: Vec<f32>,
    zero: Vec<f32>,
    crown: CrownUse,
    /// Identifies `W1v` for a [`FirstLayerCache`] ([`first_layer_key`]).
    w1v_key: u64,
    /// First-layer ends of boxes (`Self::ends_per_box` numbers a box), and of those of a block of
    /// units not in a cache.
    ends: Vec<f32>,
    missed: Vec<f32>,
}

/// The part of box bounds' first layer that does not depend on the query, kept per unit
/// (leaf or group) of one set of boxes across queries (the `l2v` index keeps one with its
/// directory): `W1v·c − |W1v|·r` per first-layer unit, and `W1v·c + |W1v|·r` for a head
/// that is not monotone — the very numbers [`BoxBounds`] computes for the box, so a bound is
/// the same with or without it. They are 2·DIM·h1 of a monotone bound's ~2.4·DIM·h1
/// multiply-adds (h1 = 256, ~18 % of layer-1 units on); kept, a bound adds h1 numbers
/// instead. Filled as units are first bounded, up to `max_bytes` (beyond it bounds are
/// computed whole, as without a cache); emptied when weights of another first layer use it.
#[derive(Debug)]
pub struct FirstLayerCache {
    /// The weights (a fingerprint of `W1v`) and the numbers per unit it holds.
    key: (u64, usize),
    /// Per unit, its slot in `data` (`u32::MAX`: not kept); sized on first use.
    at: Vec<u32>,
    data: Vec<f32>,
    units: usize,
    max_bytes: usize,
}

impl FirstLayerCache {
    /// For a set of `units` boxes, holding at most `max_bytes`.
    pub fn new(units: usize, max_bytes: usize) -> FirstLayerCache {
        FirstLayerCache { key: (0, 0), at: Vec::new(), data: Vec::new(), units, max_bytes }
    }

    /// Bytes a unit's first layer takes under `mlp`'s weights.
    pub fn bytes_per_unit(mlp: &SimilarityMlp) -> usize {
        let w = mlp.weights();
        ends_per_box(w.h1, w.is_monotone()) * std::mem::size_of::<f32>()
    }

    /// Bytes that keeping `kept` of `units` units at `bytes_per_unit` takes: their first
    /// layers and the slot of every unit (the accounting of [`Self::keep`] and of a limit
    /// that holds them all).
    pub fn bytes_for(units: usize, kept: usize, bytes_per_unit: usize) -> usize {
        units * std::mem::size_of::<u32>() + kept * bytes_per_unit
    }

    /// Heap bytes held now.
    pub fn heap_bytes(&self) -> usize {
        self.at.capacity() * std::mem::size_of::<u32>() + self.data.capacity() * std::mem::size_of::<f32>()
    }

    /// Units kept.
    pub fn kept(&self) -> usize {
        self.data.len() / self.key.1.max(1)
    }

    /// Ready for weights `key`: emptied if it held another's.
    fn use_for(&mut self, key: (u64, usize)) {
        if self.key != key {
            (self.key, self.at, self.data) = (key, Vec::new(), Vec::new());
        }
    }

    fn get(&self, unit: usize) -> Option<&[f32]> {
        let per = self.key.1;
        let slot = *self.at.get(unit)?;
        (slot != u32::MAX).then(|| &self.data[slot as usize * per..(slot as usize + 1) * per])
    }

    fn keep(&mut self, unit: usize, ends: &[f32]) {
        let per = self.key.1;
        if self.at.is_empty() {
            // The most units that fit, reserved at once so the memory held stays within the
            // limit (pages the kernel maps only as they are written).
            let per_unit = per * std::mem::size_of::<f32>();
            let room = self.max_bytes.saturating_sub(Self::bytes_for(self.units, 0, per_unit)) / per_unit.max(1);
            if room == 0 {
                return;
            }
            self.at = vec![u32::MAX; self.units];
            self.data.reserve_exact(room.min(self.units).min(u32::MAX as usize) * per);
        }
        if unit >= self.units || self.data.len() + per > self.data.capacity() {
            return;
        }
        if self.at[unit] == u32::MAX {
            self.at[unit] = self.kept() as u32;
            self.data.extend_from_slice(ends);
        }
    }
}

/// Numbers of a box's first-layer ends: the lower ends, and the upper ones unless the head is
/// monotone (its bound reads only the lower, [`corner`]).
fn ends_per_box(h1: usize, monotone: bool) -> usize {
    if monotone { h1 } else { 2 * h1 }
}

/// Identifies a first layer's `W1v` (FNV-1a over the bits).
fn first_layer_key(w: &MlpWeights) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for x in w.w1v_t {
        h = (h ^ x.to_bits() as u64).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h ^ (w.h1 as u64) << 32
}

impl BoxBounds {
    /// Prepares `pq` for boxes inside `[all_lo, all_hi]`.
    pub fn new(pq: &PreparedQuery, all_lo: &[f32; DIM], all_hi: &[f32; DIM]) -> BoxBounds {
        let mlp = pq.mlp().clone();
        let base = pq.first_layer_base().to_vec();
        let (abs_w1v_t, abs_w2_t, w2, slack, h1, w1v_key) = {
            let w = mlp.weights();
            let abs_w1v_t: Vec<f32> = w.w1v_t.iter().map(|x| x.abs()).collect();
            let abs_w2_t: Vec<f32> = w.w2_t.iter().map(|x| x.abs()).collect();
            let (_, hi1) = box_first_layer_with(&w, &abs_w1v_t, all_lo, all_hi);
            let abs_max: [f32; DIM] = std::array::from_fn(|d| all_lo[d].abs().max(all_hi[d].abs()));
            let slack = Slack::new(&w, &abs_w1v_t, &abs_w2_t, &base, &abs_max, &hi1);
            // A monotone head never reaches CROWN (`corner`): no transpose for it.
            let w2 = if slack.monotone { Vec::new() } else { transpose(w.w2_t, w.h1, w.h2) };
            (abs_w1v_t, abs_w2_t, w2, slack, w.h1, first_layer_key(&w))
        };
        BoxBounds { mlp, base, abs_w1v_t, abs_w2_t, w2, slack, scratch: Scratch::default(), cw: vec![0.0; h1], rw: vec![0.0; h1], zero: vec![0.0; h1], crown: CrownUse::default(), w1v_key, ends: Vec::new(), missed: Vec::new() }
    }

    /// A certified upper bound on the similarity of every embedding in `[lo, hi]` (a box
    /// inside the one given to [`BoxBounds::new`]).
    pub fn upper_bound(&mut self, lo: &[f32; DIM], hi: &[f32; DIM]) -> f32 {
        self.upper_bound_below(lo, hi, None)
    }

    /// As [`Self::upper_bound`], but with `Some(t)` IBP's bound is returned as it is when
    /// already below `t` (CROWN, the costlier part, would only tighten what prunes anyway),
    /// or once CROWN stopped paying for this query ([`CrownUse`]).
    pub fn upper_bound_below(&mut self, lo: &[f32; DIM], hi: &[f32; DIM], threshold: Option<f32>) -> f32 {
        let mut out = [0f32];
        self.upper_bounds_below(&[(lo, hi)], threshold, &mut out);
        out[0]
    }

    /// [`Self::upper_bound_below`] of several boxes (`out[b]` for `boxes[b]`), computed
    /// together: a bound's time goes to reading the weights (~130 KB of f32, from L2), which a
    /// block of boxes reads once, so a few boxes cost about what one does. Each box's bound is
    /// the same as alone, up to rounding.
    pub fn upper_bounds_below(&mut self, boxes: &[(&[f32; DIM], &[f32; DIM])], threshold: Option<f32>, out: &mut [f32]) {
        let mut ends = std::mem::take(&mut self.ends);
        self.first_layer_ends(boxes, &mut ends);
        let per = self.ends_per_box();
        for (block, part) in ends.chunks(8 * per).zip(out[..boxes.len()].chunks_mut(8)) {
            let mut e: [&[f32]; 8] = [&[]; 8];
            for (j, x) in block.chunks(per).enumerate() {
                e[j] = x;
            }
            self.bounds_from_ends(&e[..part.len()], threshold, part);
        }
        self.ends = ends;
    }

    /// [`Self::upper_bounds_below`] of units `units` of a set of boxes (`unit(i)`: unit `i`'s
    /// box; `out[j]` for unit `units.start + j`), with their first layers from `cache` where
    /// kept, and kept there as computed while it has room. The same bounds as without it.
    pub fn upper_bounds_of_units<'b>(&mut self, cache: &mut FirstLayerCache, units: std::ops::Range<usize>, unit: impl Fn(usize) -> (&'b [f32; DIM], &'b [f32; DIM]), threshold: Option<f32>, out: &mut [f32]) {
        if units.is_empty() {
            return;
        }
        let per = self.ends_per_box();
        cache.use_for((self.w1v_key, per));
        let mut missed = std::mem::take(&mut self.missed);
        // Blocks of 8 boxes (what a caller bounds at once: a group's children), from the stack.
        let mut boxes = [unit(units.start); 8];
        let mut at = [0usize; 8];
        for (b, part) in out[..units.len()].chunks_mut(boxes.len()).enumerate() {
            let first = units.start + b * boxes.len();
            // One lookup a unit: kept ends are read in place (a copy of them cost ~9 % of an
            // anytime search), the misses' are computed together, then sliced.
            let mut ends: [&[f32]; 8] = [&[]; 8];
            let mut n_missed = 0;
            for (j, e) in ends[..part.len()].iter_mut().enumerate() {
                match cache.get(first + j) {
                    Some(kept) => *e = kept,
                    None => {
                        (boxes[n_missed], at[n_missed]) = (unit(first + j), j);
                        n_missed += 1;
                    }
                }
            }
            if n_missed > 0 {
                self.first_layer_ends(&boxes[..n_missed], &mut missed);
            }
            for (m, &j) in at[..n_missed].iter().enumerate() {
                ends[j] = &missed[m * per..(m + 1) * per];
            }
            self.bounds_from_ends(&ends[..part.len()], threshold, part);
            for (m, &j) in at[..n_missed].iter().enumerate() {
                cache.keep(first + j, &missed[m * per..(m + 1) * per]);
            }
        }
        self.missed = missed;
    }

    /// [`ends_per_box`] of these weights (as the bound treats the head).
    fn ends_per_box(&self) -> usize {
        ends_per_box(self.base.len(), self.slack.monotone)
    }

    /// The boxes' first-layer ends without the query's part (`W1v·c ∓ |W1v|·r`,
    /// [`Self::ends_per_box`] numbers a box, box after box), into `ends`.
    fn first_layer_ends(&mut self, boxes: &[(&[f32; DIM], &[f32; DIM])], ends: &mut Vec<f32>) {
        let w = self.mlp.weights();
        let (n, h1, per) = (boxes.len(), w.h1, self.ends_per_box());
        let s = &mut self.scratch;
        box_centre_radius(&w, &self.abs_w1v_t, boxes, &self.zero, &mut s.cs, &mut s.rs, &mut self.cw, &mut self.rw);
        ends.resize(n * per, 0.0);
        for b in 0..n {
            let (cw, rw) = (&self.cw[b * h1..(b + 1) * h1], &self.rw[b * h1..(b + 1) * h1]);
            let e = &mut ends[b * per..(b + 1) * per];
            for u in 0..h1 {
                e[u] = cw[u] - rw[u];
            }
            if per > h1 {
                for u in 0..h1 {
                    e[h1 + u] = cw[u] + rw[u];
                }
            }
        }
    }

    /// The bounds of boxes from their first-layer ends ([`Self::first_layer_ends`], a slice a
    /// box).
    fn bounds_from_ends(&mut self, ends: &[&[f32]], threshold: Option<f32>, out: &mut [f32]) {
        let w = self.mlp.weights();
        let (n, h1) = (ends.len(), w.h1);
        let s = &mut self.scratch;
        let (base, s1) = (&self.base, &self.slack.s1);
        if self.slack.monotone {
            // Only the lower ends are needed (`corner`).
            s.pre_lo.clear();
            for b in 0..n {
                s.pre_lo.extend(ends[b][..h1].iter().zip(base).zip(s1).map(|((d, b), s1)| d + b - s1));
            }
            return corner(&w, &self.slack, n, s, out);
        }
        for v in [&mut s.pre_lo, &mut s.pre_hi, &mut s.centre, &mut s.radius] {
            v.resize(n * h1, 0.0);
        }
        for k in 0..n * h1 {
            let (b, u) = (k / h1, k % h1);
            let (pl, pu) = (ends[b][u] + base[u] - s1[u], ends[b][h1 + u] + base[u] + s1[u]);
            let (la, ua) = (pl.max(0.0), pu.max(0.0));
            s.pre_lo[k] = pl;
            s.pre_hi[k] = pu;
            s.centre[k] = 0.5 * (la + ua);
            s.radius[k] = 0.5 * (ua - la);
        }
        propagate(&w, &self.abs_w2_t, &self.w2, &self.slack, n, s, out, threshold, Some(&mut self.crown));
    }
}

/// Per-layer widening for rounding (see the module notes), one vector per query.
struct Slack {
    s1: Vec<f32>,
    s2: Vec<f32>,
    /// Per second-layer unit, `Σ_u |W2_ju| · (largest activation of unit u)`: bounds the
    /// rounding of CROWN's backward product `W2ᵀ λ`.
    m2: Vec<f64>,
    s3: f64,
    /// `max(w3, 0)` and `min(w3, 0)`: the last layer's halves (kept here, computed once).
    w3_pos: Vec<f32>,
    w3_neg: Vec<f32>,
    /// A monotone head ([`MlpWeights::is_monotone`]): bounds take the corner shortcut of
    /// [`propagate`].
    monotone: bool,
}

impl Slack {
    /// `abs_max`: per dimension the largest |v_d| of any row; `hi1`: the top of a first-layer
    /// interval containing every row (the root's), giving the magnitudes of later layers.
    fn new(w: &MlpWeights, abs_w1v_t: &[f32], abs_w2_t: &[f32], base: &[f32], abs_max: &[f32; DIM], hi1: &[f32]) -> Slack {
        let (h1, h2) = (w.h1, w.h2);
        let mut s1 = vec![0f32; h1];
        let mut a = vec![0f64; h1];
        for u in 0..h1 {
            let mut mag = base[u].abs() as f64;
            for d in 0..DIM {
                mag += abs_w1v_t[d * h1 + u] as f64 * abs_max[d] as f64;
            }
            let s = SAFETY * gamma(DIM + 2) * mag;
            s1[u] = s as f32;
            // The largest post-ReLU activation any row can have.
            a[u] = ((hi1[u] + base[u]) as f64 + s).max(0.0);
        }
        let mut s2 = vec![0f32; h2];
        let mut m2 = vec![0f64; h2];
        let mut b = vec![0f64; h2];
        for v in 0..h2 {
            let mut hi = w.b2[v] as f64;
            for u in 0..h1 {
                m2[v] += abs_w2_t[u * h2 + v] as f64 * a[u];
                hi += (w.w2_t[u * h2 + v] as f64).max(0.0) * a[u];
            }
            let s = SAFETY * gamma(h1 + 2) * (m2[v] + w.b2[v].abs() as f64);
            s2[v] = s as f32;
            b[v] = (hi + s).max(0.0);
        }
        let mut mag3 = w.b3.abs() as f64;
        for v in 0..h2 {
            mag3 += w.w3[v].abs() as f64 * b[v];
        }
        // The bound's own f32 sum over h2 terms is covered by SAFETY (it is one more γ(h2)).
        Slack { s1, s2, m2, s3: SAFETY * gamma(h2 + 2) * mag3, w3_pos: w.w3.iter().map(|x| x.max(0.0)).collect(), w3_neg: w.w3.iter().map(|x| x.min(0.0)).collect(), monotone: w.is_monotone() }
    }
}

#[derive(Default)]
struct Scratch {
    /// Widened first-layer pre-activations (`n × h1`), and their ReLU as centre ± radius.
    pre_lo: Vec<f32>,
    pre_hi: Vec<f32>,
    centre: Vec<f32>,
    radius: Vec<f32>,
    centre2: Vec<f32>,
    radius2: Vec<f32>,
    /// Boxes' centres and radii (`n × DIM`).
    cs: Vec<f32>,
    rs: Vec<f32>,
    /// CROWN's backward coefficients on the second layer's outputs and inputs, and the
    /// constant part of each node's bound.
    lambda: Vec<f32>,
    g: Vec<f32>,
    constant: Vec<f64>,
    selected: Vec<usize>,
    zero: Vec<f32>,
}

/// Bounds from widened first-layer intervals (`s.pre_lo/pre_hi`, and their ReLU as
/// `s.centre ± s.radius`, `n × h1`) to similarity upper bounds (`out[..n]`): the smaller of
/// IBP's and CROWN's (CROWN only where IBP's is not already below `threshold`, and with a
/// `judge`, while it pays).
#[allow(clippy::too_many_arguments)]
fn propagate(w: &MlpWeights, abs_w2_t: &[f32], w2: &[f32], slack: &Slack, n: usize, s: &mut Scratch, out: &mut [f32], threshold: Option<f32>, judge: Option<&mut CrownUse>) {
    let (h1, h2) = (w.h1, w.h2);
    if slack.monotone {
        return corner(w, slack, n, s, out);
    }
    s.centre2.resize(n * h2, 0.0);
    s.radius2.resize(n * h2, 0.0);
    affine(&s.centre, n, w.w2_t, h1, h2, w.b2, &mut s.centre2, false);
    // The radius starts at the layer's widening s2 instead of 0.
    affine(&s.radius, n, abs_w2_t, h1, h2, &slack.s2, &mut s.radius2, false);
    for i in 0..n {
        let (c2, r2) = (&s.centre2[i * h2..(i + 1) * h2], &s.radius2[i * h2..(i + 1) * h2]);
        // relu is monotone: the top of the interval where w3 > 0, the bottom where < 0.
        let mut z = 0f32;
        for v in 0..h2 {
            z += slack.w3_pos[v] * (c2[v] + r2[v]).max(0.0) + slack.w3_neg[v] * (c2[v] - r2[v]).max(0.0);
        }
        out[i] = sigmoid_upper(z as f64 + w.b3 as f64 + slack.s3);
    }
    s.selected.clear();
    s.selected.extend((0..n).filter(|&i| !threshold.is_some_and(|th| out[i] < th)));
    let Some(th) = threshold else { return crown(w, w2, slack, s, out) };
    match judge {
        None => crown(w, w2, slack, s, out),
        Some(j) if j.pays() => {
            crown(w, w2, slack, s, out);
            j.checked += s.selected.len() as u64;
            j.pruned += s.selected.iter().filter(|&&i| out[i] < th).count() as u64;
        }
        // IBP's bound stands: certified, only looser.
        Some(_) => {}
    }
}

/// A monotone head's bound ([`MlpWeights::is_monotone`]): its logit never rises with a
/// layer-1 activation, so over the box of widened first-layer pre-activations the largest
/// logit is the network's at the lowest activations `max(pre_lo, 0)` — one forward pass of
/// layers 2 and 3 where IBP does two (centre and radius) and CROWN a relaxation that cannot
/// beat the exact maximum. Rounding as IBP's lower end: the layer-2 pre-activation lowered by
/// `s2` (it covers the kernel's sum and this one, `SAFETY` ≥ 2), the logit raised by `s3`.
///
/// Most of those activations are zero (82 % over the boxes an exact search bounds on 300K
/// real rows, v3, counted with a probe in session 12): layer 2 is summed over the units that are on only, each adding its
/// weight row ([`corner_layer2`]). Zero terms add nothing and are not rounded, so the sum is
/// one of the orders `s2` covers.
fn corner(w: &MlpWeights, slack: &Slack, n: usize, s: &mut Scratch, out: &mut [f32]) {
    let (h1, h2) = (w.h1, w.h2);
    s.centre2.resize(n * h2, 0.0);
    s.selected.resize(h1, 0);
    for (b, o) in out[..n].iter_mut().enumerate() {
        let pre = &s.pre_lo[b * h1..(b + 1) * h1];
        // The units that are on, in order: a mask of 64 units at a time (compares the
        // compiler vectorises), then its set bits; no branch per unit (which is on is data).
        let mut on = 0;
        for (c, chunk) in pre.chunks(64).enumerate() {
            let mut m = 0u64;
            for (i, p) in chunk.iter().enumerate() {
                m |= ((*p > 0.0) as u64) << i;
            }
            while m != 0 {
                s.selected[on] = c * 64 + m.trailing_zeros() as usize;
                on += 1;
                m &= m - 1;
            }
        }
        let p2 = &mut s.centre2[b * h2..(b + 1) * h2];
        corner_layer2(pre, &s.selected[..on], w.w2_t, w.b2, p2);
        // w3 ≤ 0: the lowest layer-2 activation gives the largest term.
        let z: f32 = p2.iter().zip(&slack.s2).zip(w.w3).map(|((p, s2), w3)| w3 * (p - s2).max(0.0)).sum();
        *o = sigmoid_upper(z as f64 + w.b3 as f64 + slack.s3);
    }
}

/// `out = b2 + Σ_{j ∈ on} a_j · W2[j]` (`W2` as `[h1][h2]`, `w2_t`): a row of weights per
/// unit that is on, by fused multiply-adds (eight outputs a register on AVX2).
fn corner_layer2(a: &[f32], on: &[usize], w2_t: &[f32], b2: &[f32], out: &mut [f32]) {
    let h2 = b2.len();
    assert!(out.len() == h2 && w2_t.len() == a.len() * h2 && on.iter().all(|&j| j < a.len()));
    #[cfg(target_arch = "x86_64")]
    if h2.is_multiple_of(8) && crate::kernel::KernelPath::F32Avx2.available() {
        // SAFETY: AVX2 and FMA were just detected; the lengths were just checked.
        return unsafe { corner_layer2_avx2(a, on, w2_t, b2, out) };
    }
    corner_layer2_scalar(a, on, w2_t, b2, out);
}

/// [`corner_layer2`] one output at a time: the same fused steps in the same order as the
/// AVX2 path, so the same bits (tested).
fn corner_layer2_scalar(a: &[f32], on: &[usize], w2_t: &[f32], b2: &[f32], out: &mut [f32]) {
    let h2 = b2.len();
    out.copy_from_slice(b2);
    for &j in on {
        let row = &w2_t[j * h2..(j + 1) * h2];
        for (o, w) in out.iter_mut().zip(row) {
            *o = a[j].mul_add(*w, *o);
        }
    }
}

/// [`corner_layer2`] in 8-wide registers, up to 64 outputs (8 registers) at a time.
///
/// # Safety
/// AVX2 and FMA available; `out` and `b2` hold `h2` values (a multiple of 8), `w2_t`
/// `a.len() · h2`, and every index in `on` is below `a.len()` (as [`corner_layer2`] checks).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn corner_layer2_avx2(a: &[f32], on: &[usize], w2_t: &[f32], b2: &[f32], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let h2 = b2.len();
    let mut c = 0;
    while c < h2 {
        let regs = ((h2 - c) / 8).min(8);
        let mut acc: [__m256; 8] = [_mm256_setzero_ps(); 8];
        // SAFETY (every load and store below): c + 8·regs ≤ h2, and row j of w2_t is
        // w2_t[j·h2 .. (j+1)·h2] with j < a.len() (the contract).
        for (r, v) in acc.iter_mut().enumerate().take(regs) {
            *v = unsafe { _mm256_loadu_ps(b2.as_ptr().add(c + 8 * r)) };
        }
        for &j in on {
            let x = _mm256_set1_ps(unsafe { *a.get_unchecked(j) });
            let row = unsafe { w2_t.as_ptr().add(j * h2 + c) };
            for (r, v) in acc.iter_mut().enumerate().take(regs) {
                *v = _mm256_fmadd_ps(x, unsafe { _mm256_loadu_ps(row.add(8 * r)) }, *v);
            }
        }
        for (r, v) in acc.iter().enumerate().take(regs) {
            unsafe { _mm256_storeu_ps(out.as_mut_ptr().add(c + 8 * r), *v) };
        }
        c += 8 * regs;
    }
}

/// Whether CROWN still pays against a threshold, for one query's box bounds: judged by the
/// one rule ([`bounding_pays`]) on the bounds CROWN was tried on (IBP had not pruned them)
/// and those it then pruned. Bounds without a threshold (emission's keys) always get CROWN.
/// (Monotone heads, v3's, take [`corner`] and never reach CROWN; before that shortcut, CROWN
/// pruned none of the 929–1,664 v3 bounds it was tried on per query — 5 queries, 300K real
/// rows, top-200, instrumentation not kept — at about a third of a bound's cost.)
#[derive(Clone, Copy, Debug, Default)]
pub struct CrownUse {
    checked: u64,
    pruned: u64,
}

impl CrownUse {
    fn pays(&self) -> bool {
        // The judge's population is open-ended: decide after GIVE_UP_MIN tries.
        bounding_pays(0, self.checked, self.pruned)
    }
}

/// CROWN (linear relaxation, backward; Zhang et al. 2018) on IBP's intervals: each ReLU with
/// an interval `[l, u]` is replaced by a line above it (where its output is multiplied by a
/// positive coefficient) or below it (negative), from the last layer back to the first, so
/// the bound is `const + Σ_u μ_u · h1_u`, maximised over the first-layer interval. Unlike
/// IBP it keeps the second layer's units coupled, which is what makes it tight on trained
/// weights. Sound for the kernel's f32 values: the intervals are the widened ones, the
/// second layer's rounding enters as `|λ|·s2`, the f32 product `W2ᵀλ` as its γ bound, and
/// the f64 arithmetic by a relative 1e-9. Lowers `out[i]` where it is tighter.
fn crown(w: &MlpWeights, w2: &[f32], slack: &Slack, s: &mut Scratch, out: &mut [f32]) {
    let (h1, h2) = (w.h1, w.h2);
    let m = s.selected.len();
    s.lambda.resize(m * h2, 0.0);
    s.g.resize(m * h1, 0.0);
    s.constant.resize(m, 0.0);
    s.zero.resize(h1, 0.0);
    // Row `r` of lambda / g / constant belongs to node `selected[r]` of the batch.
    for (r, &i) in s.selected.iter().enumerate() {
        let (mut c, mut mag, mut eg) = (w.b3 as f64 + slack.s3, 0.0f64, 0.0f64);
        for j in 0..h2 {
            let k = i * h2 + j;
            let (centre, radius) = (s.centre2[k] as f64, s.radius2[k] as f64);
            let (l, u) = (centre - radius, centre + radius);
            let w3 = w.w3[j] as f64;
            let (slope, intercept) = relax(l, u, w3 >= 0.0);
            let lambda = w3 * slope;
            let lf = lambda as f32;
            // Σ_j λ_j p_j with p_j = (W2 x)_j + b2_j + rounding ≤ s2_j; λ is used rounded to
            // f32, and the difference costs at most |δλ_j| · max|p_j|.
            let terms = [w3 * intercept, lf as f64 * w.b2[j] as f64, (lf as f64).abs() * slack.s2[j] as f64, (lambda - lf as f64).abs() * l.abs().max(u.abs())];
            c += terms.iter().sum::<f64>();
            mag += terms.iter().map(|t| t.abs()).sum::<f64>();
            eg += (lf as f64).abs() * slack.m2[j];
            s.lambda[r * h2 + j] = lf;
        }
        s.constant[r] = c + SAFETY * gamma(h2 + 1) * eg + 1e-9 * (mag + c.abs());
    }
    // g = W2ᵀ λ: the bound as a linear function of the first layer's activations.
    affine(&s.lambda, m, w2, h2, h1, &s.zero, &mut s.g, false);
    for (r, &i) in s.selected.iter().enumerate() {
        let (mut z, mut mag) = (s.constant[r], 0.0f64);
        for u in 0..h1 {
            let k = i * h1 + u;
            let (l, up, g) = (s.pre_lo[k] as f64, s.pre_hi[k] as f64, s.g[r * h1 + u] as f64);
            let (slope, intercept) = relax(l, up, g >= 0.0);
            let mu = g * slope;
            let t = g * intercept + (mu * l).max(mu * up);
            z += t;
            mag += t.abs();
        }
        let bound = sigmoid_upper(z + 1e-9 * mag);
        if bound < out[i] {
            out[i] = bound;
        }
    }
}

/// A line `slope · p + intercept` above (`upper`) or below relu on `[l, u]`: exact where the
/// unit is stable, the chord above, and below the better of `0` and `p` (CROWN's choice).
fn relax(l: f64, u: f64, upper: bool) -> (f64, f64) {
    if u <= 0.0 {
        (0.0, 0.0)
    } else if l >= 0.0 {
        (1.0, 0.0)
    } else if upper {
        let slope = u / (u - l);
        (slope, -slope * l)
    } else {
        (if u > -l { 1.0 } else { 0.0 }, 0.0)
    }
}

/// `[rows][cols]` → `[cols][rows]`.
fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    (0..cols * rows).map(|k| m[(k % rows) * cols + k / rows]).collect()
}

/// An f32 at least the kernel's f32 sigmoid of any logit ≤ `z`.
fn sigmoid_upper(z: f64) -> f32 {
    let s = (1.0 / (1.0 + (-z).exp())) * (1.0 + 1e-6);
    let f = s as f32;
    if (f as f64) < s {
        f.next_up()
    } else {
        f
    }
}

/// `W1vᵀ W1v` (`DIM × DIM`): principal axes of `W1v · v` come from it (see [`principal_axis`]).
fn gram(w: &MlpWeights) -> [[f64; DIM]; DIM] {
    let mut g = [[0f64; DIM]; DIM];
    for a in 0..DIM {
        for b in 0..DIM {
            g[a][b] = (0..w.h1).map(|u| w.w1v_t[a * w.h1 + u] as f64 * w.w1v_t[b * w.h1 + u] as f64).sum();
        }
    }
    g
}

/// The direction `d` whose projection `d · v` spreads the node's rows most: the top
/// principal axis of the embeddings, or with `metric = G = W1vᵀW1v` of `W1v · v` (if `y`
/// is the top eigenvector of `Σ G`, `W1v y` is that of `W1v Σ W1vᵀ`, and
/// `(W1v y) · (W1v v) = (G y) · v`). Power iteration on a sample of the rows.
fn principal_axis(rows: &[Embedding], ids: &[u32], metric: Option<&[[f64; DIM]; DIM]>) -> [f32; DIM] {
    const SAMPLE: usize = 512;
    let step = (ids.len() / SAMPLE).max(1);
    let sample: Vec<&[f32; DIM]> = ids.iter().step_by(step).map(|&i| &rows[i as usize].0).collect();
    let mut mean = [0f64; DIM];
    for v in &sample {
        for d in 0..DIM {
            mean[d] += v[d] as f64;
        }
    }
    mean.iter_mut().for_each(|m| *m /= sample.len() as f64);
    let mut cov = [[0f64; DIM]; DIM];
    for v in &sample {
        let x: [f64; DIM] = std::array::from_fn(|d| v[d] as f64 - mean[d]);
        for a in 0..DIM {
            for b in a..DIM {
                cov[a][b] += x[a] * x[b];
            }
        }
    }
    for a in 0..DIM {
        for b in 0..a {
            cov[a][b] = cov[b][a];
        }
    }
    let apply = |m: &[[f64; DIM]; DIM], x: &[f64; DIM]| -> [f64; DIM] { std::array::from_fn(|a| (0..DIM).map(|b| m[a][b] * x[b]).sum()) };
    // Start from the widest axis, so the iteration never starts orthogonal to the answer in
    // the common case, and is deterministic.
    let widest = (0..DIM).max_by(|&a, &b| cov[a][a].total_cmp(&cov[b][b])).unwrap_or(0);
    let mut y = [0f64; DIM];
    y[widest] = 1.0;
    for _ in 0..16 {
        let gy = match metric {
            Some(g) => apply(g, &y),
            None => y,
        };
        let next = apply(&cov, &gy);
        let norm = next.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm == 0.0 || !norm.is_finite() {
            break;
        }
        y = next.map(|x| x / norm);
    }
    let d = match metric {
        Some(g) => apply(g, &y),
        None => y,
    };
    d.map(|x| x as f32)
}

fn dot(a: &[f32; DIM], b: &[f32; DIM]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Identifies the weights a tree's intervals belong to (FNV-1a over the bits).
fn fingerprint(w: &MlpWeights) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for part in [w.w1v_t, w.w2_t, w.b2, w.w3, &[w.b3]] {
        for x in part {
            h = (h ^ x.to_bits() as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h ^ (w.h1 as u64) << 32 ^ w.h2 as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::SplitMix64;
    use crate::synthetic::random_mlp;
    use crate::search::evaluators::tests::scaled;
    use crate::similarity::tests::test_mlp;

    fn random_embedding(r: &mut SplitMix64, scale: f64) -> Embedding {
        Embedding(std::array::from_fn(|_| (r.normal() * scale) as f32))
    }

    fn score(pq: &PreparedQuery, v: &Embedding) -> f32 {
        let mut o = [0f32];
        pq.score_block(std::slice::from_ref(v), &mut o);
        o[0]
    }

    #[test]
    fn box_bound_is_an_upper_bound_for_points_inside() {
        let mut r = SplitMix64(11);
        for (mi, mlp) in [test_mlp(), random_mlp(1, 128, 64), random_mlp(2, 16, 8)].iter().enumerate() {
            for trial in 0..scaled(60) {
                let pq = mlp.prepare(&random_embedding(&mut r, 1.0));
                let centre = random_embedding(&mut r, 1.0);
                let width = [0.0, 1e-3, 0.1, 1.0][trial % 4];
                let half: [f32; DIM] = std::array::from_fn(|_| (r.unit() * width) as f32);
                let lo = Embedding(std::array::from_fn(|d| centre.0[d] - half[d]));
                let hi = Embedding(std::array::from_fn(|d| centre.0[d] + half[d]));
                let ub = box_upper_bound(&pq, &lo, &hi);
                for p in 0..200 {
                    let v = Embedding(std::array::from_fn(|d| match p {
                        0 => lo.0[d],
                        1 => hi.0[d],
                        _ => lo.0[d] + (r.unit() as f32) * (hi.0[d] - lo.0[d]),
                    }));
                    let s = score(&pq, &v);
                    assert!(s <= ub, "model {mi} trial {trial}: score {s} above bound {ub}");
                }
            }
        }
    }

    /// CROWN against a threshold stops once it has pruned too few of its tries (the one
    /// rule), after which bounds are IBP's: looser where CROWN was tighter, still certified;
    /// bounds without a threshold keep CROWN.
    #[test]
    fn crown_that_does_not_prune_is_dropped_and_bounds_stay_certified() {
        let mut r = SplitMix64(21);
        let mlp = random_mlp(1, 128, 64);
        let pq = mlp.prepare(&random_embedding(&mut r, 1.0));
        let centre = random_embedding(&mut r, 1.0);
        let lo: [f32; DIM] = std::array::from_fn(|d| centre.0[d] - 0.02);
        let hi: [f32; DIM] = std::array::from_fn(|d| centre.0[d] + 0.02);
        let mut bb = BoxBounds::new(&pq, &lo, &hi);
        let tight = bb.upper_bound(&lo, &hi);
        // A threshold of 0 is never reached (a sigmoid's bound is > 0): CROWN never prunes.
        let first = bb.upper_bound_below(&lo, &hi, Some(0.0));
        assert_eq!(first.to_bits(), tight.to_bits(), "CROWN runs until judged");
        let mut after = first;
        for _ in 0..GIVE_UP_MIN + 1 {
            after = bb.upper_bound_below(&lo, &hi, Some(0.0));
        }
        assert!(after > tight, "IBP alone ({after}) is looser than with CROWN ({tight}) on this box");
        assert_eq!(bb.upper_bound(&lo, &hi).to_bits(), tight.to_bits(), "no threshold: CROWN still runs");
        for _ in 0..500 {
            let v = Embedding(std::array::from_fn(|d| lo[d] + (r.unit() as f32) * (hi[d] - lo[d])));
            assert!(score(&pq, &v) <= after.min(tight));
        }
    }

    #[test]
    fn a_point_box_bound_is_tight() {
        let mlp = random_mlp(3, 128, 64);
        let mut r = SplitMix64(12);
        for _ in 0..50 {
            let pq = mlp.prepare(&random_embedding(&mut r, 1.0));
            let v = random_embedding(&mut r, 1.0);
            let (s, ub) = (score(&pq, &v), box_upper_bound(&pq, &v, &v));
            assert!(s <= ub && ub - s < 1e-3, "{s} vs {ub}");
        }
    }

    #[test]
    fn the_corners_layer_2_is_the_same_on_every_path_and_sums_only_the_units_that_are_on() {
        let mut r = crate::util::SplitMix64(5);
        for (h1, h2) in [(256usize, 64usize), (64, 24), (32, 8), (48, 200)] {
            let w2_t: Vec<f32> = (0..h1 * h2).map(|_| r.unit() as f32).collect();
            let b2: Vec<f32> = (0..h2).map(|_| r.unit() as f32 - 0.5).collect();
            let a: Vec<f32> = (0..h1).map(|_| r.unit() as f32 - 0.7).collect();
            let on: Vec<usize> = (0..h1).filter(|&j| a[j] > 0.0).collect();
            let (mut fast, mut scalar) = (vec![0f32; h2], vec![0f32; h2]);
            corner_layer2(&a, &on, &w2_t, &b2, &mut fast);
            corner_layer2_scalar(&a, &on, &w2_t, &b2, &mut scalar);
            assert_eq!(fast.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), scalar.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), "{h1}×{h2}");
            // Against the dense sum over max(a, 0) in f64.
            for (k, v) in fast.iter().enumerate() {
                let want = b2[k] as f64 + (0..h1).map(|j| (a[j].max(0.0) * w2_t[j * h2 + k]) as f64).sum::<f64>();
                assert!((*v as f64 - want).abs() <= 1e-4 * (1.0 + want.abs()), "{h1}×{h2} output {k}: {v} vs {want}");
            }
        }
    }

    /// A monotone head's bound is the network at the box's lowest layer-1 activations
    /// ([`corner`]): certified for every point of the box, and never looser than IBP and
    /// CROWN on the same box beyond rounding (they bound the same maximum from above).
    #[test]
    fn a_monotone_heads_corner_bound_is_certified_and_tighter_than_ibp_and_crown() {
        let mut r = SplitMix64(41);
        let mut models = vec![crate::synthetic::monotone_mlp(4, 256, 64), crate::synthetic::monotone_mlp(7, 32, 16)];
        // The shipped v3 head (monotone) where the repository's model is at hand.
        models.extend(Some(crate::kernel::tests::real_mlp()).filter(|m| m.weights().is_monotone()));
        for (mi, mlp) in models.iter().enumerate() {
            assert!(mlp.weights().is_monotone());
            let mut tighter = 0;
            for trial in 0..scaled(80) {
                let pq = mlp.prepare(&random_embedding(&mut r, 1.0));
                let centre = random_embedding(&mut r, 1.0);
                let width = [0.0, 1e-3, 0.05, 0.5][trial % 4];
                let lo: [f32; DIM] = std::array::from_fn(|d| centre.0[d] - (r.unit() * width) as f32);
                let hi: [f32; DIM] = std::array::from_fn(|d| centre.0[d] + (r.unit() * width) as f32);
                let mut bb = BoxBounds::new(&pq, &lo, &hi);
                let corner = bb.upper_bound(&lo, &hi);
                // The general path (IBP and CROWN) on the same box, with CROWN's W2.
                bb.slack.monotone = false;
                let w = mlp.weights();
                bb.w2 = transpose(w.w2_t, w.h1, w.h2);
                let general = bb.upper_bound(&lo, &hi);
                // Up to rounding: the corner's sums are f32, CROWN's f64.
                assert!(corner <= general + 1e-6, "model {mi} trial {trial}: corner {corner} looser than IBP/CROWN {general}");
                tighter += (corner < general) as usize;
                for p in 0..200 {
                    let v = Embedding(std::array::from_fn(|d| match p {
                        0 => lo[d],
                        1 => hi[d],
                        _ => lo[d] + (r.unit() as f32) * (hi[d] - lo[d]),
                    }));
                    let s = score(&pq, &v);
                    assert!(s <= corner, "model {mi} trial {trial}: score {s} above the corner bound {corner}");
                }
                if width == 0.0 {
                    let s = score(&pq, &Embedding(lo));
                    assert!(corner - s < 1e-3, "a point box bounds tightly: {corner} vs {s}");
                }
            }
            assert!(tighter > 0, "model {mi}: the corner was never tighter than IBP/CROWN");
        }
    }

    #[test]
    fn kept_first_layers_give_the_same_bounds_and_keep_to_their_limit() {
        let mut r = SplitMix64(43);
        // Monotone (the corner) and general (IBP and CROWN) heads; two of the same shapes so
        // the cache meets another model's weights.
        let models = [crate::synthetic::monotone_mlp(4, 256, 64), random_mlp(3, 128, 64), crate::synthetic::monotone_mlp(5, 256, 64)];
        let units: Vec<([f32; DIM], [f32; DIM])> = (0..50)
            .map(|i| {
                let c = random_embedding(&mut r, 1.0);
                let width = [0.0, 1e-3, 0.05, 0.5][i % 4];
                (std::array::from_fn(|d| c.0[d] - (r.unit() * width) as f32), std::array::from_fn(|d| c.0[d] + (r.unit() * width) as f32))
            })
            .collect();
        let all = crate::geometry::bounding_box(units.iter().flat_map(|(l, h)| [l, h]));
        let unit = |i: usize| (&units[i].0, &units[i].1);
        // Unlimited, and room for 7 units.
        for max_bytes in [usize::MAX, 50 * 4 + 7 * FirstLayerCache::bytes_per_unit(&models[0])] {
            let mut cache = FirstLayerCache::new(units.len(), max_bytes);
            for round in 0..3 {
                for (mi, mlp) in models.iter().enumerate() {
                    let pq = mlp.prepare(&random_embedding(&mut r, 1.0));
                    // Two bounders, the same calls: with a threshold CROWN is used while it
                    // pays, judged from the calls before.
                    let (mut bb, mut plain) = (BoxBounds::new(&pq, &all.0, &all.1), BoxBounds::new(&pq, &all.0, &all.1));
                    for threshold in [None, Some(0.5)] {
                        // Runs of units as a search asks for them: a group's children, and more
                        // than a block of 8.
                        for range in [0..4, 4..16, 16..50, 0..50, 3..4] {
                            let mut kept = vec![0f32; range.len()];
                            bb.upper_bounds_of_units(&mut cache, range.clone(), unit, threshold, &mut kept);
                            let mut whole = vec![0f32; range.len()];
                            let boxes: Vec<_> = range.clone().map(unit).collect();
                            plain.upper_bounds_below(&boxes, threshold, &mut whole);
                            assert_eq!(kept, whole, "model {mi}, round {round}, units {range:?}, {threshold:?}");
                        }
                    }
                    assert!(cache.heap_bytes() <= max_bytes, "{} bytes kept, limit {max_bytes}", cache.heap_bytes());
                    let expect = if max_bytes == usize::MAX { units.len() } else { 7 };
                    assert_eq!(cache.kept(), expect, "model {mi}: units kept");
                }
            }
        }
    }

    fn rows(n: usize, seed: u64) -> Vec<Embedding> {
        let mut r = SplitMix64(seed);
        let centres: Vec<Embedding> = (0..8).map(|_| random_embedding(&mut r, 1.5)).collect();
        (0..n)
            .map(|_| {
                let c = centres[r.below(8)];
                Embedding(std::array::from_fn(|d| c.0[d] + (r.normal() * 0.3) as f32))
            })
            .collect()
    }

    #[test]
    fn tree_nodes_are_contiguous_and_bounds_hold_for_every_row() {
        let data = rows(scaled(3000), 4);
        let mlp = random_mlp(5, 128, 64);
        for split in [Split::Embedding, Split::FirstLayer] {
            for how in [FirstLayer::Hull, FirstLayer::Box] {
                let (t, order) = BoundsTree::build(&data, &mlp, &TreeParams { leaf_size: 64, split, first_layer: how });
                let mut seen = order.clone();
                seen.sort();
                assert_eq!(seen, (0..data.len() as u32).collect::<Vec<u32>>(), "order is a permutation");
                let stored: Vec<Embedding> = order.iter().map(|&i| data[i as usize]).collect();
                let mut r = SplitMix64(6);
                for _ in 0..scaled(6) {
                    let pq = mlp.prepare(&random_embedding(&mut r, 1.0));
                    let mut qb = t.query(&pq);
                    let mut scores = vec![0f32; stored.len()];
                    pq.score_block(&stored, &mut scores);
                    for k in 0..t.node_count() as u32 {
                        let n = t.node(k);
                        if n.is_leaf {
                            assert!(n.end - n.start <= 64 && n.end > n.start);
                        } else {
                            let [a, b] = t.children(k);
                            assert_eq!((t.node(a).start, t.node(a).end, t.node(b).end), (n.start, t.node(b).start, n.end));
                        }
                        let ub = qb.upper_bound(k);
                        let max = scores[n.start..n.end].iter().fold(f32::NEG_INFINITY, |m, s| m.max(*s));
                        assert!(max <= ub, "{split:?}/{how:?} node {k}: {max} > {ub}");
                    }
                }
            }
        }
    }

    #[test]
    fn best_first_visits_every_leaf_in_bound_order_without_a_threshold() {
        let data = rows(3000, 13);
        let mlp = random_mlp(14, 128, 64);
        let (t, _) = BoundsTree::build(&data, &mlp, &TreeParams { leaf_size: 32, ..Default::default() });
        let pq = mlp.prepare(&data[5]);
        let mut bf = BestFirst::new(&t, &pq);
        let mut qb = t.query(&pq);
        let (mut last, mut rows, mut leaves) = (f32::INFINITY, 0, 0);
        while let Some((leaf, bound)) = bf.next_leaf(None) {
            assert_eq!(bf.rows_waiting(), 3000 - rows - (leaf.end - leaf.start), "rows waiting are counted");
            assert!(bound <= last, "bounds come in decreasing order");
            assert_eq!(bound.to_bits(), qb.upper_bound(leaf.index).to_bits(), "incremental decoding = decoding from the root");
            last = bound;
            rows += leaf.end - leaf.start;
            leaves += 1;
        }
        assert_eq!(rows, 3000);
        assert_eq!(bf.bounds_computed(), t.node_count());
        assert_eq!(leaves, t.node_count().div_ceil(2));
        let mut bf = BestFirst::new(&t, &pq);
        assert!(bf.next_leaf(Some(2.0)).is_none(), "nothing reaches a similarity of 2");
    }

    #[test]
    fn hull_is_at_least_as_tight_as_the_box() {
        let data = rows(2000, 7);
        let mlp = random_mlp(8, 128, 64);
        let p = |how| TreeParams { leaf_size: 64, split: Split::Embedding, first_layer: how };
        let (hull, _) = BoundsTree::build(&data, &mlp, &p(FirstLayer::Hull));
        let (boxed, _) = BoundsTree::build(&data, &mlp, &p(FirstLayer::Box));
        let pq = mlp.prepare(&data[0]);
        let (mut a, mut b) = (hull.query(&pq), boxed.query(&pq));
        for k in 0..hull.node_count() as u32 {
            assert!(a.upper_bound(k) <= b.upper_bound(k));
        }
    }

    #[test]
    #[should_panic(expected = "another similarity model")]
    fn refuses_a_query_for_another_model() {
        let data = rows(100, 9);
        let (t, _) = BoundsTree::build(&data, &random_mlp(1, 16, 8), &TreeParams::default());
        let other = random_mlp(2, 16, 8);
        let pq = other.prepare(&data[0]);
        let _ = t.query(&pq);
    }

    #[test]
    fn tiny_trees() {
        let mlp = test_mlp();
        let (t, order) = BoundsTree::build(&[], &mlp, &TreeParams::default());
        assert!(t.is_empty() && order.is_empty() && t.node(0).is_leaf);
        let one = [Embedding([0.25; DIM])];
        let (t, _) = BoundsTree::build(&one, &mlp, &TreeParams { leaf_size: 1, ..Default::default() });
        let pq = mlp.prepare(&one[0]);
        assert!(score(&pq, &one[0]) <= t.query(&pq).upper_bound(0));
        let same = vec![Embedding([0.25; DIM]); 500];
        let (t, _) = BoundsTree::build(&same, &mlp, &TreeParams { leaf_size: 16, ..Default::default() });
        assert!(t.node_count() > 1, "equal rows still split (median by index)");
    }
}

#[cfg(test)]
mod box_tests {
    //! Boxes of rows (the index's leaves): the bound holds for every f32 score inside, for
    //! the shipped shape and for layers wider than 128 units.
    use super::*;
    use crate::similarity::tests::test_mlp;
    use crate::similarity::FORMAT;

    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        /// Uniform in [-1, 1).
        fn unit(&mut self) -> f32 {
            (self.next() >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next() % n as u64) as usize
        }
    }

    /// A random network the size of the shipped one (128, 64 hidden units).
    fn random_mlp(seed: u64, scale: f32) -> SimilarityMlp {
        random_mlp_of(seed, scale, 128, 64)
    }

    fn random_mlp_of(seed: u64, scale: f32, h1: usize, h2: usize) -> SimilarityMlp {
        let mut rng = Rng(seed);
        let mut w = |o: usize, i: usize| -> Vec<Vec<f32>> { (0..o).map(|_| (0..i).map(|_| rng.unit() * scale).collect()).collect() };
        let (l1, l2, l3) = (w(h1, 2 * DIM), w(h2, h1), w(1, h2));
        let j = serde_json::json!({
            "format": FORMAT, "embedding_dim": DIM,
            "layers": [
                {"weight": l1, "bias": vec![0.05f32; h1]},
                {"weight": l2, "bias": vec![-0.02f32; h2]},
                {"weight": l3, "bias": vec![0.3f32]},
            ]
        });
        SimilarityMlp::from_json(j.to_string().as_bytes()).unwrap()
    }

    fn random_emb(rng: &mut Rng, scale: f32) -> Embedding {
        let mut v = [0f32; DIM];
        v.iter_mut().for_each(|x| *x = rng.unit() * scale);
        Embedding(v)
    }

    fn check_boxes(mlp: &SimilarityMlp, seed: u64, point_tol: f32) {
        let mut rng = Rng(seed);
        for _ in 0..15 {
            let q = random_emb(&mut rng, 2.0);
            let p = mlp.prepare(&q);
            for _ in 0..15 {
                let centre = random_emb(&mut rng, 2.0);
                let width = [0.0f32, 0.01, 0.3, 1.0, 3.0][rng.below(5)];
                let mut lo = centre;
                let mut hi = centre;
                for d in 0..DIM {
                    let a = rng.unit().abs() * width;
                    let b = rng.unit().abs() * width;
                    lo.0[d] -= a;
                    hi.0[d] += b;
                }
                let bound = box_upper_bound(&p, &lo, &hi);
                // Random points inside, plus the corners' extremes per coordinate.
                let mut pts: Vec<Embedding> = (0..60)
                    .map(|_| {
                        let mut v = lo;
                        for d in 0..DIM {
                            let t = (rng.unit() + 1.0) / 2.0;
                            v.0[d] = (lo.0[d] + t * (hi.0[d] - lo.0[d])).clamp(lo.0[d], hi.0[d]);
                        }
                        v
                    })
                    .collect();
                for _ in 0..20 {
                    let mut v = lo;
                    for d in 0..DIM {
                        if rng.next() & 1 == 1 {
                            v.0[d] = hi.0[d];
                        }
                    }
                    pts.push(v);
                }
                pts.push(lo);
                pts.push(hi);
                let scores = p.score_many(&pts);
                for (s, v) in scores.iter().zip(pts.iter()) {
                    assert!(*s <= bound, "score {s} above bound {bound} (width {width})");
                    assert!(mlp.similarity(&q, v) <= bound);
                }
                if width == 0.0 {
                    assert!(bound - scores[0] < point_tol, "a point box bounds tightly: {bound} vs {}", scores[0]);
                }
            }
        }
    }

    #[test]
    fn bound_holds_for_random_points_in_random_boxes() {
        // The rounding slack grows with the weights: a point box is tight up to it.
        check_boxes(&test_mlp(), 7, 3e-3);
        check_boxes(&random_mlp(11, 0.3), 13, 2e-2);
        check_boxes(&random_mlp(17, 1.0), 19, 1.0); // soundness only: logits in the hundreds
        // Layers wider than 128 units: the slack is γ(n) of the actual width.
        check_boxes(&random_mlp_of(29, 0.3, 512, 256), 31, 1.0);
    }

    #[test]
    fn leaf_bounds_hold_with_the_slack_of_all_leaves() {
        // BoxBounds over many leaves (slack for the box of all of them) bounds every row of
        // each leaf, as the leaf's own box_upper_bound (slack for that leaf alone) does.
        let mlp = random_mlp(5, 0.3);
        let mut rng = Rng(99);
        let q = random_emb(&mut rng, 1.0);
        let p = mlp.prepare(&q);
        let boxes: Vec<(Embedding, Embedding)> = (0..50)
            .map(|_| {
                let a = random_emb(&mut rng, 1.0);
                let mut b = a;
                b.0.iter_mut().for_each(|x| *x += 0.2);
                (a, b)
            })
            .collect();
        let (all_lo, all_hi) = crate::geometry::bounding_box(boxes.iter().flat_map(|b| [&b.0 .0, &b.1 .0]));
        let mut bb = BoxBounds::new(&p, &all_lo, &all_hi);
        for (l, h) in &boxes {
            let (all, own) = (bb.upper_bound(&l.0, &h.0), box_upper_bound(&p, l, h));
            let mid = Embedding(std::array::from_fn(|d| 0.5 * (l.0[d] + h.0[d])));
            let scores = p.score_many(&[*l, *h, mid]);
            assert!(scores.iter().all(|s| *s <= all && *s <= own), "{scores:?} vs {all}, {own}");
        }
    }

    /// The index scores rows a leaf at a time (`score_many`); `l2v_similarity` scores one
    /// pair. They must agree to the bit, or the index order would differ from a brute-force
    /// ORDER BY on near-ties.
    #[test]
    fn blocked_scores_equal_single_scores_bitwise() {
        for mlp in [random_mlp(23, 0.3), test_mlp()] {
            let mut rng = Rng(31);
            for _ in 0..10 {
                let q = random_emb(&mut rng, 1.5);
                let rows: Vec<Embedding> = (0..(1 + rng.below(300))).map(|_| random_emb(&mut rng, 1.5)).collect();
                let block = mlp.prepare(&q).score_many(&rows);
                for (r, s) in rows.iter().zip(block.iter()) {
                    assert_eq!(s.to_bits(), mlp.similarity(&q, r).to_bits());
                }
            }
        }
    }
}
