//! The paper's similarity network: three fully connected layers with ReLU on
//! concat(q, v), then a sigmoid, giving a score in (0, 1).
//!
//! Hand-written so the database evaluates it without a model runtime. The first layer is
//! split: `W1 · [q; v] = W1q · q + W1v · v`, and `W1q · q + b1` is computed once per query,
//! so each row costs only `W1v · v` and the two small layers after it.
//!
//! Exact scores are always this module's fp32 block kernel. For a top-k search,
//! [`BlockScorer`] puts a fast bf16 kernel with a certified error bound in front of it
//! ([`crate::kernel`]) and rescores in fp32 only the rows that can still enter the top k;
//! for a monotone head a certified cascade of truncated networks ([`crate::cascade`]) rules
//! most rows out before that.

use crate::cascade::{Cascade, CascadeQuery, Stage, MAX_STAGES};
use crate::embedding::{Embedding, DIM};
use crate::error::{Error, Result};
use crate::kernel::{self, ExactKernel, FastWeights, KernelPath};
use crate::topk::TopK;
use ndarray::{Array1, Array2};
use serde::Deserialize;
use std::sync::{Arc, OnceLock};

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
    /// bf16 weights and bound coefficients of the fast kernels ([`crate::kernel`]); `None`
    /// for a model they do not suit (its rows are then always scored in fp32).
    pub(crate) fast: Option<Arc<FastWeights>>,
    /// The certified cascade of a monotone head ([`crate::cascade`]); `None` for others.
    pub(crate) cascade: Option<Arc<Cascade>>,
}

/// A query prepared once: `W1q · q + b1`.
pub struct PreparedQuery<'m> {
    mlp: &'m SimilarityMlp,
    base: Array1<f32>,
    /// The query's constants of the fast kernels' error bounds, single and split (`+∞`:
    /// no fast path).
    fast_constant: [f32; 2],
    /// The cascade's stages for this query, made on first use (a pair scored alone never
    /// needs them).
    cascade: OnceLock<Option<CascadeQuery>>,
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

pub(crate) fn sigmoid(x: f32) -> f32 {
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
        let mut mlp = SimilarityMlp {
            w1q_t: w1.slice(ndarray::s![.., ..DIM]).t().to_owned(),
            w1v_t: w1.slice(ndarray::s![.., DIM..]).t().as_standard_layout().to_owned(),
            b1: Array1::from(j.layers[0].bias.clone()),
            w2_t: w2.t().as_standard_layout().to_owned(),
            b2: Array1::from(j.layers[1].bias.clone()),
            w3: w3.row(0).to_owned(),
            b3: j.layers[2].bias[0],
            fast: None,
            cascade: None,
        };
        let w = mlp.weights();
        let fast = FastWeights::new(w.h1, w.h2, w.w1v_t, w.b1, w.w2_t, w.b2, w.w3, w.b3).map(Arc::new);
        let cascade = Cascade::new(&w).map(Arc::new);
        (mlp.fast, mlp.cascade) = (fast, cascade);
        Ok(mlp)
    }

    /// The model's cascade, if its head is monotone ([`crate::cascade`]).
    pub fn cascade(&self) -> Option<&Cascade> {
        self.cascade.as_deref()
    }

    /// The model with other cascade stages ([`Cascade::with_stages`]); `None` if it has no
    /// cascade or the stages do not fit it.
    pub fn with_cascade_stages(mut self, stages: &[(usize, usize)]) -> Option<Self> {
        self.cascade = Some(Arc::new(self.cascade()?.with_stages(stages)?));
        Some(self)
    }

    /// The model with the cascade's linear stage on or off ([`Cascade::with_linear`]);
    /// `None` if it has no cascade.
    pub fn with_cascade_linear(mut self, on: bool) -> Option<Self> {
        self.cascade = Some(Arc::new(self.cascade()?.with_linear(on)));
        Some(self)
    }

    /// Whether the fast kernels can score this model (see [`crate::kernel`]).
    pub fn has_fast_kernels(&self) -> bool {
        self.fast.is_some()
    }

    pub fn hidden(&self) -> (usize, usize) {
        (self.b1.len(), self.b2.len())
    }

    pub fn prepare(&self, q: &Embedding) -> PreparedQuery<'_> {
        let qv = ndarray::ArrayView1::from(&q.0[..]);
        let base = qv.dot(&self.w1q_t) + &self.b1;
        let fast_constant = match &self.fast {
            Some(f) => f.query_constants(base.as_slice().expect("contiguous")),
            None => [f32::INFINITY; 2],
        };
        PreparedQuery { mlp: self, base, fast_constant, cascade: OnceLock::new() }
    }

    /// Similarity of one pair (query first: the network is not symmetric).
    pub fn similarity(&self, q: &Embedding, v: &Embedding) -> f32 {
        self.prepare(q).score(v)
    }

    /// The query prepared from `parts` (of [`PreparedQuery::parts`] of a query this model
    /// prepared: the same scores, without the first-layer product).
    pub fn prepared(&self, parts: QueryParts) -> PreparedQuery<'_> {
        assert_eq!(parts.base.len(), self.b1.len(), "query parts of another model");
        PreparedQuery { mlp: self, base: parts.base, fast_constant: parts.fast_constant, cascade: OnceLock::new() }
    }
}

