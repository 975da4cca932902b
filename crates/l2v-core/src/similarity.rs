//! The paper's similarity network: three fully connected layers with ReLU on
//! concat(q, v), then a sigmoid, giving a score in (0, 1).
//!
//! Hand-written so the database evaluates it without a model runtime. The first layer is
//! split: `W1 · [q; v] = W1q · q + W1v · v`, and `W1q · q + b1` is computed once per query,
//! so each row costs only `W1v · v` and the two small layers after it.

use crate::embedding::{Embedding, DIM};
use crate::error::{Error, Result};
use ndarray::{Array1, Array2, ArrayView2, Axis};
use serde::Deserialize;

pub const FORMAT: &str = "l2v-similarity-mlp/1";

#[derive(Deserialize)]
struct LayerJson {
    weight: Vec<Vec<f32>>,
    bias: Vec<f32>,
}

#[derive(Deserialize)]
struct MlpJson {
    format: String,
    embedding_dim: usize,
    layers: Vec<LayerJson>,
}

#[derive(Clone, Debug)]
pub struct SimilarityMlp {
    /// Transposed first-layer halves, `[DIM, h1]`, so a block of rows multiplies as `V · W`.
    pub(crate) w1q_t: Array2<f32>,
    pub(crate) w1v_t: Array2<f32>,
    pub(crate) b1: Array1<f32>,
    pub(crate) w2_t: Array2<f32>,
    pub(crate) b2: Array1<f32>,
    pub(crate) w3: Array1<f32>,
    pub(crate) b3: f32,
}

/// A query prepared once: `W1q · q + b1`.
pub struct PreparedQuery<'m> {
    mlp: &'m SimilarityMlp,
    base: Array1<f32>,
}

fn matrix(name: &str, rows: &[Vec<f32>], n_out: usize, n_in: usize) -> Result<Array2<f32>> {
    if rows.len() != n_out || rows.iter().any(|r| r.len() != n_in) {
        return Err(Error::Model(format!("similarity layer {name}: weight must be {n_out}×{n_in}")));
    }
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    if flat.iter().any(|x| !x.is_finite()) {
        return Err(Error::Model(format!("similarity layer {name}: non-finite weight")));
    }
    Ok(Array2::from_shape_vec((n_out, n_in), flat).expect("shape checked"))
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

impl SimilarityMlp {
    pub fn from_json(text: &[u8]) -> Result<Self> {
        let j: MlpJson = serde_json::from_slice(text).map_err(|e| Error::Model(format!("similarity weights: {e}")))?;
        if j.format != FORMAT {
            return Err(Error::Model(format!("similarity weights: format \"{}\", expected \"{FORMAT}\"", j.format)));
        }
        if j.embedding_dim != DIM || j.layers.len() != 3 {
            return Err(Error::Model(format!(
                "similarity weights: need embedding_dim {DIM} and 3 layers, got {} and {}",
                j.embedding_dim,
                j.layers.len()
            )));
        }
        let h1 = j.layers[0].bias.len();
        let h2 = j.layers[1].bias.len();
        let w1 = matrix("1", &j.layers[0].weight, h1, 2 * DIM)?;
        let w2 = matrix("2", &j.layers[1].weight, h2, h1)?;
        let w3 = matrix("3", &j.layers[2].weight, 1, h2)?;
        if j.layers[2].bias.len() != 1 {
            return Err(Error::Model("similarity layer 3: bias must have one value".into()));
        }
        Ok(SimilarityMlp {
            w1q_t: w1.slice(ndarray::s![.., ..DIM]).t().to_owned(),
            w1v_t: w1.slice(ndarray::s![.., DIM..]).t().as_standard_layout().to_owned(),
            b1: Array1::from(j.layers[0].bias.clone()),
            w2_t: w2.t().as_standard_layout().to_owned(),
            b2: Array1::from(j.layers[1].bias.clone()),
            w3: w3.row(0).to_owned(),
            b3: j.layers[2].bias[0],
        })
    }

    pub fn hidden(&self) -> (usize, usize) {
        (self.b1.len(), self.b2.len())
    }

    pub fn prepare(&self, q: &Embedding) -> PreparedQuery<'_> {
        let qv = ndarray::ArrayView1::from(&q.0[..]);
        PreparedQuery { mlp: self, base: qv.dot(&self.w1q_t) + &self.b1 }
    }

    /// Similarity of one pair (query first: the network is not symmetric).
    pub fn similarity(&self, q: &Embedding, v: &Embedding) -> f32 {
        self.prepare(q).score(v)
    }
}

