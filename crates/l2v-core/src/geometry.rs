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

/// An orthonormal basis of embedding space, one axis a row: the rows' principal axes by
/// decreasing variance ([`Axes::principal`]), or the identity. Leaves are split along these
/// axes and their boxes in it key the anytime descent by distance: a rotation keeps every
/// distance, and the shipped model's embeddings put 79 % of their variance on 10 principal
/// axes against 44 % on the 10 widest coordinates (41,277 real scans under v8, a throwaway
/// numpy count, not repo output), so the ~15 splits down to a leaf of 1M rows cut the
/// directions that matter and its box there is tight where a box over coordinates is not.
#[derive(Debug, Clone, PartialEq)]
pub struct Axes(pub [[f32; DIM]; DIM]);

impl Axes {
    pub fn identity() -> Axes {
        Axes(std::array::from_fn(|i| std::array::from_fn(|j| if i == j { 1.0 } else { 0.0 })))
    }

    pub fn is_identity(&self) -> bool {
        *self == Axes::identity()
    }

    /// The principal axes of `rows` (up to 65,536 of them, evenly spaced, are used): the
    /// eigenvectors of their covariance (Jacobi's method, in f64), by decreasing eigenvalue,
    /// each signed so its largest component is positive (deterministic for the same rows).
    /// Fewer than two rows: the identity.
    pub fn principal<T>(rows: &[T], emb: impl Fn(&T) -> &[f32; DIM]) -> Axes {
        if rows.len() < 2 {
            return Axes::identity();
        }
        let step = rows.len().div_ceil(1 << 16);
        let n = rows.len().div_ceil(step) as f64;
        let mut mean = [0f64; DIM];
        for r in rows.iter().step_by(step) {
            for (m, x) in mean.iter_mut().zip(emb(r)) {
                *m += *x as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut cov = [[0f64; DIM]; DIM];
        for r in rows.iter().step_by(step) {
            let c: [f64; DIM] = std::array::from_fn(|d| emb(r)[d] as f64 - mean[d]);
            for i in 0..DIM {
                for j in i..DIM {
                    cov[i][j] += c[i] * c[j];
                }
            }
        }
        for i in 0..DIM {
            for j in 0..i {
                cov[i][j] = cov[j][i];
            }
        }
        let (values, vectors) = symmetric_eigen(cov);
        let mut order: Vec<usize> = (0..DIM).collect();
        order.sort_by(|&a, &b| values[b].total_cmp(&values[a]).then(a.cmp(&b)));
        Axes(std::array::from_fn(|i| {
            let v: [f64; DIM] = std::array::from_fn(|d| vectors[d][order[i]]);
            let big = (0..DIM).max_by(|&a, &b| v[a].abs().total_cmp(&v[b].abs()).then(b.cmp(&a))).unwrap_or(0);
            let sign = if v[big] < 0.0 { -1.0 } else { 1.0 };
            std::array::from_fn(|d| (sign * v[d]) as f32)
        }))
    }

    /// `x` in these axes (coordinate `i` = axis `i` · `x`, summed in 8 lanes).
    pub fn apply(&self, x: &[f32; DIM]) -> [f32; DIM] {
        std::array::from_fn(|i| {
            let a = &self.0[i];
            let mut acc = [0f32; 8];
            for c in 0..DIM / 8 {
                for l in 0..8 {
                    acc[l] += a[c * 8 + l] * x[c * 8 + l];
                }
            }
            (acc[0] + acc[4]) + (acc[1] + acc[5]) + (acc[2] + acc[6]) + (acc[3] + acc[7])
        })
    }
}

/// Eigenvalues and eigenvectors (columns) of the symmetric `a`: cyclic Jacobi rotations until
/// the off-diagonal part vanishes (32 × 32: microseconds).
fn symmetric_eigen(mut a: [[f64; DIM]; DIM]) -> ([f64; DIM], [[f64; DIM]; DIM]) {
    let mut v: [[f64; DIM]; DIM] = std::array::from_fn(|i| std::array::from_fn(|j| if i == j { 1.0 } else { 0.0 }));
    let scale: f64 = (0..DIM).map(|i| a[i][i].abs()).sum::<f64>().max(f64::MIN_POSITIVE);
    for _sweep in 0..100 {
        let off: f64 = (0..DIM).flat_map(|p| (p + 1..DIM).map(move |q| (p, q))).map(|(p, q)| a[p][q] * a[p][q]).sum();
        if off.sqrt() <= 1e-15 * scale {
            break;
        }
        for p in 0..DIM {
            for q in p + 1..DIM {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for row in a.iter_mut() {
                    let (kp, kq) = (row[p], row[q]);
                    row[p] = c * kp - s * kq;
                    row[q] = s * kp + c * kq;
                }
                for k in 0..DIM {
                    let (pk, qk) = (a[p][k], a[q][k]);
                    a[p][k] = c * pk - s * qk;
                    a[q][k] = s * pk + c * qk;
                }
                for row in v.iter_mut() {
                    let (kp, kq) = (row[p], row[q]);
                    row[p] = c * kp - s * kq;
                    row[q] = s * kp + c * kq;
                }
            }
        }
    }
    (std::array::from_fn(|i| a[i][i]), v)
}

/// Orders `rows` so that consecutive runs of `leaf` rows have tight boxes in `axes`: split on
/// the widest of its coordinates at a multiple of `leaf` rows near the median, recursively.
/// Returns each leaf's box in `axes` (low, high).
pub fn order_into_leaves<T: Copy>(rows: &mut [T], leaf: usize, axes: &Axes, emb: fn(&T) -> &[f32; DIM]) -> Vec<([f32; DIM], [f32; DIM])> {
    let leaf = leaf.max(1);
    // The rows in `axes` with their places (132 bytes a row while building).
    let mut at: Vec<([f32; DIM], u32)> = rows.iter().enumerate().map(|(i, r)| (axes.apply(emb(r)), i as u32)).collect();
    split_into_leaves(&mut at, leaf);
    let boxes = at.chunks(leaf).map(|c| bounding_box(c.iter().map(|r| &r.0))).collect();
    let mut order: Vec<u32> = at.into_iter().map(|r| r.1).collect();
    permute(rows, &mut order);
    boxes
}

fn split_into_leaves(rows: &mut [([f32; DIM], u32)], leaf: usize) {
    if rows.len() <= leaf {
        return;
    }
    let (lo, hi) = bounding_box(rows.iter().map(|r| &r.0));
    let dim = (0..DIM).max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b]))).unwrap_or(0);
    let split = (rows.len().div_ceil(leaf) / 2) * leaf;
    rows.select_nth_unstable_by(split, |a, b| a.0[dim].total_cmp(&b.0[dim]).then(a.1.cmp(&b.1)));
    let (left, right) = rows.split_at_mut(split);
    split_into_leaves(left, leaf);
    split_into_leaves(right, leaf);
}

