//! The routing analysis of the paper's §V ("Routing analysis") from episode traces, on core's routing metrics.
//!
//! Per episode, the executed controllers c_t are compared with ȳ_t = g(y_t) from the trace's privileged phase:
//! entry recall (strict, k = 0, and with the near-boundary tolerance k), median entry delay, switches per
//! episode, false entries (strict, and with tolerance: the difference is the near-boundary offsets the paper
//! discounts), and the failures where a critical phase never completes — the episode ends while its privileged
//! phase is still critical, so no router, learned or privileged, could have observed an exit.

use super::{RouterError, router_bail};
use routerlt_core::metrics::{RoutingEpisode, RoutingSummary, routing_episode, summarize_routing};
use routerlt_core::{ControllerId, TraceRecord};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// One episode's steps, in order.
#[derive(Clone, Debug, PartialEq)]
pub struct TraceEpisode {
    /// Where it came from (file and episode index), for messages.
    pub source: String,
    /// c_t.
    pub controllers: Vec<ControllerId>,
    /// y_t's name per step (`None` where the env gave none).
    pub phases: Vec<Option<String>>,
}

/// Group trace records by episode (records of one episode must be contiguous with t = 0, 1, …).
pub fn episodes_from_trace(records: &[TraceRecord], source: &str) -> Result<Vec<TraceEpisode>, RouterError> {
    let mut out: Vec<TraceEpisode> = Vec::new();
    let mut index: BTreeMap<u64, usize> = BTreeMap::new();
    for r in records {
        let slot = match index.get(&r.episode) {
            Some(&i) => i,
            None => {
                index.insert(r.episode, out.len());
                out.push(TraceEpisode {
                    source: format!("{source} episode {}", r.episode),
                    controllers: Vec::new(),
                    phases: Vec::new(),
                });
                out.len() - 1
            }
        };
        let ep = &mut out[slot];
        if r.t != ep.controllers.len() as u64 {
            router_bail!(
                "{}: step t = {} follows {} recorded steps (steps must run 0, 1, 2, …)",
                ep.source,
                r.t,
                ep.controllers.len()
            );
        }
        ep.controllers.push(r.controller);
        ep.phases.push(r.privileged_phase.clone());
    }
    Ok(out)
}

/// Routing numbers at one tolerance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ToleranceReport {
    /// k in control steps (0 = strict).
    pub tolerance: usize,
    /// Pooled over every specialist.
    pub all: RoutingSummary,
    /// Per critical phase (specialist order).
    pub per_specialist: BTreeMap<String, RoutingSummary>,
}

/// The whole analysis.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RoutingAnalysis {
    /// Episodes analysed.
    pub episodes: usize,
    /// Executed steps.
    pub steps: usize,
    /// Critical phases in specialist order (π_1 first).
    pub critical_phases: Vec<String>,
    /// k = 0.
    pub strict: ToleranceReport,
    /// k = the requested tolerance.
    pub tolerant: ToleranceReport,
    /// Strict false entries that lie within k steps before a target interval (timing offsets, not spurious).
    pub near_boundary_false_entries: usize,
    /// Episodes that end while their privileged phase is critical: the critical phase never completes.
    pub critical_never_completes: usize,
    /// Of those, per critical phase.
    pub critical_never_completes_by_phase: BTreeMap<String, usize>,
    /// Of those, episodes in which the specialist holds control at the last step (it entered but no exit was
    /// ever observable).
    pub critical_never_completes_specialist_holding: usize,
    /// Episodes without any privileged phase label (they contribute no targets).
    pub episodes_without_phase_labels: usize,
}

fn report(
    episodes: &[TraceEpisode],
    labels: &[Vec<ControllerId>],
    critical: &[String],
    tol: usize,
) -> ToleranceReport {
    let mut pooled = Vec::with_capacity(episodes.len());
    let mut per: Vec<Vec<RoutingEpisode>> = vec![Vec::new(); critical.len()];
    for (ep, lab) in episodes.iter().zip(labels) {
        let mut merged = RoutingEpisode::default();
        for (k, per_k) in per.iter_mut().enumerate() {
            let r = routing_episode(&ep.controllers, lab, ControllerId::specialist(k), tol);
            merged.target_intervals += r.target_intervals;
            merged.covered += r.covered;
            merged.entry_delays.extend(r.entry_delays.iter().copied());
            merged.entries += r.entries;
            merged.false_entries += r.false_entries;
            merged.switches = r.switches;
            per_k.push(r);
        }
        pooled.push(merged);
    }
    ToleranceReport {
        tolerance: tol,
        all: summarize_routing(&pooled),
        per_specialist: critical.iter().cloned().zip(per.iter().map(|p| summarize_routing(p))).collect(),
    }
}