/// What preparing a query computed (the first layer's query half and the fast kernels'
/// constants), kept to prepare the same query again with the same model: SQL scores one
/// query against row after row (`ORDER BY embedding <~> q` evaluates the operator for every
/// row it returns), and the product cost more than the row.
#[derive(Clone, Debug)]
pub struct QueryParts {
    base: Array1<f32>,
    fast_constant: [f32; 2],
}

impl PreparedQuery<'_> {
    /// See [`QueryParts`].
    pub fn parts(&self) -> QueryParts {
        QueryParts { base: self.base.clone(), fast_constant: self.fast_constant }
    }

    /// One row, by the block kernel: the same bits as in any block (see below), so SQL's
    /// `l2v_similarity`, the index and every evaluator agree to the last bit.
    pub fn score(&self, v: &Embedding) -> f32 {
        let mut out = [0f32];
        self.score_block(std::slice::from_ref(v), &mut out);
        out[0]
    }

    pub fn score_many(&self, rows: &[Embedding]) -> Vec<f32> {
        let mut out = vec![0f32; rows.len()];
        self.score_block(rows, &mut out);
        out
    }
}

// ---------------------------------------------------------------------------------------
// The block kernel: the network as a plain matrix product would compute it, written for
// speed and for one more
// property the evaluators need: a row's score is bit-identical whether it is scored alone
// or in any block. Every output is one fixed chain of fused multiply-adds,
// `acc = init; acc = fma(x[i], w[i], acc)` for i = 0, 1, …, whatever the tile or the SIMD
// width, so brute force, Algorithm 1 and the bounded evaluator agree to the last bit.
// ---------------------------------------------------------------------------------------

/// Rows per tile: enough independent FMA chains to hide latency, few enough that the
/// accumulators stay in registers.
const TILE_ROWS: usize = 4;
/// Lanes of the last layer's dot product (see [`dot_lanes`]).
const LANES: usize = 16;

// The weights' view lives beside the arithmetic that reads it (kernel.rs), so the cascade
// (below the scorer) can take it without importing this module.
pub use crate::kernel::MlpWeights;

impl SimilarityMlp {
    pub fn weights(&self) -> MlpWeights<'_> {
        let (h1, h2) = self.hidden();
        MlpWeights {
            h1,
            h2,
            w1v_t: self.w1v_t.as_slice().expect("standard layout"),
            b1: self.b1.as_slice().expect("contiguous"),
            w2_t: self.w2_t.as_slice().expect("standard layout"),
            b2: self.b2.as_slice().expect("contiguous"),
            w3: self.w3.as_slice().expect("contiguous"),
            b3: self.b3,
        }
    }
}

