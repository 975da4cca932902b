//! A certified cascade for monotone similarity heads: most rows of a top-k search are ruled
//! out by a network of a fraction of the first layer's units, and the answer stays exactly
//! the fp32 network's.
//!
//! # Why a truncated network bounds the full one
//!
//! A head is *monotone* when every layer-2 weight is `≥ 0` and every layer-3 weight `≤ 0`
//! (what `training/l2v_training/similarity.py`'s `project_monotone` enforces; detected
//! exactly at load, [`Cascade::new`]). Its layer-1 activations `h1 = relu(…)` are `≥ 0`, so
//! for any subset `S` of the layer-1 units, in real arithmetic on the same inputs (the row
//! `x` and the query's fp32 base `b = fl(W1q·q + b1)`), dropping the units outside `S`
//! removes non-negative terms `h1_j·W2_jk` from every `z2_k`, ReLU keeps the order, and
//! `w3 ≤ 0` turns a smaller `h2` into a larger logit: `z_S ≥ z`. Dropping layer-2 units
//! too (a subset `K`) removes non-positive terms `w3_k·h2_k` from the logit: `z_{S,K} ≥ z`.
//! A stage of `|S|` and `|K|` units costs `DIM·|S| + |S|·|K| + |K|` multiply-adds a row.
//!
//! The kernels compute neither in real arithmetic. With `ẑ` the fp32 kernel's logit and
//! `ẑ_S` the truncated network's by the same kernel, `|ẑ − z| ≤ E` and `|ẑ_S − z_S| ≤ E_S`,
//! so `ẑ ≤ ẑ_S + E_S + E`. Both bounds are the standard ones for chains of fused
//! multiply-adds (`|fl(Σ) − Σ| ≤ γ_n Σ|terms|`, `γ_n = n·u/(1 − n·u)`, `u = 2⁻²⁴`, any
//! order), carried through ReLU (1-Lipschitz) and the layers. Writing
//! `P1_j = |b_j| + Σ_i |x_i||W1_ij|` (it bounds `|a1_j|`, and `ĥ1_j ≤ (1+g1)P1_j`), with
//! `g1 = γ_{DIM+2}`, `g2 = γ_{h1+2}`, `g3 = γ_{h2+2}`:
//!
//! `d1_j ≤ g1·P1_j`, `d2_k ≤ g2(|b2_k| + Σ_j ĥ1_j|W2_jk|) + Σ_j d1_j|W2_jk|`,
//! `ĥ2_k ≤ (1+g2)(|b2_k| + Σ_j ĥ1_j|W2_jk|)`, `E ≤ g3(|b3| + Σ_k ĥ2_k|w3_k|) + Σ_k d2_k|w3_k|`,
//!
//! a linear form in `P1` with non-negative coefficients, so in `|x|` and `|b|`:
//! `E ≤ C + Σ_j c_j|b_j| + Σ_i α_i|x_i|`, the coefficients computed once per model in f64.
//! `E_S`'s bound is the same sums over `S ⊂` all units (and `K`) with `γ_{|S|+2} ≤ γ_{h1+2}`
//! (and `γ_{|K|+2} ≤ γ_{h2+2}`), so it is at most `E`'s, and the cascade's slack is twice `E`'s bound: `DIM` multiply-adds a row.
//! Subnormals (read as zero or flushed, should the process run with DAZ/FTZ) add at most
//! `2⁻¹²⁶` per value or step; a generous constant `τ` covers them through the same weights.
//! The slack is evaluated with its roundings covered by a relative margin, and `ẑ_S + slack`
//! in f64 with one more (see [`CascadeQuery::upper`]), so the upper bound is `≥ ẑ` as a real
//! number. A row whose bound is below the logit of the running k-th score
//! ([`crate::kernel::logit_cut`]) cannot enter the top k, ties included; the others go on to
//! the next stage and finally to the fast kernel and fp32 rescoring of
//! [`crate::similarity::BlockScorer`].
//!
//! # A linear stage first
//!
//! For any `λ_j, μ_k ∈ [0, 1]`, `relu(t) ≥ λt`. With `W2 ≥ 0`, `z2_k ≥ ℓ_k(x) = b2_k +
//! Σ_j W2_jk λ_j a1_j`, and then `relu(z2_k) ≥ μ_k ℓ_k(x)`; with `w3 ≤ 0` the real logit is
//! `z ≤ L(x) = b3 + Σ_k w3_k μ_k ℓ_k(x)`, which is *linear* in the row: `L(x) = c + u·x`,
//! `v_j = λ_j Σ_k w3_k μ_k W2_jk`, `u_i = Σ_j v_j W1_ij`, `c = b3 + Σ_k w3_k μ_k b2_k +
//! Σ_j v_j b_j`, all made once per query (in f64). So a row costs `DIM` multiply-adds
//! (and `DIM` for the slack), against `DIM·|S| + |S|·|K|` for a stage of `|S|×|K|` units:
//! [`LinearStage`] runs before the stages and rules out most far rows (their units are
//! mostly on where the query's are). Per query `λ_j = 1` for the units whose pre-activation
//! is positive at a row of zero mean (`b_j > 0`), else `0`, and `μ_k = 1` where `ℓ_k` is
//! positive there; any choice is certified.
//!
//! Rounding: `c` and `u` are sums of exact f64 products of f32 weights, each within
//! `γ_n` (f64, `n ≤ DIM + h1 + h2 + 4`) of its absolute sum, taken as `10⁻¹²` of it;
//! `u` is rounded to f32 (`2⁻²⁴` relative) and `u·x` is summed in f32 in 8 lanes of 4
//! products and 7 adds (`γ₁₂ < 2⁻²⁰` of `Σ|u_i x_i|`; the AVX2 path of eight rows at a
//! time, [`LinearStage::each_bound`], fuses the products and sums the lanes by a tree: 7
//! roundings a term), so the per-dimension slack
//! `β_i = 2⁻¹⁹|u_i|` covers both, added to the fp32 kernel's `α_i`: the bound is
//! `c + fl(u·x) + Σ(α_i + β_i)|x_i| + E's constant`, that sum's own roundings covered as in
//! [`CascadeQuery::upper`]. Underflow in the 64 products and sums adds at most `2⁻¹²⁶` each.
//! A query whose `Σ|u_i|·X_LIMIT` could leave f32's range gets no linear stage.
//!
//! # Which arithmetic
//!
//! On fp32 paths every stage runs the fp32 kernel. On the AMX path
//! ([`crate::kernel::KernelPath::Bf16Amx`]) the stages whose sizes suit the tile kernel
//! (multiples of 64) run on it instead, and the others are skipped: the tile kernel gives
//! a certified upper bound `ũ_S ≥ ẑ_S` of the truncated network's fp32 logit (the bound of
//! [`crate::kernel`], for the truncated weights, made once per query), and
//! `ũ_S + E_S + E ≥ ẑ` as before. A 64×64 stage on AMX costs about a quarter of the full
//! network there.
//!
//! Guards as the fast kernels': rows with a value beyond [`X_LIMIT`] (or NaN) always go on,
//! queries with a base beyond [`BASE_LIMIT`] get no cascade, and a model whose worst case at
//! those limits could overflow f32 (or that has subnormal weights) has none; within them no
//! step overflows, so the analysis holds for every row the cascade rules out.
//!
//! # Which units
//!
//! Any subset is certified; a good one makes `z_S` close to `z` for the many far rows. Per
//! query the layer-1 units are ranked by `E[h1_j] · Σ_k W2_jk|w3_k|`: how far unit `j` can
//! pull the logit down, times its expected activation over rows of unit-variance dimensions
//! (the encoder's), `E[relu(N(b_j, ‖W1_j‖²))]`; the layer-2 units by
//! `|w3_k| · relu(b2_k + Σ_j W2_jk E[h1_j])`. Stage `s` takes the first [`STAGES`]`[s]` of each.

