//! The evaluator behind the `l2v` index: the paper's **Algorithm 1** run over *leaves*
//! (pages of ~47 rows) instead of single rows, combined with **certified pruning** by an
//! upper bound of the similarity over each leaf's box, and then an exact ordered emission.
//!
//! Why leaves: in a database the unit of reading is a page, and scoring the other rows of a
//! page already read costs less than reading another, so "evaluate a row" becomes "evaluate
//! its leaf". Leaves are built so their rows are alike (a median split on the widest
//! dimension, [`crate::geometry::order_into_leaves`]), and every row keeps up to [`crate::graph::refs::MAX_DEGREE`] ε-graph
//! neighbours as *refs* (leaf unit and slot, see [`crate::graph::refs::make_ref`]) to rows of any leaf.
//!
//! [`PagedSearch`] has two phases:
//!
//! 1. **Algorithm 1** ([`PagedSearch::run`]): sample random unscored leaves until `t` rows
//!    were scored (lines 5–9), then expand: take the best row of the set K with an
//!    unvisited neighbour, score that neighbour's leaf, and repeat while rows keep entering
//!    K (lines 12–20); then sample again (line 21). A leaf whose certified bound is below
//!    the k-th score so far is never scored (it cannot hold a row of the top k); the phase
//!    ends when every leaf is scored or pruned — or early, in anytime mode, when
//!    `max_evaluations` or the deadline is reached.
//!    **With bounds that prune** (the index's default, [`SearchParams::descend`]) the phase
//!    after the first sample takes, instead of expansions and random samples, the unscored
//!    leaf of the highest bound, found best first down the groups
//!    ([`PagedSearch::next_best_bound`]), and ends when the best bound left is below the
//!    k-th score: no leaf is scored whose bound was below the k-th score when it was
//!    taken, so an exact search scores little more than the leaves whose bound reaches the
//!    final k-th score, and an anytime one spends its budget on the likeliest leaves (the
//!    measurements are at `descends`). The paper's order stays where bounds do not pay.
//!    K holds the best `expansion` rows, by default [`EXPANSION_FACTOR`]·k rather than the
//!    paper's k: with K = k expansion stops as soon as K is good, which at leaf granularity
//!    leaves true top-k rows unvisited
//!    (measured on 100K real embeddings, top-200, 20 random queries, 20 % of the rows
//!    scored: recall 0.84 with K = k, 0.92 with 5k, 0.98 with 50k; `examples/paged_recall.rs`).
//! 2. **Ordered emission** ([`PagedSearch::next`]): scored rows leave best first; before a row
//!    leaves, unscored leaves are scored best bound first while their bound is ≥ that row's
//!    similarity. So rows come out in exact non-increasing similarity (ties: smaller key
//!    first) for *any* number of rows pulled, whatever `k` phase 1 used: the first k without
//!    further work, later ones (a filter above the scan rejected some) by best-first search.
//!
//! **The unit is a parameter.** A leaf may hold one row: [`crate::search::evaluators::Algorithm1`]
//! runs this same search over the rows of an in-memory index as one-row leaves (the paper's
//! unit, without bounds), and [`crate::search::evaluators::LinearScan`] over one-row leaves without
//! neighbours (the paper's random order). [`SearchParams::sample_block`] lets such small
//! leaves be sampled a block at a time, and [`PagedSearch::advance`] lets a caller stop and
//! resume phase 1 at any row.
//!
//! Exactness needs only `bound ≥ score` for every row of a leaf (see [`crate::bounds`]);
//! the graph and the sampling decide the order of work, never the answer.
//!
//! All cores ([`crate::parallel`]): an exact search on several threads takes phase 1's
//! leaves a batch at a time once bounding was judged, reads the batch on the calling thread
//! (the store may be the database) and scores it on all threads; the answer is the same
//! rows and score bits as one leaf at a time (tested), only the order of work differs.

use crate::bounds::{bounding_decided, bounding_pays, BoxBounds, FirstLayerCache};
use crate::embedding::{Embedding, DIM};
use crate::geometry::{bounding_box, coarse_centred_distance, coarse_group_distance, Axes, CoarseBoxes};
use crate::graph::refs::NO_REF;
use crate::kernel::KernelPath;
use crate::sampling::RandomOrder;
use crate::search::budget::Budget;
use crate::search::store::{LeafRows, LeafStore};
use crate::parallel::{for_each_part, part_range, parts_for};
use crate::similarity::{BlockScorer, PreparedQuery, SimilarityMlp};
use crate::topk::{Ranked, TopK};
use std::collections::BinaryHeap;

/// Bound not computed yet.
const UNKNOWN: f32 = f32::NAN;

/// The certified bounds of a run of units — leaves, or groups of leaves ([`Groups`]) —
/// computed on demand: `bound(units, t, out)` writes unit `units.start + j`'s bound to
/// `out[j]`. The search asks for a unit with its siblings (the other units of its group,
/// [`Groups::siblings`]): box bounds of a few boxes cost about one's, and a group that does
/// not prune has each of its units checked next. With `Some(t)` a looser bound may come back
/// once it is below `t` (it prunes anyway: IBP alone, without CROWN's tightening).
pub type BoundFn = Box<dyn FnMut(std::ops::Range<usize>, Option<f32>, &mut [f32])>;

/// The boxes of a search's units — the leaves' (`DIM` lows and highs per leaf), then those of
/// their [`Groups`] — and the box of them all. They depend on the leaves only, not on the
/// query, so they are made once and shared by every search over the same leaves (the `l2v`
/// index keeps them across scans while its directory is unchanged).
#[derive(Debug)]
pub struct UnitBoxes {
    groups: Groups,
    lo: Vec<f32>,
    hi: Vec<f32>,
    /// The root's box (every leaf's): it sizes the bounds' rounding slack.
    all: ([f32; DIM], [f32; DIM]),
    /// The same boxes on a grid over `all`, for a descent by box distance
    /// ([`AnytimeOrder::BoxDistance`]).
    coarse: CoarseBoxes,
    /// The units' first layers, kept as queries bound them (the bound's query-independent
    /// part). Borrowed for one bound call at a time, on the thread that bounds, so several
    /// searches over the same boxes (two scans of one index in a query) can share it.
    first_layer: std::cell::RefCell<FirstLayerCache>,
}

/// Appends each group's box (per dimension the smallest low and largest high of its
/// children's) to the leaves' boxes `lo`, `hi`.
fn add_group_boxes(groups: &Groups, lo: &mut Vec<f32>, hi: &mut Vec<f32>) {
    lo.reserve_exact((groups.units() - groups.leaves()) * DIM);
    hi.reserve_exact((groups.units() - groups.leaves()) * DIM);
    for node in groups.leaves()..groups.units() {
        let c = groups.children(node);
        let (mut lo_b, mut hi_b) = ([f32::INFINITY; DIM], [f32::NEG_INFINITY; DIM]);
        for (l, h) in lo[c.start * DIM..c.end * DIM].chunks_exact(DIM).zip(hi[c.start * DIM..c.end * DIM].chunks_exact(DIM)) {
            for ((lb, hb), (x, y)) in lo_b.iter_mut().zip(hi_b.iter_mut()).zip(l.iter().zip(h)) {
                *lb = lb.min(*x);
                *hb = hb.max(*y);
            }
        }
        lo.extend_from_slice(&lo_b);
        hi.extend_from_slice(&hi_b);
    }
}

/// The box of every box `lo[i·DIM..]`, `hi[i·DIM..]` (zeros for none).
fn frame_of(lo: &[f32], hi: &[f32]) -> ([f32; DIM], [f32; DIM]) {
    if lo.is_empty() {
        return ([0f32; DIM], [0f32; DIM]);
    }
    bounding_box(lo.chunks_exact(DIM).chain(hi.chunks_exact(DIM)).map(as_dim))
}

fn as_dim(c: &[f32]) -> &[f32; DIM] {
    c.try_into().expect("DIM values per unit")
}

impl UnitBoxes {
    /// From the leaves' boxes, grouped `fanout` units a group (0: [`GROUP_FANOUT`], 1: no
    /// groups); a descent by distance keys units by these boxes.
    pub fn new(lo: Vec<f32>, hi: Vec<f32>, fanout: usize) -> UnitBoxes {
        UnitBoxes::with_keys(lo, hi, None, fanout)
    }

    /// The same, a descent by distance keying units by their boxes in the given axes
    /// (`(axes, low, high)`, `DIM` values a leaf each: the leaves' boxes there) instead.
    pub fn with_keys(mut lo: Vec<f32>, mut hi: Vec<f32>, keys: Option<(Axes, Vec<f32>, Vec<f32>)>, fanout: usize) -> UnitBoxes {
        assert_eq!(lo.len(), hi.len(), "as many lows as highs");
        assert_eq!(lo.len() % DIM, 0, "DIM values per leaf");
        let groups = Groups::new(lo.len() / DIM, fanout);
        add_group_boxes(&groups, &mut lo, &mut hi);
        let all = frame_of(&lo, &hi);
        let first_layer = std::cell::RefCell::new(FirstLayerCache::new(groups.units(), usize::MAX));
        let mut coarse = match keys {
            None => CoarseBoxes::new(&lo, &hi, &all),
            Some((axes, mut klo, mut khi)) => {
                assert!(klo.len() == groups.leaves() * DIM && khi.len() == klo.len(), "a box in the axes per leaf");
                add_group_boxes(&groups, &mut klo, &mut khi);
                CoarseBoxes::in_axes(axes, &klo, &khi, &frame_of(&klo, &khi))
            }
        };
        coarse.add_group_centres(groups.leaves(), |u| groups.children(u));
        UnitBoxes { groups, lo, hi, all, coarse, first_layer }
    }

    /// Keeps at most `bytes` of the units' first layers from now on ([`FirstLayerCache`];
    /// until this is called, no limit: ~1 KB a unit under v3's weights). 0: none kept.
    pub fn limit_first_layer_cache(&self, bytes: usize) {
        self.first_layer.replace(FirstLayerCache::new(self.groups.units(), bytes));
    }

    /// The bytes the kept first layers hold now, and the units they are kept for.
    pub fn first_layer_cache(&self) -> (usize, usize) {
        let c = self.first_layer.borrow();
        (c.heap_bytes(), c.kept())
    }

    pub fn units(&self) -> usize {
        self.groups.units()
    }

    pub fn leaves(&self) -> usize {
        self.groups.leaves()
    }

    /// Unit `i`'s box.
    pub fn unit(&self, i: usize) -> (&[f32; DIM], &[f32; DIM]) {
        (as_dim(&self.lo[i * DIM..(i + 1) * DIM]), as_dim(&self.hi[i * DIM..(i + 1) * DIM]))
    }

    /// Heap bytes held (a cache's accounting), without the kept first layers.
    pub fn heap_bytes(&self) -> usize {
        (self.lo.capacity() + self.hi.capacity()) * std::mem::size_of::<f32>() + self.groups.starts.capacity() * std::mem::size_of::<usize>() + self.coarse.heap_bytes()
    }
}

/// Bounds of the units of `boxes` for query `q`: IBP and CROWN over each box ([`BoxBounds`],
/// the one bound module); the rounding slack is taken over the root's box. `lazy`: the
/// bounder is made on the first bound asked for (a search that may need none: an anytime
/// descent by distance bounds only once its rows run out), at the cost of a copy of the model.
fn box_bound_fn(mlp: &SimilarityMlp, q: &Embedding, boxes: std::rc::Rc<UnitBoxes>, lazy: bool) -> BoundFn {
    let make = |mlp: &SimilarityMlp, q: &Embedding, boxes: &UnitBoxes| BoxBounds::new(&mlp.prepare(q), &boxes.all.0, &boxes.all.1);
    let (mut bb, mut later) = if lazy { (None, Some((mlp.clone(), *q))) } else { (Some(make(mlp, q, &boxes)), None) };
    Box::new(move |units, below, out| {
        let bb = bb.get_or_insert_with(|| {
            let (mlp, q) = later.take().expect("the model, until the bounder is made");
            make(&mlp, &q, &boxes)
        });
        let mut kept = boxes.first_layer.borrow_mut();
        bb.upper_bounds_of_units(&mut kept, units, |i| boxes.unit(i), below, out);
    })
}