impl<'m> PreparedQuery<'m> {
    pub fn mlp(&self) -> &'m SimilarityMlp {
        self.mlp
    }

    /// `W1q · q + b1`: the query's constant part of the first layer.
    pub fn first_layer_base(&self) -> &[f32] {
        self.base.as_slice().expect("contiguous")
    }

    /// Scores `rows` into `out[..rows.len()]` with the block kernel (see above). Any block
    /// size works; a few hundred rows keep the hidden activations in cache. The fp32 kernel
    /// is the process-wide path's ([`kernel::set_kernel_path`]); all give the same bits.
    pub fn score_block(&self, rows: &[Embedding], out: &mut [f32]) {
        self.score_block_with(kernel::kernel_path().resolve(), rows, out)
    }

    /// [`Self::score_block`] with the fp32 kernel of `path` (resolved if need be).
    pub fn score_block_with(&self, path: KernelPath, rows: &[Embedding], out: &mut [f32]) {
        assert!(out.len() >= rows.len(), "score_block: output shorter than input");
        let w = self.mlp.weights();
        let base = self.first_layer_base();
        let x = embeddings_as_f32(rows);
        let path = if path == KernelPath::Auto || !path.available() { path.resolve() } else { path };
        match path.exact() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `exact()` picks AVX-512 only where it was detected.
            ExactKernel::Avx512 => unsafe { score_avx512(&w, base, x, rows.len(), out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `exact()` picks AVX2 only where it was detected.
            ExactKernel::Avx2 => unsafe { score_avx2(&w, base, x, rows.len(), out) },
            _ => score_rows_with::<8, 8, false>(&w, base, x, rows.len(), out),
        }
    }

    /// The cascade's stages for this query (made once), if the model has a cascade and the
    /// query is within its guard.
    pub(crate) fn cascade_query(&self) -> Option<&CascadeQuery> {
        let c = self.mlp.cascade.as_deref()?;
        self.cascade.get_or_init(|| c.prepare(&self.mlp.weights(), self.first_layer_base())).as_ref()
    }

    /// Logits of the truncated network of one cascade stage, by the fp32 kernel of `path`
    /// (the same chains as the full network, over the stage's units only).
    pub(crate) fn stage_logits_with(&self, path: KernelPath, stage: &Stage, rows: &[Embedding], out: &mut [f32]) {
        assert!(out.len() >= rows.len(), "stage_logits: output shorter than input");
        let full = self.mlp.weights();
        let w = MlpWeights { h1: stage.units, h2: stage.outputs, w1v_t: &stage.w1v_t, b1: &stage.base, w2_t: &stage.w2_t, b2: &stage.b2, w3: &stage.w3, b3: full.b3 };
        let x = embeddings_as_f32(rows);
        let path = if path == KernelPath::Auto || !path.available() { path.resolve() } else { path };
        match path.exact() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `exact()` picks AVX-512 only where it was detected.
            ExactKernel::Avx512 => unsafe { stage_avx512(&w, &stage.base, x, rows.len(), out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `exact()` picks AVX2 only where it was detected.
            ExactKernel::Avx2 => unsafe { stage_avx2(&w, &stage.base, x, rows.len(), out) },
            _ => score_rows_with::<8, 8, true>(&w, &stage.base, x, rows.len(), out),
        }
    }

    #[cfg(test)]
    pub(crate) fn stage_logits(&self, stage: &Stage, rows: &[Embedding], out: &mut [f32]) {
        self.stage_logits_with(kernel::kernel_path().resolve(), stage, rows, out)
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma")
}

#[cfg(target_arch = "x86_64")]
pub(crate) fn has_avx2() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

// Column tiles per instruction set: 4 rows × 64 outputs = 16 zmm accumulators (AVX-512),
// 4 rows × 16 outputs = 8 ymm (AVX2); the portable path (where `mul_add` is a library call:
// slow, but the same bits) uses 8.

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn score_avx512(w: &MlpWeights, base: &[f32], x: &[f32], n: usize, out: &mut [f32]) {
    score_rows_wide::<64, 64, 64, 128, 64, 128, false>(w, base, x, n, out)
}

// A cascade stage's layers are multiples of 16 units wide: 32-wide tiles (two zmm a row)
// where they fit, else 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn stage_avx512(w: &MlpWeights, base: &[f32], x: &[f32], n: usize, out: &mut [f32]) {
    match (w.h1 % 32, w.h2 % 32) {
        (0, 0) => score_rows_with::<32, 32, true>(w, base, x, n, out),
        (0, _) => score_rows_with::<32, 16, true>(w, base, x, n, out),
        (_, 0) => score_rows_with::<16, 32, true>(w, base, x, n, out),
        _ => score_rows_with::<16, 16, true>(w, base, x, n, out),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn stage_avx2(w: &MlpWeights, base: &[f32], x: &[f32], n: usize, out: &mut [f32]) {
    score_rows_with::<16, 16, true>(w, base, x, n, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn score_avx2(w: &MlpWeights, base: &[f32], x: &[f32], n: usize, out: &mut [f32]) {
    // Ragged rows in 8 ymm of chains, as affine_avx2's.
    score_rows_wide::<16, 16, 32, 64, 32, 64, false>(w, base, x, n, out)
}

/// The whole network for `n` rows, a tile of rows at a time (hidden activations stay in L1):
/// scores, or logits if `LOGIT`.
#[inline(always)]
fn score_rows_with<const C1: usize, const C2: usize, const LOGIT: bool>(w: &MlpWeights, base: &[f32], x: &[f32], n: usize, out: &mut [f32]) {
    score_rows_wide::<C1, C2, C1, C1, C2, C2, LOGIT>(w, base, x, n, out)
}

/// [`score_rows_with`] with the ragged pair and single rows of each layer in tiles `P·` and
/// `S·` wide ([`affine_rows_wide`]): a row scored alone (the `<~>` operator's, per row an
/// index scan returns) in a `C`-wide tile waits on the FMA latency. The same bits.
#[inline(always)]
fn score_rows_wide<const C1: usize, const C2: usize, const P1: usize, const S1: usize, const P2: usize, const S2: usize, const LOGIT: bool>(w: &MlpWeights, base: &[f32], x: &[f32], n: usize, out: &mut [f32]) {
    let mut h1 = vec![0f32; TILE_ROWS * w.h1];
    let mut h2 = vec![0f32; TILE_ROWS * w.h2];
    let mut r = 0;
    while r < n {
        let m = TILE_ROWS.min(n - r);
        affine_rows_wide::<TILE_ROWS, C1, P1, S1>(&x[r * DIM..(r + m) * DIM], m, w.w1v_t, DIM, w.h1, base, &mut h1, true);
        affine_rows_wide::<TILE_ROWS, C2, P2, S2>(&h1[..m * w.h1], m, w.w2_t, w.h1, w.h2, w.b2, &mut h2, true);
        for i in 0..m {
            let z = dot_lanes(&h2[i * w.h2..(i + 1) * w.h2], w.w3) + w.b3;
            out[r + i] = if LOGIT { z } else { sigmoid(z) };
        }
        r += m;
    }
}

pub use crate::embedding::embeddings_as_f32;

/// `out[r] = act(init + x[r] · w_t)` for `n` rows of `x` (`n × n_in`, row-major), `w_t`
/// `n_in × n_out`, `act` ReLU or identity. Each output is the chain
/// `acc = init[o]; acc = fma(x[r][i], w_t[i][o], acc)` for i ascending, in every code path.
#[allow(clippy::too_many_arguments)]
pub(crate) fn affine(x: &[f32], n: usize, w_t: &[f32], n_in: usize, n_out: usize, init: &[f32], out: &mut [f32], relu: bool) {
    assert!(x.len() >= n * n_in && out.len() >= n * n_out && w_t.len() == n_in * n_out && init.len() == n_out);
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512() {
            // SAFETY: the features were just detected.
            return unsafe { affine_avx512(x, n, w_t, n_in, n_out, init, out, relu) };
        }
        if has_avx2() {
            // SAFETY: the features were just detected.
            return unsafe { affine_avx2(x, n, w_t, n_in, n_out, init, out, relu) };
        }
    }
    affine_rows::<TILE_ROWS, 8>(x, n, w_t, n_in, n_out, init, out, relu)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn affine_avx512(x: &[f32], n: usize, w_t: &[f32], n_in: usize, n_out: usize, init: &[f32], out: &mut [f32], relu: bool) {
    affine_rows_wide::<TILE_ROWS, 64, 64, 128>(x, n, w_t, n_in, n_out, init, out, relu)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn affine_avx2(x: &[f32], n: usize, w_t: &[f32], n_in: usize, n_out: usize, init: &[f32], out: &mut [f32], relu: bool) {
    affine_rows_wide::<TILE_ROWS, 16, 32, 64>(x, n, w_t, n_in, n_out, init, out, relu)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn affine_rows<const R: usize, const C: usize>(x: &[f32], n: usize, w_t: &[f32], n_in: usize, n_out: usize, init: &[f32], out: &mut [f32], relu: bool) {
    affine_rows_wide::<R, C, C, C>(x, n, w_t, n_in, n_out, init, out, relu)
}

/// [`affine_rows`] with the ragged pair and single rows in tiles `W2` and `W1` wide: `affine`
/// gives them 8 vector registers of chains (the box bounds' centre and radius are single rows).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn affine_rows_wide<const R: usize, const C: usize, const W2: usize, const W1: usize>(x: &[f32], n: usize, w_t: &[f32], n_in: usize, n_out: usize, init: &[f32], out: &mut [f32], relu: bool) {
    let mut r = 0;
    while r + R <= n {
        affine_cols::<R, C, C>(&x[r * n_in..], w_t, n_in, n_out, init, &mut out[r * n_out..], relu);
        r += R;
    }
    // Ragged bottom edge: a pair (the bounds evaluate children in pairs), then singles, in
    // wider tiles where given so as many chains run at once (a lone row in a C-wide tile
    // waits on the FMA latency: the box bounds' single rows spent most of their time
    // there). Each output is still its own chain, in the same order: the same bits.
    if R > 2 && r + 2 <= n {
        affine_cols::<2, W2, C>(&x[r * n_in..], w_t, n_in, n_out, init, &mut out[r * n_out..], relu);
        r += 2;
    }
    while r < n {
        affine_cols::<1, W1, C>(&x[r * n_in..], w_t, n_in, n_out, init, &mut out[r * n_out..], relu);
        r += 1;
    }
}

/// Outputs in tiles of `W`, then of `C`, then one at a time.
#[inline(always)]
fn affine_cols<const R: usize, const W: usize, const C: usize>(x: &[f32], w_t: &[f32], n_in: usize, n_out: usize, init: &[f32], out: &mut [f32], relu: bool) {
    let mut c = 0;
    while W > C && c + W <= n_out {
        affine_tile::<R, W>(x, w_t, n_in, n_out, c, init, out, relu);
        c += W;
    }
    while c + C <= n_out {
        affine_tile::<R, C>(x, w_t, n_in, n_out, c, init, out, relu);
        c += C;
    }
    // The ragged right edge, one output at a time: the same chain per output.
    while c < n_out {
        affine_tile::<R, 1>(x, w_t, n_in, n_out, c, init, out, relu);
        c += 1;
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn affine_tile<const R: usize, const C: usize>(x: &[f32], w_t: &[f32], n_in: usize, n_out: usize, c0: usize, init: &[f32], out: &mut [f32], relu: bool) {
    let mut acc = [[0f32; C]; R];
    let init: &[f32; C] = init[c0..c0 + C].try_into().expect("C outputs");
    for a in acc.iter_mut() {
        *a = *init;
    }
    let x = &x[..R * n_in];
    for i in 0..n_in {
        let w: &[f32; C] = w_t[i * n_out + c0..i * n_out + c0 + C].try_into().expect("C weights");
        for (r, a) in acc.iter_mut().enumerate() {
            let xv = x[r * n_in + i];
            for (a, w) in a.iter_mut().zip(w.iter()) {
                *a = xv.mul_add(*w, *a);
            }
        }
    }
    for (r, a) in acc.iter().enumerate() {
        let o: &mut [f32; C] = (&mut out[r * n_out + c0..r * n_out + c0 + C]).try_into().expect("C outputs");
        for (o, a) in o.iter_mut().zip(a.iter()) {
            *o = if relu { a.max(0.0) } else { *a };
        }
    }
}

/// `Σ h[o] · w[o]` in a fixed order that vectorises: lane `l` accumulates `o ≡ l (mod 16)`
/// by FMA chains from 0, then the lanes are added pairwise (8+8, 4+4, 2+2, 1+1).
#[inline(always)]
pub(crate) fn dot_lanes(h: &[f32], w: &[f32]) -> f32 {
    debug_assert_eq!(h.len(), w.len());
    let mut lanes = [0f32; LANES];
    let mut hc = h.chunks_exact(LANES);
    let mut wc = w.chunks_exact(LANES);
    for (hh, ww) in (&mut hc).zip(&mut wc) {
        for l in 0..LANES {
            lanes[l] = hh[l].mul_add(ww[l], lanes[l]);
        }
    }
    for (l, (a, b)) in hc.remainder().iter().zip(wc.remainder()).enumerate() {
        lanes[l] = a.mul_add(*b, lanes[l]);
    }
    let mut width = LANES / 2;
    while width > 0 {
        for l in 0..width {
            lanes[l] += lanes[l + width];
        }
        width /= 2;
    }
    lanes[0]
}

// ---------------------------------------------------------------------------------------
// Exact top-k with a fast kernel in front: the one place where a fast score, its certified
// bound and the fp32 rescoring meet (see crate::kernel for the bound).
// ---------------------------------------------------------------------------------------

/// Counts of a [`BlockScorer`]'s work since it was made.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ScorerStats {
    /// Rows given to it.
    pub rows: u64,
    /// Rows that went through the fast kernel.
    pub fast: u64,
    /// Rows scored exactly in fp32 (all rows on an fp32 path; on a fast path those whose
    /// bound reached the cut, plus every row while the top k was not full).
    pub exact: u64,
    /// Rows bounded by the cascade's linear stage (it runs before the others).
    pub linear: u64,
    /// Rows scored by each stage of the cascade ([`crate::cascade::Cascade::stages`]; zero
    /// without one). Stage `s + 1` scores the rows stage `s` could not rule out.
    pub stage: [u64; MAX_STAGES],
    /// Rows no stage could rule out (they went on to the fast kernel or fp32).
    pub survived: u64,
}

impl std::ops::Add for ScorerStats {
    type Output = ScorerStats;
    fn add(self, o: ScorerStats) -> ScorerStats {
        ScorerStats {
            rows: self.rows + o.rows,
            fast: self.fast + o.fast,
            exact: self.exact + o.exact,
            linear: self.linear + o.linear,
            stage: std::array::from_fn(|s| self.stage[s] + o.stage[s]),
            survived: self.survived + o.survived,
        }
    }
}

/// Scores blocks of rows for a top-k search, exactly as the fp32 kernel would: for a
/// monotone head the certified cascade ([`crate::cascade`]) first rules out the rows whose
/// truncated network's bound is below the running k-th score; with a fast
/// path ([`KernelPath::Bf16Amx`], [`KernelPath::Bf16Avx512`]) each block then goes through
/// the bf16 kernel, which gives every row a certified upper bound of its fp32 score, and
/// only the rows whose bound reaches the running k-th score are scored in fp32. Rows are
/// offered with their fp32 scores only, so the answer (ties included: score desc, id asc)
/// is the fp32 network's on every path.
///
/// With `Auto`, a fast path gives way to fp32 once it has seen this many rows (with a cut)
/// and rescored more than [`AUTO_FALLBACK_SHARE`] of them: the fast kernel then costs more
/// than it saves. Its cost is 25–35 % of fp32's on AVX512-BF16 (AMD EPYC) and ~75 % on Intel's
/// (docs/results/kernels.md), so a quarter is below the break-even of both.
pub const AUTO_FALLBACK_ROWS: u64 = 8192;
/// (numerator, denominator) of the share of rows rescored above which `Auto` falls back.
pub const AUTO_FALLBACK_SHARE: (u64, u64) = (1, 4);

/// Query-independent: keep one per search (or thread) and pass each block's query.
pub struct BlockScorer {
    path: KernelPath,
    /// The path came from `Auto`: a fast path that rescores most rows gives way to fp32
    /// (see [`AUTO_FALLBACK_ROWS`]).
    auto: bool,
    /// Rows through the fast kernel in a search with a cut, and those of them rescored.
    fast_seen: u64,
    fast_rescored: u64,
    cascade: bool,
    scratch: kernel::Scratch,
    /// The cascade's survivors (rows, their indices in the block) and stage logits.
    cand: Vec<Embedding>,
    cand_idx: Vec<u32>,
    stage_z: Vec<f32>,
    approx: Vec<f32>,
    upper: Vec<f32>,
    picked: Vec<u32>,
    rows: Vec<Embedding>,
    exact: Vec<f32>,
    stats: ScorerStats,
}

impl Default for BlockScorer {
    fn default() -> Self {
        BlockScorer::new()
    }
}

impl Drop for BlockScorer {
    fn drop(&mut self) {
        kernel::Scratch::keep(std::mem::take(&mut self.scratch));
    }
}

impl BlockScorer {
    /// With the process-wide path ([`kernel::set_kernel_path`], `Auto` unless set).
    pub fn new() -> Self {
        BlockScorer::with_path(kernel::kernel_path())
    }

    /// With `path`, resolved to what this CPU runs ([`KernelPath::resolve`]), and the
    /// process-wide cascade setting ([`crate::cascade::set_enabled`]).
    pub fn with_path(path: KernelPath) -> Self {
        BlockScorer {
            path: path.resolve(),
            auto: path == KernelPath::Auto,
            fast_seen: 0,
            fast_rescored: 0,
            cascade: crate::cascade::enabled(),
            scratch: kernel::Scratch::reused(),
            cand: Vec::new(),
            cand_idx: Vec::new(),
            stage_z: Vec::new(),
            approx: Vec::new(),
            upper: Vec::new(),
            picked: Vec::new(),
            rows: Vec::new(),
            exact: Vec::new(),
            stats: ScorerStats::default(),
        }
    }

    /// The path that runs (an `Auto` scorer's may turn to fp32 as it goes, see
    /// [`AUTO_FALLBACK_ROWS`]).
    pub fn path(&self) -> KernelPath {
        self.path
    }

    /// With the cascade on or off (for models that have one; answers are the same).
    pub fn with_cascade(mut self, on: bool) -> Self {
        self.cascade = on;
        self
    }

    /// Whether blocks for `pq` go through the cascade.
    pub fn is_cascade_for(&self, pq: &PreparedQuery) -> bool {
        self.cascade && pq.cascade_query().is_some()
    }

    pub fn stats(&self) -> ScorerStats {
        self.stats
    }

    /// Exact fp32 scores, with this path's fp32 kernel (the same bits on every path).
    pub fn score_exact(&mut self, pq: &PreparedQuery, rows: &[Embedding], out: &mut [f32]) {
        pq.score_block_with(self.path, rows, out);
        self.stats.rows += rows.len() as u64;
        self.stats.exact += rows.len() as u64;
    }

    /// Whether blocks for `pq` go through a fast kernel (the path has one, the model suits
    /// it, and the query is within its guard).
    pub fn is_fast_for(&self, pq: &PreparedQuery) -> bool {
        self.path.is_fast() && pq.mlp.fast.is_some() && self.query_constant(pq).is_finite()
    }

    fn query_constant(&self, pq: &PreparedQuery) -> f32 {
        match kernel::split_of(self.path) {
            kernel::Split::Single => pq.fast_constant[0],
            kernel::Split::Triple => pq.fast_constant[1],
        }
    }

    /// The fast kernel alone: `approx[i]` the fast logit of row `i`, `upper[i]` a certified
    /// upper bound of its fp32 logit (compare with [`kernel::logit_cut`], or turn into a
    /// score bound with [`kernel::score_upper_bound`]). Returns false, writing nothing, when
    /// there is no fast kernel for `pq` ([`Self::is_fast_for`]).
    pub fn fast_bounds(&mut self, pq: &PreparedQuery, rows: &[Embedding], approx: &mut [f32], upper: &mut [f32]) -> bool {
        if !self.is_fast_for(pq) {
            return false;
        }
        let fw = pq.mlp.fast.as_deref().expect("checked");
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the path is resolved, so available on this CPU; the slices are checked by
        // `fast_block` (base is the model's h1 long).
        unsafe {
            kernel::fast_block(self.path, fw, pq.first_layer_base(), self.query_constant(pq), embeddings_as_f32(rows), rows.len(), approx, upper, &mut self.scratch)
        };
        #[cfg(not(target_arch = "x86_64"))]
        unreachable!("fast paths resolve only on x86_64 {fw:p}");
        self.stats.fast += rows.len() as u64;
        true
    }

    /// Every row of `rows` that may score `≥ t` (all rows if `t` is `None`, or if neither a
    /// cascade nor a fast kernel applies), with its exact fp32 score: `each(i, score)` in row
    /// order. Returns a certified upper bound of the scores of the rows left out (`−∞` if
    /// none).
    pub fn score_reaching(&mut self, pq: &PreparedQuery, rows: &[Embedding], t: Option<f32>, mut each: impl FnMut(usize, f32)) -> f32 {
        let n = rows.len();
        let cut = t.map(kernel::logit_cut).filter(|c| *c > f32::NEG_INFINITY);
        let Some(cut) = cut.filter(|_| n > 0 && (self.is_fast_for(pq) || self.is_cascade_for(pq))) else {
            self.exact.resize(n, 0.0);
            let mut out = std::mem::take(&mut self.exact);
            self.score_exact(pq, rows, &mut out);
            for (i, s) in out.iter().enumerate() {
                each(i, *s);
            }
            self.exact = out;
            return f32::NEG_INFINITY;
        };
        self.stats.rows += n as u64;
        // A logit bound of the rows left out, by the cascade or the fast kernel.
        let mut left_out = f32::NEG_INFINITY;
        let (mut cand, mut cand_idx) = (std::mem::take(&mut self.cand), std::mem::take(&mut self.cand_idx));
        let cascaded = match pq.cascade_query().filter(|_| self.cascade) {
            Some(cq) => {
                left_out = self.cascade_filter(pq, cq, rows, cut, &mut cand, &mut cand_idx);
                true
            }
            None => false,
        };
        // The rows still in: the cascade's survivors (`cand_idx` maps them back), or all.
        let (sub, map): (&[Embedding], Option<&[u32]>) = if cascaded { (&cand, Some(&cand_idx)) } else { (rows, None) };
        let orig = |i: usize| map.map_or(i, |m| m[i] as usize);
        if sub.is_empty() {
            // Nothing left to score.
        } else if self.is_fast_for(pq) {
            let m = sub.len();
            let (mut approx, mut upper) = (std::mem::take(&mut self.approx), std::mem::take(&mut self.upper));
            approx.resize(m, 0.0);
            upper.resize(m, 0.0);
            self.fast_bounds(pq, sub, &mut approx, &mut upper);
            self.picked.clear();
            self.rows.clear();
            for (i, u) in upper.iter().enumerate() {
                // A NaN bound (never produced, but cheap to refuse) is rescored too.
                if *u >= cut || u.is_nan() {
                    self.picked.push(i as u32);
                    self.rows.push(sub[i]);
                } else {
                    left_out = left_out.max(*u);
                }
            }
            self.approx = approx;
            self.upper = upper;
            self.exact.resize(self.rows.len(), 0.0);
            pq.score_block_with(self.path, &self.rows, &mut self.exact);
            self.stats.exact += self.rows.len() as u64;
            for (i, s) in self.picked.iter().zip(&self.exact) {
                each(orig(*i as usize), *s);
            }
            self.fast_seen += m as u64;
            self.fast_rescored += self.rows.len() as u64;
            if self.auto && self.fast_seen >= AUTO_FALLBACK_ROWS && self.fast_rescored * AUTO_FALLBACK_SHARE.1 > self.fast_seen * AUTO_FALLBACK_SHARE.0 {
                // The bound is too wide for this model and query (most rows pass it):
                // the fast kernel only adds its cost. The fp32 kernel gives the same bits.
                self.path = KernelPath::F32Avx512.resolve();
            }
        } else {
            self.exact.resize(sub.len(), 0.0);
            pq.score_block_with(self.path, sub, &mut self.exact);
            self.stats.exact += sub.len() as u64;
            for (i, s) in self.exact.iter().enumerate() {
                each(orig(i), *s);
            }
        }
        self.cand = cand;
        self.cand_idx = cand_idx;
        if left_out == f32::NEG_INFINITY {
            f32::NEG_INFINITY
        } else {
            kernel::score_upper_bound(left_out)
        }
    }

    /// The cascade's stages over a block: `cand` gets the rows no stage could rule out (in
    /// row order), `cand_idx` their indices in `rows`. Returns a certified upper bound
    /// (rounded up to f32) of the fp32 logits of the rows ruled out, `−∞` if none. A row is
    /// ruled out when its stage bound ([`CascadeQuery::upper`], `≥` the fp32 logit as a real
    /// number) is below `cut`, the logit under which no score reaches the k-th.
    fn cascade_filter(&mut self, pq: &PreparedQuery, cq: &CascadeQuery, rows: &[Embedding], cut: f32, cand: &mut Vec<Embedding>, cand_idx: &mut Vec<u32>) -> f32 {
        cand.clear();
        cand_idx.clear();
        let cut = cut as f64;
        let mut left = f64::NEG_INFINITY;
        let mut z = std::mem::take(&mut self.stage_z);
        let mut approx = std::mem::take(&mut self.approx);
        // On the AMX path the stages that suit the tile kernel run on it, the others not at
        // all (see crate::cascade); elsewhere every stage runs in fp32.
        let b3 = pq.mlp.b3;
        let tiles = self.path == KernelPath::Bf16Amx && cq.stages.iter().any(|st| st.tile_weights(b3).is_some());
        let mut first = true;
        // The linear stage first, on every path: `DIM` multiply-adds a row.
        if let Some(lin) = &cq.linear {
            left = lin.filter(rows, cut, cand_idx);
            cand.extend(cand_idx.iter().map(|i| rows[*i as usize]));
            self.stats.linear += rows.len() as u64;
            first = false;
        }
        for (s, stage) in cq.stages.iter().enumerate() {
            let on_tiles = if tiles { stage.tile_weights(b3) } else { None };
            if tiles && on_tiles.is_none() {
                continue;
            }
            let m = if first { rows.len() } else { cand.len() };
            if m == 0 {
                break;
            }
            z.resize(m, 0.0);
            let src = if first { rows } else { &cand[..] };
            match on_tiles {
                #[cfg(target_arch = "x86_64")]
                Some((fw, c_q)) => {
                    approx.resize(m, 0.0);
                    // SAFETY: the path is AMX and resolved, so available on this CPU; the
                    // stage's base is `fw.h1` long and `fast_block` checks the slices.
                    unsafe { kernel::fast_block(self.path, fw, &stage.base, c_q, embeddings_as_f32(src), m, &mut approx, &mut z, &mut self.scratch) };
                }
                _ => pq.stage_logits_with(self.path, stage, src, &mut z),
            }
            self.stats.stage[s] += m as u64;
            let mut kept = 0;
            for i in 0..m {
                let x = if first { rows[i] } else { cand[i] };
                let u = cq.upper(&x, z[i]);
                // `!(u < cut)`: a NaN bound (never produced) keeps the row too.
                if !(u < cut) {
                    if first {
                        cand.push(x);
                        cand_idx.push(i as u32);
                    } else {
                        cand[kept] = x;
                        cand_idx[kept] = cand_idx[i];
                    }
                    kept += 1;
                } else {
                    left = left.max(u);
                }
            }
            cand.truncate(kept);
            cand_idx.truncate(kept);
            first = false;
        }
        if first {
            // No stage ran (no rows): all go on.
            cand.extend_from_slice(rows);
            cand_idx.extend(0..rows.len() as u32);
        }
        self.approx = approx;
        self.stage_z = z;
        self.stats.survived += cand.len() as u64;
        kernel::f32_up(left)
    }

    /// The top-k step of a scan: offers to `top`, with its exact fp32 score, every row of the
    /// block that can enter it (rows whose certified bound is below the k-th score cannot,
    /// ties included, so skipping them changes nothing).
    pub fn offer_block(&mut self, pq: &PreparedQuery, ids: &[i64], rows: &[Embedding], top: &mut TopK) {
        assert_eq!(ids.len(), rows.len(), "offer_block: one id per row");
        let t = top.threshold();
        self.score_reaching(pq, rows, t, |i, s| {
            top.offer(ids[i], s);
        });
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
    fn block_kernel_matches_the_formula_and_is_bitwise_independent_of_blocking() {
        let j = test_json();
        let mlp = test_mlp();
        let q = emb(7);
        let pq = mlp.prepare(&q);
        let rows: Vec<Embedding> = (0..203).map(|i| emb(1000 + i)).collect();
        let mut all = vec![0f32; rows.len()];
        pq.score_block(&rows, &mut all);
        for (i, r) in rows.iter().enumerate() {
            let want = reference(&j, &q, r);
            assert!((all[i] - want).abs() < 1e-5, "{} vs {want}", all[i]);
            let mut one = [0f32];
            pq.score_block(std::slice::from_ref(r), &mut one);
            assert_eq!(one[0].to_bits(), all[i].to_bits(), "row {i} alone");
        }
        for start in [1usize, 3, 5, 17] {
            let mut part = vec![0f32; rows.len() - start];
            pq.score_block(&rows[start..], &mut part);
            for (i, s) in part.iter().enumerate() {
                assert_eq!(s.to_bits(), all[start + i].to_bits());
            }
        }
        let fallback = {
            let w = mlp.weights();
            let x = embeddings_as_f32(&rows[..9]);
            let mut h1 = vec![0f32; 9 * w.h1];
            affine_rows::<TILE_ROWS, 8>(x, 9, w.w1v_t, DIM, w.h1, pq.first_layer_base(), &mut h1, true);
            let mut h1b = vec![0f32; 9 * w.h1];
            affine(x, 9, w.w1v_t, DIM, w.h1, pq.first_layer_base(), &mut h1b, true);
            h1 == h1b
        };
        assert!(fallback, "portable path and SIMD path give the same bits");
    }

    #[test]
    fn dot_lanes_handles_ragged_lengths() {
        for n in [0usize, 1, 5, 16, 17, 64, 70] {
            let h: Vec<f32> = (0..n).map(|i| i as f32 * 0.5 - 3.0).collect();
            let w: Vec<f32> = (0..n).map(|i| 1.0 - i as f32 * 0.25).collect();
            let want: f64 = h.iter().zip(&w).map(|(a, b)| *a as f64 * *b as f64).sum();
            assert!((dot_lanes(&h, &w) as f64 - want).abs() < 1e-3 * (1.0 + want.abs()), "n={n}");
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