/// Analyse `episodes` for a bank whose specialists own `critical` (π_1 owns `critical[0]`), at tolerance `tol`.
pub fn analyze_routing(
    episodes: &[TraceEpisode],
    critical: &[String],
    tol: usize,
) -> Result<RoutingAnalysis, RouterError> {
    if critical.is_empty() {
        router_bail!("the routing analysis needs at least one critical phase name");
    }
    if episodes.is_empty() {
        router_bail!("no episodes to analyse");
    }
    let g = |p: &Option<String>| -> ControllerId {
        p.as_ref()
            .and_then(|n| critical.iter().position(|c| c == n))
            .map(ControllerId::specialist)
            .unwrap_or(ControllerId::GENERALIST)
    };
    for ep in episodes {
        if let Some((t, c)) = ep.controllers.iter().enumerate().find(|(_, c)| c.index() > critical.len()) {
            router_bail!(
                "{} step {t}: controller {} is outside the bank of {} specialists",
                ep.source,
                c.0,
                critical.len()
            );
        }
    }
    let labels: Vec<Vec<ControllerId>> = episodes.iter().map(|e| e.phases.iter().map(g).collect()).collect();
    let strict = report(episodes, &labels, critical, 0);
    let tolerant = report(episodes, &labels, critical, tol);
    let mut by_phase = BTreeMap::new();
    let (mut never, mut holding) = (0, 0);
    for (ep, lab) in episodes.iter().zip(&labels) {
        if let (Some(last), Some(c)) = (lab.last(), ep.controllers.last())
            && !last.is_generalist()
        {
            never += 1;
            *by_phase.entry(critical[last.index() - 1].clone()).or_insert(0) += 1;
            holding += usize::from(c == last);
        }
    }
    Ok(RoutingAnalysis {
        episodes: episodes.len(),
        steps: episodes.iter().map(|e| e.controllers.len()).sum(),
        critical_phases: critical.to_vec(),
        near_boundary_false_entries: strict.all.false_entries.saturating_sub(tolerant.all.false_entries),
        strict,
        tolerant,
        critical_never_completes: never,
        critical_never_completes_by_phase: by_phase,
        critical_never_completes_specialist_holding: holding,
        episodes_without_phase_labels: episodes.iter().filter(|e| e.phases.iter().all(Option::is_none)).count(),
    })
}

impl RoutingAnalysis {
    /// A plain-text table of the main numbers.
    pub fn table(&self) -> String {
        let f = |x: Option<f64>| x.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into());
        let mut s = String::new();
        s.push_str(&format!(
            "episodes {}  steps {}  critical phases {:?}\n",
            self.episodes, self.steps, self.critical_phases
        ));
        s.push_str(&format!(
            "{:<34}{:>12}{:>12}\n",
            "metric",
            "strict",
            format!("k = {}", self.tolerant.tolerance)
        ));
        let (a, b) = (&self.strict.all, &self.tolerant.all);
        let rows = [
            ("target intervals", a.target_intervals.to_string(), b.target_intervals.to_string()),
            ("covered", a.covered.to_string(), b.covered.to_string()),
            ("entry recall", f(a.entry_recall), f(b.entry_recall)),
            ("median entry delay (steps)", f(a.median_entry_delay), f(b.median_entry_delay)),
            (
                "switches / episode",
                format!("{:.3}", a.switches_per_episode),
                format!("{:.3}", b.switches_per_episode),
            ),
            ("false entries", a.false_entries.to_string(), b.false_entries.to_string()),
            (
                "false entries / episode",
                format!("{:.3}", a.false_entries_per_episode),
                format!("{:.3}", b.false_entries_per_episode),
            ),
            (
                "episodes with a false entry",
                a.episodes_with_false_entry.to_string(),
                b.episodes_with_false_entry.to_string(),
            ),
        ];
        for (name, x, y) in rows {
            s.push_str(&format!("{name:<34}{x:>12}{y:>12}\n"));
        }
        s.push_str(&format!("near-boundary false entries (strict − k): {}\n", self.near_boundary_false_entries));
        s.push_str(&format!(
            "critical phase never completes: {} episodes {:?} (specialist holding at the end: {})\n",
            self.critical_never_completes,
            self.critical_never_completes_by_phase,
            self.critical_never_completes_specialist_holding
        ));
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(ctrl: &[u8], phases: &[&str]) -> TraceEpisode {
        TraceEpisode {
            source: "test".into(),
            controllers: ctrl.iter().map(|&c| ControllerId(c)).collect(),
            phases: phases.iter().map(|p| Some(p.to_string())).collect(),
        }
    }

    #[test]
    fn early_entry_is_near_boundary_and_unfinished_pickup_is_counted() {
        let a = ep(&[0, 1, 1, 1, 0, 0], &["approach", "approach", "pickup", "pickup", "transport", "place"]);
        let b = ep(&[0, 0, 1, 1], &["approach", "pickup", "pickup", "pickup"]);
        let r = analyze_routing(&[a, b], &["pickup".to_string()], 2).unwrap();
        assert_eq!(r.strict.all.false_entries, 1);
        assert_eq!(r.tolerant.all.false_entries, 0);
        assert_eq!(r.near_boundary_false_entries, 1);
        assert_eq!(r.tolerant.all.entry_recall, Some(1.0));
        assert_eq!(r.tolerant.all.median_entry_delay, Some(0.0), "delays -1 and +1");
        assert_eq!(r.critical_never_completes, 1);
        assert_eq!(r.critical_never_completes_specialist_holding, 1);
        assert!(r.table().contains("entry recall"));
    }

    #[test]
    fn gap_in_trace_steps_is_rejected() {
        let mut recs = Vec::new();
        for t in [0u64, 2] {
            let line = format!(
                r#"{{"episode":0,"t":{t},"controller":0,"phase":"PRE","p":0.1,"decision":true,"plan_id":0,"plan_controller":0,"plan_created_at":0,"action_index":0,"action":[0.0],"reward":0.0,"done":false}}"#
            );
            recs.push(serde_json::from_str::<TraceRecord>(&line).unwrap());
        }
        assert!(episodes_from_trace(&recs, "f").is_err());
    }
}