/// A descent key per unit, larger first ([`AnytimeOrder::BoxDistance`]).
type OrderKey = Box<dyn Fn(usize) -> f32>;

/// Minus a leaf's [`coarse_centred_distance`] from `q` (its box on the grid, [`CoarseBoxes`]:
/// a quarter of the bytes), `w` the weight of its centre; minus a group's
/// [`coarse_group_distance`], at least the key of every leaf under it, so the best-first
/// descent meets leaves in the order of their own keys.
fn box_distance_key(q: &Embedding, boxes: std::rc::Rc<UnitBoxes>, w: f32) -> OrderKey {
    let cq = boxes.coarse.query(&q.0);
    let leaves = boxes.leaves();
    Box::new(move |u| {
        let codes = boxes.coarse.unit(u);
        if u < leaves {
            -coarse_centred_distance(&cq, codes, w)
        } else {
            -coarse_group_distance(&cq, codes, boxes.coarse.group_centres(u), w)
        }
    })
}

/// The distance gate of an anytime descent by box distance ([`SearchParams::distance_gate`]):
/// of the rows the descent reads, only those among the `m` nearest to the query (L2) so far
/// are scored with the similarity. A distance costs `DIM` operations, a similarity
/// thousands, and a monotone head's similarity falls with the distance (1M real rows under
/// v8, top-200, 20 queries, a throwaway count, not repo output: the 400 nearest rows held
/// 0.9998 of the top 200, the 800 nearest all of them), so rows read far from the query cost
/// little more than their reading (docs/results/paged.md: the gate's share). Not
/// certified, as the descent's order is not: a leaf with rows held back is deferred with an
/// unknown key (`+∞`, under its group's certified bound), so emission scores those rows
/// before returning any row they might precede when the budget did not stop the search
/// (which stays exact), and after the rows waiting otherwise.
struct DistanceGate {
    q: Embedding,
    /// The nearest rows so far, keyed by minus their squared distance.
    nearest: TopK,
    /// Per leaf read, the set's threshold before its rows were offered: its rows below it
    /// were held back (`−∞`: none were). Empty until a row is held back (made on demand,
    /// as `cut` is: a vector of every leaf for every query would cost with the index's size).
    held_below: Vec<f32>,
    leaves: usize,
    /// Scratch: a leaf's rows let through, and their slots in the leaf's rows.
    rows: Vec<Embedding>,
    slots: Vec<u32>,
}

impl DistanceGate {
    fn new(q: &Embedding, m: usize, leaves: usize) -> Self {
        DistanceGate { q: *q, nearest: TopK::new(m), held_below: Vec::new(), leaves, rows: Vec::new(), slots: Vec::new() }
    }

    /// Minus the squared distance of `e` (the nearest set's key; the same bits every time).
    fn key(&self, e: &Embedding) -> f32 {
        -crate::geometry::squared_distance(&self.q, e)
    }

    /// Whether row `e` of leaf `leaf` was held back when the leaf was read.
    fn held(&self, leaf: usize, e: &Embedding) -> bool {
        let t = self.held_below.get(leaf).copied().unwrap_or(f32::NEG_INFINITY);
        t > f32::NEG_INFINITY && self.key(e) < t
    }

    /// Lets leaf `leaf`'s rows (`rows`, with `keys`; of its `total` rows, those not already
    /// left out below an earlier threshold) through into `self.rows`/`self.slots` against
    /// the threshold from before them, offering them to the nearest set; says whether any
    /// row was held back.
    fn admit(&mut self, leaf: usize, rows: &[Embedding], keys: &[i64], total: usize) -> bool {
        let t = self.nearest.threshold();
        self.rows.clear();
        self.slots.clear();
        for (r, (e, &key)) in rows.iter().zip(keys).enumerate() {
            let d = self.key(e);
            if t.is_none_or(|t| d >= t) {
                self.nearest.offer(key, d);
                self.rows.push(*e);
                self.slots.push(r as u32);
            }
        }
        let held = self.rows.len() < total;
        if held {
            if self.held_below.is_empty() {
                self.held_below = vec![f32::NEG_INFINITY; self.leaves];
            }
            self.held_below[leaf] = t.unwrap_or(f32::NEG_INFINITY);
        }
        held
    }
}

/// Leaves per group, and groups per group above, when `SearchParams::group_fanout` is 0.
/// Leaves are laid out in median-split order ([`crate::geometry::order_into_leaves`]), so
/// consecutive leaves are alike and a group's box is not much wider than its leaves'. Box
/// bounds loosen fast as groups grow (32 dimensions), and a descent bounds every child of a
/// group it opens. On 1M real v3 embeddings, top-200, exact, one thread, the descent
/// (`examples/paged_time.rs --fanout F`, docs/results/paged.md): pairs 8,476 bounds a query
/// and a median of 12.1 ms, groups of 4 7,348 and 8.9 ms, of 8 8,064 and 11.0 ms (the same
/// 43,301 rows scored); without groups every leaf is bounded against the first sample's
/// k-th score (21,272 bounds), few prune that early, and one query gave bounding up.
pub const GROUP_FANOUT: usize = 4;

/// The units a search bounds: the `n` leaves (units `0..n`), then groups of `fanout`
/// consecutive units of the level below, level by level, up to one root. A group whose
/// certified bound is below the k-th score prunes its leaves without bounding each; a
/// group's bound is an upper bound for every row of its leaves, so exactness still needs
/// only `bound ≥ score`. Fan-out 1 (or fewer than two leaves): no groups.
#[derive(Clone, Debug)]
pub struct Groups {
    fanout: usize,
    /// The first unit of each level, then the number of units.
    starts: Vec<usize>,
}

impl Groups {
    /// Groups of `fanout` units (0: [`GROUP_FANOUT`]; 1: no groups) over `n` leaves.
    pub fn new(n: usize, fanout: usize) -> Groups {
        let fanout = if fanout == 0 { GROUP_FANOUT } else { fanout };
        let mut starts = vec![0, n];
        let mut len = n;
        while fanout > 1 && len > 1 {
            len = len.div_ceil(fanout);
            starts.push(starts.last().unwrap() + len);
        }
        Groups { fanout, starts }
    }

    pub fn leaves(&self) -> usize {
        self.starts[1]
    }

    /// Leaves and groups.
    pub fn units(&self) -> usize {
        *self.starts.last().unwrap()
    }

    /// Levels, the leaves' included.
    fn levels(&self) -> usize {
        self.starts.len() - 1
    }

    fn level_len(&self, l: usize) -> usize {
        self.starts[l + 1] - self.starts[l]
    }

    fn level(&self, unit: usize) -> usize {
        self.starts.partition_point(|&s| s <= unit) - 1
    }

    /// The units of the top level (the root; every leaf when there are no groups).
    fn top(&self) -> std::ops::Range<usize> {
        let l = self.starts.len();
        self.starts[l - 2]..self.starts[l - 1]
    }

    /// The groups holding leaf `leaf`, bottom up, with their levels: each unit's parent by
    /// level arithmetic (each phase-1 step walks one; a level search per step
    /// was ~8 % of an anytime scan at 1M rows).
    fn ancestors(&self, leaf: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        let mut j = leaf;
        (1..self.levels()).map(move |l| {
            j /= self.fanout;
            (l, self.starts[l] + j)
        })
    }

    /// The group holding `unit`, if any (the search walks [`Self::ancestors`]).
    #[cfg(test)]
    fn parent(&self, unit: usize) -> Option<usize> {
        let l = self.level(unit);
        (l + 2 < self.starts.len()).then(|| self.starts[l + 1] + (unit - self.starts[l]) / self.fanout)
    }

    /// The units that share `unit`'s group, `unit` among them (`unit` alone at the top).
    fn siblings(&self, unit: usize) -> std::ops::Range<usize> {
        let l = self.level(unit);
        if l + 2 >= self.starts.len() {
            return unit..unit + 1;
        }
        let a = self.starts[l] + (unit - self.starts[l]) / self.fanout * self.fanout;
        a..(a + self.fanout).min(self.starts[l + 1])
    }

    /// The leaves under group (or leaf) `unit`: consecutive, `fanout`^level of them.
    fn leaves_under(&self, unit: usize) -> std::ops::Range<usize> {
        let l = self.level(unit);
        let span = self.fanout.saturating_pow(l as u32);
        let a = (unit - self.starts[l]).saturating_mul(span);
        a.min(self.leaves())..a.saturating_add(span).min(self.leaves())
    }

    /// The units of the level below that group `unit` holds.
    fn children(&self, unit: usize) -> std::ops::Range<usize> {
        let l = self.level(unit);
        debug_assert!(l > 0, "a leaf has no children");
        let j = unit - self.starts[l];
        let a = self.starts[l - 1] + j * self.fanout;
        a..(a + self.fanout).min(self.starts[l])
    }
}

/// K's size as a multiple of k when `SearchParams::expansion` is 0 (see the module notes).
pub const EXPANSION_FACTOR: usize = 50;

/// The weight of a leaf box's centre in the descent by distance ([`coarse_centred_distance`],
/// `SearchParams::centre_weight`). On 1M real rows under v8, top-200, 50 queries, in memory
/// (`examples/paged_time.rs --centre-weight W`, docs/results/paged.md), mean recall (worst
/// query) at 5,000 rows read: 0.985 (0.665) by the box alone (weight 0), 0.995 (0.825) at 0.5;
/// at 7,500 0.992 (0.740) → 0.999 (0.945); on 100K rows at 10,000 0.969 (0.490) → 0.991
/// (0.805). (0.3 and 1 gave about the same as 0.5 in throwaway runs; the leaves' means in
/// place of their boxes' centres no better.)
pub const CENTRE_WEIGHT: f32 = 0.5;

/// The distance gate's rows as a multiple of k when `SearchParams::distance_gate` is 0. 2·k:
/// the 400 nearest rows held 0.9998 of the top 200 (see [`DistanceGate`]); in memory at 1M
/// rows, 50 queries, the same recall at every budget as 4·k with a tenth fewer rows scored
/// exactly (`examples/paged_time.rs --gate 400` against `--gate 800`, docs/results/paged.md).
pub const GATE_FACTOR: usize = 2;

#[derive(Clone, Debug)]
pub struct SearchParams {
    /// The rank whose score prunes leaves (the query's k).
    pub k: usize,
    /// Size of Algorithm 1's set K, whose members' neighbours are expanded; 0 means
    /// [`EXPANSION_FACTOR`]·k. Never below k.
    pub expansion: usize,
    /// t: rows sampled per sampling period.
    pub sample_period: usize,
    /// Leaves sampled at once in the paper's order (one thread, or anytime): 1 for pages of
    /// rows; more for one-row leaves, whose rows are then scored as one block (the leaves
    /// are drawn before any is scored and kept in the order drawn, so the search is the
    /// same, only faster). Never past the sampling period's or the budget's rows.
    pub sample_block: usize,
    /// Anytime mode: stop phase 1 and further scoring when this is spent.
    pub budget: Budget,
    pub seed: u64,
    /// Units per group of the bound hierarchy ([`Groups`]); 0 means [`GROUP_FANOUT`], 1 no
    /// groups (every leaf bounded on its own). Exact answers do not depend on it.
    pub group_fanout: usize,
    /// After the first sample, take leaves by bound ([`PagedSearch::next_best_bound`])
    /// instead of the paper's expansion and random samples, while bounds pay. Answers of an
    /// exact search do not depend on it; benchmarks compare.
    pub descend: bool,
    /// What an anytime search's descent orders units by (exact searches: bounds always).
    pub anytime_order: AnytimeOrder,
    /// A descent by box distance scores with the similarity only the rows among the
    /// `distance_gate` nearest to the query (L2) of those it read so far (the **distance
    /// gate**); 0 means [`GATE_FACTOR`]·k, `usize::MAX` no gate; never below k. See
    /// [`DistanceGate`].
    pub distance_gate: usize,
    /// The weight of a leaf box's centre in a descent by box distance (see
    /// [`CENTRE_WEIGHT`], the default; 0: the box distance alone).
    pub centre_weight: f32,
}

