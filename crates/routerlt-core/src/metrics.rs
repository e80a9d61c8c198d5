//! The metrics the paper reports: task success, successes per 1,000 steps, mean ± sample std over seeds, Wilson
//! 95 % intervals, average precision (scikit-learn's semantics) and the routing analysis of DESIGN §4.

use crate::ControllerId;
use serde::{Deserialize, Serialize};

/// z for a two-sided 95 % interval.
pub const Z95: f64 = 1.959963984540054;

/// k / n (0 when n = 0).
pub fn rate(k: u64, n: u64) -> f64 {
    if n == 0 { 0.0 } else { k as f64 / n as f64 }
}

/// Successes per 1,000 executed environment steps: 1000 · successes / total steps.
pub fn successes_per_1000(successes: u64, total_steps: u64) -> f64 {
    if total_steps == 0 { 0.0 } else { 1000.0 * successes as f64 / total_steps as f64 }
}

/// Mean and sample standard deviation (n − 1 in the denominator).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation; `None` for fewer than two values.
    pub std: Option<f64>,
    /// Number of values.
    pub n: usize,
}

/// Mean ± sample std of `xs` (`None` when empty).
pub fn mean_std(xs: &[f64]) -> Option<MeanStd> {
    if xs.is_empty() {
        return None;
    }
    let n = xs.len();
    let mean = xs.iter().sum::<f64>() / n as f64;
    let std = (n >= 2).then(|| (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt());
    Some(MeanStd { mean, std, n })
}

/// Wilson score interval for k successes in n trials at z = [`Z95`]; `None` when n = 0.
pub fn wilson95(k: u64, n: u64) -> Option<(f64, f64)> {
    wilson(k, n, Z95)
}

/// Wilson score interval at an arbitrary z.
pub fn wilson(k: u64, n: u64, z: f64) -> Option<(f64, f64)> {
    if n == 0 || k > n {
        return None;
    }
    let n_f = n as f64;
    let p = k as f64 / n_f;
    let z2 = z * z;
    let denom = 1.0 + z2 / n_f;
    let centre = (p + z2 / (2.0 * n_f)) / denom;
    let half = z * (p * (1.0 - p) / n_f + z2 / (4.0 * n_f * n_f)).sqrt() / denom;
    Some(((centre - half).max(0.0), (centre + half).min(1.0)))
}

/// Average precision as scikit-learn's `average_precision_score` computes it: AP = Σ_n (R_n − R_{n−1}) P_n over
/// the distinct score thresholds in decreasing order (tied scores form one threshold), no interpolation.
/// `None` when there is no positive label or the lengths differ.
pub fn average_precision(labels: &[bool], scores: &[f32]) -> Option<f64> {
    if labels.len() != scores.len() {
        return None;
    }
    let positives = labels.iter().filter(|&&l| l).count();
    if positives == 0 {
        return None;
    }
    let mut order: Vec<usize> = (0..scores.len()).collect();
    // NaN scores sort last (treated as the lowest confidence).
    order.sort_by(|&a, &b| {
        let (sa, sb) = (scores[a], scores[b]);
        sb.partial_cmp(&sa).unwrap_or_else(|| sa.is_nan().cmp(&sb.is_nan()))
    });
    let (mut tp, mut fp, mut prev_recall, mut ap) = (0usize, 0usize, 0.0f64, 0.0f64);
    let mut i = 0;
    while i < order.len() {
        let s = scores[order[i]];
        while i < order.len() && (scores[order[i]] == s || (s.is_nan() && scores[order[i]].is_nan())) {
            if labels[order[i]] {
                tp += 1
            } else {
                fp += 1
            }
            i += 1;
        }
        let recall = tp as f64 / positives as f64;
        let precision = tp as f64 / (tp + fp) as f64;
        ap += (recall - prev_recall) * precision;
        prev_recall = recall;
    }
    Some(ap)
}

/// Maximal runs `[start, end]` (inclusive step indices) where `labels[t] == k`.
pub fn intervals(labels: &[ControllerId], k: ControllerId) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (t, &l) in labels.iter().enumerate() {
        match (l == k, start) {
            (true, None) => start = Some(t),
            (false, Some(s)) => {
                out.push((s, t - 1));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, labels.len() - 1));
    }
    out
}

