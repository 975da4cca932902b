//! Which arithmetic scores a block of rows, and the fast bf16 kernels with their certified
//! error bounds.
//!
//! The exact score of a row is what the fp32 block kernel of [`crate::similarity`] computes
//! (the same bits on every fp32 path: scalar, AVX2, AVX-512). A top-k search need not
//! compute it for every row: a fast kernel in bf16 gives each row an approximate logit `z̃`
//! *and* a certified bound `E` with `|z̃ − ẑ| ≤ E`, `ẑ` being the fp32 kernel's logit. A row
//! whose upper bound `z̃ + E` is below the logit of the running k-th score cannot enter the
//! top k, so only the others are rescored in fp32 — and the answer is exactly the fp32
//! network's, ties included. [`crate::similarity::BlockScorer`] does that; this module holds
//! the arithmetic and the choice of path ([`KernelPath`], [`set_kernel_path`]). For a
//! monotone head, [`crate::cascade`] first rules rows out with truncated networks (their
//! 64×64 stage on the AMX kernel below, with this bound for the truncated weights).
//!
//! Two fast kernels:
//!
//! * **AMX** (`tdpbf16ps`, [`KernelPath::Bf16Amx`]), "bf16x3": every multiply-add becomes
//!   three bf16 products `x_hi·W_hi + x_lo·W_hi + x_hi·W_lo` with fp32 accumulation, which
//!   keeps about 16 bits of each operand, so the bound is a few thousandths of a logit and
//!   a top-200 of 1M rows rescores ~0.3 % of them. 3× the products, but a tile product does
//!   8,192 multiply-adds. ≈ 60–80 ns a row against ≈ 340 for fp32 AVX-512.
//! * **AVX512-BF16** (`vdpbf16ps`, [`KernelPath::Bf16Avx512`]): one bf16 product per
//!   multiply-add, so the bound (8 bits per operand) is looser. What it is worth depends on
//!   the CPU and the model (docs/results/kernels.md): on AMD EPYC with AVX512-BF16 (no AMX)
//!   its kernel takes a third of fp32's time and, with the shipped 256×64 head, rescores
//!   0.3 % of 1M rows: an exact top-200 2.9–4.1× faster. On Intel (Sapphire Rapids) `vdpbf16ps`
//!   does no more multiply-adds per cycle than fp32 FMA, and with the earlier 128×64 head
//!   the bound was wider than the scores' spread (68–85 % rescored): slower than fp32.
//!   [`KernelPath::Auto`] takes it where AMX is not available, and a scorer falls back to
//!   fp32 when it rescores more than a quarter of its rows (`similarity::AUTO_FALLBACK_ROWS`).
//!
//! # The bound (why it is certified)
//!
//! Notation: `x` a row, `W1` (row half, `DIM × h1`), `b` = `W1q·q + b1` (the query's fp32
//! base, the same in both paths), `W2` (`h1 × h2`), `b2`, `w3`, `b3`. The fp32 path computes
//! `â1 = fl(b + x·W1)` (a chain of FMAs), `ĥ1 = relu(â1)`, `â2 = fl(b2 + ĥ1·W2)`,
//! `ĥ2 = relu(â2)`, `ẑ = fl(ĥ2·w3 + b3)`. The fast path computes the same with each input `y`
//! of a layer represented as `x' = x_hi + x_lo` and each weight as `W' = W_hi + W_lo` (bf16
//! values; `x_lo = W_lo = 0` for the single-product kernel), the product `x_lo·W_lo` left out,
//! fp32 accumulation, the last layer in fp32. `γ_n = n·u/(1 − n·u)` bounds the relative error
//! of a sum with `n` roundings of unit `u` in any order: `u = 2⁻²⁴` for the fp32 kernel (IEEE
//! FMA), `u = 2⁻²³` for the bf16 instructions (twice RNE's, so any internal rounding of their
//! fp32 adds is covered). Per element: `|y − x'| ≤ u_in·|y|`, `|x_hi| ≤ κ|y|`,
//! `|x_lo| ≤ ρ|y|`, with (`u_in`, `κ`, `ρ`) = (2⁻⁸, 1+2⁻⁸, 0) for one RNE bf16 and
//! (2⁻¹⁵, 1, 2⁻⁷(1+2⁻⁸)) for the split (`x_hi` = `x` truncated to bf16, `x_lo` = RNE of the
//! exact remainder); `ΔW = |W − W'|` is computed exactly per weight at load.
//!
//! For one layer with fast input `ỹ`, fp32 input `ŷ` and `|ỹ − ŷ| ≤ d` (d = 0 for layer 1),
//! `x'W' − ŷW = (x' − ŷ)W' + ŷ(W' − W) − x_lo·W_lo` and `|ŷ| ≤ |ỹ| + d` give the error of the
//! output pre-activations
//!
//! `d_out ≤ (γ_f + γ_r)|bias| + Σ |ỹ|·M + Σ d·N`, with
//! `M = u_in|W'| + ΔW + ρ|W_lo| + γ_f(κ|W_hi| + ρ|W_hi| + κ|W_lo|) + γ_r|W|`,
//! `N = |W'| + ΔW + γ_r|W|`
//!
//! (`γ_f` over the fast products and the bias, `γ_r` over the fp32 chain). ReLU is
//! 1-Lipschitz, so the same `d` bounds the activations. The last layer, fp32 in both paths:
//! `|z̃ − ẑ| ≤ 2γ₃(|b3| + Σ h̃2|w3|) + Σ (1+γ₃)|w3|·d2`. Every coefficient is non-negative,
//! so substituting layer into layer gives one linear form
//!
//! `E = C_q + Σ_i α_i|x_i| + Σ_j β_j h̃1_j + Σ_k γ_k h̃2_k`, with `g2 = (1+γ₃)|w3|`,
//! `g1 = N2·g2`, `α = M1·g1`, `β = M2·g2`, `γ = 2γ₃|w3|`,
//! `C_q = 2γ₃|b3| + (γ_f+γ_r)₂ Σ g2|b2| + (γ_f+γ_r)₁ Σ g1|b| + τ`,
//!
//! where `τ` covers subnormals read or written as zero (bf16 conversion and the tile and
//! dot-product instructions flush them: at most `2⁻¹²⁶` per value or step). The
//! coefficients are computed in f64 and rounded up to f32; the kernels evaluate `E` with
//! every operation rounded toward +∞ (AVX-512 embedded rounding), and `z̃ + E` likewise, so
//! the computed upper bound is `≥ ẑ` as a real number, not merely approximately. The bound
//! costs `DIM + h1 + h2` multiply-adds per row (224 of 12,352): the products of absolute
//! values fold into the three vectors at model load. It assumes every rounding error at its
//! worst, so it is 100–1000× the error actually seen (the tests print both).
//!
//! From logit to score: the fp32 sigmoid `1/(1 + exp(−z))` is within a relative `2⁻²⁰` of
//! the real one (libm's `expf` within 2 ulp, two roundings), so [`logit_cut`] turns the k-th
//! score `t` into a logit `L` with `z < L ⇒ fl(sigmoid(z)) < t`, and [`score_upper_bound`]
//! turns a logit bound into a score bound the same way.
//!
//! # Guards
//!
//! A row with a value of magnitude above [`X_LIMIT`] (or NaN), or a query whose base is
//! above [`BASE_LIMIT`], gets bound `+∞` (always rescored); a model whose worst case at those
//! limits could overflow f32, or whose hidden sizes are not multiples of 64, has no fast
//! path. So the fast arithmetic never overflows and the analysis applies to every row it
//! clears.
//!
//! # AMX and the process
//!
//! Linux lends the AMX tile state only on request (`arch_prctl(ARCH_REQ_XCOMP_PERM)`, done
//! once by [`amx_enabled`]; without it the first tile instruction kills the process). Each
//! call loads the tile configuration and releases the tiles when done, so a context switch
//! between calls saves no tile data.

use crate::embedding::DIM;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

/// Read-only view of the weights, for analyses of the network such as interval bounds.
/// Matrices are row-major and transposed (`[in][out]`), as the kernel reads them.
pub struct MlpWeights<'a> {
    pub h1: usize,
    pub h2: usize,
    /// `[DIM][h1]`: the row half of the first layer.
    pub w1v_t: &'a [f32],
    pub b1: &'a [f32],
    /// `[h1][h2]`.
    pub w2_t: &'a [f32],
    pub b2: &'a [f32],
    /// `[h2]`.
    pub w3: &'a [f32],
    pub b3: f32,
}

impl MlpWeights<'_> {
    /// A *monotone* head: every layer-2 weight `≥ 0` and every layer-3 weight `≤ 0`, checked
    /// weight by weight (`>= 0.0` is false for NaN), so the logit never rises when a layer-1
    /// activation does (what the cascade and the bounds' corner shortcut rest on).
    pub fn is_monotone(&self) -> bool {
        self.w2_t.iter().all(|v| *v >= 0.0) && self.w3.iter().all(|v| *v <= 0.0)
    }
}

/// The arithmetic that scores a block; see [`set_kernel_path`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum KernelPath {
    /// The fastest available: AMX where it runs, else AVX512-BF16, else the best fp32
    /// kernel. A scorer on a fast path that rescores more than a quarter of its rows turns
    /// to fp32 (`similarity::AUTO_FALLBACK_ROWS`): where the single-product bound is wider
    /// than the scores' spread, the fast kernel only adds its cost. See
    /// docs/results/kernels.md.
    Auto = 0,
    /// fp32, portable (`mul_add`): every row exact, slowest.
    F32Scalar = 1,
    /// fp32, AVX2 + FMA: every row exact.
    F32Avx2 = 2,
    /// fp32, AVX-512F: every row exact.
    F32Avx512 = 3,
    /// bf16 dot products (AVX512-BF16) with certified bounds; fp32 rescoring (AVX-512).
    Bf16Avx512 = 4,
    /// bf16 tile products (AMX-BF16) with certified bounds; fp32 rescoring (AVX-512).
    Bf16Amx = 5,
}

/// Which fp32 kernel computes exact scores (all give the same bits).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum ExactKernel {
    Scalar,
    Avx2,
    Avx512,
}

impl KernelPath {
    pub const ALL: [KernelPath; 6] =
        [KernelPath::Auto, KernelPath::F32Scalar, KernelPath::F32Avx2, KernelPath::F32Avx512, KernelPath::Bf16Avx512, KernelPath::Bf16Amx];

