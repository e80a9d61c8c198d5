//! Router labels from the deployed policy: DAgger for the phase selector (beyond the paper, which collects routing
//! labels under privileged routing only and names collection under the deployed policy as future work).
//!
//! Privileged-routing rollouts never visit the states where a learned router enters a specialist too early or
//! too late, because the oracle never hands over there. A relabel round runs the deployed RouteRLT — f_φ of the
//! previous fit, its η*, the specialists of the run — on fresh training reset seeds, labels every step with
//! ȳ_t = g(y_t) of the privileged phase of the state the rollout actually reached (the labelling code of
//! `collect routing`, [`label_rollouts`]), adds those rows to the routing set with `source = relabel-R`, refits
//! f_φ on the union and redoes the η grid search. N rounds.
//!
//! **Split.** A round's rollouts split by episode exactly as the privileged set does (the last ⌈N · fraction⌉
//! seeds are validation, [`split_of`], with the privileged set's fraction): a relabelled validation episode is
//! never fitted on. Early stopping and the η grid search run on every validation episode — privileged and
//! relabelled — because the deployed policy's own states are where the false entries the grid must bound
//! happen. Each round also reports φ* and η* on the privileged validation episodes alone
//! ([`RoundMetrics::privileged_val`]), the one set every round shares, so rounds compare on equal footing.
//!
//! **Seeds.** Relabel episode i of round R resets with [`relabel_seed`]: inside
//! `[RELABEL_SEED_BASE, RELABEL_SEED_BASE + RELABEL_SEED_SPAN)` = [7·10¹¹, 8·10¹¹), disjoint from the specialists'
//! validation seeds (5·10¹¹ + j), the entry seeds (6·10¹¹ + i), the held-out seeds (10¹² + i) and — checked —
//! the privileged set's `seed + i`; distinct across rounds and episodes.

use super::collect::{LabelledEpisode, RolloutOutcome, label_rollouts, split_of};
use super::{
    EpochStats, GridRow, RouterError, RouterTrainOptions, RoutingMeta, RoutingRow, RowSource, Split, TrainedRouter,
    ValEpisode, pooled_routing_episode, router_bail, score_eta, train_router, val_auprc,
};
use burn::tensor::Device;
use routerlt_core::metrics::{RoutingSummary, summarize_routing};
use routerlt_core::{Env, Generalist, ResetOptions, Runtime, RuntimeConfig, Specialist, StabilizerParams};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// First reset seed of the relabel rollouts.
pub const RELABEL_SEED_BASE: u64 = 700_000_000_000;
/// Relabel seeds lie in `[RELABEL_SEED_BASE, RELABEL_SEED_BASE + RELABEL_SEED_SPAN)`, below the held-out 10¹².
pub const RELABEL_SEED_SPAN: u64 = 100_000_000_000;
/// Seeds between the first episodes of consecutive rounds (so at most this many episodes per round).
const RELABEL_ROUND_STRIDE: u64 = 1_000_000_000;
/// Most relabel rounds of one call (rounds × stride stays inside the span).
pub const MAX_RELABEL_ROUNDS: u32 = 10;
/// Most relabel episodes per round.
pub const MAX_RELABEL_EPISODES: usize = 100_000;

/// Reset seed of relabel episode `i` of round `round` (≥ 1) for a routing set collected from seed
/// `routing_seed`: `RELABEL_SEED_BASE + ((routing_seed mod span) + round · 10⁹ + i) mod span`. Different training
/// seeds (different routing seeds) get different relabel episodes; within one set the (round, i) never collide
/// for round ≤ [`MAX_RELABEL_ROUNDS`] and i < [`MAX_RELABEL_EPISODES`].
pub fn relabel_seed(routing_seed: u64, round: u32, i: usize) -> u64 {
    let offset = routing_seed % RELABEL_SEED_SPAN + u64::from(round) * RELABEL_ROUND_STRIDE + i as u64;
    RELABEL_SEED_BASE + offset % RELABEL_SEED_SPAN
}

/// How the deployed router routed one round's rollouts, against their privileged labels (every specialist
/// pooled, DESIGN §4's routing metrics).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeployedRouting {
    /// Near-boundary tolerance k of `near_boundary`.
    pub tolerance: usize,
    /// k = 0.
    pub strict: RoutingSummary,
    /// k = tolerance.
    pub near_boundary: RoutingSummary,
}

