//! The experiments of the paper's Results section, on data the caller loaded and embedded.
//! Every method answers exactly the same queries against exactly the same database.
//!
//! One assumption all five methods meet, used by [`subset`] to avoid rebuilding a database
//! per template: a scan's score depends only on the query and that scan, not on the rest of
//! the database.

use super::episodes::{self, Clock};
use super::metrics::{episode_recall, hit_at, mean, median, precision_at, spearman, top_k};
use super::templates::{inject, Template};
use super::{items, par_map, Baseline, Embedder, Item};
use crate::graph::SplitMix64;
use crate::scan::{Pose, Scan};

/// One log with ground truth: scans (embedded), corrected poses and the clock.
pub struct EvalLog {
    pub name: String,
    /// Where the building is in training/split.json: "train", "validation", "test".
    pub split: String,
    pub items: Vec<Item>,
    pub poses: Vec<Pose>,
    pub clock: Clock,
}

/// `k` distinct indices of `0..n` in random order (all of them if `k >= n`).
pub fn sample(n: usize, k: usize, rng: &mut SplitMix64) -> Vec<usize> {
    let mut v: Vec<usize> = (0..n).collect();
    let k = k.min(n);
    for i in 0..k {
        let j = i + rng.below(n - i);
        v.swap(i, j);
    }
    v.truncate(k);
    v
}

/// Episode recall per method and query: `queries` are (query index in `db`, the episodes
/// to find); k = 10 × the number of episodes (paper Table I). The query stays in the
/// database, as in the paper (its own episode counts).
pub fn episode_recall_trials(methods: &[Box<dyn Baseline>], db: &[Item], queries: &[(usize, Vec<(usize, usize)>)]) -> Vec<Vec<f64>> {
    methods
        .iter()
        .map(|m| {
            let idx = m.index(db);
            par_map(queries, |(q, eps)| episode_recall(&top_k(&idx.scores(&db[*q]), 10 * eps.len(), |_| true), eps))
        })
        .collect()
}

/// Real-data episodes of a query place: the maximal intervals within `r` of its pose.
pub fn place_queries(log: &EvalLog, trials: usize, r: f64, rng: &mut SplitMix64) -> Vec<(usize, Vec<(usize, usize)>)> {
    // Places the robot came back to (at least two episodes), so recall means something.
    let mut out = Vec::new();
    for i in sample(log.items.len(), log.items.len(), rng) {
        let eps = episodes::within(&log.poses, &log.poses[i], r);
        if eps.len() >= 2 {
            out.push((i, eps));
        }
        if out.len() == trials {
            break;
        }
    }
    out
}

/// "The same place" by corrected poses: within `radius` m and, when `heading` is set, facing
/// within that many radians (a 180° scan turned around sees other things).
#[derive(Clone, Copy, Debug)]
pub struct Place {
    pub radius: f64,
    pub heading: Option<f64>,
}

impl Place {
    pub fn same(&self, a: &Pose, b: &Pose) -> bool {
        (a.x - b.x).hypot(a.y - b.y) < self.radius && self.heading.is_none_or(|h| heading_gap(a, b) < h)
    }
}

/// The absolute difference of two headings, in [0, π].
pub fn heading_gap(a: &Pose, b: &Pose) -> f64 {
    let d = (a.theta - b.theta).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}

/// Revisit retrieval: per method recall@k for each k in `ks`, over queries that have a
/// revisit (a scan at the same `place` taken far apart, by the log's clock); candidates
/// exclude every scan not far apart in time from the query. Returns (queries, recalls).
pub fn revisits(methods: &[Box<dyn Baseline>], log: &EvalLog, queries: usize, place: Place, ks: &[usize], rng: &mut SplitMix64) -> (usize, Vec<Vec<f64>>) {
    let n = log.items.len();
    let positive = |q: usize, j: usize| log.clock.separated(q, j) && place.same(&log.poses[q], &log.poses[j]);
    let mut qs = Vec::new();
    for i in sample(n, n, rng) {
        if (0..n).any(|j| positive(i, j)) {
            qs.push(i);
        }
        if qs.len() == queries {
            break;
        }
    }
    let kmax = ks.iter().copied().max().unwrap_or(1);
    let recalls = methods
        .iter()
        .map(|m| {
            let idx = m.index(&log.items);
            let hits = par_map(&qs, |&q| {
                let top = top_k(&idx.scores(&log.items[q]), kmax, |j| log.clock.separated(q, j));
                ks.iter().map(|&k| hit_at(&top, k, |j| positive(q, j))).collect::<Vec<f64>>()
            });
            (0..ks.len()).map(|c| mean(&hits.iter().map(|h| h[c]).collect::<Vec<_>>())).collect()
        })
        .collect();
    (qs.len(), recalls)
}