    /// The setting's spelling (`auto`, `f32-scalar`, `f32-avx2`, `f32-avx512`, `bf16-avx512`,
    /// `bf16-amx`).
    pub fn name(self) -> &'static str {
        match self {
            KernelPath::Auto => "auto",
            KernelPath::F32Scalar => "f32-scalar",
            KernelPath::F32Avx2 => "f32-avx2",
            KernelPath::F32Avx512 => "f32-avx512",
            KernelPath::Bf16Avx512 => "bf16-avx512",
            KernelPath::Bf16Amx => "bf16-amx",
        }
    }

    pub fn from_name(s: &str) -> Option<KernelPath> {
        KernelPath::ALL.into_iter().find(|p| p.name().eq_ignore_ascii_case(s.trim()))
    }

    /// Whether this CPU (and OS) can run the path. `Auto` always can.
    pub fn available(self) -> bool {
        match self {
            KernelPath::Auto | KernelPath::F32Scalar => true,
            KernelPath::F32Avx2 => cpu().avx2,
            KernelPath::F32Avx512 => cpu().avx512,
            KernelPath::Bf16Avx512 => cpu().avx512bf16,
            KernelPath::Bf16Amx => cpu().avx512bf16 && amx_enabled(),
        }
    }

    /// The path that runs: `Auto` becomes the fastest available (see [`KernelPath::Auto`]);
    /// an unavailable path falls back to the best fp32 kernel that runs (AVX-512, AVX2,
    /// scalar), never to a slower one than asked for.
    pub fn resolve(self) -> KernelPath {
        if self.available() && self != KernelPath::Auto {
            return self;
        }
        if self == KernelPath::Auto {
            if let Some(fast) = [KernelPath::Bf16Amx, KernelPath::Bf16Avx512].into_iter().find(|p| p.available()) {
                return fast;
            }
        }
        let f32_from = match self {
            KernelPath::F32Avx2 => 1,
            KernelPath::F32Scalar => 2,
            _ => 0,
        };
        [KernelPath::F32Avx512, KernelPath::F32Avx2, KernelPath::F32Scalar][f32_from..].iter().copied().find(|p| p.available()).unwrap_or(KernelPath::F32Scalar)
    }

    /// Whether the path has a fast approximate kernel (with bounds) in front of fp32.
    pub fn is_fast(self) -> bool {
        matches!(self, KernelPath::Bf16Avx512 | KernelPath::Bf16Amx)
    }

    /// The fp32 kernel of a resolved path.
    pub(crate) fn exact(self) -> ExactKernel {
        match self {
            KernelPath::F32Scalar => ExactKernel::Scalar,
            KernelPath::F32Avx2 => ExactKernel::Avx2,
            _ if cpu().avx512 => ExactKernel::Avx512,
            _ if cpu().avx2 => ExactKernel::Avx2,
            _ => ExactKernel::Scalar,
        }
    }
}

static PATH: AtomicU8 = AtomicU8::new(KernelPath::Auto as u8);

/// Sets the process-wide path: what [`crate::similarity::BlockScorer::new`],
/// `PreparedQuery::score_block` and the evaluators use. Every path gives the same answers;
/// this only picks the speed (an extension setting, or tests and benchmarks forcing one).
pub fn set_kernel_path(p: KernelPath) {
    PATH.store(p as u8, Ordering::Relaxed);
}

/// The process-wide setting (possibly `Auto`; see [`KernelPath::resolve`]).
pub fn kernel_path() -> KernelPath {
    let v = PATH.load(Ordering::Relaxed);
    KernelPath::ALL.into_iter().find(|p| *p as u8 == v).unwrap_or(KernelPath::Auto)
}

#[derive(Clone, Copy, Default)]
struct Cpu {
    avx2: bool,
    avx512: bool,
    avx512bf16: bool,
    amx: bool,
}

fn cpu() -> Cpu {
    static CPU: OnceLock<Cpu> = OnceLock::new();
    *CPU.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            let avx512 = has!("avx512f") && has!("fma");
            Cpu {
                avx2: has!("avx2") && has!("fma"),
                avx512,
                avx512bf16: avx512 && has!("avx512bw") && has!("avx512vl") && has!("avx512bf16"),
                amx: amx_cpuid(),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Cpu::default()
    })
}

/// AMX-TILE and AMX-BF16 by CPUID, and the OS saving tile state (XCR0 bits 17 and 18).
#[cfg(target_arch = "x86_64")]
fn amx_cpuid() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count, _xgetbv};
    // Leaf 7 is read only if the CPU reports it.
    let (max_leaf, leaf1) = (__cpuid(0).eax, __cpuid(1));
    if max_leaf < 7 || leaf1.ecx & (1 << 27) == 0 {
        return false; // no leaf 7, or no OSXSAVE (so no XGETBV)
    }
    let l7 = __cpuid_count(7, 0);
    let (bf16, tile) = (l7.edx & (1 << 22) != 0, l7.edx & (1 << 24) != 0);
    // SAFETY: OSXSAVE is set, so XGETBV is enabled.
    let xcr0 = unsafe { _xgetbv(0) };
    bf16 && tile && xcr0 & (0b11 << 17) == 0b11 << 17
}

/// Whether AMX can be used by this process: the CPU has it and Linux granted the tile data
/// state (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`, asked once per process;
/// without it the first tile instruction would kill the process).
pub fn amx_enabled() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(|| {
        #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
        {
            if !cpu().amx {
                return false;
            }
            const SYS_ARCH_PRCTL: usize = 158;
            const ARCH_REQ_XCOMP_PERM: usize = 0x1023;
            const XFEATURE_XTILEDATA: usize = 18;
            let ret: isize;
            // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM) only changes which xstate features
            // this process may use; it reads and writes no user memory. `syscall` clobbers
            // rcx and r11, declared.
            unsafe {
                std::arch::asm!("syscall", inlateout("rax") SYS_ARCH_PRCTL as isize => ret, in("rdi") ARCH_REQ_XCOMP_PERM,
                    in("rsi") XFEATURE_XTILEDATA, lateout("rcx") _, lateout("r11") _, options(nostack));
            }
            ret == 0
        }
        #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
        false
    })
}

// ---------------------------------------------------------------------------------------
// Constants of the bound
// ---------------------------------------------------------------------------------------

/// fp32 unit roundoff of the fp32 kernels (IEEE FMA, round to nearest even).
pub(crate) const U_REF: f64 = 1.0 / 16_777_216.0; // 2^-24
/// fp32 accumulation unit of the bf16 instructions: twice the RNE unit, so the bound holds
/// whatever rounding their internal fp32 adds use (RNE, or a directed one).
const U_FAST: f64 = 1.0 / 8_388_608.0; // 2^-23
/// Relative error of the fp32 sigmoid `1/(1+exp(−z))` against the real one (see the notes).
const SIGMOID_REL: f64 = 1.0 / 1_048_576.0; // 2^-20
/// Rows with a larger |value| are always rescored; queries with a larger |base| too.
pub const X_LIMIT: f32 = 65536.0;
pub const BASE_LIMIT: f32 = 1.0e12;
/// The fast path must stay far below f32's range at the limits.
const SAFE_MAGNITUDE: f64 = 1.0e30;
pub(crate) const TINY: f64 = 1.1754943508222875e-38; // 2^-126, the largest flushed magnitude

/// `γ_n`: relative error bound of a sum with `n` roundings of unit `u`.
pub(crate) fn gamma(n: usize, u: f64) -> f64 {
    n as f64 * u / (1.0 - n as f64 * u)
}

/// `v` as f32, rounded up (so an f64 bound stays a bound).
pub(crate) fn f32_up(v: f64) -> f32 {
    let f = v as f32;
    if (f as f64) < v {
        f.next_up()
    } else {
        f
    }
}

