//! Stage 4 end to end (Algorithm 1, "Router fitting"): routing rows → windows → standardization → f_φ with early
//! stopping → validation posteriors → η* by grid search → one [`TrainedRouter`] holding everything
//! `RUN/router/` is written from.

use super::fit::predict_split;
use super::{
    FitConfig, FitReport, GridConstraints, GridSelection, LearnedSelector, RouterConfig, RouterError, RoutingRow,
    SelectorKind, StabilizerGrid, Standardization, ValEpisode, WindowSpec, build_splits, fit_selector, save_router,
    select_eta,
};
use crate::router::fit::EpochStats;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::path::Path;

/// Everything stage 4 is configured by.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RouterTrainOptions {
    /// W, Δ, Δ_r.
    pub window: WindowSpec,
    /// Optimization.
    pub fit: FitConfig,
    /// 𝒢.
    pub grid: StabilizerGrid,
    /// Entry-recall floor, false-entry ceiling, tolerance.
    pub constraints: GridConstraints,
    /// Critical phase names in specialist order (recorded in `config.json`).
    pub critical_phases: Vec<String>,
}

/// p_t at one validation decision.
#[derive(Clone, Debug, PartialEq)]
pub struct ValPrediction {
    /// Episode index.
    pub episode: u64,
    /// Decision step.
    pub t: usize,
    /// ȳ_t.
    pub label: u8,
    /// p_t over 𝒞.
    pub posterior: Vec<f32>,
}

/// A fitted router and the numbers that selected it.
#[derive(Clone, Debug)]
pub struct TrainedRouter {
    /// `config.json`.
    pub config: RouterConfig,
    /// f_φ*.
    pub selector: LearnedSelector,
    /// Early-stopping history.
    pub fit: FitReport,
    /// The stabilizer grid search.
    pub grid: GridSelection,
    /// Validation posteriors of φ*.
    pub val_predictions: Vec<ValPrediction>,
    /// Episodes per split (train, val).
    pub episodes: (usize, usize),
    /// The validation episodes the grid search replayed, with their dataset episode index, in split order.
    pub val_replay: Vec<(u64, ValEpisode)>,
    /// With `train router --relabel-rounds N`: the fit of every round, 0 (privileged rows) to N (this one).
    pub rounds: Vec<super::RoundMetrics>,
}

/// Fit f_φ on `device` and choose η* from routing rows of a bank of `controllers` = |𝒞| controllers with latents
/// of d_z.
pub fn train_router(
    rows: &[RoutingRow],
    d_z: usize,
    controllers: usize,
    opts: &RouterTrainOptions,
    device: &Device,
    on_epoch: &mut dyn FnMut(&EpochStats),
) -> Result<TrainedRouter, RouterError> {
    let kind = SelectorKind::for_controllers(controllers)?;
    let splits = build_splits(rows, opts.window, d_z, controllers)?;
    let standardization = Standardization::fit(&splits.train_latents, d_z)?;
    let (mut selector, fit) =
        fit_selector(&splits.train, &splits.val, &standardization, kind, &opts.fit, device, on_epoch)?;
    let post = predict_split(&mut selector, &splits.val);
    let c = controllers;
    let mut episodes = Vec::with_capacity(splits.val_episodes.len());
    let mut ids = Vec::with_capacity(splits.val_episodes.len());
    let mut val_predictions = Vec::with_capacity(splits.val.len());
    for lay in &splits.val_episodes {
        let n = lay.decision_steps.len();
        let range = lay.first_window * c..(lay.first_window + n) * c;
        for (j, &t) in lay.decision_steps.iter().enumerate() {
            let i = lay.first_window + j;
            val_predictions.push(ValPrediction {
                episode: lay.episode,
                t,
                label: splits.val.labels[i],
                posterior: post[i * c..(i + 1) * c].to_vec(),
            });
        }
        ids.push(lay.episode);
        episodes.push(ValEpisode {
            labels: lay.labels.clone(),
            decision_steps: lay.decision_steps.clone(),
            posteriors: post[range].to_vec(),
        });
    }
    let grid = select_eta(&episodes, c, &opts.grid, &opts.constraints)?;
    let config = RouterConfig {
        w: opts.window.w,
        stride: opts.window.stride,
        delta_r: opts.window.delta_r,
        d_z,
        hidden: opts.fit.hidden,
        controllers,
        standardization,
        eta: grid.chosen.eta,
        critical_phases: opts.critical_phases.clone(),
    };
    let val_replay = ids.into_iter().zip(episodes).collect();
    Ok(TrainedRouter {
        config,
        selector,
        fit,
        grid,
        val_predictions,
        episodes: splits.episodes,
        val_replay,
        rounds: Vec::new(),
    })
}

impl TrainedRouter {
    /// `router/metrics.json`: validation AUPRC per epoch and at φ*, the grid's `top` best rows, η* with its
    /// entry recall, false entries and switches; after relabel rounds also `relabel_rounds` and `rounds` (one
    /// [`super::RoundMetrics`] per fit, round 0 first), the top-level fields being the last round's.
    pub fn metrics_json(&self, top: usize) -> serde_json::Value {
        let g = &self.grid;
        let mut m = json!({
            "val_auprc": self.fit.best_val_auprc,
            "best_epoch": self.fit.best_epoch,
            "stopped_early": self.fit.stopped_early,
            "epochs": self.fit.epochs,
            "class_weights": self.fit.class_weights,
            "train_windows": self.fit.train_windows,
            "val_windows": self.fit.val_windows,
            "episodes": {"train": self.episodes.0, "val": self.episodes.1},
            "eta": g.chosen.eta,
            "j_val": g.chosen.j_val,
            "entry_recall": g.chosen.entry_recall,
            "false_entries_per_episode": g.chosen.false_entries_per_episode,
            "switches_per_episode": g.chosen.switches_per_episode,
            "median_entry_delay": g.chosen.median_entry_delay,
            "grid": {
                "size": g.rows.len(),
                "feasible": g.feasible,
                "feasible_count": g.rows.iter().filter(|r| r.feasible).count(),
                "relaxation": g.relaxation,
                "constraints": g.constraints,
                "top": &g.rows[..g.rows.len().min(top)],
            },
        });
        if !self.rounds.is_empty() {
            m["relabel_rounds"] = json!(self.rounds.len() - 1);
            m["rounds"] = json!(self.rounds);
        }
        m
    }

    /// `router/val_predictions.jsonl`: `{"label": 0|1, "score": p}` per validation decision (multi:
    /// `{"label": k, "scores": [...]}`), with the episode and step.
    pub fn val_predictions_jsonl(&self) -> Vec<u8> {
        let mut out = Vec::new();
        for p in &self.val_predictions {
            let v = if self.config.controllers == 2 {
                json!({"episode": p.episode, "t": p.t, "label": p.label, "score": p.posterior[1]})
            } else {
                json!({"episode": p.episode, "t": p.t, "label": p.label, "scores": p.posterior})
            };
            out.extend_from_slice(v.to_string().as_bytes());
            out.push(b'\n');
        }
        out
    }

    /// Write `dir` (`RUN/router`) atomically: weights, config, metrics and validation predictions.
    pub fn save(&self, dir: &Path) -> Result<(), RouterError> {
        let metrics =
            serde_json::to_vec_pretty(&self.metrics_json(10)).map_err(|e| RouterError::Invalid(e.to_string()))?;
        save_router(
            dir,
            &self.config,
            &self.selector,
            &[("metrics.json", metrics), ("val_predictions.jsonl", self.val_predictions_jsonl())],
        )
    }
}