/// The scan turned in place by `k` beams: beam i reads what beam i + k read; beams with
/// nothing to read are no return.
pub fn turned(s: &Scan, k: i64) -> Scan {
    let n = s.ranges.len() as i64;
    let mut out = s.clone();
    for i in 0..n {
        let j = i + k;
        out.ranges[i as usize] = if (0..n).contains(&j) { s.ranges[j as usize] } else { f32::INFINITY };
    }
    out
}

/// Mean Spearman ρ per method for each query size in `ks`, over the queries.
fn rho_means(per_query: Vec<Vec<Vec<f64>>>, methods: usize, ks: &[usize]) -> Vec<Vec<f64>> {
    (0..methods).map(|m| (0..ks.len()).map(|c| mean(&per_query.iter().map(|q| q[m][c]).collect::<Vec<_>>())).collect()).collect()
}

/// MNSS (multi-noise single-scan): the database is `db_size` copies of one scan turned in
/// place by a random k ∈ [−45°, 45°] (in beams), the query the scan itself; ρ between the
/// score and −|k| over the top k results (the protocol of training/l2v_training/evaluate.py).
pub fn mnss(methods: &[Box<dyn Baseline>], embedder: &mut dyn Embedder, pool: &[Scan], queries: usize, db_size: usize, ks: &[usize], rng: &mut SplitMix64) -> crate::Result<Vec<Vec<f64>>> {
    let mut per_query = Vec::new();
    for _ in 0..queries {
        let s = &pool[rng.below(pool.len())];
        let kmax = ((std::f64::consts::FRAC_PI_4) / s.angle_increment).round() as i64;
        let shifts: Vec<i64> = (0..db_size).map(|_| rng.below(2 * kmax as usize + 1) as i64 - kmax).collect();
        let q = items(embedder, vec![(s.clone(), None)])?.remove(0);
        let db = items(embedder, shifts.iter().map(|&k| (turned(s, k), None)).collect())?;
        let noise: Vec<f64> = shifts.iter().map(|k| -(k.abs() as f64)).collect();
        per_query.push(
            methods
                .iter()
                .map(|m| {
                    let sc = m.index(&db).scores(&q);
                    ks.iter()
                        .map(|&k| {
                            let top = top_k(&sc, k, |_| true);
                            spearman(&top.iter().map(|&i| sc[i] as f64).collect::<Vec<_>>(), &top.iter().map(|&i| noise[i]).collect::<Vec<_>>())
                        })
                        .collect()
                })
                .collect(),
        );
    }
    Ok(rho_means(per_query, methods.len(), ks))
}

/// SNMS (single-noise multi-scan): one rotation θ ~ U(0, π/4) (added to every bearing) of
/// the query and of a database of `db_size` scans; ρ between the original scores of the
/// original top k and the scores of the same scans after the rotation.
pub fn snms(methods: &[Box<dyn Baseline>], embedder: &mut dyn Embedder, pool: &[Scan], queries: usize, db_size: usize, ks: &[usize], rng: &mut SplitMix64) -> crate::Result<Vec<Vec<f64>>> {
    let picks = sample(pool.len(), db_size, rng);
    let db0 = items(embedder, picks.iter().map(|&i| (pool[i].clone(), None)).collect())?;
    let idx0: Vec<_> = methods.iter().map(|m| m.index(&db0)).collect();
    let mut per_query = Vec::new();
    for _ in 0..queries {
        let theta = rng.unit() * std::f64::consts::FRAC_PI_4;
        let qs = pool[rng.below(pool.len())].clone();
        let rot = |s: &Scan| {
            let mut r = s.clone();
            r.angle_min += theta;
            r
        };
        let q0 = items(embedder, vec![(qs.clone(), None)])?.remove(0);
        let q1 = items(embedder, vec![(rot(&qs), None)])?.remove(0);
        let db1 = items(embedder, db0.iter().map(|d| (rot(&d.scan), None)).collect())?;
        per_query.push(
            methods
                .iter()
                .zip(&idx0)
                .map(|(m, i0)| {
                    let s0 = i0.scores(&q0);
                    let s1 = m.index(&db1).scores(&q1);
                    ks.iter()
                        .map(|&k| {
                            let top = top_k(&s0, k, |_| true);
                            spearman(&top.iter().map(|&i| s0[i] as f64).collect::<Vec<_>>(), &top.iter().map(|&i| s1[i] as f64).collect::<Vec<_>>())
                        })
                        .collect()
                })
                .collect(),
        );
    }
    Ok(rho_means(per_query, methods.len(), ks))
}