/// One relabel round's rollouts, as `meta.json` records them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RelabelRollouts {
    /// R ≥ 1 (its rows carry `source = relabel-R`).
    pub round: u32,
    /// Dataset episode index of its first rollout; rollout i is episode `first_episode + i`.
    pub first_episode: u64,
    /// Reset seed of every rollout, in order ([`relabel_seed`]).
    pub seeds: Vec<u64>,
    /// Task variants the rollouts took in turn (empty: the env's choice per seed).
    pub tasks: Vec<String>,
    /// Rollouts in the training split.
    pub train_episodes: usize,
    /// Rollouts in the validation split (the last ones).
    pub val_episodes: usize,
    /// Executed steps over the rollouts.
    pub steps: u64,
    /// Full-task successes of the deployed RouteRLT on them.
    pub successes: u64,
    /// η the deployed router ran with (round R − 1's η*).
    pub eta: StabilizerParams,
    /// How the deployed router routed them.
    pub deployed: DeployedRouting,
}

/// The fit of one round: φ* and η* on the rows up to that round.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoundMetrics {
    /// 0: the privileged rows alone; R: the union with relabel rounds 1…R.
    pub round: u32,
    /// Validation AUPRC at φ* (every validation episode).
    pub val_auprc: f64,
    /// φ*'s epoch (1-based).
    pub best_epoch: usize,
    /// η*.
    pub eta: StabilizerParams,
    /// Whether η* met the grid's constraints.
    pub feasible: bool,
    /// η* on every validation episode (J_val, entry recall, false entries and switches per episode, median
    /// entry delay at the grid's tolerance).
    pub val: GridRow,
    /// η* on the privileged validation episodes alone, the set every round shares.
    pub privileged_val: GridRow,
    /// AUPRC of φ* on the privileged validation decisions alone (`None` without a positive one).
    pub privileged_val_auprc: Option<f64>,
    /// Decision windows fitted on / validated on.
    pub train_windows: usize,
    /// Validation decision windows.
    pub val_windows: usize,
    /// Episodes in the training split.
    pub train_episodes: usize,
    /// Episodes in the validation split.
    pub val_episodes: usize,
}

impl RoundMetrics {
    /// The metrics of `trained`, the fit of round `round`; `privileged` holds the privileged episodes' indices.
    pub fn of(
        round: u32,
        trained: &TrainedRouter,
        privileged: &BTreeSet<u64>,
        opts: &RouterTrainOptions,
    ) -> Result<Self, RouterError> {
        let c = trained.config.controllers;
        let eta = trained.grid.chosen.eta;
        let own: Vec<ValEpisode> =
            trained.val_replay.iter().filter(|(e, _)| privileged.contains(e)).map(|(_, v)| v.clone()).collect();
        if own.is_empty() {
            router_bail!("round {round}: no privileged validation episode is left to compare the rounds on");
        }
        let privileged_val = score_eta(&own, eta, c, &opts.constraints)?;
        let (mut post, mut labels) = (Vec::new(), Vec::new());
        for p in trained.val_predictions.iter().filter(|p| privileged.contains(&p.episode)) {
            post.extend_from_slice(&p.posterior);
            labels.push(p.label);
        }
        Ok(Self {
            round,
            val_auprc: trained.fit.best_val_auprc,
            best_epoch: trained.fit.best_epoch,
            eta,
            feasible: trained.grid.feasible,
            val: trained.grid.chosen,
            privileged_val,
            privileged_val_auprc: val_auprc(&post, &labels, c),
            train_windows: trained.fit.train_windows,
            val_windows: trained.fit.val_windows,
            train_episodes: trained.episodes.0,
            val_episodes: trained.episodes.1,
        })
    }
}

/// What to relabel.
#[derive(Clone, Debug, PartialEq)]
pub struct RelabelOptions {
    /// N ≥ 1 rounds.
    pub rounds: u32,
    /// Rollouts per round.
    pub episodes: usize,
    /// Fraction of each round's rollouts for validation (the privileged set's: [`RoutingMeta::val_fraction`]).
    pub val_fraction: f64,
    /// Reset options of every rollout.
    pub reset: ResetOptions,
    /// Task variants taken in turn, rollout by rollout (the privileged set's, [`RoutingMeta::tasks`]).
    pub tasks: Vec<String>,
}

/// The outcome of N relabel rounds.
#[derive(Clone, Debug)]
pub struct Relabelled {
    /// The last round's router, with [`TrainedRouter::rounds`] filled.
    pub router: TrainedRouter,
    /// The union dataset's `meta.json` (its `relabel` and `rounds` filled).
    pub meta: RoutingMeta,
    /// The union: the privileged rows, then each round's rows.
    pub rows: Vec<RoutingRow>,
}