/// The key of an anytime search's descent ([`SearchParams::anytime_order`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum AnytimeOrder {
    /// The certified bounds, as an exact search: right for any model, at one bound (about a
    /// row's score) per unit met, which at 1M rows is as much work as the rows scored.
    #[default]
    Bounds,
    /// The query's distance to the unit's box in embedding space, and to the box's centre
    /// ([`CENTRE_WEIGHT`]), nearest first (the box on a grid,
    /// [`crate::geometry::CoarseBoxes`]): `DIM` operations a unit.
    /// It suits models whose similarity falls with that distance, as the ε-graph's
    /// neighbourhoods already assume (the shipped heads start as L2 and stay monotone in
    /// |q − v|). Not a bound, so it prunes nothing: the search spends its whole budget.
    BoxDistance,
    /// `BoxDistance` for a monotone head ([`crate::kernel::MlpWeights::is_monotone`]: its
    /// score never rises with a first-layer activation, and the shipped monotone heads' units
    /// are functions of `q − v` that start as L2), `Bounds` for any other.
    Auto,
}

impl Default for SearchParams {
    fn default() -> Self {
        SearchParams { k: 100, expansion: 0, sample_period: 200, sample_block: 1, budget: Budget::EXACT, seed: 0x5eed, group_fanout: 0, descend: true, anytime_order: AnytimeOrder::Bounds, distance_gate: 0, centre_weight: CENTRE_WEIGHT }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SearchStats {
    /// Rows read and scored, each once (a deferred leaf scored again is not counted again).
    pub rows_scored: u64,
    /// Of those, rows whose exact (fp32) score was computed: all of them on an fp32 kernel
    /// path; with a fast kernel ([`crate::kernel`]) phase 1 skips rows whose certified
    /// bound is below the K set's threshold.
    pub rows_exact: u64,
    pub leaves_total: u64,
    /// Leaves scored by sampling (lines 5–9, and line 21's: random, or by bound when the
    /// search descends), by expansion (12–20), and while emitting.
    pub leaves_sampled: u64,
    pub leaves_expanded: u64,
    pub leaves_emission: u64,
    /// Leaves phase 1 skipped because their bound was below the k-th score.
    pub leaves_pruned: u64,
    /// Deferred leaves scored again because emission went below their cut.
    pub leaves_rescored: u64,
    /// Bounds computed (of leaves and of groups; a unit's siblings' come with it), and
    /// whether phase 1 stopped computing them as not paying.
    pub bounds_computed: u64,
    pub bounds_abandoned: bool,
    /// Groups of leaves ([`Groups`]): how many there are, how many were bounded, and how
    /// many had a bound below the k-th score (each prunes all its leaves at once).
    pub groups_total: u64,
    pub groups_bounded: u64,
    pub groups_pruned: u64,
    pub rows_returned: u64,
    /// Rows of `rows_scored` the distance gate held back in phase 1 ([`DistanceGate`]): read
    /// and measured, not scored with the similarity.
    pub rows_held: u64,
    /// Whether a budget stopped the search (the order may then be approximate).
    pub budget_stopped: bool,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Leaf {
    Unscored,
    Pruned,
    Scored,
    /// Scored, but its rows below the k-th score at the time were not kept (see
    /// `score_leaf`); `bounds` then holds the best of those rows, `cut` the score they fell
    /// below.
    Deferred,
}

/// A member of K whose neighbours may still be unvisited (in the frontier, ranked by its
/// score, best first): `refs[next..end]` of the search are those not walked yet, nearest
/// first (a row's list is copied there when it enters K, as its leaf is not read again).
struct Expansion {
    next: usize,
    end: usize,
}

/// [`PagedSearch::next_unscored`]: the next row needs a leaf scored, so the prepared query.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NeedsQuery;

/// One query's search over a set of leaves (see the module notes).
pub struct PagedSearch {
    /// Per unit (leaves, then groups: [`Groups`]): its certified bound once computed
    /// ([`UNKNOWN`] before), or for a deferred leaf the best of its unreturned rows.
    bounds: Vec<f32>,
    groups: Groups,
    /// Per group, whether its bound was found below the k-th score (counted once), and
    /// whether it was checked against one (its level's count, [`Self::group_prunes`]).
    group_pruned: Vec<bool>,
    group_checked: Vec<bool>,
    /// Leaves whose own bound was checked against the k-th score (the leaves' count for
    /// [`bounding_pays`]; siblings' bounds come early, so bounds computed is not it).
    leaf_checks: u64,
    /// Scratch of [`Self::bound_below`].
    bound_out: Vec<f32>,
    /// Per level of groups: bounds computed against a threshold, those below it, and
    /// whether the level is still bounded ([`Self::group_prunes`]).
    level_checks: Vec<(u64, u64, bool)>,
    bound_fn: BoundFn,
    bounding: bool,
    state: Vec<Leaf>,
    params: SearchParams,
    /// The best k rows (pruning) and the best `expansion` rows (K of Algorithm 1).
    kset: TopK,
    expand_set: TopK,
    frontier: BinaryHeap<Ranked<Expansion>>,
    /// The neighbour lists of the frontier's rows (see [`Expansion`]).
    refs: Vec<u32>,
    /// Phase 1's state between calls of [`Self::advance`]: the random order of leaves
    /// (lines 5–9), rows left in the sampling period (0 while expanding), whether the order
    /// is used up, and whether phase 1 is over.
    order: RandomOrder,
    sampling_left: u64,
    sampled_all: bool,
    phase1_done: bool,
    batch: Vec<usize>,
    /// A descending search's line 21 ([`Self::next_best_bound`]): units not settled yet, keyed
    /// by their bound (capped by their group's), best first; filled on first use.
    descent: BinaryHeap<Ranked>,
    descent_started: bool,
    /// [`AnytimeOrder::BoxDistance`]: the descent's key of a unit (minus its box distance),
    /// instead of its bound; `None` otherwise.
    order_key: Option<OrderKey>,
    /// With `order_key`: the distance gate, unless the params turned it off.
    gate: Option<DistanceGate>,
    /// Leaves the descent scored.
    descended: usize,
    /// Scored rows waiting to be returned, best first (ties: the smaller key), each with its
    /// embedding's place in `kept` (`NOT_KEPT` once `kept` is full).
    waiting: BinaryHeap<Ranked<u32>>,
    /// Embeddings of the rows pushed to `waiting`, up to [`KEPT_ROWS`]: the caller may reuse
    /// a returned row's score ([`Self::returned_row`]) instead of scoring it again.
    kept: Vec<Embedding>,
    /// `kept`'s place of the row returned last, or `NOT_KEPT`.
    returned: u32,
    /// Emission's best-first search over units: leaves not scored and groups holding one
    /// (`open`, per group, set when emission starts), keyed by their bound (a unit's key is
    /// also capped by its group's, both being certified).
    pending: BinaryHeap<Ranked>,
    open: Vec<bool>,
    cut: Vec<f32>,
    emitting: bool,
    /// Whether emission's walk (`pending`, `open`) was set up (see `emit`).
    walk_started: bool,
    stats: SearchStats,
    /// The rows of the leaves being scored (one leaf, or a batch: see [`Self::run`]), and
    /// where each leaf's rows start in it.
    rows: LeafRows,
    starts: Vec<usize>,
    /// Rows each leaf of the batch has (`rows` may hold fewer: see `score_fresh`).
    leaf_rows: Vec<usize>,
    scores: Vec<f32>,
    /// One per thread ([`crate::parallel`]); part 0 runs on the calling thread.
    parts: Vec<ScorePart>,
}

/// Rows waiting to be returned whose embeddings a search keeps (128 bytes each, 1 MB in all):
/// an anytime top-200 pushes ~700 (docs/results/paged.md, "rows scored (of them exact)"),
/// an exact one a few thousand; past it rows are still returned, without their embedding.
const KEPT_ROWS: usize = 8192;
const NOT_KEPT: u32 = u32::MAX;

/// `e`'s place in `kept`, or `NOT_KEPT` when full.
fn keep_row(kept: &mut Vec<Embedding>, e: &Embedding) -> u32 {
    if kept.len() >= KEPT_ROWS {
        return NOT_KEPT;
    }
    kept.push(*e);
    (kept.len() - 1) as u32
}

/// Leaves per thread in one batch of phase 1 on several threads: ~24,000 rows, so a batch
/// costs far more than starting and joining its threads, also on a loaded machine where a
/// join waits for a thread's next time slice (with 64 leaves, ~3,000 rows, 2 threads took
/// twice one thread's time at 1M under load average 10: docs/results/index-bench.md).
const LEAVES_PER_THREAD: usize = 512;

/// Leaves a thread's share of a batch holds at least (~1,500 rows): a descent's first
/// batches are a few leaves, less work than starting a thread.
const MIN_PART_LEAVES: usize = 32;

/// One thread's scorer and what it found in its share of a batch of leaves.
struct ScorePart {
    scorer: BlockScorer,
    /// `(row in the batch, exact score)` of the rows that may reach the cut, in row order.
    picked: Vec<(u32, f32)>,
    /// Per leaf of its share: the certified bound of the rows it left out (`−∞` if none).
    skipped: Vec<f32>,
}

impl ScorePart {
    fn new(path: KernelPath) -> Self {
        ScorePart { scorer: BlockScorer::with_path(path), picked: Vec::new(), skipped: Vec::new() }
    }
}

impl PagedSearch {
    /// A search over leaves with boxes `boxes` (see [`UnitBoxes`],
    /// [`crate::search::store::MemoryLeaves::build`] or the index's directory) for query `q`,
    /// bounded by [`BoxBounds`] over the leaves and their groups (the boxes' grouping, not
    /// `params.group_fanout`).
    pub fn over_boxes(mlp: &SimilarityMlp, q: &Embedding, boxes: std::rc::Rc<UnitBoxes>, params: SearchParams) -> Self {
        let groups = boxes.groups.clone();
        // (Exact searches decide nothing here: `Auto`'s look at every layer-2 weight is only
        // for anytime ones.)
        let by_distance = !params.budget.is_exact()
            && match params.anytime_order {
                AnytimeOrder::Bounds => false,
                AnytimeOrder::BoxDistance => true,
                AnytimeOrder::Auto => mlp.weights().is_monotone(),
            };
        let order_key = by_distance.then(|| box_distance_key(q, boxes.clone(), params.centre_weight.max(0.0)));
        let bound = box_bound_fn(mlp, q, boxes, by_distance);
        let gate = match params.distance_gate {
            _ if !by_distance => None,
            usize::MAX => None,
            0 => Some(params.k.max(1).saturating_mul(GATE_FACTOR)),
            m => Some(m.max(params.k.max(1))),
        };
        let leaves = groups.leaves();
        let mut s = Self::with_groups(groups, bound, params);
        s.order_key = order_key;
        if by_distance {
            // No random sample first: it would only spend the budget far from the query
            // (its k-th score serves bounds, which a descent by distance does not use).
            s.sampling_left = 0;
        }
        s.gate = gate.map(|m| DistanceGate::new(q, m, leaves));
        s
    }

    fn groups_for(n: usize, params: &SearchParams) -> Groups {
        Groups::new(n, params.group_fanout)
    }

    /// `n` leaves; `bound(i)`: a certified upper bound of the similarity to the query of every
    /// row of unit `i` (leaf `i`, or for `i ≥ n` a group of [`Groups::new`] with the params'
    /// fan-out).
    pub fn new(n: usize, bound: BoundFn, params: SearchParams) -> Self {
        Self::with_groups(Self::groups_for(n, &params), bound, params)
    }

    fn with_groups(groups: Groups, bound: BoundFn, params: SearchParams) -> Self {
        let n = groups.leaves();
        let bounds = vec![UNKNOWN; groups.units()];
        let k = params.k.max(1);
        let e = if params.expansion == 0 { k.saturating_mul(EXPANSION_FACTOR) } else { params.expansion.max(k) };
        let t = params.sample_period.max(1) as u64;
        PagedSearch {
            state: vec![Leaf::Unscored; n],
            refs: Vec::new(),
            order: RandomOrder::new(n, params.seed),
            sampling_left: t,
            sampled_all: false,
            phase1_done: false,
            batch: Vec::new(),
            descent: BinaryHeap::new(),
            descent_started: false,
            order_key: None,
            gate: None,
            descended: 0,
            kset: TopK::new(k),
            expand_set: TopK::new(e),
            params,
            bounds,
            group_pruned: vec![false; groups.units() - n],
            group_checked: vec![false; groups.units() - n],
            leaf_checks: 0,
            bound_out: Vec::new(),
            level_checks: vec![(0, 0, true); groups.levels()],
            stats: SearchStats { leaves_total: n as u64, groups_total: (groups.units() - n) as u64, ..Default::default() },
            groups,
            bound_fn: bound,
            bounding: true,
            frontier: BinaryHeap::new(),
            waiting: BinaryHeap::new(),
            kept: Vec::new(),
            returned: NOT_KEPT,
            pending: BinaryHeap::new(),
            open: Vec::new(),
            cut: Vec::new(),
            emitting: false,
            walk_started: false,
            rows: LeafRows::default(),
            starts: Vec::new(),
            leaf_rows: Vec::new(),
            scores: Vec::new(),
            parts: (0..crate::parallel::threads()).map(|_| ScorePart::new(crate::kernel::kernel_path())).collect(),
        }
    }

    /// A search without bounds (nothing is pruned; emission scores every leaf it needs).
    pub fn unbounded(n: usize, params: SearchParams) -> Self {
        // Groups would only cost: every bound is infinite.
        let mut s = PagedSearch::new(n, Box::new(|_, _, out: &mut [f32]| out.fill(f32::INFINITY)), SearchParams { group_fanout: 1, ..params });
        s.bounding = false;
        s
    }

    /// Scores with `path` instead of the process-wide kernel path (same answers; tests and
    /// benchmarks).
    pub fn set_kernel_path(&mut self, path: KernelPath) {
        self.parts.iter_mut().for_each(|p| *p = ScorePart::new(path));
    }

    /// Scores on `threads` threads instead of the process-wide count (same answers; tests
    /// and benchmarks). Call before [`Self::run`].
    pub fn set_threads(&mut self, threads: usize) {
        let path = self.parts[0].scorer.path();
        self.parts = (0..threads.clamp(1, crate::parallel::MAX_THREADS)).map(|_| ScorePart::new(path)).collect();
    }

    /// Leaves phase 1 scores at once: one (the paper's order exactly) unless an exact search
    /// has several threads, which then share a batch — once bounding was judged
    /// ([`bounding_pays`]): a batch is taken with the cut from before it, and a weaker cut
    /// during the first checks would make bounds look useless and be abandoned (measured at
    /// 1M rows: 35 % of the rows pruned one leaf at a time, 3 % with batches from the start).
    /// Anytime searches stay one leaf at a time, so what a budget buys does not depend on
    /// the thread count.
    fn batch_leaves(&self) -> usize {
        let exact = self.params.budget.is_exact();
        // (A descent sizes its batches itself, see `advance`.)
        let judged = !self.bounding || self.descent_started || bounding_decided(self.state.len() as u64, self.leaf_checks);
        if exact && judged && self.parts.len() > 1 {
            self.parts.len() * LEAVES_PER_THREAD
        } else {
            1
        }
    }

    pub fn stats(&self) -> SearchStats {
        self.stats
    }

    /// The K set's rows so far, best first (Algorithm 1's answer when it stops).
    pub fn top_k(&self) -> Vec<crate::topk::Scored> {
        self.kset.sorted()
    }

    /// Whether phase 1 is over: every leaf scored or pruned.
    pub fn phase1_done(&self) -> bool {
        self.phase1_done
    }

    fn out_of_budget(&mut self) -> bool {
        let over = self.params.budget.spent(self.stats.rows_scored);
        if over {
            self.stats.budget_stopped = true;
        }
        over
    }

    /// Unit `i`'s bound, computed now if need be.
    fn bound(&mut self, i: usize) -> f32 {
        self.bound_below(i, None)
    }

    /// Unit `i`'s bound, or with `Some(t)` possibly a looser one below `t` (kept: `t` only
    /// rises in phase 1, so it still prunes; emission only needs bounds to be certified).
    /// Computed with its siblings' ([`BoundFn`]), which are kept for when they are met.
    fn bound_below(&mut self, i: usize, t: Option<f32>) -> f32 {
        if self.bounds[i].is_nan() {
            let units = self.groups.siblings(i);
            let mut out = std::mem::take(&mut self.bound_out);
            out.resize(units.len(), UNKNOWN);
            (self.bound_fn)(units.clone(), t, &mut out);
            let n = self.state.len();
            for (u, b) in units.zip(&out) {
                if self.bounds[u].is_nan() {
                    self.bounds[u] = *b;
                    self.stats.bounds_computed += 1;
                    self.stats.groups_bounded += (u >= n) as u64;
                }
            }
            self.bound_out = out;
        }
        self.bounds[i]
    }

    /// Prunes leaf `i` if it cannot hold a row of the top k: the bound of the leaf or of a
    /// group holding it is below the k-th score; says whether it did. Groups come first, from
    /// the top: one bound below the score settles every leaf under it, which are pruned then
    /// and there ([`Self::group_prunes`]), so phase 1 never visits them one by one (at 1M rows
    /// an exact scan prunes ~21,000 leaves, and walking each one's ~15 ancestors was 15 % of
    /// its time in `perf`). Also decides when bounding stops paying ([`bounding_pays`]).
    fn prune(&mut self, i: usize) -> bool {
        debug_assert!(self.state[i] == Leaf::Unscored, "only unscored leaves are checked");
        let Some(t) = self.kset.threshold() else { return false };
        if !self.bounding {
            return false;
        }
        // (At most 64 levels: every group above the leaves holds at least two units.)
        let mut chain = [(0usize, 0usize); 64];
        let mut len = 0;
        for a in self.groups.ancestors(i) {
            chain[len] = a;
            len += 1;
        }
        let n = self.state.len();
        let by_group = chain[..len].iter().rev().any(|&(l, g)| self.group_prunes(l, g, t));
        let prune = by_group || self.bound_below(i, Some(t)) < t;
        if prune {
            self.prune_unit(i);
        }
        self.leaf_checks += !by_group as u64;
        self.bound_while_it_pays(n as u64, self.leaf_checks, self.stats.leaves_pruned);
        prune
    }

    /// The one give-up rule ([`bounding_pays`]) on `checked` of `total` leaves, `pruned` of
    /// them pruned: stops bounding for the rest of the search when it does not pay.
    fn bound_while_it_pays(&mut self, total: u64, checked: u64, pruned: u64) {
        if !bounding_pays(total, checked, pruned) {
            self.bounding = false;
            self.stats.bounds_abandoned = true;
        }
    }

    /// Whether group `g`'s bound is below `t`, while its level's bounds pay: each level above
    /// the leaves is judged on its own by [`bounding_pays`] (its groups checked against pruned),
    /// so levels too wide to prune stop costing bounds. The first time it is, its unscored
    /// leaves are pruned (`t` only rises in phase 1, so the group stays below it).
    fn group_prunes(&mut self, l: usize, g: usize, t: f32) -> bool {
        debug_assert_eq!(l, self.groups.level(g));
        let (checked, pruned, on) = self.level_checks[l];
        let n = self.state.len();
        // A bound computed with a sibling's is used even where the level stopped bounding.
        if self.bounds[g].is_nan() && !on {
            return false;
        }
        let fresh = !self.group_checked[g - n];
        self.group_checked[g - n] = true;
        let below = self.bound_below(g, Some(t)) < t;
        if below {
            self.prune_unit(g);
        }
        if fresh {
            let (checked, pruned) = (checked + 1, pruned + below as u64);
            self.level_checks[l] = (checked, pruned, bounding_pays(self.groups.level_len(l) as u64, checked, pruned));
        }
        below
    }

    /// Scores leaf `i`. In phase 1 rows below the k-th score so far cannot be among the first
    /// k returned, so they are not kept (a heap of every row would cost more than scoring
    /// them): the leaf becomes `Deferred` with the best of them as its bound, and is scored
    /// again if emission ever needs rows that low.
    fn score_leaf(&mut self, store: &mut dyn LeafStore, pq: &PreparedQuery, i: usize) {
        if self.state[i] != Leaf::Deferred {
            self.state[i] = Leaf::Scored;
            return self.score_fresh(store, pq, &[i]);
        }
        let cut = self.cut[i];
        self.state[i] = Leaf::Scored;
        self.rows.clear();
        store.read_leaf(i, &mut self.rows);
        let n = self.rows.embeddings.len();
        // (Its rows were counted when first read: `rows_scored` and `rows_exact` count rows,
        // not readings, so a budget covering every row leaves emission free to finish
        // exactly; `leaves_rescored` counts these.)
        self.scores.resize(n, 0.0);
        self.parts[0].scorer.score_exact(pq, &self.rows.embeddings, &mut self.scores);
        // The rows kept the first time are out already or waiting; those the distance gate
        // held back are not.
        let gate = self.gate.as_ref();
        for r in 0..n {
            if self.scores[r] < cut || gate.is_some_and(|g| g.held(i, &self.rows.embeddings[r])) {
                let at = keep_row(&mut self.kept, &self.rows.embeddings[r]);
                self.waiting.push(Ranked::new(self.rows.keys[r], self.scores[r], at));
            }
        }
        self.stats.leaves_rescored += 1;
    }

    /// Scores leaves not scored before (already marked `Scored`, so no other step picks
    /// them), on up to one thread per part: reads them all (the caller's thread: the store
    /// may be the database), scores each thread's share, then keeps the results leaf by leaf
    /// in the order given — what scoring them one at a time with the cut of the first would
    /// do. A cut from before the batch is lower than each leaf's own would have been, so more
    /// rows are scored exactly, never fewer; a row's score is the same bits either way.
    fn score_fresh(&mut self, store: &mut dyn LeafStore, pq: &PreparedQuery, leaves: &[usize]) {
        // Neighbour refs serve expansion only ([`Self::keep_scored`]): a descent or emission
        // reads the rows without them (a third of a leaf item's bytes).
        let degree = if self.descends() || self.emitting { 0 } else { store.degree() };
        if self.rows.degree() != degree {
            self.rows = LeafRows::new(degree);
        }
        self.rows.clear();
        self.starts.clear();
        self.leaf_rows.clear();
        // Behind the distance gate, rows below the gate's threshold now are left where they
        // lie: the gate would hold them back (its threshold only rises, see `admit`).
        let gate = if self.emitting { None } else { self.gate.as_ref() };
        let floor = gate.and_then(|g| g.nearest.threshold());
        for &i in leaves {
            self.starts.push(self.rows.embeddings.len());
            let n = match (gate, floor) {
                (Some(g), Some(t)) => store.read_leaf_where(i, &mut self.rows, &mut |e| g.key(Embedding::of_array(e)) >= t),
                _ => {
                    let before = self.rows.embeddings.len();
                    store.read_leaf(i, &mut self.rows);
                    self.rows.embeddings.len() - before
                }
            };
            self.leaf_rows.push(n);
        }
        self.starts.push(self.rows.embeddings.len());
        self.stats.rows_scored += self.leaf_rows.iter().sum::<usize>() as u64;
        // In phase 1 a row below the k-th score is deferred (its leaf keeps its score as a
        // bound, see keep_scored), so its exact score is not needed now: rows whose certified
        // bound is below the k-th score are skipped (the cascade, a fast kernel) and their
        // bound goes into the leaf's. Such a row would otherwise only have joined K (the
        // `expansion` best rows, well below the k-th): skipping it changes the order of
        // work, never the answer. With K's threshold as the cut (K = 50k rows) far more rows
        // passed the cascade; the k-th's made phase 1 ~2.5× faster on 300K real rows, exact
        // and anytime, with the same anytime recall (examples/paged_time.rs, paged_recall.rs).
        if !self.emitting && self.gate.is_some() {
            return self.score_gated(pq, leaves);
        }
        let reach = if self.emitting { None } else { self.kset.threshold() };
        let used = parts_for(leaves.len(), self.parts.len(), MIN_PART_LEAVES);
        let (rows, starts, n) = (&self.rows.embeddings, &self.starts, leaves.len());
        for_each_part(&mut self.parts[..used], |p, part| {
            part.picked.clear();
            part.skipped.clear();
            let share = part_range(n, used, p);
            if share.len() > 1 && share.clone().all(|l| starts[l + 1] - starts[l] == 1) {
                // One-row leaves (an in-memory index's rows): the share is scored as one
                // block, as a row loop would; a row left out gets the bound of all rows left
                // out (certified for it, if looser).
                let (a, b) = (starts[share.start], starts[share.end]);
                let left_out = part.scorer.score_reaching(pq, &rows[a..b], reach, |r, s| part.picked.push(((a + r) as u32, s)));
                let mut picked = part.picked.iter().peekable();
                for l in share {
                    let kept = picked.next_if(|(r, _)| *r as usize == starts[l]).is_some();
                    part.skipped.push(if kept { f32::NEG_INFINITY } else { left_out });
                }
                return;
            }
            for l in share {
                let (a, b) = (starts[l], starts[l + 1]);
                let left_out = part.scorer.score_reaching(pq, &rows[a..b], reach, |r, s| part.picked.push(((a + r) as u32, s)));
                part.skipped.push(left_out);
            }
        });
        let mut parts = std::mem::take(&mut self.parts);
        for (p, part) in parts[..used].iter().enumerate() {
            let mut picked = &part.picked[..];
            for (j, l) in part_range(n, used, p).enumerate() {
                let end = picked.partition_point(|(r, _)| (*r as usize) < self.starts[l + 1]);
                self.keep_scored(leaves[l], &picked[..end], part.skipped[j]);
                picked = &picked[end..];
            }
        }
        self.parts = std::mem::take(&mut parts);
    }

    /// [`Self::score_fresh`]'s scoring behind the distance gate, a leaf at a time on this
    /// thread (an anytime search takes one leaf at a time): rows held back go into their
    /// leaf's deferred key as unknown (`+∞`).
    fn score_gated(&mut self, pq: &PreparedQuery, leaves: &[usize]) {
        let mut gate = self.gate.take().expect("a gate");
        let mut picked = std::mem::take(&mut self.parts[0].picked);
        for (j, &i) in leaves.iter().enumerate() {
            let (a, b) = (self.starts[j], self.starts[j + 1]);
            let n = self.leaf_rows[j];
            let held = gate.admit(i, &self.rows.embeddings[a..b], &self.rows.keys[a..b], n);
            self.stats.rows_held += (n - gate.rows.len()) as u64;
            // (The gate's set holds at least k rows, all scored and offered to the k set
            // before any is held back: a row held back always finds a threshold to defer to.)
            debug_assert!(!held || self.kset.threshold().is_some());
            picked.clear();
            let reach = self.kset.threshold();
            let slots = &gate.slots;
            let left_out = self.parts[0].scorer.score_reaching(pq, &gate.rows, reach, |r, s| picked.push((a as u32 + slots[r], s)));
            self.keep_scored(i, &picked, if held { f32::INFINITY } else { left_out });
        }
        self.parts[0].picked = picked;
        self.gate = Some(gate);
    }

    /// The sets' step for freshly scored leaf `i`: its rows `picked` (row in `self.rows`,
    /// exact score) and the bound `skipped_best` of the rows left unscored.
    fn keep_scored(&mut self, i: usize, picked: &[(u32, f32)], skipped_best: f32) {
        let keep_from = if self.emitting { None } else { self.kset.threshold() };
        // K and the frontier serve expansion only, which a descending search skips.
        let expanding = !self.descends();
        self.stats.rows_exact += picked.len() as u64;
        let mut deferred_best = skipped_best;
        for &(r, sim) in picked {
            let r = r as usize;
            let key = self.rows.keys[r];
            if keep_from.is_some_and(|t| sim < t) {
                deferred_best = deferred_best.max(sim);
            } else {
                let at = keep_row(&mut self.kept, &self.rows.embeddings[r]);
                self.waiting.push(Ranked::new(key, sim, at));
            }
            if self.emitting {
                continue;
            }
            self.kset.offer(key, sim);
            if !expanding {
                continue;
            }
            let nb = self.rows.neighbours(r);
            if self.expand_set.offer(key, sim) && nb.first().is_some_and(|&f| f != NO_REF) {
                let next = self.refs.len();
                self.refs.extend(nb.iter().copied().take_while(|&f| f != NO_REF));
                self.frontier.push(Ranked::new(key, sim, Expansion { next, end: self.refs.len() }));
            }
        }
        if let Some(t) = keep_from.filter(|_| deferred_best > f32::NEG_INFINITY) {
            if self.cut.is_empty() {
                self.cut = vec![0.0; self.state.len()];
            }
            self.state[i] = Leaf::Deferred;
            self.bounds[i] = deferred_best;
            self.cut[i] = t;
        }
    }

    /// Lines 12–13: the unscored leaf of the nearest unvisited neighbour of the best member
    /// of K that has one; leaves found prunable on the way are marked.
    fn next_expansion(&mut self, store: &dyn LeafStore) -> Option<usize> {
        loop {
            let mut top = self.frontier.peek_mut()?;
            if !self.expand_set.holds(top.id, top.similarity) {
                std::collections::binary_heap::PeekMut::pop(top);
                continue;
            }
            let mut found = None;
            while top.item.next < top.item.end {
                let r = self.refs[top.item.next];
                top.item.next += 1;
                if let Some(leaf) = store.leaf_of(r) {
                    if self.state[leaf] == Leaf::Unscored {
                        found = Some(leaf);
                        break;
                    }
                }
            }
            if top.item.next >= top.item.end {
                std::collections::binary_heap::PeekMut::pop(top);
            } else {
                drop(top);
            }
            if let Some(leaf) = found {
                if self.prune(leaf) {
                    continue;
                }
                return Some(leaf);
            }
        }
    }

    /// Phase 1: Algorithm 1 with pruning, until every leaf is scored or pruned, or a budget
    /// stops it.
    ///
    /// With several threads an exact search takes its leaves a batch at a time (the next
    /// expansions, or the next random leaves) and scores the batch on all of them
    /// ([`Self::score_fresh`]); the answer is the same, only the order of work differs.
    pub fn run(&mut self, store: &mut dyn LeafStore, pq: &PreparedQuery) {
        self.advance(store, pq, u64::MAX);
    }

    /// Phase 1 until `rows` more rows were scored (a leaf is never split, so it may pass
    /// them by part of one), it is over, or the budget is spent; returns the rows scored.
    /// Calls may follow each other: the search is the same whatever the steps.
    pub fn advance(&mut self, store: &mut dyn LeafStore, pq: &PreparedQuery, rows: u64) -> u64 {
        let start = self.stats.rows_scored;
        let step_end = start.saturating_add(rows);
        let t = self.params.sample_period.max(1) as u64;
        let mut batch = std::mem::take(&mut self.batch);
        while !self.phase1_done && self.stats.rows_scored < step_end && !self.out_of_budget() {
            let batch_leaves = self.batch_leaves();
            if self.sampling_left == 0 || self.sampled_all {
                // A search that descends does not expand (see `descends`).
                batch.clear();
                if !self.descends() {
                    self.take_expansions(store, &mut batch, batch_leaves);
                }
                if !batch.is_empty() {
                    self.score_fresh(store, pq, &batch);
                    self.stats.leaves_expanded += batch.len() as u64;
                    continue;
                }
                if self.sampled_all {
                    // Nothing left to sample or expand.
                    self.phase1_done = true;
                    break;
                }
                if self.descends() {
                    // Line 21, descending: the leaves of the highest bounds, not random ones.
                    // On several threads the batch grows with what the descent has scored
                    // (a quarter of it): a batch is taken with the k-th score from before
                    // it, so a full one at the start would score leaves a leaf-at-a-time
                    // descent prunes; this way at most about a quarter more.
                    let want = batch_leaves.min((self.descended / 4).max(1));
                    while batch.len() < want {
                        let Some(leaf) = self.next_best_bound() else { break };
                        self.state[leaf] = Leaf::Scored;
                        batch.push(leaf);
                    }
                    if batch.is_empty() {
                        // Every leaf left is below the k-th score (and now marked pruned).
                        self.phase1_done = true;
                        break;
                    }
                    self.score_fresh(store, pq, &batch);
                    self.stats.leaves_sampled += batch.len() as u64;
                    self.descended += batch.len();
                    // The one give-up rule, on the leaves settled so far (each scored or
                    // pruned, as a random order checks them): the descent takes the highest
                    // bounds first, so its own checks rarely prune early even where bounds
                    // pay well. Bounds that do not prune send it back to random samples.
                    // (A descent by box distance prunes nothing, and bounds nothing to give up.)
                    let st = self.stats;
                    if self.order_key.is_none() {
                        self.bound_while_it_pays(self.state.len() as u64, st.leaves_sampled + st.leaves_expanded + st.leaves_pruned, st.leaves_pruned);
                    }
                    continue;
                }
                self.sampling_left = t; // line 21
            }
            // Lines 5–9: the next random unscored leaves (one leaf, a block of one-row leaves
            // within the period and the budget, or a batch for the threads).
            let want = if batch_leaves > 1 {
                batch_leaves
            } else {
                let rows_left = (step_end - self.stats.rows_scored).min(self.params.budget.rows_left(self.stats.rows_scored));
                (self.params.sample_block as u64).min(self.sampling_left).min(rows_left).max(1) as usize
            };
            batch.clear();
            while batch.len() < want {
                match self.order.next() {
                    None => {
                        self.sampled_all = true;
                        break;
                    }
                    Some(i) if self.state[i as usize] != Leaf::Unscored => continue,
                    Some(i) if self.prune(i as usize) => {}
                    Some(i) => {
                        self.state[i as usize] = Leaf::Scored;
                        batch.push(i as usize);
                    }
                }
            }
            if !batch.is_empty() {
                let before = self.stats.rows_scored;
                self.score_fresh(store, pq, &batch);
                self.stats.leaves_sampled += batch.len() as u64;
                self.sampling_left = self.sampling_left.saturating_sub(self.stats.rows_scored - before);
            }
        }
        self.batch = batch;
        self.stats.rows_scored - start
    }

    /// Whether line 21 takes leaves by bound ([`Self::next_best_bound`]) and nothing is
    /// expanded: with [`SearchParams::descend`], while bounds pay. The paper's expansion and
    /// random samples find the top k just as surely, but at leaf granularity they score many
    /// leaves while the k-th score is still low, for nothing if a leaf's bound is below the
    /// final one; taking the highest bound first raises the k-th score fastest and scores no
    /// leaf whose bound is below it when taken. Measured on 1M real rows, top-200, 20 queries
    /// (`examples/paged_time.rs --floor [--graph]`, one thread, docs/results/paged.md): exact,
    /// the paper's order scored 1.01–7.5× the rows of the leaves whose bound reaches the final
    /// k-th score (the least any order of these bounds scores), the descent that floor plus
    /// its first sample — 47,966 → 43,301 rows a query (floor 43,071), median 25.4 → 8.9 ms;
    /// anytime at 100,000 evaluations mean recall 0.996 → 1.000 (the worst query 0.925 → 1),
    /// at 20,000 0.851 → 0.979. A model whose bounds do not prune keeps the paper's order (the
    /// give-up rule, `advance`).
    fn descends(&self) -> bool {
        self.params.descend && (self.bounding || self.order_key.is_some())
    }

    /// The unscored leaf of the highest bound, by a best-first walk down the groups: a
    /// group taken bounds its children (together, [`BoundFn`]) and puts them back keyed by
    /// their bound, capped by its own (both certified). `None` once the best key left is
    /// below the k-th score: everything left is then pruned ([`Self::prune_unit`]).
    fn next_best_bound(&mut self) -> Option<usize> {
        let n = self.state.len();
        if !self.descent_started {
            self.descent_started = true;
            for u in self.groups.top() {
                self.push_descent(u, f32::INFINITY);
            }
        }
        loop {
            let (u, key) = {
                let top = self.descent.peek()?;
                (top.id as usize, top.similarity)
            };
            // (Box-distance keys are not scores: nothing is pruned by them.)
            if self.order_key.is_none() && self.kset.threshold().is_some_and(|t| key < t) {
                while let Some(r) = self.descent.pop() {
                    self.prune_unit(r.id as usize);
                }
                return None;
            }
            self.descent.pop();
            if u >= n {
                for c in self.groups.children(u) {
                    self.push_descent(c, key);
                }
                continue;
            }
            if self.state[u] == Leaf::Unscored {
                return Some(u);
            }
        }
    }

    /// Puts unit `u` on the descent, unless nothing under it is left to score or its bound
    /// is below the k-th score (then it is pruned).
    fn push_descent(&mut self, u: usize, cap: f32) {
        let n = self.state.len();
        let open = if u < n { self.state[u] == Leaf::Unscored } else { !self.group_pruned[u - n] };
        if !open {
            return;
        }
        if let Some(key) = &self.order_key {
            self.descent.push(Ranked::new(u as i64, key(u).min(cap), ()));
            return;
        }
        let t = self.kset.threshold();
        let key = self.bound_below(u, t).min(cap);
        if t.is_some_and(|t| key < t) {
            self.prune_unit(u);
        } else {
            self.descent.push(Ranked::new(u as i64, key, ()));
        }
    }

    /// Marks the unscored leaves of unit `u` (a leaf, or a group's) pruned; a group counts
    /// once.
    fn prune_unit(&mut self, u: usize) {
        let n = self.state.len();
        if u >= n {
            if std::mem::replace(&mut self.group_pruned[u - n], true) {
                return;
            }
            self.stats.groups_pruned += 1;
        }
        for leaf in self.groups.leaves_under(u) {
            if self.state[leaf] == Leaf::Unscored {
                self.state[leaf] = Leaf::Pruned;
                self.stats.leaves_pruned += 1;
            }
        }
    }

    /// Up to `max` leaves of [`Self::next_expansion`] into `batch` (cleared first), each
    /// marked `Scored` as taken so the next call finds another.
    fn take_expansions(&mut self, store: &dyn LeafStore, batch: &mut Vec<usize>, max: usize) {
        batch.clear();
        while batch.len() < max {
            let Some(leaf) = self.next_expansion(store) else { break };
            self.state[leaf] = Leaf::Scored;
            batch.push(leaf);
        }
    }

    /// Puts unit `u` on emission's walk, keyed by its bound capped by `cap` (its group's),
    /// unless nothing under it is left to score. A unit phase 1 did not bound (a leaf a group
    /// pruned, a group below it or on a level that stopped bounding) is keyed by `cap` alone,
    /// itself a certified bound of every row under it: a box bound costs more than scoring
    /// a leaf through the cascade, and the first k rows never need it (a pruned unit's cap
    /// is below the k-th score). On 100K real rows, fan-out 2, computing them made emission
    /// 15 of an exact search's 48 ms (`examples/paged_time.rs`). Only the top units, without a
    /// cap, are bounded here.
    fn push_pending(&mut self, u: usize, cap: f32) {
        let n = self.state.len();
        let unknown = self.bounds[u].is_nan();
        let key = if u < n {
            match self.state[u] {
                Leaf::Scored => return,
                Leaf::Deferred => self.bounds[u],
                Leaf::Unscored | Leaf::Pruned if unknown && cap.is_finite() => cap,
                Leaf::Unscored | Leaf::Pruned => self.bound(u).min(cap),
            }
        } else if !self.open[u - n] {
            return;
        } else if unknown && (cap.is_finite() || !self.level_checks[self.groups.level(u)].2) {
            cap
        } else {
            self.bound(u).min(cap)
        };
        self.pending.push(Ranked::new(u as i64, key, ()));
    }

    /// Phase 2: the next row, best first (see the module notes); None when all are out.
    pub fn next(&mut self, store: &mut dyn LeafStore, pq: &PreparedQuery) -> Option<(i64, f32)> {
        self.emit(store, Some(pq)).unwrap_or_else(|_| unreachable!("the query was given"))
    }

    /// As [`Self::next`] while the next row needs no leaf scored (most rows of a top-k, whose
    /// leaves phase 1 scored): `Err(NeedsQuery)` when it does, and then [`Self::next`] goes
    /// on from there. A caller whose prepared query costs (the index rebuilds it per row
    /// returned) makes it only then.
    pub fn next_unscored(&mut self, store: &mut dyn LeafStore) -> Result<Option<(i64, f32)>, NeedsQuery> {
        self.emit(store, None)
    }

    /// The embedding of the row [`Self::next`] returned last, while kept: its score is the
    /// one returned with it, the same bits as scoring it again (the exact f32 network).
    pub fn returned_row(&self) -> Option<&Embedding> {
        self.kept.get(self.returned as usize)
    }

    fn emit(&mut self, store: &mut dyn LeafStore, pq: Option<&PreparedQuery>) -> Result<Option<(i64, f32)>, NeedsQuery> {
        let n = self.state.len();
        if !self.emitting {
            self.emitting = true;
            self.frontier.clear();
        }
        // Anytime, once the budget is spent, rows waiting leave before any leaf is scored:
        // the walk over units (bounds of the top ones, and a pass over every leaf) waits
        // until none is left.
        let waiting_first = !self.waiting.is_empty() && (self.stats.budget_stopped || self.out_of_budget());
        if !self.walk_started && !waiting_first {
            self.walk_started = true;
            // Only groups holding a leaf not scored yet are walked (emission scores leaves
            // only through this walk, so a group closed now stays closed).
            self.open = vec![false; self.groups.units() - n];
            for leaf in (0..n).filter(|&l| self.state[l] != Leaf::Scored) {
                for (_, g) in self.groups.ancestors(leaf) {
                    if std::mem::replace(&mut self.open[g - n], true) {
                        break;
                    }
                }
            }
            for u in self.groups.top() {
                self.push_pending(u, f32::INFINITY);
            }
        }
        while let Some(top) = self.pending.peek() {
            let (unit, key) = (top.id as usize, top.similarity);
            if let Some(best) = self.waiting.peek().map(|r| r.similarity) {
                // (A deferred leaf's key is its best unreturned row.)
                if key < best {
                    break;
                }
                // Anytime: return what was scored before scoring more.
                if self.stats.budget_stopped || self.out_of_budget() {
                    break;
                }
            }
            if unit >= n {
                self.pending.pop();
                for c in self.groups.children(unit) {
                    self.push_pending(c, key);
                }
                continue;
            }
            let Some(pq) = pq else { return Err(NeedsQuery) };
            self.pending.pop();
            if self.state[unit] != Leaf::Deferred {
                self.stats.leaves_emission += 1;
            }
            self.score_leaf(store, pq, unit);
        }
        let Some(r) = self.waiting.pop() else {
            self.returned = NOT_KEPT;
            return Ok(None);
        };
        self.returned = r.item;
        self.stats.rows_returned += 1;
        Ok(Some((r.id, r.similarity)))
    }
}


#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::coarse_squared_distance;
    use crate::search::evaluators::brute_force;
    use crate::search::store::MemoryLeaves;
    use crate::graph::GraphParams;
    use crate::graph::refs::MAX_DEGREE;
    use crate::synthetic;

    fn setup(n: usize, leaf: usize) -> (crate::similarity::SimilarityMlp, Vec<i64>, Vec<Embedding>, MemoryLeaves, Vec<(Embedding, Embedding)>) {
        let mlp = synthetic::random_mlp(3, 64, 32);
        let rows = synthetic::robot_log(n, 9);
        let ids: Vec<i64> = (0..n as i64).map(|i| i * 7 % 1013 + i * 1000).collect();
        let (store, boxes) = MemoryLeaves::build(&ids, &rows, leaf, &GraphParams { epsilon: f32::INFINITY, max_degree: MAX_DEGREE, ..Default::default() });
        (mlp, ids, rows, store, boxes)
    }

    fn search(mlp: &crate::similarity::SimilarityMlp, q: &Embedding, boxes: &[(Embedding, Embedding)], p: SearchParams) -> PagedSearch {
        let lo: Vec<f32> = boxes.iter().flat_map(|b| b.0 .0).collect();
        let hi: Vec<f32> = boxes.iter().flat_map(|b| b.1 .0).collect();
        PagedSearch::over_boxes(mlp, q, std::rc::Rc::new(UnitBoxes::new(lo, hi, p.group_fanout)), p)
    }


    #[test]
    fn a_returned_row_comes_with_its_embedding_and_score() {
        let (mlp, ids, rows, mut store, boxes) = setup(3000, 47);
        let by_id: std::collections::HashMap<i64, Embedding> = ids.iter().copied().zip(rows.iter().copied()).collect();
        for (order, budget) in [(AnytimeOrder::Bounds, Budget::EXACT), (AnytimeOrder::BoxDistance, Budget::evaluations(600))] {
            let q = Embedding(std::array::from_fn(|d| rows[321].0[d] + 0.02));
            let pq = mlp.prepare(&q);
            let mut s = search(&mlp, &q, &boxes, SearchParams { k: 50, budget, anytime_order: order, ..Default::default() });
            s.run(&mut store, &pq);
            let mut with_row = 0;
            for _ in 0..400 {
                let Some((id, score)) = s.next(&mut store, &pq) else { break };
                if let Some(e) = s.returned_row() {
                    // The row's own embedding, and the score of scoring it again, bit for bit.
                    assert_eq!(*e, by_id[&id]);
                    assert_eq!(score.to_bits(), pq.score(e).to_bits());
                    with_row += 1;
                }
            }
            assert!(with_row >= 50, "{order:?}: {with_row} rows came with their embedding");
        }
    }

    #[test]
    fn emits_exactly_the_brute_force_order_for_any_k() {
        let (mlp, ids, rows, mut store, boxes) = setup(3000, 47);
        for (qi, k) in [(5usize, 1usize), (700, 10), (1999, 200), (2500, 5000)] {
            let q = Embedding(std::array::from_fn(|d| rows[qi].0[d] + 0.01 * d as f32));
            let pq = mlp.prepare(&q);
            let want = brute_force(&pq, &ids, &rows, rows.len());
            let mut s = search(&mlp, &q, &boxes, SearchParams { k, sample_period: 100, ..Default::default() });
            s.run(&mut store, &pq);
            // Pull past k: the order stays exact (later rows come by best-first search).
            let pull = (k + 300).min(rows.len());
            for w in want.iter().take(pull) {
                let (key, sim) = s.next(&mut store, &pq).expect("a row");
                assert_eq!((key, sim.to_bits()), (w.id, w.similarity.to_bits()), "k = {k}");
            }
            assert!(!s.stats().budget_stopped);
        }
    }

    #[test]
    fn emission_is_exact_on_every_kernel_path() {
        // The shape the fast kernels serve; near-duplicate rows make ties.
        let mlp = synthetic::random_mlp(3, 128, 64);
        let mut rows = synthetic::robot_log(2000, 9);
        rows.extend_from_within(100..400);
        let ids: Vec<i64> = (0..rows.len() as i64).map(|i| (i * 7919) % 4001).collect();
        let (mut store, boxes) = MemoryLeaves::build(&ids, &rows, 47, &GraphParams { epsilon: f32::INFINITY, max_degree: MAX_DEGREE, ..Default::default() });
        for path in KernelPath::ALL.into_iter().filter(|p| p.available() && *p != KernelPath::F32Scalar) {
            for (qi, k) in [(5usize, 1usize), (700, 10), (150, 50)] {
                let q = Embedding(std::array::from_fn(|d| rows[qi].0[d] + 0.01 * d as f32));
                let pq = mlp.prepare(&q);
                let want = brute_force(&pq, &ids, &rows, rows.len());
                let mut s = search(&mlp, &q, &boxes, SearchParams { k, expansion: 2 * k, sample_period: 100, ..Default::default() });
                s.set_kernel_path(path);
                // One leaf at a time: a batch of all 49 leaves would start with no cut, and
                // this checks that rows are skipped (threads: `answers_do_not_depend_on_threads`).
                s.set_threads(1);
                s.run(&mut store, &pq);
                for w in want.iter().take(k + 100) {
                    let (key, sim) = s.next(&mut store, &pq).expect("a row");
                    assert_eq!((key, sim.to_bits()), (w.id, w.similarity.to_bits()), "{path:?} k = {k}");
                }
                let st = s.stats();
                assert!(st.rows_exact <= st.rows_scored);
                if path.resolve().is_fast() && k == 1 {
                    assert!(st.rows_exact < st.rows_scored, "{path:?}: no row skipped");
                }
            }
        }
    }

    /// `n` robot-log rows and `copies` near-ties (every `stride`-th row again, half of them
    /// moved by one ulp in one dimension), with scattered ids.
    fn near_ties(n: usize, seed: u64, copies: usize, stride: usize) -> (Vec<Embedding>, Vec<i64>) {
        let mut rows = synthetic::robot_log(n, seed);
        for i in 0..copies {
            let mut e = rows[i * stride];
            if i % 2 == 0 {
                e.0[i % DIM] = e.0[i % DIM].next_up();
            }
            rows.push(e);
        }
        let ids = (0..rows.len() as i64).map(|i| (i * 7919) % 10_007).collect();
        (rows, ids)
    }

    /// The index's exact scan on 1 and N threads: the same rows in the same order with the
    /// same score bits, on the shipped model and every kernel path, with near-ties
    /// (duplicated and one-ulp-moved rows), k from 1 to past the rows, pulling past k.
    #[test]
    fn answers_do_not_depend_on_threads() {
        let mlp = crate::kernel::tests::real_mlp();
        let (rows, ids) = near_ties(9000, 5, 300, 29);
        let (mut store, boxes) = MemoryLeaves::build(&ids, &rows, 47, &GraphParams { epsilon: f32::INFINITY, max_degree: MAX_DEGREE, ..Default::default() });
        let mut queries = 0;
        for path in [KernelPath::Auto, KernelPath::F32Avx512].into_iter().filter(|p| p.available()) {
            for (qi, k) in [(5usize, 1usize), (700, 10), (4000, 200), (8999, 200), (2500, 12_000)] {
                let q = Embedding(std::array::from_fn(|d| rows[qi].0[d] + 0.005 * (d % 3) as f32));
                let pq = mlp.prepare(&q);
                let pull = (k + 100).min(rows.len());
                let run = |threads: usize, store: &mut MemoryLeaves| {
                    let mut s = search(&mlp, &q, &boxes, SearchParams { k, ..Default::default() });
                    s.set_kernel_path(path);
                    s.set_threads(threads);
                    s.run(store, &pq);
                    (0..pull).map(|_| s.next(store, &pq).map(|(key, sim)| (key, sim.to_bits()))).collect::<Vec<_>>()
                };
                let one = run(1, &mut store);
                assert!(one.iter().all(|r| r.is_some()));
                for threads in [2, 3] {
                    assert_eq!(run(threads, &mut store), one, "{path:?}, query {qi}, k {k}, {threads} threads");
                }
                queries += 1;
            }
        }
        assert!(queries >= 5);
    }

    #[test]
    fn groups_cover_every_leaf_once() {
        for (n, fanout) in [(0usize, 8usize), (1, 8), (7, 8), (8, 8), (9, 8), (100, 3), (21_277, 8), (5, 1), (64, 64), (65, 64)] {
            let g = Groups::new(n, fanout);
            let mut leaves = Vec::new();
            let mut stack: Vec<usize> = g.top().collect();
            while let Some(u) = stack.pop() {
                if u < n {
                    leaves.push(u);
                    continue;
                }
                for c in g.children(u) {
                    assert_eq!(g.parent(c), Some(u), "n {n}, fan-out {fanout}");
                    stack.push(c);
                }
            }
            leaves.sort();
            assert_eq!(leaves, (0..n).collect::<Vec<_>>(), "n {n}, fan-out {fanout}");
            assert!(g.top().len() <= 1 || fanout == 1, "n {n}, fan-out {fanout}");
            assert!(g.top().all(|u| g.parent(u).is_none()));
            // ancestors(): the parent() chain of each leaf, with each group's level
            for leaf in 0..n {
                let mut want = Vec::new();
                let mut u = g.parent(leaf);
                while let Some(p) = u {
                    want.push((g.level(p), p));
                    u = g.parent(p);
                }
                assert_eq!(g.ancestors(leaf).collect::<Vec<_>>(), want, "n {n}, fan-out {fanout}, leaf {leaf}");
            }
            // siblings(): exactly the children of the unit's parent (the unit alone at the top);
            // leaves_under(): the leaves whose ancestors include the unit
            for u in 0..g.units() {
                let want = g.parent(u).map_or(u..u + 1, |p| g.children(p));
                assert_eq!(g.siblings(u), want, "n {n}, fan-out {fanout}, unit {u}");
                if n <= 1000 {
                    let under: Vec<usize> = (0..n).filter(|&leaf| leaf == u || g.ancestors(leaf).any(|(_, a)| a == u)).collect();
                    assert_eq!(g.leaves_under(u).collect::<Vec<_>>(), under, "n {n}, fan-out {fanout}, unit {u}");
                }
            }
        }
    }

    /// The grouped search, at every fan-out, returns the rows and score bits of brute force on
    /// 120 queries of the shipped model with near-ties (duplicated and one-ulp-moved rows),
    /// also after deletes (rows gone from leaves whose boxes stay, as VACUUM leaves the
    /// directory) and inserts (leaves of rows in arrival order appended after the built
    /// ones, as the index appends them); on one thread and on several.
    #[test]
    fn groups_give_the_brute_force_answer() {
        let mlp = crate::kernel::tests::real_mlp();
        let (rows, ids) = near_ties(5000, 4, 200, 23);
        let (mut store, mut boxes) = MemoryLeaves::build(&ids, &rows, 47, &GraphParams { epsilon: f32::INFINITY, max_degree: MAX_DEGREE, ..Default::default() });
        // Deletes: every third leaf loses its rows at odd slots; its box stays.
        for leaf in store.leaves.iter_mut().step_by(3) {
            let mut kept = LeafRows::default();
            for r in (0..leaf.keys.len()).step_by(2) {
                kept.push(leaf.embeddings[r], leaf.keys[r], leaf.neighbours(r));
            }
            *leaf = kept;
        }
        // Inserts: new rows (copies of rows at random places, moved a little) in leaves of
        // 40 in arrival order, without graph refs.
        let mut r = crate::graph::SplitMix64(17);
        let new: Vec<(Embedding, i64)> = (0..700).map(|i| {
            let e = rows[r.below(rows.len())];
            (Embedding(std::array::from_fn(|d| e.0[d] + 0.01 * ((i + d) % 5) as f32)), 20_000 + i as i64)
        }).collect();
        for chunk in new.chunks(40) {
            let (lo, hi) = bounding_box(chunk.iter().map(|x| &x.0 .0));
            boxes.push((Embedding(lo), Embedding(hi)));
            let mut leaf = LeafRows::default();
            chunk.iter().for_each(|x| leaf.push(x.0, x.1, &[]));
            store.leaves.push(leaf);
        }
        let live_ids: Vec<i64> = store.leaves.iter().flat_map(|l| l.keys.iter().copied()).collect();
        let live_rows: Vec<Embedding> = store.leaves.iter().flat_map(|l| l.embeddings.iter().copied()).collect();
        let (mut pruned_by_groups, mut queries) = (0u64, 0);
        for qi in 0..120usize {
            let base = if qi % 4 == 3 { new[qi * 5 % new.len()].0 } else { live_rows[qi * 977 % live_rows.len()] };
            let q = Embedding(std::array::from_fn(|d| base.0[d] + 0.004 * ((qi + d) % 3) as f32));
            let pq = mlp.prepare(&q);
            let k = [1usize, 10, 200, 50][qi % 4];
            let want = brute_force(&pq, &live_ids, &live_rows, k + 60);
            // (With `descend` off: the paper's expansion and random samples after the first.)
            for (fanout, threads, descend) in [(1usize, 1usize, true), (GROUP_FANOUT, 1, true), (GROUP_FANOUT, 2, true), (8, 1, true), (64, 1, true), (GROUP_FANOUT, 1, false), (GROUP_FANOUT, 2, false)] {
                let mut s = search(&mlp, &q, &boxes, SearchParams { k, group_fanout: fanout, descend, ..Default::default() });
                s.set_threads(threads);
                s.run(&mut store, &pq);
                for (i, w) in want.iter().enumerate() {
                    let got = s.next(&mut store, &pq).map(|(key, sim)| (key, sim.to_bits()));
                    assert_eq!(got, Some((w.id, w.similarity.to_bits())), "query {qi}, k {k}, fan-out {fanout}, {threads} threads, descend {descend}, rank {i}");
                }
                let st = s.stats();
                assert_eq!(st.groups_total == 0, fanout == 1, "{st:?}");
                assert!(st.groups_bounded <= st.bounds_computed && st.groups_pruned <= st.groups_bounded, "{st:?}");
                pruned_by_groups += st.groups_pruned;
            }
            queries += 1;
        }
        assert_eq!(queries, 120);
        // The groups did prune (else this would test nothing of them).
        assert!(pruned_by_groups > 0);
    }

    #[test]
    fn every_row_comes_out_once() {
        let (mlp, _ids, rows, mut store, boxes) = setup(500, 20);
        let q = rows[17];
        let pq = mlp.prepare(&q);
        let mut s = search(&mlp, &q, &boxes, SearchParams { k: 10, ..Default::default() });
        s.set_threads(1); // the paper's order, whose deferral this checks
        s.run(&mut store, &pq);
        let mut got = Vec::new();
        while let Some((key, _)) = s.next(&mut store, &pq) {
            got.push(key);
        }
        got.sort();
        got.dedup();
        assert_eq!(got.len(), rows.len());
        // Deferred leaves were scored again to return their low rows.
        let st = s.stats();
        assert!(st.leaves_rescored > 0, "{st:?}");
        assert!(st.rows_scored >= rows.len() as u64);
    }

    #[test]
    fn budget_stops_early_and_still_returns_every_row() {
        let (mlp, _ids, rows, mut store, boxes) = setup(2000, 40);
        let q = rows[3];
        let pq = mlp.prepare(&q);
        let mut s = search(&mlp, &q, &boxes, SearchParams { k: 10, budget: Budget::evaluations(400), ..Default::default() });
        s.run(&mut store, &pq);
        assert!(s.stats().budget_stopped);
        assert!(s.stats().rows_scored < 500, "scored {}", s.stats().rows_scored);
        let mut n = 0;
        while s.next(&mut store, &pq).is_some() {
            n += 1;
        }
        assert_eq!(n, rows.len());
    }

    /// Records the order leaves are read in.
    struct Recording<'a>(&'a mut MemoryLeaves, Vec<usize>);

    impl LeafStore for Recording<'_> {
        fn read_leaf(&mut self, leaf: usize, out: &mut LeafRows) {
            self.1.push(leaf);
            self.0.read_leaf(leaf, out)
        }
        fn leaf_of(&self, r: u32) -> Option<usize> {
            self.0.leaf_of(r)
        }
    }