use crate::embedding::{Embedding, DIM};
use crate::kernel::{self, FastWeights, MlpWeights, BASE_LIMIT, X_LIMIT};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

/// `(layer-1 units, layer-2 units)` of each stage, cheapest first (a row ruled out by a
/// stage skips the rest); stages larger than the model are left out. Multiples of 16.
pub const STAGES: [(usize, usize); 2] = [(32, 32), (64, 64)];
/// At most this many stages ([`Cascade::with_stages`]).
pub const MAX_STAGES: usize = 3;

static ENABLED: AtomicBool = AtomicBool::new(true);

/// Sets the process-wide default of [`crate::similarity::BlockScorer`]s made from now on
/// (`l2v.cascade`; tests and benchmarks force one). Answers are the same either way.
pub fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

/// The process-wide setting (on unless set).
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// A monotone model's cascade: what ranks the units per query, and the slack coefficients.
#[derive(Clone, Debug)]
pub struct Cascade {
    h1: usize,
    h2: usize,
    stages: Vec<(usize, usize)>,
    /// Whether the linear stage runs first ([`Cascade::with_linear`]).
    linear: bool,
    /// `Σ_k W2_jk·|w3_k|` per unit: how much one unit of activation lowers the logit at most.
    pull: Vec<f64>,
    /// `‖W1_j‖₂` per unit (the row half): the spread of its pre-activation.
    spread: Vec<f64>,
    /// Slack coefficients of `|x_i|`, rounded up.
    alpha: [f32; DIM],
    /// Slack coefficients of the query's `|b_j|`, and the constant.
    base_coef: Vec<f64>,
    c_model: f64,
}

/// One stage for one query: the chosen units' weights, gathered.
#[derive(Debug)]
pub(crate) struct Stage {
    pub(crate) units: usize,
    pub(crate) outputs: usize,
    /// `[DIM][units]`, `[units]`, `[units][outputs]`, `[outputs]`, `[outputs]`.
    pub(crate) w1v_t: Vec<f32>,
    pub(crate) base: Vec<f32>,
    pub(crate) w2_t: Vec<f32>,
    pub(crate) b2: Vec<f32>,
    pub(crate) w3: Vec<f32>,
    /// The stage's weights for the tile kernel and its bound's query constant (AMX
    /// split), made on first use by an AMX scorer; `None` if the stage does not suit it.
    fast: OnceLock<Option<(FastWeights, f32)>>,
}

impl Stage {
    /// Whether the tile kernel can run this stage (its sizes are multiples of 64).
    pub(crate) fn suits_tiles(&self) -> bool {
        self.units.is_multiple_of(64) && self.outputs.is_multiple_of(64)
    }

    /// The stage as the AMX kernel runs it, with the query constant of its bound.
    pub(crate) fn tile_weights(&self, b3: f32) -> Option<(&FastWeights, f32)> {
        let f = self.fast.get_or_init(|| {
            if !self.suits_tiles() {
                return None;
            }
            // `b1` only enters the range check there; the base bounds it (|b| ≤ BASE_LIMIT).
            let fw = FastWeights::new(self.units, self.outputs, &self.w1v_t, &self.base, &self.w2_t, &self.b2, &self.w3, b3)?;
            let c = fw.query_constants(&self.base)[1];
            c.is_finite().then_some((fw, c))
        });
        f.as_ref().map(|(fw, c)| (fw, *c))
    }
}

