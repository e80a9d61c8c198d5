//! Stabilizer selection (Algorithm 1 lines 4–7, DESIGN §4 "Stabilizer selection").
//!
//! The validation posteriors of φ* are replayed, episode by episode, through core's [`Stabilizer`] for every η of
//! a grid. J_val is the step-wise controller accuracy: at every control step the stabilized controller (held
//! between decisions, as the runtime holds it) is compared with ȳ_t. Routing constraints use core's routing
//! metrics at the near-boundary tolerance of [`GridConstraints::tolerance`]: an η is feasible when entry recall
//! ≥ the floor and false entries per episode ≤ the ceiling. Among feasible η: maximize J_val, then fewer switches
//! per episode, then the earlier grid position (so the choice is deterministic).
//!
//! Relaxation when nothing is feasible (reported in [`GridSelection::relaxation`]): first the false-entry ceiling
//! is dropped (coverage of the critical phase matters more than a spurious entry the stabilizer can undo — the
//! paper's routing analysis), keeping the recall floor; if no η reaches the floor either, candidates are ranked by
//! entry recall, then false entries per episode, then J_val, then switches.

use super::{RouterError, router_bail};
use routerlt_core::metrics::{RoutingEpisode, routing_episode, summarize_routing};
use routerlt_core::{ControllerId, Stabilizer, StabilizerParams};
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;

/// The grid 𝒢: every valid combination (τ_exit ≤ τ_enter) of the listed values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StabilizerGrid {
    /// τ_enter values.
    pub tau_enter: Vec<f32>,
    /// τ_exit values.
    pub tau_exit: Vec<f32>,
    /// d_enter values.
    pub d_enter: Vec<u32>,
    /// d_exit values.
    pub d_exit: Vec<u32>,
    /// d_occ values.
    pub d_occ: Vec<u32>,
}

impl Default for StabilizerGrid {
    fn default() -> Self {
        let taus = vec![0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9];
        Self {
            tau_enter: taus.clone(),
            tau_exit: vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7],
            d_enter: vec![1, 2, 3],
            d_exit: vec![1, 2, 3],
            d_occ: vec![0, 2, 4, 8],
        }
    }
}

impl StabilizerGrid {
    /// Every valid η, in lexicographic grid order. Invalid combinations (τ_exit > τ_enter, zero dwell) are
    /// skipped; an empty result is an error naming the grid.
    pub fn candidates(&self) -> Result<Vec<StabilizerParams>, RouterError> {
        let mut out = Vec::new();
        for &tau_enter in &self.tau_enter {
            for &tau_exit in &self.tau_exit {
                for &d_enter in &self.d_enter {
                    for &d_exit in &self.d_exit {
                        for &d_occ in &self.d_occ {
                            let eta = StabilizerParams { tau_enter, tau_exit, d_enter, d_exit, d_occ };
                            if eta.validate().is_ok() {
                                out.push(eta);
                            }
                        }
                    }
                }
            }
        }
        if out.is_empty() {
            router_bail!(
                "the stabilizer grid has no valid η (need τ_exit ≤ τ_enter in [0, 1], d_enter, d_exit ≥ 1): {self:?}"
            );
        }
        Ok(out)
    }
}

/// The routing constraints of the grid search.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GridConstraints {
    /// Floor on entry recall (paper / DESIGN default 1.0).
    pub entry_recall_floor: f64,
    /// Ceiling on false entries per episode (default 0.1).
    pub false_entries_ceiling: f64,
    /// Near-boundary tolerance k in control steps for coverage and false entries (default 2).
    pub tolerance: usize,
}

impl Default for GridConstraints {
    fn default() -> Self {
        Self { entry_recall_floor: 1.0, false_entries_ceiling: 0.1, tolerance: 2 }
    }
}

/// One validation episode as the grid search replays it.
#[derive(Clone, Debug, PartialEq)]
pub struct ValEpisode {
    /// ȳ_t at every control step t = 0, 1, …, T − 1.
    pub labels: Vec<ControllerId>,
    /// Control steps of the router decisions, increasing.
    pub decision_steps: Vec<usize>,
    /// p_t at each decision, `|𝒞|` values per decision.
    pub posteriors: Vec<f32>,
}

/// η with its validation scores.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GridRow {
    /// η.
    pub eta: StabilizerParams,
    /// J_val: step-wise controller accuracy over all validation steps.
    pub j_val: f64,
    /// Entry recall at the grid's tolerance (1 when the validation split has no target interval).
    pub entry_recall: f64,
    /// False entries per episode at the grid's tolerance.
    pub false_entries_per_episode: f64,
    /// Controller switches per episode.
    pub switches_per_episode: f64,
    /// Median entry delay in steps over covered intervals.
    pub median_entry_delay: Option<f64>,
    /// Entry recall ≥ floor and false entries ≤ ceiling.
    pub feasible: bool,
}