    #[test]
    fn anytime_by_box_distance_takes_the_nearest_boxes_first_and_bounds_little() {
        let (mlp, ids, rows, mut store, boxes) = setup(6000, 40);
        let q = rows[777];
        let pq = mlp.prepare(&q);
        let by = |store: &mut MemoryLeaves, order, budget| {
            let mut s = search(&mlp, &q, &boxes, SearchParams { k: 20, budget, anytime_order: order, ..Default::default() });
            let mut rec = Recording(store, Vec::new());
            s.run(&mut rec, &pq);
            (s.stats(), rec.1, s)
        };
        let (bst, _, _) = by(&mut store, AnytimeOrder::Bounds, Budget::evaluations(1200));
        let (st, read, _) = by(&mut store, AnytimeOrder::BoxDistance, Budget::evaluations(1200));
        assert!(st.budget_stopped && st.rows_scored >= 1200 && st.rows_scored < 1240, "{st:?}");
        assert!(st.leaves_pruned == 0, "{st:?}");
        // No random sample first and no bound at all in phase 1; the descent by bound
        // computes many.
        assert_eq!(st.bounds_computed, 0, "{st:?}");
        assert!(bst.bounds_computed > 0, "{bst:?}");
        // Leaves come nearest first by their key (box and centre, on the grid over every
        // leaf's box), from the first; the groups' keys bound them, up to rounding.
        let (lo, hi): (Vec<f32>, Vec<f32>) = (boxes.iter().flat_map(|b| b.0 .0).collect(), boxes.iter().flat_map(|b| b.1 .0).collect());
        let coarse = CoarseBoxes::new(&lo, &hi, &bounding_box(boxes.iter().flat_map(|b| [&b.0 .0, &b.1 .0])));
        let cq = coarse.query(&q.0);
        let d: Vec<f32> = read.iter().map(|&l| coarse_centred_distance(&cq, coarse.unit(l), CENTRE_WEIGHT)).collect();
        assert!(d.windows(2).all(|w| w[0] <= w[1] * (1.0 + 1e-5)), "{d:?}");
        // Weight 0 takes them by box distance alone.
        let mut s0 = search(&mlp, &q, &boxes, SearchParams { k: 20, budget: Budget::evaluations(1200), anytime_order: AnytimeOrder::BoxDistance, centre_weight: 0.0, ..Default::default() });
        let mut rec = Recording(&mut store, Vec::new());
        s0.run(&mut rec, &pq);
        let d0: Vec<f32> = rec.1.iter().map(|&l| coarse_squared_distance(&cq, coarse.unit(l))).collect();
        assert!(d0.windows(2).all(|w| w[0] <= w[1] * (1.0 + 1e-5)), "{d0:?}");
        assert_ne!(rec.1, read);
        // The nearest boxes hold the query's own row.
        assert!(read.iter().any(|&l| boxes[l].0 .0.iter().zip(&q.0).all(|(lo, x)| lo <= x) && boxes[l].1 .0.iter().zip(&q.0).all(|(hi, x)| hi >= x)));
        // A budget covering every row scores every leaf: the exact answer, in order.
        let (st, _, mut s) = by(&mut store, AnytimeOrder::BoxDistance, Budget::evaluations(rows.len() as u64 + 1));
        assert_eq!(st.rows_scored, rows.len() as u64, "{st:?}");
        for w in brute_force(&pq, &ids, &rows, 20) {
            assert_eq!(s.next(&mut store, &pq).map(|r| r.0), Some(w.id));
        }
        // Auto takes box distance for a monotone head, bounds for another.
        let mono = synthetic::monotone_mlp(4, 64, 32);
        assert!(mono.weights().is_monotone() && !mlp.weights().is_monotone());
        for (m, want_distance) in [(&mono, true), (&mlp, false)] {
            let mut s = search(m, &q, &boxes, SearchParams { k: 20, budget: Budget::evaluations(1200), anytime_order: AnytimeOrder::Auto, ..Default::default() });
            s.run(&mut store, &m.prepare(&q));
            assert_eq!(s.order_key.is_some(), want_distance);
        }
        // Exact searches ignore it: bounds, pruning, the same answer.
        let mut s = search(&mlp, &q, &boxes, SearchParams { k: 20, anytime_order: AnytimeOrder::BoxDistance, ..Default::default() });
        s.run(&mut store, &pq);
        assert!(s.stats().bounds_computed > 0 && !s.stats().budget_stopped);
        for w in brute_force(&pq, &ids, &rows, 20) {
            assert_eq!(s.next(&mut store, &pq).map(|r| r.0), Some(w.id));
        }
    }