/// The linear stage for one query (module notes): the bound `c + u·x` of the real logit,
/// with every rounding covered.
#[derive(Debug)]
pub(crate) struct LinearStage {
    u: [f32; DIM],
    /// The fp32 kernel's `α` plus the stage's own `β`, rounded up.
    slack: [f32; DIM],
    /// `c` rounded up, and the slack's constant (non-negative).
    c: f64,
    constant: f64,
}

/// The cascade prepared for one query ([`Cascade::prepare`]).
#[derive(Debug)]
pub(crate) struct CascadeQuery {
    /// The linear stage, run before the others; `None` if off or out of range.
    pub(crate) linear: Option<LinearStage>,
    pub(crate) stages: Vec<Stage>,
    /// The query's part of the slack (`2(C + Σ c_j|b_j|)`), rounded up.
    constant: f64,
    alpha: [f32; DIM],
}

impl Cascade {
    /// The cascade of a model, if it is monotone (every `W2 ≥ 0`, every `w3 ≤ 0`, checked
    /// weight by weight), larger than the first stage, free of subnormal weights, and in
    /// range at the guards; `None` otherwise (its rows take today's path).
    pub fn new(w: &MlpWeights) -> Option<Cascade> {
        let (h1, h2) = (w.h1, w.h2);
        let stages: Vec<(usize, usize)> = STAGES.iter().copied().filter(|(u, o)| *u < h1 && *o <= h2).collect();
        if stages.is_empty() || h2 == 0 {
            return None;
        }
        if !w.is_monotone() {
            return None;
        }
        let subnormal = |v: &f32| *v != 0.0 && v.abs() < f32::MIN_POSITIVE;
        if [w.w1v_t, w.b1, w.w2_t, w.b2, w.w3, &[w.b3][..]].iter().any(|s| s.iter().any(subnormal)) {
            return None;
        }
        if !kernel::worst_case_in_range(h1, h2, w.w1v_t, w.b1, w.w2_t, w.b2, w.w3, w.b3) {
            return None;
        }
        let u = kernel::U_REF;
        let (g1, g2, g3) = (kernel::gamma(DIM + 2, u), kernel::gamma(h1 + 2, u), kernel::gamma(h2 + 2, u));
        // E ≤ g3|b3| + Σ_k |w3_k|(g3(1+g2) + g2)|b2_k| + Σ_j P1_j·c_j (module notes), with
        // c_j = Σ_k |w3_k||W2_jk|·(g3(1+g2)(1+g1) + g2(1+g1) + g1).
        let per_w2 = g3 * (1.0 + g2) * (1.0 + g1) + g2 * (1.0 + g1) + g1;
        let mut pull = vec![0f64; h1];
        for (j, p) in pull.iter_mut().enumerate() {
            *p = (0..h2).map(|k| w.w2_t[j * h2 + k] as f64 * (w.w3[k] as f64).abs()).sum();
        }
        let c: Vec<f64> = pull.iter().map(|p| p * per_w2).collect();
        let mut alpha = [0f32; DIM];
        for (i, a) in alpha.iter_mut().enumerate() {
            let s: f64 = (0..h1).map(|j| (w.w1v_t[i * h1 + j] as f64).abs() * c[j]).sum();
            // Twice: the full network's error and the truncated one's (at most the same).
            *a = kernel::f32_up(2.0 * s * (1.0 + 1e-12));
        }
        let sum_abs = |v: &[f32]| v.iter().map(|x| (*x as f64).abs()).sum::<f64>();
        let c_b = g3 * (w.b3 as f64).abs() + (0..h2).map(|k| (w.w3[k] as f64).abs() * (g3 * (1.0 + g2) + g2) * (w.b2[k] as f64).abs()).sum::<f64>();
        // Subnormals: at most 2^-126 per value read or step written, amplified at most by
        // each later layer's largest absolute row sum (plus one for the step itself).
        let a1 = (0..h1).map(|j| (0..DIM).map(|i| (w.w1v_t[i * h1 + j] as f64).abs()).sum::<f64>()).fold(0f64, f64::max) + 1.0;
        let a2 = (0..h2).map(|k| (0..h1).map(|j| w.w2_t[j * h2 + k] as f64).sum::<f64>()).fold(0f64, f64::max) + 1.0;
        let a3 = sum_abs(w.w3) + 1.0;
        let steps = (DIM + h1 + h2 + 8) as f64 * (h1 * h2) as f64;
        let tau = 16.0 * kernel::TINY * steps * a1 * a2 * a3;
        let spread = (0..h1).map(|j| (0..DIM).map(|i| (w.w1v_t[i * h1 + j] as f64).powi(2)).sum::<f64>().sqrt()).collect();
        Some(Cascade {
            h1,
            h2,
            stages,
            linear: true,
            pull,
            spread,
            alpha,
            base_coef: c.iter().map(|c| 2.0 * c).collect(),
            c_model: 2.0 * c_b + 2.0 * tau,
        })
    }

    /// The stages' sizes, `(layer-1 units, layer-2 units)`.
    pub fn stages(&self) -> &[(usize, usize)] {
        &self.stages
    }

