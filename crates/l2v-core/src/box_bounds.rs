//! Certified upper bounds of the learned similarity over an axis-aligned box of rows, by
//! interval bound propagation (IBP) through the MLP. The `l2v` index keeps one box per leaf
//! page and expands leaves best bound first; a leaf whose bound is below the best row
//! already scored cannot hold a better row, so the search is exact.
//!
//! For a query `q` and a box `lo ≤ v ≤ hi` (centre `c`, radius `r`):
//! * layer 1 is exact per neuron: `W1q·q + b1 + W1v·c ± |W1v|·r`, then ReLU;
//! * layers 2 and 3 propagate the intervals the same way (`W·c' ± |W|·r'`), ReLU after 2;
//! * the sigmoid is monotone, so the bound of the logit gives the bound of the score.
//!
//! The bound is computed in f32 and every layer's interval is widened by a worst-case
//! estimate of the f32 rounding of both the scorer (`PreparedQuery::score_block`) and the
//! bound itself, so it holds for the f32 scores the database compares, not only for exact
//! arithmetic; the sigmoid is taken in f64 and rounded up.

use crate::embedding::{Embedding, DIM};
use crate::similarity::SimilarityMlp;
use ndarray::ArrayView2;

/// Relative slack per layer for f32 rounding: an f32 dot product of n terms is off by at
/// most about n·2⁻²⁴ of the sum of the absolute terms (n ≤ 128 here: 7.6e-6). The scorer
/// and this bound, both in f32, each make such an error; 4e-5 covers both (and the few
/// roundings of the interval ends) with a factor 2.5 to spare.
const EPS_REL: f32 = 4e-5;
/// Absolute slack for the f32 sigmoid (exp and the division, each within a few ulps of 1).
const EPS_SIGMOID: f64 = 1e-6;

/// A query prepared for bounding boxes of rows: plain f32 loops over row-major weights
/// (inner loops over output units, which vectorise), about the cost of scoring two rows.
pub struct BoxBounds {
    h1: usize,
    h2: usize,
    /// `W1q·q + b1` and its magnitude `|W1q|·|q| + |b1|`.
    base: Vec<f32>,
    base_mag: Vec<f32>,
    /// `[DIM][h1]`, its absolute values, and their column sums.
    w1: Vec<f32>,
    w1a: Vec<f32>,
    w1a_colsum: Vec<f32>,
    /// `[h1][h2]`, likewise.
    w2: Vec<f32>,
    w2a: Vec<f32>,
    w2a_colsum: Vec<f32>,
    b2: Vec<f32>,
    w3: Vec<f32>,
    b3: f32,
}

impl SimilarityMlp {
    /// Prepares `q` for [`BoxBounds::upper_bounds`].
    pub fn box_bounds(&self, q: &Embedding) -> BoxBounds {
        let w = self.weights();
        let (h1, h2) = (w.h1, w.h2);
        let w1q = self.w1q_t.as_slice().expect("standard layout");
        let mut base = w.b1.to_vec();
        let mut base_mag: Vec<f32> = w.b1.iter().map(|b| b.abs()).collect();
        for d in 0..DIM {
            for u in 0..h1 {
                base[u] += q.0[d] * w1q[d * h1 + u];
                base_mag[u] += (q.0[d] * w1q[d * h1 + u]).abs();
            }
        }
        let colsum = |a: &[f32], rows: usize, cols: usize| -> Vec<f32> {
            let mut s = vec![0f32; cols];
            for r in 0..rows {
                for c in 0..cols {
                    s[c] += a[r * cols + c];
                }
            }
            s
        };
        let w1a: Vec<f32> = w.w1v_t.iter().map(|x| x.abs()).collect();
        let w2a: Vec<f32> = w.w2_t.iter().map(|x| x.abs()).collect();
        BoxBounds {
            h1,
            h2,
            base,
            base_mag,
            w1a_colsum: colsum(&w1a, DIM, h1),
            w1: w.w1v_t.to_vec(),
            w1a,
            w2a_colsum: colsum(&w2a, h1, h2),
            w2: w.w2_t.to_vec(),
            w2a,
            b2: w.b2.to_vec(),
            w3: w.w3.to_vec(),
            b3: w.b3,
        }
    }
}