impl RoutingMeta {
    /// The privileged set's validation fraction, val / (train + val) episodes.
    pub fn val_fraction(&self) -> f64 {
        let n = self.train_episodes + self.val_episodes;
        if n == 0 { 0.0 } else { self.val_episodes as f64 / n as f64 }
    }
}

/// Fit round 0 on the privileged `rows`, then N times: run the deployed RouteRLT (the last fit's f_φ and η*,
/// with `runtime`'s C_VLA, C and action bounds, and the router's W, Δ, Δ_r) on fresh relabel seeds, label its
/// steps with the privileged phase of the states reached, add them, refit on the union and redo the grid search.
/// Every fit runs on `device`. `on_episode` sees (round, rollout, outcome). The same inputs give bitwise the
/// same union and router.
#[allow(clippy::too_many_arguments)]
pub fn relabel(
    env: &mut dyn Env,
    runtime: &RuntimeConfig,
    generalist: &mut dyn Generalist,
    specialists: &mut [&mut dyn Specialist],
    meta: &RoutingMeta,
    rows: Vec<RoutingRow>,
    train: &RouterTrainOptions,
    opts: &RelabelOptions,
    device: &Device,
    on_epoch: &mut dyn FnMut(u32, &EpochStats),
    on_episode: &mut dyn FnMut(u32, usize, &RolloutOutcome),
) -> Result<Relabelled, RouterError> {
    check(&*env, &*generalist, &*specialists, meta, &rows, opts)?;
    let privileged: BTreeSet<u64> = rows.iter().map(|r| r.episode).collect();
    let mut rows = rows;
    let mut trained = train_router(&rows, meta.d_z, meta.controllers, train, device, &mut |e| on_epoch(0, e))?;
    let mut rounds = vec![RoundMetrics::of(0, &trained, &privileged, train)?];
    let mut out_meta = meta.clone();
    let last = privileged.last().copied().unwrap_or(0);
    let Some(mut next_episode) =
        last.checked_add(1).filter(|n| n.checked_add(u64::from(opts.rounds) * opts.episodes as u64).is_some())
    else {
        router_bail!("steps.jsonl: episode index {last} leaves no room to number the relabel episodes after it");
    };
    for round in 1..=opts.rounds {
        let mut cfg = runtime.clone();
        cfg.eta = trained.config.eta;
        cfg.window = trained.config.w;
        cfg.stride = trained.config.stride;
        cfg.delta_r = trained.config.delta_r;
        cfg.latent_dim = meta.d_z;
        cfg.num_specialists = specialists.len();
        let mut rt = Runtime::new(cfg.clone())
            .map_err(|e| RouterError::Invalid(format!("relabel round {round}: runtime config: {}", e.message())))?;
        let mut selector = trained.selector.clone();
        let plan: Vec<LabelledEpisode> = (0..opts.episodes)
            .map(|i| LabelledEpisode {
                episode: next_episode + i as u64,
                seed: relabel_seed(meta.seed, round, i),
                reset: opts.reset.for_episode(&opts.tasks, i as u64),
                split: split_of(i, opts.episodes, opts.val_fraction),
            })
            .collect();
        let tol = train.constraints.tolerance;
        let (mut strict, mut near) = (Vec::new(), Vec::new());
        let (mut steps, mut successes) = (0u64, 0u64);
        label_rollouts(
            env,
            &mut rt,
            generalist,
            specialists,
            &mut selector,
            &plan,
            RowSource::Relabel(round),
            &mut rows,
            &mut |i, o| {
                strict.push(pooled_routing_episode(&o.controllers, &o.labels, meta.controllers, 0));
                near.push(pooled_routing_episode(&o.controllers, &o.labels, meta.controllers, tol));
                steps += o.steps;
                successes += u64::from(o.success);
                on_episode(round, i, o);
            },
        )?;
        let n_val = plan.iter().filter(|p| p.split == Split::Val).count();
        out_meta.relabel.push(RelabelRollouts {
            round,
            first_episode: next_episode,
            seeds: plan.iter().map(|p| p.seed).collect(),
            tasks: opts.tasks.clone(),
            train_episodes: opts.episodes - n_val,
            val_episodes: n_val,
            steps,
            successes,
            eta: cfg.eta,
            deployed: DeployedRouting {
                tolerance: tol,
                strict: summarize_routing(&strict),
                near_boundary: summarize_routing(&near),
            },
        });
        next_episode += opts.episodes as u64;
        trained = train_router(&rows, meta.d_z, meta.controllers, train, device, &mut |e| on_epoch(round, e))?;
        rounds.push(RoundMetrics::of(round, &trained, &privileged, train)?);
    }
    out_meta.format = super::ROUTING_FORMAT.to_string();
    out_meta.train_episodes = trained.episodes.0;
    out_meta.val_episodes = trained.episodes.1;
    out_meta.rounds = rounds.clone();
    trained.rounds = rounds;
    Ok(Relabelled { router: trained, meta: out_meta, rows })
}