impl PreparedQuery<'_> {
    pub fn score(&self, v: &Embedding) -> f32 {
        let rows = ArrayView2::from_shape((1, DIM), &v.0[..]).expect("1×DIM");
        self.score_rows(rows)[0]
    }

    /// Scores a block of rows stored contiguously (`n × DIM`); blocks of a few hundred rows
    /// keep the matrices in cache and let the matrix kernel vectorise.
    pub fn score_rows(&self, rows: ArrayView2<f32>) -> Vec<f32> {
        let m = self.mlp;
        let mut h1 = rows.dot(&m.w1v_t);
        h1 += &self.base.view().insert_axis(Axis(0));
        h1.mapv_inplace(|x| x.max(0.0));
        let mut h2 = h1.dot(&m.w2_t);
        h2 += &m.b2.view().insert_axis(Axis(0));
        h2.mapv_inplace(|x| x.max(0.0));
        h2.dot(&m.w3).iter().map(|&z| sigmoid(z + m.b3)).collect()
    }

    pub fn score_many(&self, rows: &[Embedding]) -> Vec<f32> {
        // Embedding is repr(C) [f32; DIM], so a slice of them is a contiguous n × DIM matrix.
        let flat: &[f32] = unsafe { std::slice::from_raw_parts(rows.as_ptr() as *const f32, rows.len() * DIM) };
        self.score_rows(ArrayView2::from_shape((rows.len(), DIM), flat).expect("n×DIM"))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small deterministic network for tests (not a trained model).
    pub fn test_json() -> serde_json::Value {
        let (h1, h2) = (8, 4);
        let w = |o: usize, i: usize, s: f32| -> Vec<Vec<f32>> {
            (0..o).map(|r| (0..i).map(|c| (((r * 31 + c * 17) % 13) as f32 - 6.0) * s).collect()).collect()
        };
        serde_json::json!({
            "format": FORMAT, "embedding_dim": DIM,
            "layers": [
                {"weight": w(h1, 2 * DIM, 0.05), "bias": vec![0.1f32; h1]},
                {"weight": w(h2, h1, 0.1), "bias": vec![0.0f32; h2]},
                {"weight": w(1, h2, 0.2), "bias": vec![-0.1f32]},
            ]
        })
    }

    pub fn test_mlp() -> SimilarityMlp {
        SimilarityMlp::from_json(test_json().to_string().as_bytes()).unwrap()
    }

    /// The plain formula, written out without the split or the blocks.
    fn reference(j: &serde_json::Value, q: &Embedding, v: &Embedding) -> f32 {
        let layer = |k: usize| -> (Vec<Vec<f32>>, Vec<f32>) {
            (serde_json::from_value(j["layers"][k]["weight"].clone()).unwrap(), serde_json::from_value(j["layers"][k]["bias"].clone()).unwrap())
        };
        let mut x: Vec<f32> = q.0.iter().chain(v.0.iter()).copied().collect();
        for k in 0..3 {
            let (w, b) = layer(k);
            x = w.iter().zip(b.iter()).map(|(row, bi)| row.iter().zip(x.iter()).map(|(a, b)| a * b).sum::<f32>() + bi).collect();
            if k < 2 {
                x.iter_mut().for_each(|z| *z = z.max(0.0));
            }
        }
        1.0 / (1.0 + (-x[0]).exp())
    }

    pub fn emb(seed: u32) -> Embedding {
        let mut v = [0f32; DIM];
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        for x in v.iter_mut() {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            *x = (s % 2000) as f32 / 1000.0 - 1.0;
        }
        Embedding(v)
    }

    #[test]
    fn split_and_blocks_match_the_formula() {
        let j = test_json();
        let mlp = test_mlp();
        let q = emb(1);
        let rows: Vec<Embedding> = (2..300).map(emb).collect();
        let block = mlp.prepare(&q).score_many(&rows);
        for (r, s) in rows.iter().zip(block.iter()) {
            let want = reference(&j, &q, r);
            assert!((s - want).abs() < 1e-5, "{s} vs {want}");
            assert!(*s > 0.0 && *s < 1.0);
            assert!((mlp.similarity(&q, r) - want).abs() < 1e-5);
        }
    }

    #[test]
    fn rejects_bad_weights() {
        assert!(SimilarityMlp::from_json(b"{}").is_err());
        assert!(SimilarityMlp::from_json(br#"{"format":"x","embedding_dim":32,"layers":[]}"#).is_err());
        let j = serde_json::json!({"format": FORMAT, "embedding_dim": DIM, "layers": [
            {"weight": [[1.0]], "bias": [0.0]}, {"weight": [[1.0]], "bias": [0.0]}, {"weight": [[1.0]], "bias": [0.0]}]});
        assert!(SimilarityMlp::from_json(j.to_string().as_bytes()).is_err());
    }
}