    /// With other stages (every size a multiple of 16, at most the model's, at most
    /// [`MAX_STAGES`] of them; `None` otherwise): any subsets are certified, this only
    /// changes the speed (benchmarks compare them).
    pub fn with_stages(&self, stages: &[(usize, usize)]) -> Option<Cascade> {
        let ok = |(u, o): &(usize, usize)| *u > 0 && *o > 0 && u % 16 == 0 && o % 16 == 0 && *u <= self.h1 && *o <= self.h2;
        if stages.is_empty() || stages.len() > MAX_STAGES || !stages.iter().all(ok) {
            return None;
        }
        Some(Cascade { stages: stages.to_vec(), ..self.clone() })
    }

    /// Whether the linear stage runs first (it does unless turned off here).
    pub fn linear(&self) -> bool {
        self.linear
    }

    /// With the linear stage on or off (benchmarks compare; answers are the same).
    pub fn with_linear(&self, on: bool) -> Cascade {
        Cascade { linear: on, ..self.clone() }
    }

    /// The linear stage for a query's base (module notes); `None` where its worst case at
    /// the guard could leave f32's range.
    fn linear_stage(&self, w: &MlpWeights, base: &[f32], constant: f64) -> Option<LinearStage> {
        let (h1, h2) = (self.h1, self.h2);
        let lam: Vec<bool> = base.iter().map(|b| *b > 0.0).collect();
        // μ_k = 1 where ℓ_k is positive at x = 0 (λ_j a1_j = λ_j b_j there).
        let mu: Vec<bool> = (0..h2).map(|k| w.b2[k] as f64 + (0..h1).filter(|j| lam[*j]).map(|j| w.w2_t[j * h2 + k] as f64 * base[j] as f64).sum::<f64>() > 0.0).collect();
        // v_j ≤ 0: every term has the sign of w3_k ≤ 0 (W2 ≥ 0), so |v_j| is its own absolute sum.
        let v: Vec<f64> = (0..h1).map(|j| if lam[j] { (0..h2).filter(|k| mu[*k]).map(|k| w.w3[k] as f64 * w.w2_t[j * h2 + k] as f64).sum() } else { 0.0 }).collect();
        let mut c = w.b3 as f64;
        let mut c_abs = (w.b3 as f64).abs();
        for k in (0..h2).filter(|k| mu[*k]) {
            c += w.w3[k] as f64 * w.b2[k] as f64;
            c_abs += (w.w3[k] as f64 * w.b2[k] as f64).abs();
        }
        for j in 0..h1 {
            c += v[j] * base[j] as f64;
            c_abs += (v[j] * base[j] as f64).abs();
        }
        let mut u = [0f32; DIM];
        let mut slack = [0f32; DIM];
        let mut reach = 0f64;
        for i in 0..DIM {
            let (mut s, mut s_abs) = (0f64, 0f64);
            for j in 0..h1 {
                let t = v[j] * w.w1v_t[i * h1 + j] as f64;
                s += t;
                s_abs += t.abs();
            }
            u[i] = s as f32;
            let beta = (s.abs() + 1e-12 * s_abs) / 524_288.0 + 1e-12 * s_abs; // 2^-19|u_i| + f64's error
            slack[i] = kernel::f32_up((self.alpha[i] as f64 + beta) * (1.0 + 1e-12));
            reach += (s.abs() + slack[i] as f64) * X_LIMIT as f64;
        }
        if !(reach < 1e30 && c.abs() < 1e30) || u.iter().any(|v| !v.is_finite()) {
            return None;
        }
        // Underflow: at most 2^-126 for each of the 64 products and 14 sums of a row.
        let constant = constant + 128.0 * kernel::TINY;
        Some(LinearStage { u, slack, c: c + 1e-12 * c_abs + kernel::TINY, constant })
    }

    /// Ranks the units for a query's base `b` and gathers each stage's weights; `None` for a
    /// base beyond the guard.
    pub(crate) fn prepare(&self, w: &MlpWeights, base: &[f32]) -> Option<CascadeQuery> {
        if base.len() != self.h1 || base.iter().any(|b| !(b.abs() <= BASE_LIMIT)) {
            return None;
        }
        let e1: Vec<f64> = (0..self.h1).map(|j| expected_relu(base[j] as f64, self.spread[j])).collect();
        let order1 = ranking(&(0..self.h1).map(|j| e1[j] * self.pull[j]).collect::<Vec<_>>());
        let h2 = self.h2;
        let imp2: Vec<f64> = (0..h2).map(|k| (w.w3[k] as f64).abs() * (w.b2[k] as f64 + (0..self.h1).map(|j| w.w2_t[j * h2 + k] as f64 * e1[j]).sum::<f64>()).max(0.0)).collect();
        let order2 = ranking(&imp2);
        let stages = self
            .stages
            .iter()
            .map(|&(m, o)| {
                // Units in index order within a stage: the chains read weight rows in order.
                let mut units = order1[..m].to_vec();
                units.sort_unstable();
                let mut outs = order2[..o].to_vec();
                outs.sort_unstable();
                let mut w1v_t = Vec::with_capacity(DIM * m);
                for i in 0..DIM {
                    w1v_t.extend(units.iter().map(|&j| w.w1v_t[i * self.h1 + j]));
                }
                let mut w2_t = Vec::with_capacity(m * o);
                for &j in &units {
                    w2_t.extend(outs.iter().map(|&k| w.w2_t[j * h2 + k]));
                }
                Stage {
                    units: m,
                    outputs: o,
                    w1v_t,
                    base: units.iter().map(|&j| base[j]).collect(),
                    w2_t,
                    b2: outs.iter().map(|&k| w.b2[k]).collect(),
                    w3: outs.iter().map(|&k| w.w3[k]).collect(),
                    fast: OnceLock::new(),
                }
            })
            .collect();
        let constant = self.c_model + self.base_coef.iter().zip(base).map(|(c, b)| c * (*b as f64).abs()).sum::<f64>();
        let constant = constant * (1.0 + 1e-12) + 64.0 * kernel::TINY;
        let linear = if self.linear { self.linear_stage(w, base, constant) } else { None };
        Some(CascadeQuery { linear, stages, constant, alpha: self.alpha })
    }
}