/// Round to nearest even to bf16, subnormals flushed to zero as the hardware reads them.
pub(crate) fn bf16_bits(v: f32) -> u16 {
    if v.abs() < f32::MIN_POSITIVE {
        return ((v.to_bits() >> 16) & 0x8000) as u16;
    }
    let b = v.to_bits();
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

pub fn bf16_value(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// The largest bf16 at most `v` (finite `v`; a box's low side kept in bf16 stays below).
pub fn bf16_below(v: f32) -> u16 {
    // Truncation rounds toward zero: below for positives, above for negatives, where one
    // more unit in the last place (a larger magnitude) is below.
    let t = (v.to_bits() >> 16) as u16;
    if bf16_value(t) <= v { t } else { t + 1 }
}

/// The smallest bf16 at least `v` (finite `v`).
pub fn bf16_above(v: f32) -> u16 {
    let t = (v.to_bits() >> 16) as u16;
    if bf16_value(t) >= v { t } else { t + 1 }
}

/// How a fast kernel represents values in bf16, which sets its bound's constants.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Split {
    /// One product per multiply-add: inputs and weights rounded to nearest bf16
    /// (`|x̃ − x| ≤ 2⁻⁸|x|`). Cheapest; the bound is a few tenths of a logit.
    Single,
    /// Three products, `x_hi·W_hi + x_lo·W_hi + x_hi·W_lo` ("bf16x3"): `x_hi` is `x`
    /// truncated to bf16, `x_lo = bf16(x − x_hi)` (so `|x − x_hi − x_lo| ≤ 2⁻¹⁵|x|` and
    /// `|x_lo| ≤ 2⁻⁷(1+2⁻⁸)|x|`), `W_hi = bf16(W)`, `W_lo = bf16(W − W_hi)`. Three times
    /// the tile products, a bound about a hundred times tighter.
    Triple,
}

/// The coefficients of one kernel's bound `E = C_q + α·|x| + β·h̃1 + γ·h̃2` (module notes).
#[derive(Clone, Debug)]
pub(crate) struct BoundCoefficients {
    pub(crate) alpha: Vec<f32>,
    pub(crate) beta: Vec<f32>,
    pub(crate) gamma: Vec<f32>,
    /// The query's term: `C_q = c_model + Σ_j base_coef_j·|b_j|`.
    base_coef: Vec<f64>,
    c_model: f64,
}

/// One layer's weights as the fast kernel uses them: `hi` and `lo` bf16 (lo zero for
/// [`Split::Single`]), and per weight the coefficients `M` (of the fast input `|ỹ|`) and `N`
/// (of the error `d` the input already carries) of the layer's output error (module notes).
struct LayerSplit {
    hi: Vec<u16>,
    lo: Vec<u16>,
    m: Vec<f64>,
    n: Vec<f64>,
    /// `|W_hi| + |W_lo| + |W|` per weight, for the flush term.
    mag: Vec<f64>,
    /// Coefficient of `|bias|` (fast and fp32 roundings).
    bias: f64,
}

fn layer_split(w_t: &[f32], n_in: usize, split: Split) -> LayerSplit {
    let (u_in, kappa, rho, products) = match split {
        Split::Single => (1.0 / 256.0, 1.0 + 1.0 / 256.0, 0.0, 1),
        Split::Triple => (1.0 / 32768.0, 1.0, (1.0 + 1.0 / 256.0) / 128.0, 3),
    };
    // Roundings per output: every product and the bias (added first or last), plus one.
    let g_fast = gamma(products * n_in + 2, U_FAST);
    let g_ref = gamma(n_in + 2, U_REF);
    let mut l = LayerSplit { hi: vec![0; w_t.len()], lo: vec![0; w_t.len()], m: vec![0.0; w_t.len()], n: vec![0.0; w_t.len()], mag: vec![0.0; w_t.len()], bias: g_fast + g_ref };
    for (i, &w) in w_t.iter().enumerate() {
        let hi = bf16_bits(w);
        let lo = if split == Split::Triple { bf16_bits(w - bf16_value(hi)) } else { 0 };
        let (wh, wl, w) = (bf16_value(hi) as f64, bf16_value(lo) as f64, w as f64);
        let wp = wh + wl;
        let dw = (w - wp).abs();
        l.hi[i] = hi;
        l.lo[i] = lo;
        // x'W' − ŷW = (x' − ŷ)W' + ŷ(W' − W) − x_lo·W_lo, |x' − ŷ| ≤ u_in|ỹ| + d, |ŷ| ≤ |ỹ| + d,
        // and the two accumulations (fast over |x_hi W_hi| + |x_lo W_hi| + |x_hi W_lo|, fp32
        // over |ŷ W|).
        l.m[i] = u_in * wp.abs() + dw + rho * wl.abs() + g_fast * (kappa * wh.abs() + rho * wh.abs() + kappa * wl.abs()) + g_ref * w.abs();
        l.n[i] = wp.abs() + dw + g_ref * w.abs();
        l.mag[i] = wh.abs() + wl.abs() + w.abs();
    }
    l
}

/// A 64-byte aligned buffer: tile rows and zmm loads that straddle two cache lines cost
/// two accesses (measured: the AMX kernel ran at half speed on plain `Vec` storage).
#[derive(Clone, Debug, Default)]
pub(crate) struct Aligned {
    lines: Vec<Line>,
}

#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
struct Line([u8; 64]);

impl Aligned {
    fn from_u16(v: &[u16]) -> Aligned {
        let mut a = Aligned::default();
        a.fit(v.len() * 2);
        for (i, x) in v.iter().enumerate() {
            a.lines[i / 32].0[(i % 32) * 2..(i % 32) * 2 + 2].copy_from_slice(&x.to_le_bytes());
        }
        a
    }

    /// At least `bytes` long (new bytes zero).
    fn fit(&mut self, bytes: usize) {
        self.lines.resize(bytes.div_ceil(64), Line([0; 64]));
    }

    pub(crate) fn bytes(&self) -> usize {
        self.lines.len() * 64
    }

    pub(crate) fn ptr<T>(&self) -> *const T {
        self.lines.as_ptr() as *const T
    }

    pub(crate) fn mut_ptr<T>(&mut self) -> *mut T {
        self.lines.as_mut_ptr() as *mut T
    }
}

/// `[n_in][n_out]` to the bf16 pair layout `[n_in/2][n_out][2]` of `vdpbf16ps` and of AMX B
/// tiles: rows `2p` and `2p+1` of an output side by side.
fn pairs(v: &[u16], n_in: usize, n_out: usize) -> Vec<u16> {
    let mut p = vec![0u16; n_in * n_out];
    for i in 0..n_in {
        for o in 0..n_out {
            p[((i / 2) * n_out + o) * 2 + (i % 2)] = v[i * n_out + o];
        }
    }
    p
}

/// The model's weights in bf16 pair layout, and the coefficients of both kernels' bounds
/// (see the module notes). Exists only for models of the kernels' shape (`h1`, `h2`
/// multiples of 64) whose worst case at the guards stays in range.
#[derive(Clone, Debug)]
pub struct FastWeights {
    pub(crate) h1: usize,
    pub(crate) h2: usize,
    /// `[DIM/2][h1][2]` bf16 (see [`pairs`]): `bf16(W1)` and `bf16(W1 − bf16(W1))`.
    pub(crate) w1h: Aligned,
    pub(crate) w1l: Aligned,
    /// `[h1/2][h2][2]` bf16.
    pub(crate) w2h: Aligned,
    pub(crate) w2l: Aligned,
    pub(crate) b2: Vec<f32>,
    pub(crate) w3: Vec<f32>,
    pub(crate) b3: f32,
    pub(crate) single: BoundCoefficients,
    pub(crate) triple: BoundCoefficients,
}

#[allow(clippy::too_many_arguments)]
fn coefficients(h1: usize, h2: usize, l1: &LayerSplit, l2: &LayerSplit, b2: &[f32], w3: &[f32], b3: f32, split: Split) -> BoundCoefficients {
    let g3 = gamma(h2 + 2, U_REF);
    // z̃ = fl(h̃2·w3 + b3) and ẑ likewise, both fp32 RNE: |z̃ − ẑ| ≤ 2γ₃(|b3| + Σ h̃2|w3|) + Σ g2·d2.
    let g2: Vec<f64> = w3.iter().map(|w| (1.0 + g3) * w.abs() as f64).collect();
    let mut g1 = vec![0f64; h1];
    let mut beta = vec![0f64; h1];
    let mut flush = 0f64;
    for (j, (g1, beta)) in g1.iter_mut().zip(beta.iter_mut()).enumerate() {
        for (k, g2) in g2.iter().enumerate() {
            *g1 += l2.n[j * h2 + k] * g2;
            *beta += l2.m[j * h2 + k] * g2;
            flush += l2.mag[j * h2 + k] * g2;
        }
    }
    let mut alpha = vec![0f64; DIM];
    for (i, a) in alpha.iter_mut().enumerate() {
        for (j, g1) in g1.iter().enumerate() {
            *a += l1.m[i * h1 + j] * g1;
            flush += l1.mag[i * h1 + j] * g1;
        }
    }
    // Subnormals read as zero (inputs, both halves of a split) and flushed results (every
    // accumulation step of both paths): at most 2^-126 each, through the same coefficients.
    let products = if split == Split::Triple { 3.0 } else { 1.0 };
    let steps = (products + 1.0) * ((DIM + 2) as f64 * g1.iter().sum::<f64>() + (h1 + 2) as f64 * g2.iter().sum::<f64>()) + 2.0 * (h2 + 2) as f64;
    let tau = 4.0 * TINY * (2.0 * flush + steps);
    let c_model = 2.0 * g3 * b3.abs() as f64 + l2.bias * g2.iter().zip(b2).map(|(g, b)| g * b.abs() as f64).sum::<f64>() + tau;
    BoundCoefficients {
        alpha: alpha.into_iter().map(f32_up).collect(),
        beta: beta.into_iter().map(f32_up).collect(),
        gamma: w3.iter().map(|w| f32_up(2.0 * g3 * w.abs() as f64)).collect(),
        base_coef: g1.iter().map(|g| l1.bias * g).collect(),
        c_model,
    }
}

impl BoundCoefficients {
    /// `C_q` for a query's base, rounded up; `+∞` if the base is beyond [`BASE_LIMIT`] (then
    /// every row's bound is `+∞` and every row is rescored).
    pub(crate) fn query_constant(&self, base: &[f32]) -> f32 {
        if base.iter().any(|b| b.is_nan() || b.abs() > BASE_LIMIT) {
            return f32::INFINITY;
        }
        f32_up(self.c_model + self.base_coef.iter().zip(base).map(|(c, b)| c * b.abs() as f64).sum::<f64>())
    }
}

/// Whether every value of the network stays far inside f32's range for rows and bases within
/// the guards ([`X_LIMIT`], [`BASE_LIMIT`]): `|h1| ≤ A1`, `|h2| ≤ A2`, `|z| ≤ A3` below
/// `SAFE_MAGNITUDE`, with room for a weight grown by bf16 rounding (2^-8 at most) or an
/// fp32 chain's rounding. The fast kernels and the cascade ([`crate::cascade`]) need it.
#[allow(clippy::too_many_arguments)]
pub(crate) fn worst_case_in_range(h1: usize, h2: usize, w1v_t: &[f32], b1: &[f32], w2_t: &[f32], b2: &[f32], w3: &[f32], b3: f32) -> bool {
    let mut a1 = 0f64;
    for j in 0..h1 {
        let s: f64 = (0..DIM).map(|i| w1v_t[i * h1 + j].abs() as f64).sum();
        a1 = a1.max(BASE_LIMIT as f64 + (b1[j].abs() as f64) + 1.02 * X_LIMIT as f64 * s);
    }
    let mut a2 = 0f64;
    for k in 0..h2 {
        let s: f64 = (0..h1).map(|j| w2_t[j * h2 + k].abs() as f64).sum();
        a2 = a2.max(b2[k].abs() as f64 + 1.02 * a1 * s);
    }
    let a3 = b3.abs() as f64 + a2 * w3.iter().map(|w| w.abs() as f64).sum::<f64>();
    a1 < SAFE_MAGNITUDE && a2 < SAFE_MAGNITUDE && a3 < SAFE_MAGNITUDE
}

impl FastWeights {
    /// From the fp32 weights as the exact kernel reads them: `w1v_t` `[DIM][h1]`,
    /// `w2_t` `[h1][h2]`. `None` if the model does not suit the fast kernels.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(h1: usize, h2: usize, w1v_t: &[f32], b1: &[f32], w2_t: &[f32], b2: &[f32], w3: &[f32], b3: f32) -> Option<FastWeights> {
        if h1 == 0 || h2 == 0 || !h1.is_multiple_of(64) || !h2.is_multiple_of(64) || h1 > 4096 || h2 > 4096 {
            return None;
        }
        if !worst_case_in_range(h1, h2, w1v_t, b1, w2_t, b2, w3, b3) {
            return None;
        }
        let (s1, s2) = (layer_split(w1v_t, DIM, Split::Single), layer_split(w2_t, h1, Split::Single));
        let (t1, t2) = (layer_split(w1v_t, DIM, Split::Triple), layer_split(w2_t, h1, Split::Triple));
        Some(FastWeights {
            h1,
            h2,
            w1h: Aligned::from_u16(&pairs(&t1.hi, DIM, h1)),
            w1l: Aligned::from_u16(&pairs(&t1.lo, DIM, h1)),
            w2h: Aligned::from_u16(&pairs(&t2.hi, h1, h2)),
            w2l: Aligned::from_u16(&pairs(&t2.lo, h1, h2)),
            b2: b2.to_vec(),
            w3: w3.to_vec(),
            b3,
            single: coefficients(h1, h2, &s1, &s2, b2, w3, b3, Split::Single),
            triple: coefficients(h1, h2, &t1, &t2, b2, w3, b3, Split::Triple),
        })
    }

    /// The bound's query constants `[Single, Triple]` (see [`BoundCoefficients::query_constant`]).
    pub(crate) fn query_constants(&self, base: &[f32]) -> [f32; 2] {
        [self.single.query_constant(base), self.triple.query_constant(base)]
    }
}