/// Refuse what would make a round meaningless or reuse seeds, before any rollout.
fn check(
    env: &dyn Env,
    generalist: &dyn Generalist,
    specialists: &[&mut dyn Specialist],
    meta: &RoutingMeta,
    rows: &[RoutingRow],
    opts: &RelabelOptions,
) -> Result<(), RouterError> {
    if opts.rounds == 0 || opts.rounds > MAX_RELABEL_ROUNDS {
        router_bail!("relabel rounds {}: must be in 1..={MAX_RELABEL_ROUNDS}", opts.rounds);
    }
    if opts.episodes < 2 || opts.episodes > MAX_RELABEL_EPISODES {
        router_bail!(
            "relabel episodes {}: must be in 2..={MAX_RELABEL_EPISODES} (one training and one validation rollout)",
            opts.episodes
        );
    }
    if !(opts.val_fraction > 0.0 && opts.val_fraction < 1.0) {
        router_bail!("relabel validation fraction {} must lie strictly between 0 and 1", opts.val_fraction);
    }
    if !meta.relabel.is_empty() || rows.iter().any(|r| r.source != RowSource::Privileged) {
        router_bail!(
            "meta.json: the routing dataset already holds relabel rounds; relabel from the privileged set \
             (RUN/routing, written by `collect routing`)"
        );
    }
    let spec = env.spec();
    if spec.name != meta.env {
        router_bail!("meta.json: env {:?}, but the relabel rollouts would run in {:?}", meta.env, spec.name);
    }
    if specialists.len() + 1 != meta.controllers {
        router_bail!(
            "meta.json: controllers {} (|𝒞|), but the bank to deploy has {} specialists",
            meta.controllers,
            specialists.len()
        );
    }
    if generalist.spec().latent_dim != meta.d_z {
        router_bail!(
            "meta.json: d_z {}, but the generalist encodes z_t of {}",
            meta.d_z,
            generalist.spec().latent_dim
        );
    }
    // The privileged set's seeds `seed + i` must not meet any relabel seed (the relabel range is fixed).
    let n = (meta.train_episodes + meta.val_episodes) as u64;
    let (lo, hi) = (meta.seed, meta.seed.saturating_add(n));
    if lo < RELABEL_SEED_BASE + RELABEL_SEED_SPAN && hi > RELABEL_SEED_BASE {
        router_bail!(
            "meta.json: seed {}: the privileged episodes' seeds [{lo}, {hi}) overlap the relabel seeds [{}, {}); \
             collect routing with a seed outside that range",
            meta.seed,
            RELABEL_SEED_BASE,
            RELABEL_SEED_BASE + RELABEL_SEED_SPAN
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relabel_seeds_stay_in_their_range_and_never_collide() {
        let held_out = 1_000_000_000_000u64;
        let mut seen = BTreeSet::new();
        for routing_seed in [0, 79_190, RELABEL_SEED_SPAN - 1, u64::MAX] {
            seen.clear();
            for round in [1, 2, MAX_RELABEL_ROUNDS] {
                for i in [0, 1, 59, MAX_RELABEL_EPISODES - 1] {
                    let s = relabel_seed(routing_seed, round, i);
                    assert!((RELABEL_SEED_BASE..RELABEL_SEED_BASE + RELABEL_SEED_SPAN).contains(&s), "{s}");
                    // Above the validation (5·10¹¹ + j) and entry (6·10¹¹ + i) seeds, below the held-out ones.
                    assert!(s < held_out && s >= 700_000_000_000, "{s} meets another range");
                    assert!(seen.insert(s), "seed {s} reused (routing seed {routing_seed}, round {round}, i {i})");
                }
            }
        }
        assert_ne!(relabel_seed(7_919, 1, 0), relabel_seed(7_920, 1, 0), "training seeds get their own episodes");
    }
}