/// Indices by descending value, ties to the smaller index.
fn ranking(v: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|a, b| v[*b].total_cmp(&v[*a]).then(a.cmp(b)));
    order
}

/// `E[relu(Y)]` for `Y ~ N(m, s²)`: `m·Φ(m/s) + s·φ(m/s)` (a ranking heuristic only, so
/// Φ's logistic approximation is plenty).
fn expected_relu(m: f64, s: f64) -> f64 {
    if s <= 0.0 {
        return m.max(0.0);
    }
    let t = m / s;
    let phi = (-0.5 * t * t).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let cdf = 1.0 / (1.0 + (-1.702 * t).exp());
    (m * cdf + s * phi).max(0.0)
}

impl LinearStage {
    /// A certified upper bound of the fp32 kernel's logit of row `x` (module notes); `+∞`
    /// for a row beyond the guard.
    #[inline(always)]
    pub(crate) fn upper(&self, x: &Embedding) -> f64 {
        let (mut dot, mut abs) = ([0f32; 8], [0f32; 8]);
        let mut ok = true;
        for ((xs, us), al) in x.0.chunks_exact(8).zip(self.u.chunks_exact(8)).zip(self.slack.chunks_exact(8)) {
            for l in 0..8 {
                let a = xs[l].abs();
                ok &= a <= X_LIMIT; // false for NaN
                dot[l] += xs[l] * us[l];
                abs[l] += a * al[l];
            }
        }
        if !ok {
            return f64::INFINITY;
        }
        let (s, e): (f32, f32) = (dot.iter().sum(), abs.iter().sum());
        // Non-negative e: 12 roundings, covered by 1 + 2^-16 (as in CascadeQuery::upper);
        // the f64 sum's three roundings by 2^-50 of the magnitudes.
        let e = e as f64 * (1.0 + 1.0 / 65536.0) + self.constant;
        let (c, s) = (self.c, s as f64);
        c + s + e + (c.abs() + s.abs() + e) / 1_125_899_906_842_624.0
    }

    /// Keeps the rows of `rows` whose bound reaches `cut` (indices into `keep`, in order);
    /// returns the largest bound of the others (`−∞` if none).
    pub(crate) fn filter(&self, rows: &[Embedding], cut: f64, keep: &mut Vec<u32>) -> f64 {
        let mut left = f64::NEG_INFINITY;
        self.each_bound(rows, |i, u| {
            // `!(u < cut)`: a NaN bound (never produced) keeps the row too.
            if !(u < cut) {
                keep.push(i as u32);
            } else {
                left = left.max(u);
            }
        });
        left
    }

    /// `each(i, bound of row i)` for every row, in order: eight rows at a time in AVX2
    /// registers where the CPU has them, else (and for the last `len % 8` rows) [`Self::upper`].
    #[inline]
    pub(crate) fn each_bound(&self, rows: &[Embedding], mut each: impl FnMut(usize, f64)) {
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if kernel::KernelPath::F32Avx2.available() {
            // SAFETY: AVX2 and FMA were just detected; the body reads whole groups of eight
            // rows inside the slice only.
            done = unsafe { self.each_bound_avx2(rows, &mut each) };
        }
        for (i, x) in rows.iter().enumerate().skip(done) {
            each(i, self.upper(x));
        }
    }