/// Which bound a path's kernel uses.
pub(crate) fn split_of(path: KernelPath) -> Split {
    if path == KernelPath::Bf16Amx {
        Split::Triple
    } else {
        Split::Single
    }
}

/// The smallest logit that can still reach score `t`: a row whose certified logit upper
/// bound is `< logit_cut(t)` has an exact score `< t`. `−∞` (nothing skipped) if `t ≤ 0` or
/// NaN.
pub fn logit_cut(t: f32) -> f32 {
    if t.is_nan() || t <= 0.0 {
        return f32::NEG_INFINITY;
    }
    // fl(sigmoid(z)) ≤ sigmoid(z)·(1 + SIGMOID_REL) < t  ⇐  z < logit(t / (1 + SIGMOID_REL)).
    let p = t as f64 / (1.0 + SIGMOID_REL);
    let l = (p / (1.0 - p)).ln();
    let l = l - 1e-9 * (1.0 + l.abs()); // f64 ln and division are far better than this
    let f = l as f32;
    if f as f64 > l {
        f.next_down()
    } else {
        f
    }
}

/// A certified upper bound of the exact fp32 score of any row whose logit is `≤ z`.
pub fn score_upper_bound(z: f32) -> f32 {
    if z.is_nan() {
        return 1.0;
    }
    let s = 1.0 / (1.0 + (-(z as f64)).exp());
    // fl(sigmoid(ẑ)) ≤ sigmoid(ẑ)(1 + SIGMOID_REL) ≤ sigmoid(z)(1 + SIGMOID_REL); f64's own
    // error is far inside the doubled margin. The fp32 sigmoid never exceeds 1.
    f32_up(s * (1.0 + 2.0 * SIGMOID_REL)).min(1.0)
}

/// Buffers of the fast kernels (inputs and hidden activations of one tile of rows).
#[derive(Default)]
pub struct Scratch {
    xh: Aligned,
    xl: Aligned,
    pad: Vec<f32>,
    h1f: Aligned,
    hh: Aligned,
    hl: Aligned,
    h2f: Aligned,
    eb: Vec<f32>,
}

/// Rows per AMX tile.
const TILE: usize = 16;
/// Groups of 16 rows per sweep of the AMX kernel (its batch buffer holds their h̃1).
const BATCH: usize = 16;

thread_local! {
    /// A thread's spare [`Scratch`] ([`Scratch::reused`], [`Scratch::keep`]).
    static SPARE: std::cell::Cell<Option<Scratch>> = const { std::cell::Cell::new(None) };
}

impl Scratch {
    /// This thread's spare scratch, or a new one. Each search makes its scorers afresh, and
    /// fitting a new scratch (~300 KB at the shipped widths) zeroed fresh pages every query:
    /// page faults were ~9 % of an anytime index scan of 7,500 rows (`perf record` of the
    /// backend); a kept one is already the right size.
    pub fn reused() -> Scratch {
        SPARE.with(|c| c.take()).unwrap_or_default()
    }

    /// Keeps `s` as this thread's spare (one at most: a thread scores with one scorer at a
    /// time).
    pub fn keep(s: Scratch) {
        SPARE.with(|c| c.set(Some(s)));
    }

    fn fit(&mut self, fw: &FastWeights) {
        // Two slots of the inputs, h̃1 and h̃2 (neighbouring groups), a batch of h̃1 halves
        // and bound partials (see the AMX kernel).
        self.xh.fit(2 * TILE * DIM * 2);
        self.xl.fit(2 * TILE * DIM * 2);
        self.pad.resize(TILE * DIM, 0.0);
        self.h1f.fit(2 * TILE * fw.h1 * 4);
        self.hh.fit(BATCH * TILE * fw.h1 * 2);
        self.hl.fit(BATCH * TILE * fw.h1 * 2);
        self.h2f.fit(2 * TILE * fw.h2 * 4);
        self.eb.resize(BATCH * TILE * 16, 0.0);
    }
}