/// How many database scans get a template, how it goes in, and the k of the top k.
#[derive(Clone, Copy, Debug)]
pub struct Injection {
    pub injected: usize,
    pub k: usize,
    /// Turned by a uniform angle in ±this (radians); 0 keeps the heading.
    pub max_rotation: f64,
    /// Gaussian range noise (m).
    pub sigma: f64,
}

/// Subset retrieval (paper Table III): for each template, `how.injected` of the `base` scans get
/// it; the query is the template alone (its beam window); precision of the top k = the
/// fraction of the k results that contain the template. Returns [template][method].
pub fn subset(methods: &[Box<dyn Baseline>], embedder: &mut dyn Embedder, base: &[Item], templates: &[Template], how: Injection, rng: &mut SplitMix64) -> crate::Result<Vec<Vec<f64>>> {
    let base_idx: Vec<_> = methods.iter().map(|m| m.index(base)).collect();
    let mut out = Vec::new();
    for t in templates {
        let at = sample(base.len(), how.injected, rng);
        let scans: Vec<(Scan, Option<crate::scan::Window>)> = at
            .iter()
            .map(|&i| {
                let rot = how.max_rotation * (2.0 * rng.unit() - 1.0);
                (inject(&base[i].scan, t, rot, how.sigma, rng), None)
            })
            .collect();
        let inj = items(embedder, scans)?;
        let q = items(embedder, vec![(t.scan.clone(), Some(t.window))])?.remove(0);
        let mut is_pos = vec![false; base.len()];
        at.iter().for_each(|&i| is_pos[i] = true);
        let row = methods
            .iter()
            .zip(&base_idx)
            .map(|(m, bi)| {
                let mut s = bi.scores(&q);
                for (&i, v) in at.iter().zip(m.index(&inj).scores(&q)) {
                    s[i] = v;
                }
                precision_at(&top_k(&s, how.k, |_| true), how.k, |i| is_pos[i])
            })
            .collect();
        out.push(row);
    }
    Ok(out)
}

/// Mean bytes per scan of each method's stored representation over `db`.
pub fn bytes_per_scan(methods: &[Box<dyn Baseline>], db: &[Item]) -> Vec<f64> {
    methods
        .iter()
        .map(|m| {
            let idx = m.index(db);
            (0..db.len()).map(|i| idx.bytes(i) as f64).sum::<f64>() / db.len().max(1) as f64
        })
        .collect()
}

/// How one method's scores read as absolute numbers (issue 11): is a scan its own best
/// match, what do identical / same-place / far-away pairs score, and a reliability curve
/// (score bin → fraction of pairs at the same place).
#[derive(Clone, Debug)]
pub struct Calibration {
    pub queries: usize,
    /// Fraction of queries scoring themselves at least as high as every other scan (ties
    /// count: an exact copy of the query scores the same).
    pub self_best: f64,
    /// The worst rank of a query among its own scores (1 = first), ties counted in its favour.
    pub worst_self_rank: usize,
    pub median_self: f64,
    /// Median over queries of the best score among its revisits (queries that have one).
    pub median_best_revisit: f64,
    /// Median over all (query, scan) pairs more than `far` m apart.
    pub median_far: f64,
    /// `bins` equal score bins on [0, 1]: (pairs, fraction at the same place).
    pub bins: Vec<(usize, f64)>,
}