    /// The distance gate ([`DistanceGate`]): a descent by distance scores with the
    /// similarity only rows among the nearest read, rows it held back still come out (each
    /// once) when pulled, and a budget covering every row stays exact.
    #[test]
    fn distance_gate_scores_the_nearest_rows_and_loses_none() {
        let mono = synthetic::monotone_mlp(4, 64, 32);
        let rows = synthetic::robot_log(6000, 9);
        let ids: Vec<i64> = (0..rows.len() as i64).map(|i| (i * 7919) % 6007).collect();
        let (mut store, boxes) = MemoryLeaves::build(&ids, &rows, 40, &GraphParams { epsilon: f32::INFINITY, max_degree: MAX_DEGREE, ..Default::default() });
        let k = 20;
        for qi in [5usize, 777, 4321] {
            let q = Embedding(std::array::from_fn(|d| rows[qi].0[d] + 0.003 * (d % 5) as f32));
            let pq = mono.prepare(&q);
            let want = brute_force(&pq, &ids, &rows, rows.len());
            let run = |store: &mut MemoryLeaves, gate: usize, budget: Budget| {
                let mut s = search(&mono, &q, &boxes, SearchParams { k, budget, anytime_order: AnytimeOrder::Auto, distance_gate: gate, ..Default::default() });
                s.run(store, &pq);
                let st = s.stats();
                let all: Vec<(i64, f32)> = std::iter::from_fn(|| s.next(store, &pq)).collect();
                (st, all)
            };
            let budget = Budget::evaluations(2000);
            let (open, open_rows) = run(&mut store, usize::MAX, budget);
            let (gated, gated_rows) = run(&mut store, 0, budget);
            assert_eq!(gated.rows_scored, open.rows_scored, "the same leaves read");
            // Of ~2,000 rows read, only the gate's 2·k = 40 nearest so far (and any nearer
            // found later) are scored; without it every row the cascade cannot rule out.
            assert_eq!(open.rows_held, 0);
            assert!(gated.rows_held > gated.rows_scored / 2, "{gated:?}");
            assert!(gated.rows_exact + gated.rows_held <= gated.rows_scored, "{gated:?}");
            // Held-back rows come out too: every row once, whatever the gate did.
            for got in [&open_rows, &gated_rows] {
                let mut keys: Vec<i64> = got.iter().map(|r| r.0).collect();
                keys.sort_unstable();
                let mut all = ids.clone();
                all.sort_unstable();
                assert_eq!(keys, all);
            }
            // The first k: the gate's nearest rows hold the query's best under this head.
            let truth: std::collections::HashSet<i64> = want[..k].iter().map(|w| w.id).collect();
            let hits = |got: &[(i64, f32)]| got[..k].iter().filter(|r| truth.contains(&r.0)).count();
            assert!(hits(&gated_rows) + 1 >= hits(&open_rows), "gated {} against {} of {k}", hits(&gated_rows), hits(&open_rows));
            // A budget covering every row: exact, in order, bits and all.
            let (st, exact) = run(&mut store, 0, Budget::evaluations(rows.len() as u64 + 1));
            assert!(!st.budget_stopped);
            for (got, w) in exact.iter().zip(&want) {
                assert_eq!((got.0, got.1.to_bits()), (w.id, w.similarity.to_bits()));
            }
        }
    }

