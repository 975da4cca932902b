//! The metrics of the paper's tables: Spearman's ρ, recall and precision of a top-k,
//! episode recall, and the median/mean that aggregate trials.

use crate::topk::{Scored, TopK};

/// Average ranks, 1-based (ties share the mean of their positions, as scipy's `rankdata`).
pub fn ranks(x: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..x.len()).collect();
    order.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && x[order[j + 1]] == x[order[i]] {
            j += 1;
        }
        for &o in &order[i..=j] {
            r[o] = 0.5 * (i + j) as f64 + 1.0;
        }
        i = j + 1;
    }
    r
}

/// Spearman's ρ: the Pearson correlation of the (tie-averaged) ranks. NaN when either
/// side is constant (ρ is undefined there) or the lengths differ or are below 2.
pub fn spearman(a: &[f64], b: &[f64]) -> f64 {
    if a.len() != b.len() || a.len() < 2 {
        return f64::NAN;
    }
    let (ra, rb) = (ranks(a), ranks(b));
    let m = (a.len() as f64 + 1.0) / 2.0;
    let (mut num, mut da, mut db) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        num += (x - m) * (y - m);
        da += (x - m) * (x - m);
        db += (y - m) * (y - m);
    }
    if da == 0.0 || db == 0.0 {
        f64::NAN
    } else {
        num / (da * db).sqrt()
    }
}

/// Indices of the k highest scores, best first (ties: smaller index first); `allowed`
/// filters candidates (e.g. scans too close in time to the query).
pub fn top_k(scores: &[f32], k: usize, allowed: impl Fn(usize) -> bool) -> Vec<usize> {
    let mut t = TopK::new(k);
    for (i, &s) in scores.iter().enumerate() {
        if allowed(i) && !s.is_nan() {
            t.offer(i as i64, s);
        }
    }
    t.into_sorted().into_iter().map(|s| s.id as usize).collect()
}

/// Revisit recall@k of one query: 1 if any of the first k results is a positive.
pub fn hit_at(top: &[usize], k: usize, positive: impl Fn(usize) -> bool) -> f64 {
    if top.iter().take(k).any(|&i| positive(i)) {
        1.0
    } else {
        0.0
    }
}

/// Precision of a top-k: the fraction of the k results that are positives (the paper's
/// subset-retrieval accuracy, "the percentage of the top-k scans which also contain the
/// template"). Divides by k, not by the number returned.
pub fn precision_at(top: &[usize], k: usize, positive: impl Fn(usize) -> bool) -> f64 {
    if k == 0 {
        return f64::NAN;
    }
    top.iter().take(k).filter(|&&i| positive(i)).count() as f64 / k as f64
}

/// Episode recall (paper Table I): the fraction of episodes (inclusive index ranges of the
/// database) with at least one scan among `top`.
pub fn episode_recall(top: &[usize], episodes: &[(usize, usize)]) -> f64 {
    if episodes.is_empty() {
        return f64::NAN;
    }
    let hit = episodes.iter().filter(|&&(a, b)| top.iter().any(|&i| (a..=b).contains(&i))).count();
    hit as f64 / episodes.len() as f64
}

/// Median of the finite values (mean of the middle two for an even count); NaN if none.
pub fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// Mean of the finite values; NaN if none.
pub fn mean(v: &[f64]) -> f64 {
    let s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        f64::NAN
    } else {
        s.iter().sum::<f64>() / s.len() as f64
    }
}

/// The paper's NARD numerator and denominator terms: `d = Σ_{v ∈ S} (1 − δ(q, v))`.
pub fn residual_distance(top: &[Scored]) -> f64 {
    top.iter().map(|s| 1.0 - s.similarity as f64).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranks_average_ties() {
        assert_eq!(ranks(&[10.0, 30.0, 20.0]), vec![1.0, 3.0, 2.0]);
        // 5 appears twice at positions 2 and 3 (1-based): both get 2.5.
        assert_eq!(ranks(&[1.0, 5.0, 5.0, 9.0]), vec![1.0, 2.5, 2.5, 4.0]);
        assert_eq!(ranks(&[7.0, 7.0, 7.0]), vec![2.0, 2.0, 2.0]);
    }

    #[test]
    fn spearman_hand_checked() {
        assert!((spearman(&[1.0, 2.0, 3.0, 4.0], &[10.0, 20.0, 30.0, 40.0]) - 1.0).abs() < 1e-12);
        assert!((spearman(&[1.0, 2.0, 3.0, 4.0], &[4.0, 3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
        // Ranks (1,2,3,4) vs (1,3,2,4): d² = 0+1+1+0 = 2, ρ = 1 − 6·2/(4·15) = 0.8.
        assert!((spearman(&[1.0, 2.0, 3.0, 4.0], &[1.0, 3.0, 2.0, 4.0]) - 0.8).abs() < 1e-12);
        // With ties: a = (1,2,2,3) → ranks (1, 2.5, 2.5, 4); b = (1,2,3,4).
        // Centred: (−1.5, 0, 0, 1.5)·(−1.5, −0.5, 0.5, 1.5) = 4.5; |a| = √4.5, |b| = √5.
        let want = 4.5 / (4.5f64 * 5.0).sqrt();
        assert!((spearman(&[1.0, 2.0, 2.0, 3.0], &[1.0, 2.0, 3.0, 4.0]) - want).abs() < 1e-12);
        assert!(spearman(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]).is_nan(), "constant side");
        assert!(spearman(&[1.0], &[1.0]).is_nan());
        assert!(spearman(&[1.0, 2.0], &[1.0]).is_nan());
    }

    #[test]
    fn top_k_and_recall() {
        let s = [0.1, 0.9, 0.5, 0.9, f32::NAN, 0.7];
        assert_eq!(top_k(&s, 3, |_| true), vec![1, 3, 5], "ties: smaller index first; NaN never ranks");
        assert_eq!(top_k(&s, 3, |i| i != 1), vec![3, 5, 2]);
        let top = top_k(&s, 10, |_| true);
        assert_eq!(top.len(), 5);
        let pos = |i: usize| i == 2;
        assert_eq!(hit_at(&top, 1, pos), 0.0);
        assert_eq!(hit_at(&top, 3, pos), 0.0);
        assert_eq!(hit_at(&top, 4, pos), 1.0);
        assert_eq!(precision_at(&top, 4, |i| i == 1 || i == 2), 0.5);
        assert_eq!(precision_at(&top, 10, |i| i == 1 || i == 2), 0.2, "divides by k");
    }

    #[test]
    fn episode_recall_counts_episodes_hit() {
        // The paper's example: episodes 100-127 and 342-379.
        let eps = [(100, 127), (342, 379)];
        assert_eq!(episode_recall(&[5, 120, 126], &eps), 0.5);
        assert_eq!(episode_recall(&[127, 342], &eps), 1.0);
        assert_eq!(episode_recall(&[99, 128, 341, 380], &eps), 0.0);
        assert!(episode_recall(&[1], &[]).is_nan());
    }

    #[test]
    fn median_and_mean() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&[f64::NAN, 5.0]), 5.0);
        assert!(median(&[]).is_nan());
        assert_eq!(mean(&[1.0, 2.0, f64::NAN, 6.0]), 3.0);
    }
}