/// Centre and radius of `[lo, hi]`, the radius rounded up so that `[c − r, c + r] ⊇ [lo, hi]`
/// despite the rounding of `c`. A zero radius stays zero (then `lo = c = hi` exactly): a
/// subnormal one would make every later multiply-add slow.
fn centre_radius(lo: f32, hi: f32) -> (f32, f32) {
    let c = 0.5 * (lo + hi);
    let r = (hi - c).max(c - lo);
    (c, if r > 0.0 { r.next_up() } else { 0.0 })
}

/// `Σ_in c_in·W[in][out]` and `Σ_in r_in·|W|[in][out]` for every output unit.
#[inline(always)]
fn affine_interval(c: &[f32], r: &[f32], w: &[f32], wa: &[f32], outs: usize, mid: &mut [f32], rad: &mut [f32]) {
    for i in 0..c.len() {
        let (ci, ri) = (c[i], r[i]);
        let (wr, war) = (&w[i * outs..(i + 1) * outs], &wa[i * outs..(i + 1) * outs]);
        for o in 0..outs {
            mid[o] += ci * wr[o];
            rad[o] += ri * war[o];
        }
    }
}

impl BoxBounds {
    /// Upper bounds of the f32 similarity of any row in each box (`lo[i] ≤ v ≤ hi[i]`,
    /// both `n × DIM`).
    pub fn upper_bounds(&self, lo: ArrayView2<f32>, hi: ArrayView2<f32>) -> Vec<f32> {
        assert_eq!(lo.dim(), (lo.nrows(), DIM));
        assert_eq!(hi.dim(), lo.dim());
        // The same arithmetic in every case (no fused multiply-adds are formed), only wider
        // vectors where the machine has them.
        #[cfg(target_arch = "x86_64")]
        {
            if crate::similarity::has_avx512() {
                // SAFETY: the features were just detected.
                return unsafe { self.upper_bounds_avx512(lo, hi) };
            }
            if crate::similarity::has_avx2() {
                // SAFETY: the features were just detected.
                return unsafe { self.upper_bounds_avx2(lo, hi) };
            }
        }
        self.upper_bounds_with(lo, hi)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn upper_bounds_avx512(&self, lo: ArrayView2<f32>, hi: ArrayView2<f32>) -> Vec<f32> {
        self.upper_bounds_with(lo, hi)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn upper_bounds_avx2(&self, lo: ArrayView2<f32>, hi: ArrayView2<f32>) -> Vec<f32> {
        self.upper_bounds_with(lo, hi)
    }

    #[inline(always)]
    fn upper_bounds_with(&self, lo: ArrayView2<f32>, hi: ArrayView2<f32>) -> Vec<f32> {
        let n = lo.nrows();
        let (h1, h2) = (self.h1, self.h2);
        let (mut c1, mut r1) = ([0f32; DIM], [0f32; DIM]);
        let (mut mid1, mut rad1) = (vec![0f32; h1], vec![0f32; h1]);
        let (mut c2, mut r2) = (vec![0f32; h1], vec![0f32; h1]);
        let (mut mid2, mut rad2) = (vec![0f32; h2], vec![0f32; h2]);
        let mut out = Vec::with_capacity(n);
        for b in 0..n {
            let (l, h) = (lo.row(b), hi.row(b));
            let mut maxabs = 0f32;
            for d in 0..DIM {
                (c1[d], r1[d]) = centre_radius(l[d], h[d]);
                maxabs = maxabs.max(l[d].abs()).max(h[d].abs());
            }
            // Layer 1: exact interval per unit, plus rounding slack, through ReLU.
            mid1.copy_from_slice(&self.base);
            rad1.iter_mut().for_each(|x| *x = 0.0);
            affine_interval(&c1, &r1, &self.w1, &self.w1a, h1, &mut mid1, &mut rad1);
            let mut umax = 0f32;
            for u in 0..h1 {
                let s = EPS_REL * (maxabs * self.w1a_colsum[u] + self.base_mag[u]);
                let (a, z) = ((mid1[u] - rad1[u] - s).max(0.0), (mid1[u] + rad1[u] + s).max(0.0));
                (c2[u], r2[u]) = centre_radius(a, z);
                umax = umax.max(z);
            }
            // Layer 2.
            mid2.copy_from_slice(&self.b2);
            rad2.iter_mut().for_each(|x| *x = 0.0);
            affine_interval(&c2, &r2, &self.w2, &self.w2a, h2, &mut mid2, &mut rad2);
            // Layer 3 (one output): the upper end of the logit, then the monotone sigmoid.
            let (mut z, mut mag) = (self.b3, self.b3.abs());
            for j in 0..h2 {
                let s = EPS_REL * (umax * self.w2a_colsum[j] + self.b2[j].abs());
                let (a, u) = ((mid2[j] - rad2[j] - s).max(0.0), (mid2[j] + rad2[j] + s).max(0.0));
                let w = self.w3[j];
                z += if w >= 0.0 { w * u } else { w * a };
                mag += w.abs() * u;
            }
            let z = (z + EPS_REL * mag) as f64;
            let s = (1.0 / (1.0 + (-z).exp()) + EPS_SIGMOID).min(1.0);
            let f = s as f32;
            out.push(if (f as f64) < s { f.next_up() } else { f });
        }
        out
    }

    pub fn upper_bound(&self, lo: &Embedding, hi: &Embedding) -> f32 {
        let l = ArrayView2::from_shape((1, DIM), &lo.0[..]).expect("1×DIM");
        let h = ArrayView2::from_shape((1, DIM), &hi.0[..]).expect("1×DIM");
        self.upper_bounds(l, h)[0]
    }
}

#[cfg(test)]
mod tests {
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
        let mut rng = Rng(seed);
        let mut w = |o: usize, i: usize| -> Vec<Vec<f32>> { (0..o).map(|_| (0..i).map(|_| rng.unit() * scale).collect()).collect() };
        let (l1, l2, l3) = (w(128, 2 * DIM), w(64, 128), w(1, 64));
        let j = serde_json::json!({
            "format": FORMAT, "embedding_dim": DIM,
            "layers": [
                {"weight": l1, "bias": vec![0.05f32; 128]},
                {"weight": l2, "bias": vec![-0.02f32; 64]},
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
            let bb = mlp.box_bounds(&q);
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
                let bound = bb.upper_bound(&lo, &hi);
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
    }

    #[test]
    fn batched_bounds_equal_single_ones() {
        let mlp = random_mlp(5, 0.3);
        let mut rng = Rng(99);
        let q = random_emb(&mut rng, 1.0);
        let bb = mlp.box_bounds(&q);
        let boxes: Vec<(Embedding, Embedding)> = (0..50)
            .map(|_| {
                let a = random_emb(&mut rng, 1.0);
                let mut b = a;
                b.0.iter_mut().for_each(|x| *x += 0.2);
                (a, b)
            })
            .collect();
        let lo: Vec<f32> = boxes.iter().flat_map(|b| b.0 .0).collect();
        let hi: Vec<f32> = boxes.iter().flat_map(|b| b.1 .0).collect();
        let all = bb.upper_bounds(ArrayView2::from_shape((50, DIM), &lo).unwrap(), ArrayView2::from_shape((50, DIM), &hi).unwrap());
        for (i, (l, h)) in boxes.iter().enumerate() {
            assert_eq!(all[i], bb.upper_bound(l, h));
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