    #[test]
    fn graph_expansion_runs_and_pruning_is_safe_on_a_distance_like_model() {
        // A model whose bounds are tight prunes leaves; the answer stays exact, whether the
        // search descends by bound after its first sample (no expansion) or runs the paper's
        // expansion, exact or with a budget that covers every row.
        let mlp = synthetic::distance_mlp(4);
        let rows = synthetic::robot_log(4000, 2);
        let ids: Vec<i64> = (0..rows.len() as i64).collect();
        let (mut store, boxes) = MemoryLeaves::build(&ids, &rows, 32, &GraphParams { epsilon: f32::INFINITY, max_degree: MAX_DEGREE, ..Default::default() });
        let q = rows[1234];
        let pq = mlp.prepare(&q);
        let want = brute_force(&pq, &ids, &rows, 50);
        for (budget, descend) in [(Budget::EXACT, true), (Budget::EXACT, false), (Budget::evaluations(2 * rows.len() as u64), false)] {
            let mut s = search(&mlp, &q, &boxes, SearchParams { k: 50, budget, descend, ..Default::default() });
            s.set_threads(1); // the paper's order, one leaf at a time (a batch takes all 125)
            s.run(&mut store, &pq);
            let st = s.stats();
            assert_eq!(st.leaves_expanded > 0, !descend, "{st:?}");
            assert!(st.leaves_pruned > 0, "{st:?}");
            assert!(!st.bounds_abandoned, "{st:?}");
            assert!(!st.budget_stopped, "{st:?}");
            for w in &want {
                assert_eq!(s.next(&mut store, &pq).map(|r| r.0), Some(w.id));
            }
        }
    }

    #[test]
    fn loose_bounds_are_abandoned_and_the_answer_stays_exact() {
        // Bounds that never prune: bounding stops early, every leaf is scored.
        let (mlp, ids, rows, mut store, _boxes) = setup(12000, 40);
        let q = rows[99];
        let pq = mlp.prepare(&q);
        let mut s = PagedSearch::new(store.leaves.len(), Box::new(|_, _, out: &mut [f32]| out.fill(1.0)), SearchParams { k: 20, ..Default::default() });
        s.set_threads(1);
        s.run(&mut store, &pq);
        let st = s.stats();
        assert!(st.bounds_abandoned, "{st:?}");
        // Leaves' bounds stop early (after 128 checks, each with its sibling's: at most 256
        // of the 300); groups' cost at most one bound each.
        assert!(st.bounds_computed - st.groups_bounded <= 2 * 129, "{st:?}");
        assert!(st.groups_bounded <= st.groups_total, "{st:?}");
        for w in brute_force(&pq, &ids, &rows, 20) {
            assert_eq!(s.next(&mut store, &pq).map(|r| r.0), Some(w.id));
        }
    }

}