/// [`Calibration`] of `method` on `log`: `queries` random scans against every other scan of
/// the log; same place = `place` (no time separation: what a user filtering on the score
/// sees), revisits = same place and separated by the log's clock.
pub fn calibration(method: &dyn Baseline, log: &EvalLog, queries: usize, place: Place, far: f64, bins: usize, rng: &mut SplitMix64) -> Calibration {
    let n = log.items.len();
    let idx = method.index(&log.items);
    let qs = sample(n, queries, rng);
    let bin = |s: f32| ((s.clamp(0.0, 1.0) as f64 * bins as f64) as usize).min(bins - 1);
    struct One {
        rank: usize,
        own: f64,
        best_revisit: Option<f64>,
        far: Vec<f64>,
        pairs: Vec<(usize, usize)>,
    }
    let per: Vec<One> = par_map(&qs, |&q| {
        let sc = idx.scores(&log.items[q]);
        let own = sc[q];
        let mut one = One { rank: 1, own: own as f64, best_revisit: None, far: Vec::new(), pairs: vec![(0, 0); bins] };
        for (j, &s) in sc.iter().enumerate() {
            if j == q {
                continue;
            }
            if s > own {
                one.rank += 1;
            }
            let (a, b) = (&log.poses[q], &log.poses[j]);
            let same = place.same(a, b);
            if same && log.clock.separated(q, j) {
                one.best_revisit = Some(one.best_revisit.map_or(s as f64, |r: f64| r.max(s as f64)));
            }
            if (a.x - b.x).hypot(a.y - b.y) > far {
                one.far.push(s as f64);
            }
            let c = &mut one.pairs[bin(s)];
            c.0 += 1;
            c.1 += same as usize;
        }
        one
    });
    let mut counts = vec![(0usize, 0usize); bins];
    for o in &per {
        for (c, p) in counts.iter_mut().zip(&o.pairs) {
            c.0 += p.0;
            c.1 += p.1;
        }
    }
    Calibration {
        queries: qs.len(),
        self_best: mean(&per.iter().map(|o| (o.rank == 1) as u8 as f64).collect::<Vec<_>>()),
        worst_self_rank: per.iter().map(|o| o.rank).max().unwrap_or(0),
        median_self: median(&per.iter().map(|o| o.own).collect::<Vec<_>>()),
        median_best_revisit: median(&per.iter().filter_map(|o| o.best_revisit).collect::<Vec<_>>()),
        median_far: median(&per.iter().flat_map(|o| o.far.iter().copied()).collect::<Vec<_>>()),
        bins: counts.iter().map(|&(p, s)| (p, if p == 0 { f64::NAN } else { s as f64 / p as f64 })).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::test_util::{room, scan, FakeEmbedder};
    use crate::eval::{all_baselines, items};

    fn methods() -> Vec<Box<dyn Baseline>> {
        all_baselines(crate::similarity::tests::test_mlp())
    }

    #[test]
    fn sample_is_distinct() {
        let mut r = SplitMix64(3);
        let mut s = sample(10, 4, &mut r);
        assert_eq!(s.len(), 4);
        s.sort();
        s.dedup();
        assert_eq!(s.len(), 4);
        assert_eq!(sample(3, 10, &mut r).len(), 3);
    }

    #[test]
    fn turned_shifts_beams() {
        let s = scan(|a| a as f32 + 3.0);
        let t = turned(&s, 2);
        assert_eq!(t.ranges[0], s.ranges[2]);
        assert!(t.ranges[179].is_infinite() && t.ranges[180].is_infinite());
        assert_eq!(turned(&s, -1).ranges[1], s.ranges[0]);
    }

    /// A log walking up a corridor and back: revisits on the way back.
    fn corridor_log() -> EvalLog {
        let n = 40;
        let xs: Vec<f64> = (0..n).map(|i| if i < n / 2 { i as f64 * 0.5 } else { (n - 1 - i) as f64 * 0.5 }).collect();
        let scans: Vec<(Scan, Option<crate::scan::Window>)> = xs.iter().map(|&x| (room(1.0 + 0.05 * x, 10.0 - x * 0.4), None)).collect();
        EvalLog {
            name: "test".into(),
            split: "test".into(),
            items: items(&mut FakeEmbedder, scans).unwrap(),
            poses: xs.iter().map(|&x| Pose { x, y: 0.0, theta: 0.0 }).collect(),
            clock: Clock::new(&(0..n).map(|i| Some(i as f64 * 5.0)).collect::<Vec<_>>(), 30.0, 150),
        }
    }

    #[test]
    fn place_needs_radius_and_heading() {
        let a = Pose { x: 0.0, y: 0.0, theta: 3.1 };
        let b = Pose { x: 1.0, y: 0.0, theta: -3.1 };
        assert!((heading_gap(&a, &b) - (std::f64::consts::TAU - 6.2)).abs() < 1e-12);
        assert!(Place { radius: 1.5, heading: Some(0.5) }.same(&a, &b));
        assert!(!Place { radius: 0.5, heading: None }.same(&a, &b));
        let c = Pose { theta: 0.0, ..b };
        assert!(Place { radius: 1.5, heading: None }.same(&a, &c));
        assert!(!Place { radius: 1.5, heading: Some(0.5) }.same(&a, &c));
    }

    #[test]
    fn calibration_counts_self_matches_and_bins_every_pair() {
        let log = corridor_log();
        let m = methods();
        // laser2vec (the test MLP) is the last method; its scores are in (0, 1).
        let c = calibration(m.last().unwrap().as_ref(), &log, 15, Place { radius: 0.3, heading: None }, 5.0, 10, &mut SplitMix64(4));
        assert_eq!(c.queries, 15);
        assert_eq!(c.bins.iter().map(|b| b.0).sum::<usize>(), 15 * 39);
        assert!(c.worst_self_rank >= 1 && c.worst_self_rank <= 40);
        assert!((0.0..=1.0).contains(&c.self_best));
        // raw_scan (negated distance): the scan itself is always first (distance 0).
        let r = calibration(m[0].as_ref(), &log, 15, Place { radius: 0.3, heading: None }, 5.0, 10, &mut SplitMix64(4));
        assert_eq!((r.self_best, r.worst_self_rank), (1.0, 1));
        assert!(r.median_far < r.median_self);
    }

    #[test]
    fn revisits_and_episodes_run_every_method_on_the_same_queries() {
        let log = corridor_log();
        let m = methods();
        let (nq, r) = revisits(&m, &log, 10, Place { radius: 0.3, heading: None }, &[1, 10], &mut SplitMix64(1));
        assert_eq!(nq, 10);
        assert_eq!(r.len(), m.len());
        // Raw scan finds the exact revisit (the same scan geometry) first every time.
        assert_eq!(r[0], vec![1.0, 1.0]);
        let qs = place_queries(&log, 5, 0.3, &mut SplitMix64(2));
        assert!(qs.iter().all(|(_, e)| e.len() == 2));
        let rec = episode_recall_trials(&m, &log.items, &qs);
        assert!(rec[0].iter().all(|&x| x == 1.0), "{rec:?}");
    }

    #[test]
    fn rho_experiments_give_one_value_per_method_and_size() {
        let pool: Vec<Scan> = (0..6).map(|i| room(1.0 + i as f64 * 0.3, 3.0 + i as f64)).collect();
        let m = methods();
        let r = mnss(&m, &mut FakeEmbedder, &pool, 2, 30, &[10, 20], &mut SplitMix64(4)).unwrap();
        assert_eq!((r.len(), r[0].len()), (m.len(), 2));
        let s = snms(&m, &mut FakeEmbedder, &pool, 2, 6, &[3, 5], &mut SplitMix64(5)).unwrap();
        // The raw ranges do not change under a rotation of every bearing.
        assert_eq!(s[0], vec![1.0, 1.0]);
    }

    #[test]
    fn identical_subsets_are_found_by_raw_scan() {
        let base = items(&mut FakeEmbedder, (0..60).map(|i| (room(1.0 + (i % 7) as f64 * 0.2, 3.0 + (i % 5) as f64), None)).collect()).unwrap();
        let src = scan(|a| if a.abs() < 0.3 { 0.8 } else { 5.0 });
        let t = Template { name: "t", paper: None, source: "test".into(), scan: src, window: crate::scan::Window { first: 70, last: 110 } };
        let m = methods();
        let p = subset(&m, &mut FakeEmbedder, &base, &[t], Injection { injected: 10, k: 10, max_rotation: 0.0, sigma: 0.0 }, &mut SplitMix64(6)).unwrap();
        assert_eq!(p[0][0], 1.0, "raw scan on the query's beams: {p:?}");
        assert!(p[0].iter().all(|x| (0.0..=1.0).contains(x)));
        let b = bytes_per_scan(&m, &base);
        assert_eq!(b[0], 181.0 * 4.0);
        assert_eq!(b[3], 128.0);
    }
}