    /// The rows `..len − len % 8` of [`Self::each_bound`]; returns how many it did. Per row
    /// the dot product and the slack are four fused multiply-adds in 8 lanes, summed across
    /// the lanes by a 3-level tree: a term sees at most 4 + 3 = 7 roundings, within the 12
    /// [`Self::upper`]'s margins cover (module notes). The guard is an integer maximum of the
    /// |value| bits of the eight rows (a NaN's bits exceed every finite value's); a group
    /// with a value beyond it goes to [`Self::upper`] row by row. The f64 steps are
    /// [`Self::upper`]'s, in the same order (mul, add: no fusion), four rows a register.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn each_bound_avx2(&self, rows: &[Embedding], each: &mut impl FnMut(usize, f64)) -> usize {
        use std::arch::x86_64::*;
        let groups = rows.len() / 8;
        let x = crate::embedding::embeddings_as_f32(rows).as_ptr();
        // SAFETY (loads): `u` and `slack` are DIM = 32 floats; row r of a group is read at
        // x + (8g + r)·DIM .. + DIM, inside the slice for g < groups.
        let u: [__m256; 4] = std::array::from_fn(|c| unsafe { _mm256_loadu_ps(self.u.as_ptr().add(8 * c)) });
        let sl: [__m256; 4] = std::array::from_fn(|c| unsafe { _mm256_loadu_ps(self.slack.as_ptr().add(8 * c)) });
        let abs_mask = _mm256_set1_epi32(0x7fff_ffff);
        let limit = _mm256_set1_epi32(X_LIMIT.to_bits() as i32);
        let (grow, c) = (_mm256_set1_pd(1.0 + 1.0 / 65536.0), _mm256_set1_pd(self.c));
        let (constant, tiny) = (_mm256_set1_pd(self.constant), _mm256_set1_pd(1.0 / 1_125_899_906_842_624.0));
        let abs_pd = _mm256_castsi256_pd(_mm256_set1_epi64x(0x7fff_ffff_ffff_ffff));
        let mut out = [0f64; 8];
        for g in 0..groups {
            let (mut dot, mut mag) = ([_mm256_setzero_ps(); 8], [_mm256_setzero_ps(); 8]);
            let mut top = _mm256_setzero_si256();
            for r in 0..8 {
                let row = unsafe { x.add((8 * g + r) * DIM) };
                for ch in 0..4 {
                    let v = unsafe { _mm256_loadu_ps(row.add(8 * ch)) };
                    let a = _mm256_and_si256(_mm256_castps_si256(v), abs_mask);
                    top = _mm256_max_epi32(top, a);
                    dot[r] = _mm256_fmadd_ps(v, u[ch], dot[r]);
                    mag[r] = _mm256_fmadd_ps(_mm256_castsi256_ps(a), sl[ch], mag[r]);
                }
            }
            if _mm256_movemask_epi8(_mm256_cmpgt_epi32(top, limit)) != 0 {
                for r in 0..8 {
                    each(8 * g + r, self.upper(&rows[8 * g + r]));
                }
                continue;
            }
            let (s, e) = (sum_lanes(&dot), sum_lanes(&mag));
            for half in 0..2 {
                let (s, e) = if half == 0 {
                    (_mm256_cvtps_pd(_mm256_castps256_ps128(s)), _mm256_cvtps_pd(_mm256_castps256_ps128(e)))
                } else {
                    (_mm256_cvtps_pd(_mm256_extractf128_ps(s, 1)), _mm256_cvtps_pd(_mm256_extractf128_ps(e, 1)))
                };
                let e = _mm256_add_pd(_mm256_mul_pd(e, grow), constant);
                let mag = _mm256_add_pd(_mm256_add_pd(_mm256_and_pd(c, abs_pd), _mm256_and_pd(s, abs_pd)), e);
                let bound = _mm256_add_pd(_mm256_add_pd(_mm256_add_pd(c, s), e), _mm256_mul_pd(mag, tiny));
                // SAFETY: 4 f64 into out[4·half ..][..4].
                unsafe { _mm256_storeu_pd(out.as_mut_ptr().add(4 * half), bound) };
            }
            for (r, b) in out.iter().enumerate() {
                each(8 * g + r, *b);
            }
        }
        groups * 8
    }
}

/// The eight lane sums of eight 8-lane vectors, lane r the sum of `v[r]`: two levels of
/// pairwise horizontal adds and one of the 128-bit halves (three roundings per term).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn sum_lanes(v: &[std::arch::x86_64::__m256; 8]) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    // hadd(a, b) = [a0+a1, a2+a3, b0+b1, b2+b3 | a4+a5, a6+a7, b4+b5, b6+b7]
    let (h01, h23, h45, h67) = (_mm256_hadd_ps(v[0], v[1]), _mm256_hadd_ps(v[2], v[3]), _mm256_hadd_ps(v[4], v[5]), _mm256_hadd_ps(v[6], v[7]));
    // [Σ0lo, Σ1lo, Σ2lo, Σ3lo | Σ0hi, Σ1hi, Σ2hi, Σ3hi] over each 128-bit half
    let (q0, q1) = (_mm256_hadd_ps(h01, h23), _mm256_hadd_ps(h45, h67));
    // low halves of q0, q1 and high halves of q0, q1: lane r gets v[r]'s two half sums
    let lo = _mm256_permute2f128_ps(q0, q1, 0x20);
    let hi = _mm256_permute2f128_ps(q0, q1, 0x31);
    _mm256_add_ps(lo, hi)
}

impl CascadeQuery {
    /// A certified upper bound of the fp32 kernel's logit of row `x`, from its truncated
    /// logit `z_s` (module notes); `+∞` for a row beyond the guard.
    #[inline]
    pub(crate) fn upper(&self, x: &Embedding, z_s: f32) -> f64 {
        // Σ α_i|x_i| in 8 lanes (it vectorises), non-negative terms: at most 12 roundings
        // per term, a relative 2^-20, covered by the factor 1 + 2^-16 below.
        let mut lanes = [0f32; 8];
        let mut ok = true;
        for (xs, al) in x.0.chunks_exact(8).zip(self.alpha.chunks_exact(8)) {
            for l in 0..8 {
                let a = xs[l].abs();
                ok &= a <= X_LIMIT; // false for NaN
                lanes[l] += a * al[l];
            }
        }
        if !ok {
            return f64::INFINITY;
        }
        let s: f32 = lanes.iter().sum();
        // f64 from here: a handful of roundings of 2^-53 each, on non-negative values but
        // the last sum, covered by the factor 1 + 2^-30 and the 2^-30|z_s| term.
        let e = (s as f64 * (1.0 + 1.0 / 65536.0) + self.constant) * (1.0 + 1.0 / 1_073_741_824.0) + (z_s as f64).abs() / 1_073_741_824.0;
        z_s as f64 + e
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::tests::real_mlp;
    use crate::similarity::SimilarityMlp;
    use crate::synthetic;

    #[test]
    fn the_shipped_model_is_monotone_and_random_ones_are_not() {
        let real = real_mlp();
        // models/similarity.json is v3 (monotone); without it a random model stands in.
        if std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/similarity.json").is_file() {
            assert!(real.cascade().is_some(), "the shipped model should be monotone");
        }
        assert!(synthetic::random_mlp(3, 128, 64).cascade().is_none());
        assert!(synthetic::monotone_mlp(4, 256, 64).cascade().is_some());
    }