/// Result of the grid search.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GridSelection {
    /// Every scored η, best first in the selection order.
    pub rows: Vec<GridRow>,
    /// η*.
    pub chosen: GridRow,
    /// Whether η* satisfies both constraints.
    pub feasible: bool,
    /// `None` when feasible, otherwise which constraints were relaxed.
    pub relaxation: Option<String>,
    /// The constraints that were applied.
    pub constraints: GridConstraints,
}

/// Replay one episode's posteriors through `eta`: the controller at every control step.
pub fn replay_episode(
    ep: &ValEpisode,
    eta: StabilizerParams,
    controllers: usize,
) -> Result<Vec<ControllerId>, RouterError> {
    let mut stab = Stabilizer::new(eta, controllers - 1).map_err(|e| RouterError::Invalid(e.to_string()))?;
    let mut out = Vec::with_capacity(ep.labels.len());
    let mut current = ControllerId::GENERALIST;
    let mut next = 0usize;
    for t in 0..ep.labels.len() {
        if next < ep.decision_steps.len() && ep.decision_steps[next] == t {
            current = stab.decide(&ep.posteriors[next * controllers..(next + 1) * controllers]).controller();
            next += 1;
        }
        out.push(current);
    }
    Ok(out)
}

fn check_episodes(episodes: &[ValEpisode], controllers: usize) -> Result<(), RouterError> {
    if episodes.is_empty() {
        router_bail!("no validation episodes to select η on");
    }
    for (i, ep) in episodes.iter().enumerate() {
        if ep.posteriors.len() != ep.decision_steps.len() * controllers {
            router_bail!(
                "validation episode {i}: {} posterior values for {} decisions of |𝒞| = {controllers}",
                ep.posteriors.len(),
                ep.decision_steps.len()
            );
        }
        if ep.decision_steps.windows(2).any(|w| w[0] >= w[1])
            || ep.decision_steps.last().is_some_and(|&t| t >= ep.labels.len())
        {
            router_bail!("validation episode {i}: decision steps must increase and lie inside the episode");
        }
        if ep.labels.iter().any(|l| l.index() >= controllers) {
            router_bail!("validation episode {i}: a label names a controller outside the bank of {controllers}");
        }
    }
    Ok(())
}

/// The routing statistics of one episode with every specialist of a bank of `controllers` = |𝒞| pooled into
/// one record (switches counted once): `controllers_t` are the executed c_t, `labels` ȳ_t, `tol` the tolerance k.
pub fn pooled_routing_episode(
    controllers_t: &[ControllerId],
    labels: &[ControllerId],
    controllers: usize,
    tol: usize,
) -> RoutingEpisode {
    let mut merged = RoutingEpisode::default();
    for k in 1..controllers {
        let r = routing_episode(controllers_t, labels, ControllerId(k as u8), tol);
        merged.target_intervals += r.target_intervals;
        merged.covered += r.covered;
        merged.entry_delays.extend(r.entry_delays);
        merged.entries += r.entries;
        merged.false_entries += r.false_entries;
        merged.switches = r.switches;
    }
    merged
}

/// Score one η on every episode.
pub fn score_eta(
    episodes: &[ValEpisode],
    eta: StabilizerParams,
    controllers: usize,
    constraints: &GridConstraints,
) -> Result<GridRow, RouterError> {
    let (mut correct, mut steps) = (0usize, 0usize);
    let mut per_ep = Vec::with_capacity(episodes.len());
    for ep in episodes {
        let ctl = replay_episode(ep, eta, controllers)?;
        correct += ctl.iter().zip(&ep.labels).filter(|(a, b)| a == b).count();
        steps += ctl.len();
        per_ep.push(pooled_routing_episode(&ctl, &ep.labels, controllers, constraints.tolerance));
    }
    let s = summarize_routing(&per_ep);
    let entry_recall = s.entry_recall.unwrap_or(1.0);
    let feasible = entry_recall >= constraints.entry_recall_floor
        && s.false_entries_per_episode <= constraints.false_entries_ceiling;
    Ok(GridRow {
        eta,
        j_val: if steps == 0 { 0.0 } else { correct as f64 / steps as f64 },
        entry_recall,
        false_entries_per_episode: s.false_entries_per_episode,
        switches_per_episode: s.switches_per_episode,
        median_entry_delay: s.median_entry_delay,
        feasible,
    })
}