/// Steps at which specialist `k` takes control (c_t = k, c_{t−1} ≠ k, with c_{−1} = π_VLA).
pub fn entries(controllers: &[ControllerId], k: ControllerId) -> Vec<usize> {
    (0..controllers.len())
        .filter(|&t| controllers[t] == k && (t == 0 || controllers[t - 1] != k) && !k.is_generalist())
        .collect()
}

/// Controller changes in an episode (c_{−1} = π_VLA).
pub fn switches(controllers: &[ControllerId]) -> usize {
    let mut prev = ControllerId::GENERALIST;
    controllers
        .iter()
        .filter(|&&c| {
            let changed = c != prev;
            prev = c;
            changed
        })
        .count()
}

/// Routing statistics of one episode for one specialist at one near-boundary tolerance.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RoutingEpisode {
    /// Privileged target intervals of the specialist.
    pub target_intervals: usize,
    /// Intervals covered: the specialist holds control at some step of `[start − tol, end]`.
    pub covered: usize,
    /// Entry delays (entry step giving the coverage − interval start) of covered intervals; may be negative.
    pub entry_delays: Vec<i64>,
    /// Entries of the specialist.
    pub entries: usize,
    /// Entries outside every `[start − tol, end]` of the specialist's intervals.
    pub false_entries: usize,
    /// Controller changes in the episode (all controllers).
    pub switches: usize,
}

/// Routing statistics for specialist `k`: `controllers` are the executed c_t, `labels` the privileged
/// ȳ_t = g(y_t), `tol` the near-boundary tolerance k of DESIGN §4 (0 = strict).
pub fn routing_episode(
    controllers: &[ControllerId],
    labels: &[ControllerId],
    k: ControllerId,
    tol: usize,
) -> RoutingEpisode {
    let n = controllers.len().min(labels.len());
    let (controllers, labels) = (&controllers[..n], &labels[..n]);
    let targets = intervals(labels, k);
    let ents = entries(controllers, k);
    let mut ep = RoutingEpisode {
        target_intervals: targets.len(),
        entries: ents.len(),
        switches: switches(controllers),
        ..Default::default()
    };
    for &(s, e) in &targets {
        let lo = s.saturating_sub(tol);
        if let Some(u) = (lo..=e).find(|&u| controllers[u] == k) {
            ep.covered += 1;
            let entry = ents.iter().rev().find(|&&x| x <= u).copied().unwrap_or(u);
            ep.entry_delays.push(entry as i64 - s as i64);
        }
    }
    ep.false_entries =
        ents.iter().filter(|&&x| !targets.iter().any(|&(s, e)| x >= s.saturating_sub(tol) && x <= e)).count();
    ep
}

/// Routing statistics aggregated over episodes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RoutingSummary {
    /// Episodes.
    pub episodes: usize,
    /// Target intervals over all episodes.
    pub target_intervals: usize,
    /// Covered intervals.
    pub covered: usize,
    /// covered / target intervals (`None` without targets).
    pub entry_recall: Option<f64>,
    /// Median entry delay in steps over covered intervals.
    pub median_entry_delay: Option<f64>,
    /// Mean controller changes per episode.
    pub switches_per_episode: f64,
    /// False entries over all episodes.
    pub false_entries: usize,
    /// False entries per episode.
    pub false_entries_per_episode: f64,
    /// Episodes containing at least one false entry.
    pub episodes_with_false_entry: usize,
}

/// Median of integer values (mean of the two middle ones for an even count).
pub fn median(xs: &[i64]) -> Option<f64> {
    if xs.is_empty() {
        return None;
    }
    let mut v = xs.to_vec();
    v.sort_unstable();
    let m = v.len() / 2;
    Some(if v.len() % 2 == 1 { v[m] as f64 } else { (v[m - 1] + v[m]) as f64 / 2.0 })
}