    #[test]
    fn one_wrong_sign_turns_the_cascade_off() {
        let base = synthetic::monotone_json(4, 256, 64);
        let mut j = base.clone();
        j["layers"][1]["weight"][3][5] = serde_json::json!(-1e-6);
        assert!(SimilarityMlp::from_json(j.to_string().as_bytes()).unwrap().cascade().is_none());
        let mut j = base.clone();
        j["layers"][2]["weight"][0][7] = serde_json::json!(1e-6);
        assert!(SimilarityMlp::from_json(j.to_string().as_bytes()).unwrap().cascade().is_none());
        assert!(SimilarityMlp::from_json(base.to_string().as_bytes()).unwrap().cascade().is_some());
        // The distance-shaped fixture is monotone too.
        assert!(synthetic::distance_mlp(1).cascade().is_some());
    }

    #[test]
    fn stage_bounds_contain_the_fp32_logit() {
        for (name, mlp) in [("real", real_mlp()), ("monotone", synthetic::monotone_mlp(4, 256, 64))] {
            let Some(default) = mlp.cascade() else {
                eprintln!("note: {name} is not monotone; nothing to test");
                continue;
            };
            // The default stages, and others that take every tile width of the stage kernel.
            let other = default.with_stages(&[(16, 16), (48, 32), (128, 48)]).expect("fits");
            assert!(default.with_stages(&[(20, 16)]).is_none() && default.with_stages(&[(16, 16); MAX_STAGES + 1]).is_none());
            for cascade in [default, &other] {
                let rows = synthetic::robot_log(3000, 8);
                let mut r = crate::util::SplitMix64(3);
                for qi in 0..20 {
                    let q = rows[(r.next_u64() % rows.len() as u64) as usize];
                    let pq = mlp.prepare(&q);
                    let cq = cascade.prepare(&mlp.weights(), pq.first_layer_base()).expect("in range");
                    let exact = crate::kernel::tests::exact_logits(&pq, &rows);
                    let best = exact.iter().fold(f32::NEG_INFINITY, |a, b| a.max(*b)) as f64;
                    let lin = cq.linear.as_ref().expect("the linear stage is on and in range");
                    let mut below = 0;
                    for i in 0..rows.len() {
                        let u = lin.upper(&rows[i]);
                        assert!(u >= exact[i] as f64, "{name} q{qi} linear stage row {i}: bound {u} < logit {}", exact[i]);
                        below += (u < best) as usize;
                    }
                    if qi == 0 {
                        let gap: f64 = (0..rows.len()).map(|i| lin.upper(&rows[i]) - exact[i] as f64).sum::<f64>() / rows.len() as f64;
                        eprintln!("{name} linear stage: mean bound − z {gap:.3}, {below} of {} rows below the best logit", rows.len());
                    }
                    for (si, stage) in cq.stages.iter().enumerate() {
                        let mut z = vec![0f32; rows.len()];
                        pq.stage_logits(stage, &rows, &mut z);
                        // The tile kernel's bound of the stage, where it runs (AMX).
                        let mut tile_upper = None;
                        #[cfg(target_arch = "x86_64")]
                        if let (true, Some((fw, c_q))) = (crate::kernel::KernelPath::Bf16Amx.available(), stage.tile_weights(mlp.weights().b3)) {
                            let (mut a, mut u) = (vec![0f32; rows.len()], vec![0f32; rows.len()]);
                            let mut scratch = crate::kernel::Scratch::default();
                            // SAFETY: AMX is available; fast_block checks the slices.
                            unsafe { kernel::fast_block(crate::kernel::KernelPath::Bf16Amx, fw, &stage.base, c_q, crate::similarity::embeddings_as_f32(&rows), rows.len(), &mut a, &mut u, &mut scratch) };
                            tile_upper = Some(u);
                        }
                        let mut below = 0;
                        for i in 0..rows.len() {
                            let u = cq.upper(&rows[i], z[i]);
                            assert!(u >= exact[i] as f64, "{name} q{qi} stage {si} row {i}: bound {u} < logit {}", exact[i]);
                            if let Some(t) = &tile_upper {
                                assert!(t[i] >= z[i], "{name} q{qi} stage {si} row {i}: tile bound {} < stage logit {}", t[i], z[i]);
                                assert!(cq.upper(&rows[i], t[i]) >= exact[i] as f64);
                            }
                            below += (u < exact.iter().fold(f32::NEG_INFINITY, |a, b| a.max(*b)) as f64) as usize;
                        }
                        if qi == 0 {
                            let gap: f64 = (0..rows.len()).map(|i| z[i] as f64 - exact[i] as f64).sum::<f64>() / rows.len() as f64;
                            let slack: f64 = (0..rows.len()).map(|i| cq.upper(&rows[i], z[i]) - z[i] as f64).sum::<f64>() / rows.len() as f64;
                            eprintln!("{name} stage {}×{} units: mean z_S − z {gap:.3}, mean slack {slack:.2e}, {below} of {} rows below the best logit", stage.units, stage.outputs, rows.len());
                        }
                    }
                }
            }
        }
    }