fn by_objective(a: &GridRow, b: &GridRow) -> Ordering {
    b.j_val.total_cmp(&a.j_val).then(a.switches_per_episode.total_cmp(&b.switches_per_episode))
}

/// Grid search for η* on validation episodes of a bank of `controllers` = |𝒞| controllers.
pub fn select_eta(
    episodes: &[ValEpisode],
    controllers: usize,
    grid: &StabilizerGrid,
    constraints: &GridConstraints,
) -> Result<GridSelection, RouterError> {
    if controllers < 2 {
        router_bail!("the controller bank needs at least one specialist besides the VLA");
    }
    check_episodes(episodes, controllers)?;
    let mut rows = Vec::new();
    for eta in grid.candidates()? {
        rows.push(score_eta(episodes, eta, controllers, constraints)?);
    }
    let floor_ok = |r: &GridRow| r.entry_recall >= constraints.entry_recall_floor;
    let (feasible, relaxation) = if rows.iter().any(|r| r.feasible) {
        (true, None)
    } else if rows.iter().any(floor_ok) {
        (false, Some("false_entries_ceiling".to_string()))
    } else {
        (false, Some("entry_recall_floor,false_entries_ceiling".to_string()))
    };
    // Stable sort: equal keys keep grid order.
    match relaxation.as_deref() {
        None => rows.sort_by(|a, b| b.feasible.cmp(&a.feasible).then(by_objective(a, b))),
        Some("false_entries_ceiling") => {
            rows.sort_by(|a, b| floor_ok(b).cmp(&floor_ok(a)).then(by_objective(a, b)))
        }
        Some(_) => rows.sort_by(|a, b| {
            b.entry_recall
                .total_cmp(&a.entry_recall)
                .then(a.false_entries_per_episode.total_cmp(&b.false_entries_per_episode))
                .then(by_objective(a, b))
        }),
    }
    let chosen = rows[0];
    Ok(GridSelection { rows, chosen, feasible, relaxation, constraints: *constraints })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(labels: &[u8], p: &[f32]) -> ValEpisode {
        // one decision per step, binary posteriors [1 − p, p]
        ValEpisode {
            labels: labels.iter().map(|&l| ControllerId(l)).collect(),
            decision_steps: (0..labels.len()).collect(),
            posteriors: p.iter().flat_map(|&x| [1.0 - x, x]).collect(),
        }
    }

    #[test]
    fn dwell_suppresses_a_transient_spike() {
        // A one-decision spike at t = 1 before the true phase at 4..=6.
        let e = ep(&[0, 0, 0, 0, 1, 1, 1, 0, 0, 0], &[0.1, 0.9, 0.1, 0.1, 0.9, 0.9, 0.9, 0.1, 0.1, 0.1]);
        let grid = StabilizerGrid {
            tau_enter: vec![0.5],
            tau_exit: vec![0.5],
            d_enter: vec![1, 2],
            d_exit: vec![1],
            d_occ: vec![0],
        };
        let sel = select_eta(&[e], 2, &grid, &GridConstraints { tolerance: 0, ..Default::default() }).unwrap();
        assert!(sel.feasible);
        assert_eq!(sel.chosen.eta.d_enter, 2, "{:?}", sel.rows);
        assert_eq!(sel.chosen.false_entries_per_episode, 0.0);
        assert_eq!(sel.rows[1].false_entries_per_episode, 1.0);
    }

    #[test]
    fn infeasible_grid_says_so_and_relaxes_the_ceiling_first() {
        // Every η with d_enter = 1 catches the spike (false entry); d_enter = 3 misses the 2-decision phase.
        let e = ep(&[0, 0, 0, 1, 1, 0, 0], &[0.1, 0.9, 0.1, 0.9, 0.9, 0.1, 0.1]);
        let grid = StabilizerGrid {
            tau_enter: vec![0.5],
            tau_exit: vec![0.5],
            d_enter: vec![1, 3],
            d_exit: vec![1],
            d_occ: vec![0],
        };
        let c = GridConstraints { tolerance: 0, ..Default::default() };
        let sel = select_eta(&[e], 2, &grid, &c).unwrap();
        assert!(!sel.feasible);
        assert_eq!(sel.relaxation.as_deref(), Some("false_entries_ceiling"));
        assert_eq!(sel.chosen.eta.d_enter, 1);
        assert_eq!(sel.chosen.entry_recall, 1.0);
    }

    #[test]
    fn malformed_episode_is_rejected() {
        let mut e = ep(&[0, 1], &[0.1, 0.9]);
        e.posteriors.pop();
        assert!(select_eta(&[e], 2, &StabilizerGrid::default(), &GridConstraints::default()).is_err());
    }
}