/// Fast logits `approx[r]` and certified upper bounds `upper[r] ≥ ẑ_r` of the fp32 logits
/// of the `n` rows of `x` (`n × DIM`), with the AVX512-BF16 kernel or AMX. `c_q`: the query
/// constant of the path's bound ([`FastWeights::query_constants`]).
///
/// # Safety
/// `path` must be a fast path available on this CPU ([`KernelPath::available`]).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn fast_block(
    path: KernelPath,
    fw: &FastWeights,
    base: &[f32],
    c_q: f32,
    x: &[f32],
    n: usize,
    approx: &mut [f32],
    upper: &mut [f32],
    s: &mut Scratch,
) {
    // These make every pointer the kernels form stay inside the slices (the kernels index
    // by h1, h2, DIM and n only).
    assert!(base.len() == fw.h1 && x.len() >= n * DIM && approx.len() >= n && upper.len() >= n);
    assert!(fw.w1h.bytes() >= DIM * fw.h1 * 2 && fw.w1l.bytes() >= DIM * fw.h1 * 2 && fw.w2h.bytes() >= fw.h1 * fw.h2 * 2 && fw.w2l.bytes() >= fw.h1 * fw.h2 * 2);
    assert!(fw.b2.len() == fw.h2 && fw.w3.len() == fw.h2 && fw.h1.is_multiple_of(64) && fw.h2.is_multiple_of(64));
    s.fit(fw);
    match path {
        KernelPath::Bf16Amx => x86::amx_block(fw, base, c_q, x, n, approx, upper, s),
        KernelPath::Bf16Avx512 => x86::avx512_block(fw, base, c_q, x, n, approx, upper, s),
        _ => unreachable!("not a fast path"),
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{FastWeights, Scratch, BATCH, DIM, TILE, X_LIMIT};
    use std::arch::asm;
    use std::arch::x86_64::*;

    // SAFETY (of everything in this module): every function is `unsafe` and compiled for
    // AVX-512 (+BF16); the single caller, `fast_block`, runs them only where the path is
    // available (CPUID, and for AMX the kernel's permission) and after checking the lengths
    // every pointer offset below relies on: rows `< n` of `x`, `approx`, `upper`; weights
    // and scratch sized for `h1`, `h2` (FastWeights::new, Scratch::fit). Pointers into
    // `Aligned` buffers are 64-byte aligned; unaligned loads and stores are used anyway.

    const UP: i32 = _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC;

    /// Sum of the lanes rounded toward +∞ at every step (a certified upper bound of the sum).
    #[inline(always)]
    unsafe fn reduce_up(v: __m512) -> f32 {
        // Embedded rounding exists for 512-bit operations only, so every step stays in zmm.
        let t = _mm512_add_round_ps::<UP>(v, _mm512_shuffle_f32x4::<0b01_00_11_10>(v, v));
        let t = _mm512_add_round_ps::<UP>(t, _mm512_shuffle_f32x4::<0b10_11_00_01>(t, t));
        let t = _mm512_add_round_ps::<UP>(t, _mm512_permute_ps::<0b01_00_11_10>(t));
        let t = _mm512_add_round_ps::<UP>(t, _mm512_permute_ps::<0b10_11_00_01>(t));
        _mm512_cvtss_f32(t)
    }

    #[inline(always)]
    unsafe fn as_bh(v: __m512i) -> __m512bh {
        // Both are 512 plain bits.
        std::mem::transmute(v)
    }

    #[inline(always)]
    unsafe fn store_bh(p: *mut u16, v: __m512bh) {
        _mm512_storeu_si512(p as *mut _, std::mem::transmute::<__m512bh, __m512i>(v));
    }

    /// `v` truncated to bf16 (as f32) and the exact remainder `v − hi`.
    #[inline(always)]
    unsafe fn split(v: __m512) -> (__m512, __m512) {
        let hi = _mm512_castsi512_ps(_mm512_and_si512(_mm512_castps_si512(v), _mm512_set1_epi32(0xffff0000u32 as i32)));
        (hi, _mm512_sub_ps(v, hi))
    }

    /// Row `r` of `x`: bf16 into `xh` (and for the split kernel the remainder into `xl`);
    /// returns the row's `Σ α_i|x_i|` (rounded up) and whether it is within the guard.
    #[inline(always)]
    unsafe fn convert_row(alpha: &[f32], x: *const f32, xh: *mut u16, xl: Option<*mut u16>) -> (__m512, bool) {
        let lo = _mm512_loadu_ps(x);
        let hi = _mm512_loadu_ps(x.add(16));
        let (alo, ahi) = (_mm512_abs_ps(lo), _mm512_abs_ps(hi));
        let lim = _mm512_set1_ps(X_LIMIT);
        let ok = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(alo, lim) & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(ahi, lim) == 0xffff;
        let e = _mm512_mul_round_ps::<UP>(alo, _mm512_loadu_ps(alpha.as_ptr()));
        let e = _mm512_fmadd_round_ps::<UP>(ahi, _mm512_loadu_ps(alpha.as_ptr().add(16)), e);
        match xl {
            None => store_bh(xh, _mm512_cvtne2ps_pbh(hi, lo)),
            Some(xl) => {
                let ((h0, l0), (h1, l1)) = (split(lo), split(hi));
                store_bh(xh, _mm512_cvtne2ps_pbh(h1, h0)); // exact: already bf16
                store_bh(xl, _mm512_cvtne2ps_pbh(l1, l0));
            }
        }
        (e, ok)
    }

    /// `approx = z̃`, `upper = z̃ + (e + c_q)` rounded up (`+∞` for a guarded row).
    #[inline(always)]
    unsafe fn finish(z: f32, e: f32, c_q: f32, ok: bool) -> (f32, f32) {
        let e = _mm_cvtss_f32(_mm_add_round_ss::<UP>(_mm_set_ss(e), _mm_set_ss(c_q)));
        let ub = _mm_cvtss_f32(_mm_add_round_ss::<UP>(_mm_set_ss(z), _mm_set_ss(e)));
        (z, if ok && !ub.is_nan() { ub } else { f32::INFINITY })
    }

    /// Rows per tile of the AVX512-BF16 kernel: 4 rows × 4 zmm columns = 16 accumulators.
    const R: usize = 4;

    /// The single-product kernel ([`super::Split::Single`]) with `vdpbf16ps`.
    ///
    /// # Safety
    /// AVX512-BF16 available; the lengths `fast_block` checks.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,fma")]
    // Register tiles read best as indexed arrays (the compiler keeps them in zmm).
    #[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
    pub(super) unsafe fn avx512_block(fw: &FastWeights, base: &[f32], c_q: f32, x: &[f32], n: usize, approx: &mut [f32], upper: &mut [f32], s: &mut Scratch) {
        let (h1, h2) = (fw.h1, fw.h2);
        let b = &fw.single;
        let mut r0 = 0;
        while r0 < n {
            let m = R.min(n - r0);
            // A ragged last tile runs on zero-padded copies of its rows.
            let xs: *const f32 = if m == R {
                x.as_ptr().add(r0 * DIM)
            } else {
                s.pad[..R * DIM].fill(0.0);
                s.pad[..m * DIM].copy_from_slice(&x[r0 * DIM..(r0 + m) * DIM]);
                s.pad.as_ptr()
            };
            let mut eb = [_mm512_setzero_ps(); R];
            let mut ok = [true; R];
            for r in 0..R {
                let (e, g) = convert_row(&b.alpha, xs.add(r * DIM), s.xh.mut_ptr::<u16>().add(r * DIM), None);
                eb[r] = e;
                ok[r] = g;
            }
            let xb = s.xh.ptr::<i32>(); // bf16 pairs as 32-bit words
            let hh = s.hh.mut_ptr::<u16>();
            // Layer 1: 64 outputs at a time, 16 pair steps.
            for g in (0..h1).step_by(64) {
                let mut acc = [[_mm512_setzero_ps(); 4]; R];
                for a in acc.iter_mut() {
                    for (c, a) in a.iter_mut().enumerate() {
                        *a = _mm512_loadu_ps(base.as_ptr().add(g + 16 * c));
                    }
                }
                for p in 0..DIM / 2 {
                    let wp = fw.w1h.ptr::<u16>().add((p * h1 + g) * 2);
                    let mut w = [as_bh(_mm512_setzero_si512()); 4];
                    for (c, w) in w.iter_mut().enumerate() {
                        *w = as_bh(_mm512_loadu_si512(wp.add(32 * c) as *const _));
                    }
                    for r in 0..R {
                        let xv = as_bh(_mm512_set1_epi32(*xb.add(r * DIM / 2 + p)));
                        for c in 0..4 {
                            acc[r][c] = _mm512_dpbf16_ps(acc[r][c], xv, w[c]);
                        }
                    }
                }
                for r in 0..R {
                    let mut v = [_mm512_setzero_ps(); 4];
                    for c in 0..4 {
                        v[c] = _mm512_max_ps(acc[r][c], _mm512_setzero_ps());
                        eb[r] = _mm512_fmadd_round_ps::<UP>(v[c], _mm512_loadu_ps(b.beta.as_ptr().add(g + 16 * c)), eb[r]);
                    }
                    store_bh(hh.add(r * h1 + g), _mm512_cvtne2ps_pbh(v[1], v[0]));
                    store_bh(hh.add(r * h1 + g + 32), _mm512_cvtne2ps_pbh(v[3], v[2]));
                }
            }
            // Layer 2, and the last layer in fp32.
            let h1w = s.hh.ptr::<i32>();
            let mut zacc = [_mm512_setzero_ps(); R];
            for g in (0..h2).step_by(64) {
                let mut acc = [[_mm512_setzero_ps(); 4]; R];
                for a in acc.iter_mut() {
                    for (c, a) in a.iter_mut().enumerate() {
                        *a = _mm512_loadu_ps(fw.b2.as_ptr().add(g + 16 * c));
                    }
                }
                for p in 0..h1 / 2 {
                    let wp = fw.w2h.ptr::<u16>().add((p * h2 + g) * 2);
                    let mut w = [as_bh(_mm512_setzero_si512()); 4];
                    for (c, w) in w.iter_mut().enumerate() {
                        *w = as_bh(_mm512_loadu_si512(wp.add(32 * c) as *const _));
                    }
                    for r in 0..R {
                        let hv = as_bh(_mm512_set1_epi32(*h1w.add(r * h1 / 2 + p)));
                        for c in 0..4 {
                            acc[r][c] = _mm512_dpbf16_ps(acc[r][c], hv, w[c]);
                        }
                    }
                }
                for r in 0..R {
                    for c in 0..4 {
                        let v = _mm512_max_ps(acc[r][c], _mm512_setzero_ps());
                        zacc[r] = _mm512_fmadd_ps(v, _mm512_loadu_ps(fw.w3.as_ptr().add(g + 16 * c)), zacc[r]);
                        eb[r] = _mm512_fmadd_round_ps::<UP>(v, _mm512_loadu_ps(b.gamma.as_ptr().add(g + 16 * c)), eb[r]);
                    }
                }
            }
            for r in 0..m {
                let z = _mm512_reduce_add_ps(zacc[r]) + fw.b3;
                let (a, u) = finish(z, reduce_up(eb[r]), c_q, ok[r]);
                approx[r0 + r] = a;
                upper[r0 + r] = u;
            }
            r0 += m;
        }
    }

    // --- AMX -----------------------------------------------------------------------------
    //
    // The split kernel ([`super::Split::Triple`]) on tiles. Eight tile registers of 16 rows ×
    // 64 bytes: tmm0 and tmm1 the A operands (16 rows of bf16 inputs, 32 per row: the `hi`
    // and `lo` halves), tmm2 and tmm3 the B operands (16 bf16 pairs × 16 columns: `W_hi`,
    // `W_lo`), tmm4–7 four C tiles of 16 rows × 16 fp32 outputs (zeroed; the bias is added
    // in the vector epilogue). A group of 16 rows goes through five stages:
    //
    //   convert  (AVX-512) rows → bf16 hi/lo, guard, α·|x|
    //   L1       (AMX)     layer 1 in passes of 64 outputs (K = 32: one A tile each)
    //   epi1     (AVX-512) base, ReLU, β·h̃1, h̃1 → bf16 hi/lo
    //   L2       (AMX)     layer 2 (K = h1 in A tiles of 32) in passes of 64 outputs
    //   epi2     (AVX-512) bias, ReLU, the last layer, γ·h̃2, reductions, bounds
    //
    // What limits it is memory, not the tile products: the triple weights are 48 KiB (the
    // whole L1), and a tile product reads a 1 KiB operand, so streaming the weights per
    // group ran at a third of the products' speed. So a batch of up to 16 groups goes
    // through convert/L1/epi1 first (W1 stays in L1; h̃1's halves go to a batch buffer),
    // then through L2/epi2 (W2 stays in L1). Within a sweep, the stages of neighbouring
    // groups are interleaved (double buffers): a tile load just after vector stores to the
    // same lines (or vector loads after a tile store) waits for them, and the tile products
    // of one group can run while the vector unit works on another. Each C tile takes all its K
    // products before it is stored: tile stores cost ≈ 8 ns per KiB (measured).

    #[repr(C, align(64))]
    struct TileConfig {
        palette: u8,
        start_row: u8,
        reserved: [u8; 14],
        colsb: [u16; 16],
        rows: [u8; 16],
    }

    // The tile instructions touch only the tile registers and the memory their operands
    // name (16 rows of 64 bytes from `ptr`, `stride` apart), which the callers keep inside
    // the buffers; the compiler never uses tile registers itself, so they hold their values
    // from one `asm!` to the next.
    macro_rules! tileload {
        ($t:literal, $ptr:expr, $stride:expr) => {
            asm!(concat!("tileloadd tmm", $t, ", [{p} + {s}*1]"), p = in(reg) $ptr, s = in(reg) $stride, options(nostack, readonly, preserves_flags))
        };
    }
    macro_rules! tilestore {
        ($t:literal, $ptr:expr, $stride:expr) => {
            asm!(concat!("tilestored [{p} + {s}*1], tmm", $t), p = in(reg) $ptr, s = in(reg) $stride, options(nostack, preserves_flags))
        };
    }
    macro_rules! tdp {
        ($c:literal, $a:literal, $b:literal) => {
            asm!(concat!("tdpbf16ps tmm", $c, ", tmm", $a, ", tmm", $b), options(nostack, preserves_flags))
        };
    }

    /// C tile `$c` += A_hi·B_hi + A_lo·B_hi + A_hi·B_lo, with A in tmm0/tmm1.
    macro_rules! triple {
        ($c:literal, $bh:expr, $bl:expr, $stride:expr) => {
            tileload!(2, $bh, $stride);
            tdp!($c, 0, 2);
            tdp!($c, 1, 2);
            tileload!(3, $bl, $stride);
            tdp!($c, 0, 3);
        };
    }

    /// One pass of 64 outputs: C tiles 4–7 zeroed, `+= A·B` over `kc` K chunks, stored to `out` (row stride `out_stride` bytes).
    /// `a(k)`: the hi and lo A tiles of chunk `k` (stride `a_stride`); `b(k, c)`: byte offset
    /// of B tile `c` of chunk `k` in `bh`/`bl` (row stride `b_stride`).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn amx_pass(
        kc: usize,
        a: impl Fn(usize) -> (*const u8, *const u8),
        a_stride: usize,
        bh: *const u8,
        bl: *const u8,
        b: impl Fn(usize, usize) -> usize,
        b_stride: usize,
        out: *mut f32,
        out_stride: usize,
    ) {
        // (Stride-0 loads of the bias instead cost more than the vector adds.)
        asm!("tilezero tmm4", "tilezero tmm5", "tilezero tmm6", "tilezero tmm7", options(nostack, nomem, preserves_flags));
        for k in 0..kc {
            let (ah, al) = a(k);
            tileload!(0, ah, a_stride);
            tileload!(1, al, a_stride);
            triple!(4, bh.add(b(k, 0)), bl.add(b(k, 0)), b_stride);
            triple!(5, bh.add(b(k, 1)), bl.add(b(k, 1)), b_stride);
            triple!(6, bh.add(b(k, 2)), bl.add(b(k, 2)), b_stride);
            triple!(7, bh.add(b(k, 3)), bl.add(b(k, 3)), b_stride);
        }
        tilestore!(4, out, out_stride);
        tilestore!(5, out.add(16), out_stride);
        tilestore!(6, out.add(32), out_stride);
        tilestore!(7, out.add(48), out_stride);
    }

    /// One block's state: where each stage of group `g` (of the batch starting at row
    /// `first`) reads and writes.
    struct Amx<'a> {
        fw: &'a FastWeights,
        base: &'a [f32],
        c_q: f32,
        x: &'a [f32],
        n: usize,
        first: usize,
        h1: usize,
        h2: usize,
        ok: [u16; BATCH],
    }

    impl Amx<'_> {
        /// Rows of group `g` of the batch: 16 except for the block's last.
        fn rows(&self, g: usize) -> usize {
            TILE.min(self.n - self.first - g * TILE)
        }

        /// The bound's partial sums of row `r` of group `g` (16 lanes).
        fn eb(&self, s: &mut Scratch, g: usize, r: usize) -> *mut f32 {
            // In bounds: Scratch::fit sizes eb for BATCH groups.
            s.eb[((g * TILE + r) * 16)..][..16].as_mut_ptr()
        }

        #[inline(always)]
        unsafe fn convert(&mut self, g: usize, s: &mut Scratch) {
            let m = self.rows(g);
            let row0 = self.first + g * TILE;
            let src: *const f32 = if m == TILE {
                self.x.as_ptr().add(row0 * DIM)
            } else {
                // A ragged last group runs on zero-padded copies of its rows.
                s.pad.fill(0.0);
                s.pad[..m * DIM].copy_from_slice(&self.x[row0 * DIM..(row0 + m) * DIM]);
                s.pad.as_ptr()
            };
            // The rows two groups on, into L1 before their turn (the block is one stream).
            let ahead = (row0 + 2 * TILE) * DIM;
            if ahead + TILE * DIM <= self.x.len() {
                for line in (0..TILE * DIM).step_by(16) {
                    _mm_prefetch::<_MM_HINT_T0>(self.x.as_ptr().add(ahead + line) as *const i8);
                }
            }
            let slot = (g % 2) * TILE * DIM;
            let mut ok = 0u16;
            for r in 0..TILE {
                let (e, g_ok) = convert_row(&self.fw.triple.alpha, src.add(r * DIM), s.xh.mut_ptr::<u16>().add(slot + r * DIM), Some(s.xl.mut_ptr::<u16>().add(slot + r * DIM)));
                _mm512_storeu_ps(self.eb(s, g, r), e);
                ok |= (g_ok as u16) << r;
            }
            self.ok[g] = ok;
        }

        #[inline(always)]
        unsafe fn layer1(&self, g: usize, s: &mut Scratch) {
            let (h1, fw) = (self.h1, self.fw);
            let slot = (g % 2) * TILE * DIM * 2;
            let (xh, xl) = (s.xh.ptr::<u8>().add(slot), s.xl.ptr::<u8>().add(slot));
            let (w1h, w1l) = (fw.w1h.ptr::<u8>(), fw.w1l.ptr::<u8>());
            let h1f = s.h1f.mut_ptr::<f32>().add((g % 2) * TILE * h1);
            // A: 16 rows × 32 bf16, stride 64 bytes; B rows: h1 pairs = 4·h1 bytes.
            for p in (0..h1).step_by(64) {
                amx_pass(1, |_| (xh, xl), DIM * 2, w1h, w1l, |_, c| (p + 16 * c) * 4, h1 * 4, h1f.add(p), h1 * 4);
            }
        }

        #[inline(always)]
        unsafe fn epi1(&self, g: usize, s: &mut Scratch) {
            let h1 = self.h1;
            let (beta, base) = (self.fw.triple.beta.as_ptr(), self.base.as_ptr());
            let h1f = s.h1f.ptr::<f32>().add((g % 2) * TILE * h1);
            let (hh, hl) = (s.hh.mut_ptr::<u16>().add(g * TILE * h1), s.hl.mut_ptr::<u16>().add(g * TILE * h1));
            for r in 0..TILE {
                let ep = self.eb(s, g, r);
                let mut e = _mm512_loadu_ps(ep);
                for c in (0..h1).step_by(32) {
                    let v0 = _mm512_add_ps(_mm512_loadu_ps(h1f.add(r * h1 + c)), _mm512_loadu_ps(base.add(c)));
                    let v1 = _mm512_add_ps(_mm512_loadu_ps(h1f.add(r * h1 + c + 16)), _mm512_loadu_ps(base.add(c + 16)));
                    let (v0, v1) = (_mm512_max_ps(v0, _mm512_setzero_ps()), _mm512_max_ps(v1, _mm512_setzero_ps()));
                    e = _mm512_fmadd_round_ps::<UP>(v0, _mm512_loadu_ps(beta.add(c)), e);
                    e = _mm512_fmadd_round_ps::<UP>(v1, _mm512_loadu_ps(beta.add(c + 16)), e);
                    let ((hi0, lo0), (hi1, lo1)) = (split(v0), split(v1));
                    store_bh(hh.add(r * h1 + c), _mm512_cvtne2ps_pbh(hi1, hi0));
                    store_bh(hl.add(r * h1 + c), _mm512_cvtne2ps_pbh(lo1, lo0));
                }
                _mm512_storeu_ps(ep, e);
            }
        }

        #[inline(always)]
        unsafe fn layer2(&self, g: usize, s: &mut Scratch) {
            let (h1, h2, fw) = (self.h1, self.h2, self.fw);
            let (hh, hl) = (s.hh.ptr::<u8>().add(g * TILE * h1 * 2), s.hl.ptr::<u8>().add(g * TILE * h1 * 2));
            let (w2h, w2l) = (fw.w2h.ptr::<u8>(), fw.w2l.ptr::<u8>());
            let h2f = s.h2f.mut_ptr::<f32>().add((g % 2) * TILE * h2);
            // A: 16 rows × 32 bf16 of h1, stride 2·h1 bytes; B rows: 4·h2 bytes.
            for p in (0..h2).step_by(64) {
                amx_pass(h1 / 32, |k| (hh.add(k * 64), hl.add(k * 64)), h1 * 2, w2h, w2l, |k, c| ((k * 16) * h2 + p + 16 * c) * 4, h2 * 4, h2f.add(p), h2 * 4);
            }
        }

        #[inline(always)]
        unsafe fn epi2(&self, g: usize, s: &mut Scratch, approx: &mut [f32], upper: &mut [f32]) {
            let (h2, fw) = (self.h2, self.fw);
            let h2f = s.h2f.ptr::<f32>().add((g % 2) * TILE * h2);
            let (w3, gamma, b2) = (fw.w3.as_ptr(), fw.triple.gamma.as_ptr(), fw.b2.as_ptr());
            let mut z = [_mm512_setzero_ps(); TILE];
            let mut e = [_mm512_setzero_ps(); TILE];
            for r in 0..TILE {
                let mut zr = _mm512_setzero_ps();
                let mut er = _mm512_loadu_ps(self.eb(s, g, r));
                for c in (0..h2).step_by(16) {
                    let v = _mm512_add_ps(_mm512_loadu_ps(h2f.add(r * h2 + c)), _mm512_loadu_ps(b2.add(c)));
                    let v = _mm512_max_ps(v, _mm512_setzero_ps());
                    zr = _mm512_fmadd_ps(v, _mm512_loadu_ps(w3.add(c)), zr);
                    er = _mm512_fmadd_round_ps::<UP>(v, _mm512_loadu_ps(gamma.add(c)), er);
                }
                z[r] = zr;
                e[r] = er;
            }
            let zv = _mm512_add_ps(reduce16::<false>(&z), _mm512_set1_ps(fw.b3));
            let ev = reduce16::<true>(&e);
            let ub = _mm512_add_round_ps::<UP>(zv, _mm512_add_round_ps::<UP>(ev, _mm512_set1_ps(self.c_q)));
            // Guarded rows, and a NaN (never produced; cheap to refuse), get +∞.
            let good = self.ok[g] & _mm512_cmp_ps_mask::<_CMP_ORD_Q>(ub, ub);
            let ub = _mm512_mask_blend_ps(good, _mm512_set1_ps(f32::INFINITY), ub);
            let m = self.rows(g);
            let keep = if m == TILE { 0xffff } else { (1u16 << m) - 1 };
            let row0 = self.first + g * TILE;
            // In bounds: fast_block checked approx and upper hold n rows, row0 + m <= n.
            _mm512_mask_storeu_ps(approx.as_mut_ptr().add(row0), keep, zv);
            _mm512_mask_storeu_ps(upper.as_mut_ptr().add(row0), keep, ub);
        }
    }

    /// Lane `r` of the result: the sum of the lanes of `v[r]` (rounded up at every step if
    /// `UP_`). A transposing tree: 15 adds and 30 two-source permutes for 16 rows, against
    /// 16 full reductions.
    #[inline(always)]
    unsafe fn reduce16<const UP_: bool>(v: &[__m512; TILE]) -> __m512 {
        #[inline(always)]
        unsafe fn add<const UP_: bool>(a: __m512, b: __m512) -> __m512 {
            if UP_ {
                _mm512_add_round_ps::<UP>(a, b)
            } else {
                _mm512_add_ps(a, b)
            }
        }
        #[inline(always)]
        unsafe fn level<const UP_: bool>(a: __m512, b: __m512, lo: __m512i, hi: __m512i) -> __m512 {
            add::<UP_>(_mm512_permutex2var_ps(a, lo, b), _mm512_permutex2var_ps(a, hi, b))
        }
        let idx = |v: [i32; 16]| _mm512_loadu_si512(v.as_ptr() as *const _);
        // Each level halves the vectors: lanes keep partial sums of ever fewer rows' halves.
        let l1 = (idx([0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23]), idx([8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31]));
        let l2 = (idx([0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27]), idx([4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31]));
        let l3 = (idx([0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29]), idx([2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31]));
        let l4 = (idx([0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30]), idx([1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31]));
        let mut b = [_mm512_setzero_ps(); 8];
        for i in 0..8 {
            b[i] = level::<UP_>(v[2 * i], v[2 * i + 1], l1.0, l1.1);
        }
        let mut c = [_mm512_setzero_ps(); 4];
        for i in 0..4 {
            c[i] = level::<UP_>(b[2 * i], b[2 * i + 1], l2.0, l2.1);
        }
        let d0 = level::<UP_>(c[0], c[1], l3.0, l3.1);
        let d1 = level::<UP_>(c[2], c[3], l3.0, l3.1);
        let r = level::<UP_>(d0, d1, l4.0, l4.1);
        // The tree leaves row r in lane bitreverse4(r); the permutation is its own inverse.
        _mm512_permutexvar_ps(idx([0, 8, 4, 12, 2, 10, 6, 14, 1, 9, 5, 13, 3, 11, 7, 15]), r)
    }


    /// # Safety
    /// AMX and AVX512-BF16 available and granted; the lengths `fast_block` checks.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn amx_block(fw: &FastWeights, base: &[f32], c_q: f32, x: &[f32], n: usize, approx: &mut [f32], upper: &mut [f32], s: &mut Scratch) {
        if n == 0 {
            return;
        }
        // The shipped shape gets its own copy, with the loop bounds known to the compiler.
        if fw.h1 == 128 && fw.h2 == 64 {
            amx_pipeline(fw, base, c_q, x, n, approx, upper, s, 128, 64)
        } else {
            amx_pipeline(fw, base, c_q, x, n, approx, upper, s, fw.h1, fw.h2)
        }
    }

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn amx_pipeline(fw: &FastWeights, base: &[f32], c_q: f32, x: &[f32], n: usize, approx: &mut [f32], upper: &mut [f32], s: &mut Scratch, h1: usize, h2: usize) {
        // Palette 1 has 8 tiles; the entries of tiles 8–15 must be zero.
        let mut cfg = TileConfig { palette: 1, start_row: 0, reserved: [0; 14], colsb: [0; 16], rows: [0; 16] };
        cfg.colsb[..8].fill(64);
        cfg.rows[..8].fill(16);
        // AMX is enabled for the process (the path is available), the config is 64-byte
        // aligned: palette 1, 8 tiles of 16 × 64 bytes.
        asm!("ldtilecfg [{}]", in(reg) &cfg as *const TileConfig, options(nostack, readonly, preserves_flags));
        let mut first = 0;
        while first < n {
            let mut p = Amx { fw, base, c_q, x, n, first, h1, h2, ok: [0; BATCH] };
            let groups = (n - first).div_ceil(TILE).min(BATCH);
            // Sweep 1: L1(g+1), epi1(g), convert(g+2): the tile products of the next group
            // run while the vector unit finishes this one.
            p.convert(0, s);
            if groups > 1 {
                p.convert(1, s);
            }
            p.layer1(0, s);
            for g in 0..groups {
                if g + 1 < groups {
                    p.layer1(g + 1, s);
                }
                p.epi1(g, s);
                if g + 2 < groups {
                    p.convert(g + 2, s);
                }
            }
            // Sweep 2: L2(g), epi2(g−1).
            for g in 0..groups {
                p.layer2(g, s);
                if g > 0 {
                    p.epi2(g - 1, s, approx, upper);
                }
            }
            p.epi2(groups - 1, s, approx, upper);
            first += groups * TILE;
        }
        // Back to the init state, so a context switch saves no tile data.
        asm!("tilerelease", options(nostack, nomem, preserves_flags));
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::embedding::Embedding;
    use crate::evaluator::brute_force_with;
    use crate::synthetic;
    use crate::graph::SplitMix64;
    use crate::similarity::{affine, dot_lanes, embeddings_as_f32, sigmoid, BlockScorer, PreparedQuery, SimilarityMlp};
    use crate::topk::Scored;

    /// The shipped model (the crate's tests may read models/), else a random one of its shape.
    pub(crate) fn real_mlp() -> SimilarityMlp {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/similarity.json");
        match std::fs::read(&p) {
            Ok(b) => SimilarityMlp::from_json(&b).expect("models/similarity.json"),
            Err(_) => {
                eprintln!("note: no {}; a random model of its shape instead", p.display());
                synthetic::random_mlp(11, 128, 64)
            }
        }
    }

    type Named = (&'static str, SimilarityMlp);

    fn models() -> Vec<Named> {
        vec![("real", real_mlp()), ("random-128-64", synthetic::random_mlp(3, 128, 64)), ("random-64-128", synthetic::random_mlp(5, 64, 128))]
    }

    /// The fp32 kernel's logits, as it computes them (the same chains: `affine`, `dot_lanes`).
    pub(crate) fn exact_logits(pq: &PreparedQuery, rows: &[Embedding]) -> Vec<f32> {
        let w = pq.mlp().weights();
        let (x, n) = (embeddings_as_f32(rows), rows.len());
        let mut h1 = vec![0f32; n * w.h1];
        affine(x, n, w.w1v_t, DIM, w.h1, pq.first_layer_base(), &mut h1, true);
        let mut h2 = vec![0f32; n * w.h2];
        affine(&h1, n, w.w2_t, w.h1, w.h2, w.b2, &mut h2, true);
        (0..n).map(|i| dot_lanes(&h2[i * w.h2..(i + 1) * w.h2], w.w3) + w.b3).collect()
    }

    fn fast_paths() -> Vec<KernelPath> {
        [KernelPath::Bf16Avx512, KernelPath::Bf16Amx].into_iter().filter(|p| p.available()).collect()
    }

    /// Real-like rows with near-ties: the synthetic robot log, exact duplicates (other ids,
    /// the same score), rows one ulp away in one or every coordinate, rows at extremes.
    fn near_tie_rows(n: usize, seed: u64) -> Vec<Embedding> {
        let base = synthetic::robot_log(n, seed);
        let mut rows = base.clone();
        let mut r = SplitMix64(seed ^ 0xabc);
        for i in 0..n / 3 {
            let e = base[(r.next_u64() % n as u64) as usize];
            rows.push(e); // duplicate
            let d = (r.next_u64() % DIM as u64) as usize;
            let mut one = e;
            one.0[d] = if i % 2 == 0 { one.0[d].next_up() } else { one.0[d].next_down() };
            rows.push(one);
            rows.push(Embedding(std::array::from_fn(|k| e.0[k].next_up())));
        }
        rows.push(Embedding([0.0; DIM]));
        rows.push(Embedding([1e-39; DIM])); // subnormal
        rows.push(Embedding(std::array::from_fn(|k| if k % 2 == 0 { 30.0 } else { -30.0 })));
        rows
    }

    fn query_near(rows: &[Embedding], r: &mut SplitMix64) -> Embedding {
        let e = rows[(r.next_u64() % rows.len() as u64) as usize];
        Embedding(std::array::from_fn(|d| e.0[d] + (r.normal() * 0.05) as f32))
    }

    #[test]
    fn the_test_logits_are_the_kernels() {
        let mlp = real_mlp();
        let rows = near_tie_rows(300, 1);
        let pq = mlp.prepare(&rows[3]);
        let z = exact_logits(&pq, &rows);
        for (s, z) in pq.score_many(&rows).iter().zip(&z) {
            assert_eq!(s.to_bits(), sigmoid(*z).to_bits());
        }
    }

    #[test]
    fn fast_bounds_contain_the_fp32_logit() {
        let paths = fast_paths();
        if paths.is_empty() {
            eprintln!("note: no fast kernel on this CPU; nothing to test");
            return;
        }
        for (name, mlp) in models() {
            assert!(mlp.has_fast_kernels(), "{name}");
            let rows = near_tie_rows(1500, 2);
            let mut r = SplitMix64(77);
            for qi in 0..12 {
                let q = query_near(&rows, &mut r);
                let pq = mlp.prepare(&q);
                let z = exact_logits(&pq, &rows);
                for &path in &paths {
                    let mut bs = BlockScorer::with_path(path);
                    let (mut a, mut u) = (vec![0f32; rows.len()], vec![0f32; rows.len()]);
                    assert!(bs.fast_bounds(&pq, &rows, &mut a, &mut u));
                    let mut worst = 0f64;
                    for i in 0..rows.len() {
                        // upper ≥ ẑ, and ẑ ≥ approx − E (E = upper − approx).
                        let e = u[i] as f64 - a[i] as f64;
                        assert!(u[i] >= z[i] && z[i] as f64 >= a[i] as f64 - e, "{name} {path:?} q{qi} row {i}: approx {} upper {} exact {}", a[i], u[i], z[i]);
                        assert!(score_upper_bound(u[i]) >= sigmoid(z[i]));
                        worst = worst.max((a[i] as f64 - z[i] as f64).abs() / e);
                    }
                    if qi == 0 {
                        let mean_e = a.iter().zip(&u).map(|(a, u)| (u - a) as f64).sum::<f64>() / rows.len() as f64;
                        eprintln!("{name} {path:?}: mean bound {mean_e:.2e}, largest error / bound {worst:.3}");
                    }
                }
            }
        }
    }

    #[test]
    fn guarded_rows_and_queries_get_infinite_bounds() {
        let mlp = real_mlp();
        let mut rows = near_tie_rows(40, 3);
        rows[5].0[7] = f32::NAN;
        rows[6].0[0] = X_LIMIT * 2.0;
        rows[7].0[31] = f32::INFINITY;
        rows[8].0[3] = -1e30;
        for path in fast_paths() {
            let pq = mlp.prepare(&rows[0]);
            let mut bs = BlockScorer::with_path(path);
            let (mut a, mut u) = (vec![0f32; rows.len()], vec![0f32; rows.len()]);
            assert!(bs.fast_bounds(&pq, &rows, &mut a, &mut u));
            assert!(u[5..9].iter().all(|u| *u == f32::INFINITY), "{path:?}: {:?}", &u[5..9]);
            assert!(u[..5].iter().all(|u| u.is_finite()));
            // A query beyond the base guard: no fast kernel for it, every row exact.
            let huge = mlp.prepare(&Embedding([1e20; DIM]));
            assert!(!bs.is_fast_for(&huge) && !bs.fast_bounds(&huge, &rows, &mut a, &mut u));
        }
    }

    #[test]
    fn fast_results_do_not_depend_on_the_block() {
        let mlp = real_mlp();
        let rows = near_tie_rows(400, 4);
        let pq = mlp.prepare(&rows[9]);
        for path in fast_paths() {
            let mut bs = BlockScorer::with_path(path);
            let (mut a, mut u) = (vec![0f32; rows.len()], vec![0f32; rows.len()]);
            bs.fast_bounds(&pq, &rows, &mut a, &mut u);
            for (start, len) in [(0usize, 1usize), (1, 15), (3, 16), (17, 17), (5, 255), (40, 257), (0, 0), (rows.len() - 33, 33)] {
                let (mut b, mut v) = (vec![0f32; len], vec![0f32; len]);
                bs.fast_bounds(&pq, &rows[start..start + len], &mut b, &mut v);
                for i in 0..len {
                    assert_eq!((b[i].to_bits(), v[i].to_bits()), (a[start + i].to_bits(), u[start + i].to_bits()), "{path:?} block {start}+{len} row {i}");
                }
            }
        }
    }

    /// Best first, ties to the smaller id: the top-k rule.
    fn top_of(ids: &[i64], scores: &[f32], k: usize) -> Vec<Scored> {
        let mut v: Vec<Scored> = ids.iter().zip(scores).map(|(&id, &similarity)| Scored { id, similarity }).collect();
        v.sort_by(|a, b| b.similarity.total_cmp(&a.similarity).then(a.id.cmp(&b.id)));
        v.truncate(k);
        v
    }

    /// Every path, with the cascade on and off, against the portable fp32 kernel scoring every
    /// row: the shipped model (v3, monotone: the cascade runs; with other stages, and without
    /// the linear stage), a synthetic monotone head, the distance-shaped fixture (monotone
    /// too) and a random head (not monotone: it falls back).
    #[test]
    fn every_path_gives_the_scalar_fp32_top_k() {
        let rows = near_tie_rows(450, 5);
        let n = rows.len();
        // Ids out of row order, so ties are not settled by position.
        let ids: Vec<i64> = (0..n as i64).map(|i| (i * 7919) % n as i64).collect();
        let mut r = SplitMix64(2024);
        let paths: Vec<KernelPath> = KernelPath::ALL.into_iter().filter(|p| p.available()).collect();
        let models = [
            ("real", real_mlp()),
            ("random-128-64", synthetic::random_mlp(3, 128, 64)),
            ("monotone-256-64", synthetic::monotone_mlp(4, 256, 64)),
            ("distance", synthetic::distance_mlp(2)),
            ("real, other stages", real_mlp().with_cascade_stages(&[(16, 16), (48, 32), (128, 48)]).unwrap_or_else(|| synthetic::distance_mlp(3))),
            ("real, no linear stage", real_mlp().with_cascade_linear(false).unwrap_or_else(|| synthetic::monotone_mlp(5, 256, 64).with_cascade_linear(false).expect("monotone"))),
        ];
        assert!(models[1].1.cascade().is_none() && models[2].1.cascade().is_some() && models[3].1.cascade().is_some());
        for (name, mlp) in models {
            let mut skipped = vec![[0u64; 2]; paths.len()];
            let mut ruled_out = [0u64; 2];
            for qi in 0..100 {
                let q = query_near(&rows, &mut r);
                let pq = mlp.prepare(&q);
                let mut scalar = vec![0f32; n];
                pq.score_block_with(KernelPath::F32Scalar, &rows, &mut scalar);
                let k = [1usize, 10, 37, 200][qi % 4];
                let want = top_of(&ids, &scalar, k);
                for (pi, &path) in paths.iter().enumerate() {
                    if path == KernelPath::F32Scalar {
                        continue; // the reference itself
                    }
                    let mut s = vec![0f32; n];
                    pq.score_block_with(path, &rows, &mut s);
                    assert!(s.iter().zip(&scalar).all(|(a, b)| a.to_bits() == b.to_bits()), "{name} {path:?}: fp32 scores differ from scalar");
                    for (ci, cascade) in [false, true].into_iter().enumerate() {
                        let mut bs = BlockScorer::with_path(path).with_cascade(cascade);
                        assert_eq!(bs.is_cascade_for(&pq), cascade && mlp.cascade().is_some(), "{name}");
                        let got = brute_force_with(&mut bs, &pq, &ids, &rows, k);
                        assert_eq!(got.len(), want.len());
                        for (g, w) in got.iter().zip(&want) {
                            assert_eq!((g.id, g.similarity.to_bits()), (w.id, w.similarity.to_bits()), "{name} {path:?} cascade {cascade} query {qi} k {k}");
                        }
                        let st = bs.stats();
                        skipped[pi][ci] += st.rows - st.exact;
                        if cascade {
                            ruled_out[ci] += st.stage[0] - st.survived;
                        } else {
                            assert_eq!(st.stage, [0; crate::cascade::MAX_STAGES]);
                        }
                    }
                }
            }
            for (p, s) in paths.iter().zip(&skipped) {
                eprintln!("{name} {p:?}: {:.1} % / {:.1} % of rows not rescored (cascade off / on)", 100.0 * s[0] as f64 / (100 * n) as f64, 100.0 * s[1] as f64 / (100 * n) as f64);
                if p.is_fast() && name == "random-128-64" {
                    assert!(s[0] > 0, "{p:?} never skipped a row");
                }
            }
            eprintln!("{name}: the cascade ruled out {} row scorings", ruled_out[1]);
            if name.starts_with("monotone") || name == "distance" {
                assert!(ruled_out[1] > 0, "{name}: the cascade never ruled out a row");
            }
        }
    }

    #[test]
    fn score_reaching_returns_every_row_that_reaches_t() {
        let rows = near_tie_rows(600, 6);
        let mut r = SplitMix64(5);
        let models = [synthetic::random_mlp(3, 128, 64), synthetic::monotone_mlp(4, 256, 64), real_mlp()];
        for (mlp, cascade) in models.iter().flat_map(|m| [(m, false), (m, true)]) {
            for path in KernelPath::ALL.into_iter().filter(|p| p.available() && *p != KernelPath::F32Scalar) {
                let mut bs = BlockScorer::with_path(path).with_cascade(cascade);
                for _ in 0..10 {
                    let pq = mlp.prepare(&query_near(&rows, &mut r));
                    let exact = pq.score_many(&rows);
                    let mut sorted = exact.clone();
                    sorted.sort_by(|a, b| b.total_cmp(a));
                    for t in [None, Some(sorted[0]), Some(sorted[7]), Some(sorted[200]), Some(0.0), Some(1.0)] {
                        let mut got = Vec::new();
                        let left = bs.score_reaching(&pq, &rows, t, |i, s| got.push((i, s)));
                        let mut seen = vec![false; rows.len()];
                        for (i, s) in got {
                            assert_eq!(s.to_bits(), exact[i].to_bits());
                            seen[i] = true;
                        }
                        for i in 0..rows.len() {
                            if !seen[i] {
                                assert!(t.is_some_and(|t| exact[i] < t) && exact[i] <= left, "{path:?} cascade {cascade} row {i} left out");
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn auto_falls_back_to_fp32_when_the_fast_bound_rescores_most_rows() {
        let auto = KernelPath::Auto.resolve();
        if !auto.is_fast() {
            eprintln!("note: Auto is fp32 on this CPU ({auto:?}); nothing falls back");
            return;
        }
        let mlp = real_mlp();
        let rows = near_tie_rows(3000, 9);
        let mut r = SplitMix64(21);
        let pq = mlp.prepare(&query_near(&rows, &mut r));
        let exact = pq.score_many(&rows);
        let mut sorted = exact.clone();
        sorted.sort_by(|a, b| b.total_cmp(a));
        // A cut far below every score: every row passes the bound and is rescored.
        let (mut low, mut high) = (BlockScorer::with_path(KernelPath::Auto), BlockScorer::with_path(KernelPath::Auto));
        let mut forced = BlockScorer::with_path(auto);
        let mut seen = 0u64;
        while seen < crate::similarity::AUTO_FALLBACK_ROWS + rows.len() as u64 {
            for (bs, t) in [(&mut low, 1e-30f32), (&mut forced, 1e-30), (&mut high, sorted[10])] {
                let mut got = Vec::new();
                bs.score_reaching(&pq, &rows, Some(t), |i, s| got.push((i, s)));
                for (i, s) in &got {
                    assert_eq!(s.to_bits(), exact[*i].to_bits(), "{:?}", bs.path());
                }
                let want = exact.iter().filter(|s| **s >= t).count();
                assert!(got.len() >= want, "a row reaching t was left out");
            }
            seen += rows.len() as u64;
        }
        assert_eq!(low.path(), KernelPath::F32Avx512, "Auto kept a fast path that rescored every row");
        assert_eq!(forced.path(), auto, "a forced path never falls back");
        assert_eq!(high.path(), auto, "Auto left a fast path whose bound prunes ({:?})", high.stats());
    }

    #[test]
    fn the_process_wide_path_can_be_set() {
        // Every path gives the same answers, so flipping it under other tests is harmless.
        let before = kernel_path();
        set_kernel_path(KernelPath::F32Scalar);
        assert_eq!(kernel_path(), KernelPath::F32Scalar);
        assert_eq!(BlockScorer::new().path(), KernelPath::F32Scalar);
        set_kernel_path(before);
    }

    #[test]
    fn bf16_directed_rounding_brackets_the_value() {
        let mut r = crate::graph::SplitMix64(9);
        for i in 0..20_000 {
            let v = match i {
                0 => 0.0,
                1 => -0.0,
                2 => f32::MAX,
                3 => -f32::MAX,
                _ => f32::from_bits(r.next_u64() as u32),
            };
            if !v.is_finite() {
                continue;
            }
            let (lo, hi) = (bf16_value(bf16_below(v)), bf16_value(bf16_above(v)));
            assert!(lo <= v && v <= hi, "{v}: {lo} {hi}");
            // Adjacent (or equal when v is a bf16).
            assert!(bf16_above(v).abs_diff(bf16_below(v)) <= 1, "{v}");
            if bf16_value(bits16(v)) == v {
                assert_eq!((lo, hi), (v, v));
            }
        }
        fn bits16(v: f32) -> u16 {
            (v.to_bits() >> 16) as u16
        }
    }

    #[test]
    fn bf16_rounding_is_to_nearest_even() {
        assert_eq!(bf16_bits(1.0), 0x3f80);
        assert_eq!(bf16_value(bf16_bits(1.0 + 1.0 / 256.0)), 1.0, "half way rounds to even");
        assert_eq!(bf16_value(bf16_bits(1.0 + 3.0 / 256.0)), 1.0 + 1.0 / 64.0, "half way rounds to even (up)");
        assert_eq!(bf16_value(bf16_bits(-3.0)), -3.0);
        assert_eq!(bf16_value(bf16_bits(1e-39)), 0.0, "subnormals flush");
        for v in [0.1f32, -7.3, 1234.5, 3.0e-5] {
            assert!(((bf16_value(bf16_bits(v)) - v) / v).abs() <= 1.0 / 256.0);
        }
    }

    #[test]
    fn logit_cut_and_score_bound_are_conservative() {
        let sig = |z: f32| 1.0 / (1.0 + (-z).exp());
        assert_eq!(logit_cut(0.0), f32::NEG_INFINITY);
        assert_eq!(logit_cut(f32::NAN), f32::NEG_INFINITY);
        for t in [1e-30f32, 1e-6, 0.01, 0.3, 0.5, 0.77, 0.99, 0.999999, 1.0] {
            let l = logit_cut(t);
            // Logits just below the cut score below t.
            let mut z = l.next_down();
            for _ in 0..1000 {
                assert!(sig(z) < t, "t={t} z={z}");
                z = z.next_down();
            }
        }
        for z in [-100f32, -10.0, -0.5, 0.0, 0.3, 5.0, 16.0, 40.0, f32::INFINITY] {
            let b = score_upper_bound(z);
            let mut y = z;
            for _ in 0..1000 {
                assert!(sig(y) <= b, "z={z}");
                y = y.next_down();
            }
        }
        assert_eq!(score_upper_bound(f32::NAN), 1.0);
    }

    #[test]
    fn paths_resolve_to_available_ones() {
        for p in KernelPath::ALL {
            let r = p.resolve();
            assert!(r.available() && r != KernelPath::Auto, "{p:?} → {r:?}");
            assert_eq!(KernelPath::from_name(p.name()), Some(p));
        }
        assert_eq!(KernelPath::F32Scalar.resolve(), KernelPath::F32Scalar);
    }
}

