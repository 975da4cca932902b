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
//! The bound is computed in f64 and widened by a worst-case estimate of the f32 rounding of
//! the scorer (`PreparedQuery::score_block`), so it holds for the f32 scores the database
//! compares, not only for exact arithmetic.

use crate::embedding::{Embedding, DIM};
use crate::similarity::SimilarityMlp;
use ndarray::{Array1, Array2, ArrayView2, Axis};

/// Relative slack per layer for f32 rounding: an f32 dot product of n terms is off by at
/// most about n·2⁻²⁴ of the sum of the absolute terms; 4e-5 covers n up to ~600 inputs.
const EPS_REL: f64 = 4e-5;
/// Absolute slack for the f32 sigmoid (exp and the division, each within a few ulps of 1).
const EPS_SIGMOID: f64 = 1e-6;

/// A query prepared for bounding boxes of rows.
pub struct BoxBounds {
    base: Array1<f64>,
    base_mag: Array1<f64>,
    w1: Array2<f64>,
    w1a: Array2<f64>,
    w1a_colsum: Array1<f64>,
    w2: Array2<f64>,
    w2a: Array2<f64>,
    w2a_colsum: Array1<f64>,
    b2: Array1<f64>,
    w3: Array1<f64>,
    w3a: Array1<f64>,
    b3: f64,
}

fn f64s2(a: &Array2<f32>) -> Array2<f64> {
    a.mapv(|x| x as f64)
}

impl SimilarityMlp {
    /// Prepares `q` for [`BoxBounds::upper_bounds`].
    pub fn box_bounds(&self, q: &Embedding) -> BoxBounds {
        let qv: Array1<f64> = q.0.iter().map(|&x| x as f64).collect();
        let w1q = f64s2(&self.w1q_t);
        let b1 = self.b1.mapv(|x| x as f64);
        let base = qv.dot(&w1q) + &b1;
        let base_mag = qv.mapv(f64::abs).dot(&w1q.mapv(f64::abs)) + b1.mapv(f64::abs);
        let w1 = f64s2(&self.w1v_t);
        let w1a = w1.mapv(f64::abs);
        let w2 = f64s2(&self.w2_t);
        let w2a = w2.mapv(f64::abs);
        let w3 = self.w3.mapv(|x| x as f64);
        BoxBounds {
            base,
            base_mag,
            w1a_colsum: w1a.sum_axis(Axis(0)),
            w1,
            w1a,
            w2a_colsum: w2a.sum_axis(Axis(0)),
            w2,
            w2a,
            b2: self.b2.mapv(|x| x as f64),
            w3a: w3.mapv(f64::abs),
            w3,
            b3: self.b3 as f64,
        }
    }
}

/// Interval `[mid − rad − slack, mid + rad + slack]` through ReLU, in place: `mid` becomes
/// the lower end, `rad` the upper end.
fn relu_interval(mid: &mut Array2<f64>, rad: &mut Array2<f64>, slack: &Array2<f64>) {
    ndarray::Zip::from(mid).and(rad).and(slack).for_each(|m, r, s| {
        let lo = (*m - *r - *s).max(0.0);
        let hi = (*m + *r + *s).max(0.0);
        *m = lo;
        *r = hi;
    });
}

impl BoxBounds {
    /// Upper bounds of the f32 similarity of any row in each box (`lo[i] ≤ v ≤ hi[i]`,
    /// both `n × DIM`).
    pub fn upper_bounds(&self, lo: ArrayView2<f32>, hi: ArrayView2<f32>) -> Vec<f32> {
        let n = lo.nrows();
        assert_eq!(lo.dim(), (n, DIM));
        assert_eq!(hi.dim(), (n, DIM));
        if n == 0 {
            return Vec::new();
        }
        let lo = lo.mapv(|x| x as f64);
        let hi = hi.mapv(|x| x as f64);
        let c = (&lo + &hi) * 0.5;
        let r = (&hi - &lo) * 0.5;
        let maxabs: Array1<f64> = ndarray::Zip::from(lo.rows()).and(hi.rows()).map_collect(|l, h| {
            l.iter().chain(h.iter()).fold(0.0f64, |m, &x| m.max(x.abs()))
        });

        // Layer 1: exact interval per neuron, plus rounding slack.
        let mut mid = c.dot(&self.w1) + &self.base.view().insert_axis(Axis(0));
        let mut rad = r.dot(&self.w1a);
        let slack = (maxabs.view().insert_axis(Axis(1)).dot(&self.w1a_colsum.view().insert_axis(Axis(0)))
            + &self.base_mag.view().insert_axis(Axis(0)))
            * EPS_REL;
        relu_interval(&mut mid, &mut rad, &slack);
        let (l1, u1) = (mid, rad);

        // Layer 2.
        let c2 = (&l1 + &u1) * 0.5;
        let r2 = (&u1 - &l1) * 0.5;
        let umax: Array1<f64> = u1.rows().into_iter().map(|row| row.fold(0.0f64, |m, &x| m.max(x))).collect();
        let mut mid = c2.dot(&self.w2) + &self.b2.view().insert_axis(Axis(0));
        let mut rad = r2.dot(&self.w2a);
        let slack = (umax.view().insert_axis(Axis(1)).dot(&self.w2a_colsum.view().insert_axis(Axis(0)))
            + &self.b2.mapv(f64::abs).view().insert_axis(Axis(0)))
            * EPS_REL;
        relu_interval(&mut mid, &mut rad, &slack);
        let (l2, u2) = (mid, rad);

        // Layer 3 (one output): upper end of the logit, then the monotone sigmoid.
        let c3 = (&l2 + &u2) * 0.5;
        let r3 = (&u2 - &l2) * 0.5;
        let z = c3.dot(&self.w3) + r3.dot(&self.w3a) + self.b3;
        let mag = u2.dot(&self.w3a) + self.b3.abs();
        z.iter()
            .zip(mag.iter())
            .map(|(&z, &m)| {
                let z = z + EPS_REL * m;
                let s = (1.0 / (1.0 + (-z).exp()) + EPS_SIGMOID).min(1.0);
                let f = s as f32;
                if (f as f64) < s {
                    f.next_up()
                } else {
                    f
                }
            })
            .collect()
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