/// Aggregate per-episode statistics.
pub fn summarize_routing(eps: &[RoutingEpisode]) -> RoutingSummary {
    let n = eps.len();
    let target_intervals = eps.iter().map(|e| e.target_intervals).sum();
    let covered = eps.iter().map(|e| e.covered).sum();
    let delays: Vec<i64> = eps.iter().flat_map(|e| e.entry_delays.iter().copied()).collect();
    let false_entries = eps.iter().map(|e| e.false_entries).sum();
    let per = |x: usize| if n == 0 { 0.0 } else { x as f64 / n as f64 };
    RoutingSummary {
        episodes: n,
        target_intervals,
        covered,
        entry_recall: (target_intervals > 0).then(|| covered as f64 / target_intervals as f64),
        median_entry_delay: median(&delays),
        switches_per_episode: per(eps.iter().map(|e| e.switches).sum()),
        false_entries,
        false_entries_per_episode: per(false_entries),
        episodes_with_false_entry: eps.iter().filter(|e| e.false_entries > 0).count(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(v: &[u8]) -> Vec<ControllerId> {
        v.iter().map(|&x| ControllerId(x)).collect()
    }

    #[test]
    fn ap_matches_sklearn_reference() {
        // sklearn: average_precision_score([0,0,1,1], [.1,.4,.35,.8]) = 0.8333…
        let ap = average_precision(&[false, false, true, true], &[0.1, 0.4, 0.35, 0.8]).unwrap();
        assert!((ap - 5.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn ap_groups_ties() {
        // All tied: one threshold, precision = prevalence.
        let ap = average_precision(&[true, false, false, true], &[0.5; 4]).unwrap();
        assert!((ap - 0.5).abs() < 1e-12);
        // sklearn: average_precision_score([1,0,1,0],[.9,.5,.5,.1]) = 0.5*1 + 0.5*(2/3) = 0.8333…
        let ap = average_precision(&[true, false, true, false], &[0.9, 0.5, 0.5, 0.1]).unwrap();
        assert!((ap - (0.5 + 0.5 * 2.0 / 3.0)).abs() < 1e-12);
        assert_eq!(average_precision(&[false, false], &[0.1, 0.2]), None);
    }

    #[test]
    fn wilson_matches_statsmodels() {
        let (lo, hi) = wilson95(7, 10).unwrap();
        assert!((lo - 0.39678).abs() < 1e-5 && (hi - 0.89221).abs() < 1e-5, "{lo} {hi}");
        let (lo, hi) = wilson95(0, 10).unwrap();
        assert!(lo == 0.0 && (hi - 0.27753).abs() < 1e-5);
        let (lo, hi) = wilson95(10, 10).unwrap();
        assert!((lo - (1.0 - 0.27753)).abs() < 1e-5 && (hi - 1.0).abs() < 1e-12, "{lo} {hi}");
        assert_eq!(wilson95(0, 0), None);
    }

    #[test]
    fn mean_and_sample_std() {
        let m = mean_std(&[1.0, 2.0, 3.0]).unwrap();
        assert_eq!((m.mean, m.std), (2.0, Some(1.0)));
        assert_eq!(mean_std(&[4.0]).unwrap().std, None);
        assert_eq!(successes_per_1000(3, 600), 5.0);
    }

    #[test]
    fn routing_metrics_hand_computed() {
        //            t: 0  1  2  3  4  5  6  7  8  9
        let labels = c(&[0, 0, 0, 1, 1, 1, 0, 0, 0, 0]);
        // Enters one step early (t = 2), exits at 6, false re-entry at 8.
        let ctrl = c(&[0, 0, 1, 1, 1, 1, 0, 0, 1, 0]);
        let tol = routing_episode(&ctrl, &labels, ControllerId(1), 2);
        assert_eq!((tol.target_intervals, tol.covered, tol.entries), (1, 1, 2));
        assert_eq!(tol.entry_delays, vec![-1]);
        assert_eq!(tol.false_entries, 1);
        assert_eq!(tol.switches, 4);
        let strict = routing_episode(&ctrl, &labels, ControllerId(1), 0);
        assert_eq!(strict.covered, 1);
        assert_eq!(strict.false_entries, 2, "the early entry is false under the strict comparison");
        let s = summarize_routing(&[tol.clone(), routing_episode(&c(&[0; 10]), &labels, ControllerId(1), 2)]);
        assert_eq!(s.entry_recall, Some(0.5));
        assert_eq!(s.median_entry_delay, Some(-1.0));
        assert_eq!(s.switches_per_episode, 2.0);
        assert_eq!(s.episodes_with_false_entry, 1);
    }

    #[test]
    fn intervals_and_median() {
        assert_eq!(intervals(&c(&[1, 1, 0, 1]), ControllerId(1)), vec![(0, 1), (3, 3)]);
        assert_eq!(median(&[3, 1, 2, 10]), Some(2.5));
    }
}