/// `rows[i] = old rows[order[i]]`, in place (cycle by cycle; `order` is used up).
fn permute<T: Copy>(rows: &mut [T], order: &mut [u32]) {
    for start in 0..rows.len() {
        if order[start] == u32::MAX {
            continue;
        }
        let first = rows[start];
        let mut i = start;
        loop {
            let src = order[i] as usize;
            order[i] = u32::MAX;
            if src == start {
                rows[i] = first;
                break;
            }
            rows[i] = rows[src];
            i = src;
        }
    }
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
    /// The axes the boxes are taken in (None: the embedding's coordinates).
    axes: Option<Box<Axes>>,
    origin: [f32; DIM],
    step: [f32; DIM],
    codes: Vec<u8>,
    /// Per group (unit `leaves + j`, [`Self::add_group_centres`]): the box of its leaves'
    /// centres on the same grid, rounded outward, `DIM` lows then `DIM` highs.
    centres: Vec<u8>,
    leaves: usize,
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
        CoarseBoxes { axes: None, origin, step, codes, centres: Vec::new(), leaves: 0 }
    }

    /// The same for boxes taken in `axes` (a query is turned into them first).
    pub fn in_axes(axes: Axes, lo: &[f32], hi: &[f32], frame: &([f32; DIM], [f32; DIM])) -> CoarseBoxes {
        let axes = (!axes.is_identity()).then(|| Box::new(axes));
        CoarseBoxes { axes, ..CoarseBoxes::new(lo, hi, frame) }
    }

    /// Gives each group the box of its leaves' centres ([`coarse_group_distance`]): units
    /// `0..leaves` are leaves, each later unit `u` a group of the units `children(u)`, all
    /// below `u`.
    pub fn add_group_centres(&mut self, leaves: usize, children: impl Fn(usize) -> std::ops::Range<usize>) {
        let units = self.codes.len() / (2 * DIM);
        self.leaves = leaves;
        self.centres = Vec::with_capacity((units - leaves) * 2 * DIM);
        for u in leaves..units {
            let (mut lo, mut hi) = ([u8::MAX; DIM], [0u8; DIM]);
            for c in children(u) {
                let r = self.centre_range(c);
                for d in 0..DIM {
                    lo[d] = lo[d].min(r[d]);
                    hi[d] = hi[d].max(r[DIM + d]);
                }
            }
            self.centres.extend_from_slice(&lo);
            self.centres.extend_from_slice(&hi);
        }
    }

    /// Unit `c`'s range of centres (`DIM` lows then highs): a leaf's is its centre, half the
    /// sum of its codes, floor and ceil; a group's is kept (it comes before its parent).
    fn centre_range(&self, c: usize) -> [u8; 2 * DIM] {
        if c >= self.leaves {
            return *self.group_centres(c);
        }
        let b = self.unit(c);
        std::array::from_fn(|i| {
            let s = b[i % DIM] as u16 + b[DIM + i % DIM] as u16;
            if i < DIM { (s / 2) as u8 } else { s.div_ceil(2) as u8 }
        })
    }

    /// Group `u`'s box of its leaves' centres (after [`Self::add_group_centres`]).
    pub fn group_centres(&self, u: usize) -> &[u8; 2 * DIM] {
        let j = u - self.leaves;
        self.centres[j * 2 * DIM..(j + 1) * 2 * DIM].try_into().expect("2·DIM codes a group")
    }

    /// The query in grid units and the squared step per dimension, for
    /// [`coarse_squared_distance`].
    pub fn query(&self, q: &[f32; DIM]) -> CoarseQuery {
        let q = self.axes.as_ref().map_or(*q, |a| a.apply(q));
        CoarseQuery { at: std::array::from_fn(|d| (q[d] - self.origin[d]) / self.step[d]), step2: self.step.map(|s| s * s) }
    }

    /// Unit `i`'s codes.
    pub fn unit(&self, i: usize) -> &[u8; 2 * DIM] {
        self.codes[i * 2 * DIM..(i + 1) * 2 * DIM].try_into().expect("2·DIM codes a unit")
    }

    pub fn heap_bytes(&self) -> usize {
        self.codes.capacity() + self.centres.capacity() + self.axes.as_ref().map_or(0, |_| std::mem::size_of::<Axes>())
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

vectorised!(
    /// The descent key of a leaf's coarse box: its squared distance to the query
    /// ([`coarse_squared_distance`]) plus `w` times the squared distance from the query to
    /// the box's centre. In 32 dimensions a leaf's box spans the query in most of them, so
    /// many boxes lie about as near; the centre tells where their rows are. A group's key
    /// ([`coarse_group_distance`]) is at most its leaves'.
    pub fn coarse_centred_distance(q: &CoarseQuery, codes: &[u8; 2 * DIM], w: f32) -> f32 = coarse_centred_distance_portable
);

vectorised!(
    /// A group's key for a descent by [`coarse_centred_distance`]: per dimension, its box's
    /// gap to the query plus `w` times the gap of the box of its leaves' centres (`centres`,
    /// [`CoarseBoxes::group_centres`]). Each of its leaves' boxes lies in its box and each
    /// centre in that box, so for `w ≥ 0` it is at most every one of its leaves' keys: a
    /// best-first descent still meets leaves in the order of their keys, and the centres'
    /// box is far tighter than the group's (which bounds the centres too: `1 + w` times the
    /// box distance), so it opens fewer groups on the way.
    pub fn coarse_group_distance(q: &CoarseQuery, codes: &[u8; 2 * DIM], centres: &[u8; 2 * DIM], w: f32) -> f32 = coarse_group_distance_portable
);

/// `Σ_d term(d) · step²_d` in 8 lanes, the one summation order of the coarse keys (a group's
/// key is at most its leaves' because each term is, summed alike).
#[inline(always)]
fn coarse_sum(q: &CoarseQuery, term: impl Fn(usize) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    for c in 0..DIM / 8 {
        for l in 0..8 {
            let d = c * 8 + l;
            acc[l] += term(d) * q.step2[d];
        }
    }
    acc.iter().sum()
}

/// The query's gap to the code range `[lo, hi]` in dimension `d` (0 inside).
#[inline(always)]
fn coarse_gap(q: &CoarseQuery, d: usize, lo: u8, hi: u8) -> f32 {
    (lo as f32 - q.at[d]).max(q.at[d] - hi as f32).max(0.0)
}

#[inline(always)]
fn coarse_group_distance_portable(q: &CoarseQuery, codes: &[u8; 2 * DIM], centres: &[u8; 2 * DIM], w: f32) -> f32 {
    coarse_sum(q, |d| {
        let (x, y) = (coarse_gap(q, d, codes[d], codes[DIM + d]), coarse_gap(q, d, centres[d], centres[DIM + d]));
        x * x + w * (y * y)
    })
}

#[inline(always)]
fn coarse_centred_distance_portable(q: &CoarseQuery, codes: &[u8; 2 * DIM], w: f32) -> f32 {
    coarse_sum(q, |d| {
        let x = coarse_gap(q, d, codes[d], codes[DIM + d]);
        let m = 0.5 * (codes[d] as f32 + codes[DIM + d] as f32) - q.at[d];
        x * x + w * (m * m)
    })
}

#[inline(always)]
fn coarse_squared_distance_portable(q: &CoarseQuery, codes: &[u8; 2 * DIM]) -> f32 {
    coarse_sum(q, |d| {
        let x = coarse_gap(q, d, codes[d], codes[DIM + d]);
        x * x
    })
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
    fn a_groups_key_is_at_most_its_leaves_keys() {
        let mut r = crate::graph::SplitMix64(17);
        let v = |r: &mut crate::graph::SplitMix64| std::array::from_fn::<f32, DIM, _>(|_| (r.below(2001) as f32 - 1000.0) * 1e-3);
        // 64 leaves, groups of 4 consecutive units level by level up to one root (as
        // `paged::Groups` lays them out), each group's box the union of its children's.
        let (mut lo, mut hi) = (Vec::new(), Vec::new());
        for _ in 0..64 {
            let (a, b) = (v(&mut r), v(&mut r));
            lo.extend((0..DIM).map(|d| a[d].min(b[d])));
            hi.extend((0..DIM).map(|d| a[d].max(b[d])));
        }
        let mut children = Vec::new();
        let (mut level, mut next) = (0..64usize, 64usize);
        while level.len() > 1 {
            let start = next;
            for c in level.clone().step_by(4) {
                let kids = c..(c + 4).min(level.end);
                for d in 0..DIM {
                    lo.push(kids.clone().map(|k| lo[k * DIM + d]).fold(f32::INFINITY, f32::min));
                    hi.push(kids.clone().map(|k| hi[k * DIM + d]).fold(f32::NEG_INFINITY, f32::max));
                }
                children.push(kids);
                next += 1;
            }
            level = start..next;
        }
        let frame = bounding_box(lo.chunks_exact(DIM).chain(hi.chunks_exact(DIM)).map(|c| <&[f32; DIM]>::try_from(c).unwrap()));
        let mut coarse = CoarseBoxes::new(&lo, &hi, &frame);
        coarse.add_group_centres(64, |u| children[u - 64].clone());
        let under = |u: usize| -> Vec<usize> {
            let mut stack = vec![u];
            let mut out = Vec::new();
            while let Some(x) = stack.pop() {
                if x < 64 { out.push(x) } else { stack.extend(children[x - 64].clone()) }
            }
            out
        };
        for _ in 0..50 {
            let q = v(&mut r);
            let cq = coarse.query(&q);
            for w in [0.0f32, 0.5, 2.0] {
                for g in 64..next {
                    let gk = coarse_group_distance(&cq, coarse.unit(g), coarse.group_centres(g), w);
                    assert_eq!(gk.to_bits(), coarse_group_distance_portable(&cq, coarse.unit(g), coarse.group_centres(g), w).to_bits());
                    // Tighter than the group's box alone, which bounds the centres too.
                    assert!(gk >= coarse_squared_distance(&cq, coarse.unit(g)) * (1.0 - 1e-6));
                    for l in under(g) {
                        let key = coarse_centred_distance(&cq, coarse.unit(l), w);
                        assert_eq!(key.to_bits(), coarse_centred_distance_portable(&cq, coarse.unit(l), w).to_bits());
                        assert!(gk <= key, "w {w}: group {g} {gk} > leaf {l} {key}");
                    }
                }
                // Weight 0: a leaf's key is its box distance (up to summation order).
                let (k0, m) = (coarse_centred_distance(&cq, coarse.unit(3), 0.0), coarse_squared_distance(&cq, coarse.unit(3)));
                assert!((k0 - m).abs() <= 1e-5 * m + 1e-9, "{k0} vs {m}");
            }
        }
    }

    #[test]
    fn principal_axes_are_orthonormal_by_decreasing_variance() {
        // Rows stretched along a known direction, then less along a second one.
        let mut r = crate::graph::SplitMix64(11);
        let u: [f32; DIM] = std::array::from_fn(|d| if d < 4 { 0.5 } else { 0.0 });
        let w: [f32; DIM] = std::array::from_fn(|d| match d { 10 => 0.6, 11 => -0.8, _ => 0.0 });
        let rows: Vec<[f32; DIM]> = (0..3000).map(|_| {
            let (a, b) = (r.unit() as f32 * 20.0 - 10.0, r.unit() as f32 * 6.0 - 3.0);
            std::array::from_fn(|d| a * u[d] + b * w[d] + (r.unit() as f32 - 0.5) * 0.1)
        }).collect();
        let axes = Axes::principal(&rows, |x| x);
        for i in 0..DIM {
            for j in 0..DIM {
                let dot: f32 = (0..DIM).map(|d| axes.0[i][d] * axes.0[j][d]).sum();
                assert!((dot - if i == j { 1.0 } else { 0.0 }).abs() < 1e-4, "axes {i}·{j} = {dot}");
            }
        }
        let first: f32 = (0..DIM).map(|d| axes.0[0][d] * u[d]).sum();
        let second: f32 = (0..DIM).map(|d| axes.0[1][d] * w[d]).sum();
        assert!(first > 0.999 && second.abs() > 0.999, "{first} {second}");
        let var = |i: usize| -> f64 { rows.iter().map(|x| (axes.apply(x)[i] as f64).powi(2)).sum::<f64>() };
        for i in 1..DIM {
            assert!(var(i) <= var(i - 1) * 1.05 + 1e-3, "axis {i}");
        }
        // Distances are kept, and the identity is the identity.
        let (a, b) = (axes.apply(&rows[0]), axes.apply(&rows[1]));
        let d2 = |x: &[f32; DIM], y: &[f32; DIM]| -> f32 { (0..DIM).map(|d| (x[d] - y[d]).powi(2)).sum() };
        assert!((d2(&a, &b) - d2(&rows[0], &rows[1])).abs() < 1e-3 * d2(&rows[0], &rows[1]).max(1.0));
        assert_eq!(Axes::identity().apply(&rows[5]), rows[5]);
        assert!(Axes::principal(&rows[..1], |x| x).is_identity());
    }

    #[test]
    fn leaves_keep_every_row_and_their_boxes_in_the_axes_hold_them() {
        let mut r = crate::graph::SplitMix64(12);
        let rows: Vec<([f32; DIM], u32)> = (0..1000).map(|i| (std::array::from_fn(|_| r.unit() as f32 - 0.5), i)).collect();
        let axes = Axes::principal(&rows, |x| &x.0);
        let mut ordered = rows.clone();
        let boxes = order_into_leaves(&mut ordered, 47, &axes, |x| &x.0);
        assert_eq!(boxes.len(), 1000usize.div_ceil(47));
        let mut ids: Vec<u32> = ordered.iter().map(|x| x.1).collect();
        ids.sort();
        assert_eq!(ids, (0..1000).collect::<Vec<_>>());
        for (leaf, (lo, hi)) in ordered.chunks(47).zip(&boxes) {
            for x in leaf {
                assert_eq!(x.0, rows[x.1 as usize].0);
                let at = axes.apply(&x.0);
                assert!((0..DIM).all(|d| lo[d] <= at[d] && at[d] <= hi[d]));
            }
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