    /// The linear stage's bound holds on rows far from the data too: scaled up to near the
    /// guard, zero, with subnormal or signed-zero values; and it can be turned off.
    #[test]
    fn the_linear_stage_bounds_odd_rows() {
        for (name, mlp) in [("real", real_mlp()), ("monotone", synthetic::monotone_mlp(4, 256, 64)), ("distance", synthetic::distance_mlp(1))] {
            let Some(cascade) = mlp.cascade() else { continue };
            let data = synthetic::robot_log(500, 2);
            let mut rows = vec![Embedding([0.0; DIM]), Embedding([-0.0; DIM]), Embedding([f32::MIN_POSITIVE / 4.0; DIM])];
            for (i, e) in data.iter().enumerate().take(200) {
                let scale = [1.0f32, -1.0, 30.0, 1000.0, -4000.0][i % 5];
                rows.push(Embedding(std::array::from_fn(|d| if d % 7 == i % 7 { 1e-40 } else { e.0[d] * scale })));
            }
            for qi in 0..10 {
                let pq = mlp.prepare(&data[qi * 37]);
                let cq = cascade.prepare(&mlp.weights(), pq.first_layer_base()).expect("in range");
                let exact = crate::kernel::tests::exact_logits(&pq, &rows);
                match &cq.linear {
                    Some(lin) => (0..rows.len()).for_each(|i| assert!(lin.upper(&rows[i]) >= exact[i] as f64, "{name} q{qi} row {i}")),
                    None => eprintln!("note: {name} q{qi} has no linear stage (out of range)"),
                }
                assert!(cascade.with_linear(false).prepare(&mlp.weights(), pq.first_layer_base()).unwrap().linear.is_none());
            }
        }
    }

    /// The eight-row AVX2 bounds (where the CPU has AVX2) hold as the scalar ones do: on
    /// real rows and on odd ones (zero, subnormal, scaled near the guard, NaN and beyond the
    /// guard at every position of a group of eight, a tail shorter than eight), every bound
    /// is at least the fp32 logit, a guarded row's is `+∞`, the two ways agree to rounding,
    /// and `filter` keeps exactly the rows whose bound reaches the cut.
    #[test]
    fn eight_row_bounds_hold_like_the_scalar_ones() {
        if !crate::kernel::KernelPath::F32Avx2.available() {
            eprintln!("note: no AVX2 here; each_bound is the scalar bound");
        }
        for (name, mlp) in [("real", real_mlp()), ("monotone", synthetic::monotone_mlp(4, 256, 64))] {
            let Some(cascade) = mlp.cascade() else { continue };
            let data = synthetic::robot_log(1000, 5);
            let mut rows: Vec<Embedding> = data[..600].to_vec();
            rows.extend([Embedding([0.0; DIM]), Embedding([-0.0; DIM]), Embedding([f32::MIN_POSITIVE / 4.0; DIM])]);
            for i in 0..64 {
                let mut e = data[600 + i];
                match i % 4 {
                    0 => e.0[i % DIM] = f32::NAN,
                    1 => e.0[(i * 5) % DIM] = X_LIMIT * 1.5,
                    2 => e.0.iter_mut().for_each(|v| *v *= 3000.0),
                    _ => e.0[i % DIM] = -X_LIMIT,
                }
                rows.push(e);
            }
            rows.extend_from_slice(&data[700..705]); // 672 + 5: a tail of 5
            for qi in 0..8 {
                let pq = mlp.prepare(&data[qi * 97]);
                let cq = cascade.prepare(&mlp.weights(), pq.first_layer_base()).expect("in range");
                let Some(lin) = cq.linear.as_ref() else { continue };
                let exact = crate::kernel::tests::exact_logits(&pq, &rows);
                let mut bounds = vec![f64::NAN; rows.len()];
                lin.each_bound(&rows, |i, u| bounds[i] = u);
                for (i, x) in rows.iter().enumerate() {
                    let (u, s) = (bounds[i], lin.upper(x));
                    let guarded = x.0.iter().any(|v| !(v.abs() <= X_LIMIT));
                    if guarded {
                        assert_eq!(u, f64::INFINITY, "{name} q{qi} row {i}: a guarded row");
                        continue;
                    }
                    assert!(u >= exact[i] as f64, "{name} q{qi} row {i}: bound {u} < logit {}", exact[i]);
                    assert!((u - s).abs() <= 1e-5 * (1.0 + s.abs()), "{name} q{qi} row {i}: {u} vs scalar {s}");
                }
                let mut sorted = bounds.clone();
                sorted.sort_by(f64::total_cmp);
                for cut in [sorted[10], sorted[rows.len() / 2], sorted[rows.len() - 80]] {
                    let mut keep = Vec::new();
                    let left = lin.filter(&rows, cut, &mut keep);
                    let want: Vec<u32> = (0..rows.len() as u32).filter(|i| !(bounds[*i as usize] < cut)).collect();
                    assert_eq!(keep, want, "{name} q{qi} cut {cut}");
                    let max_left = bounds.iter().copied().filter(|u| *u < cut).fold(f64::NEG_INFINITY, f64::max);
                    assert_eq!(left, max_left);
                }
            }
        }
    }

    #[test]
    fn guarded_rows_and_queries() {
        let mlp = synthetic::monotone_mlp(4, 256, 64);
        let cascade = mlp.cascade().unwrap();
        let rows = synthetic::robot_log(10, 1);
        let pq = mlp.prepare(&rows[0]);
        let cq = cascade.prepare(&mlp.weights(), pq.first_layer_base()).unwrap();
        let mut bad = rows[1];
        bad.0[4] = f32::NAN;
        assert_eq!(cq.upper(&bad, -50.0), f64::INFINITY);
        bad.0[4] = X_LIMIT * 2.0;
        assert_eq!(cq.upper(&bad, -50.0), f64::INFINITY);
        let lin = cq.linear.as_ref().expect("in range");
        assert_eq!(lin.upper(&bad), f64::INFINITY);
        bad.0[4] = f32::NAN;
        assert_eq!(lin.upper(&bad), f64::INFINITY);
        let huge = mlp.prepare(&Embedding([1e20; DIM]));
        assert!(cascade.prepare(&mlp.weights(), huge.first_layer_base()).is_none());
    }
}
