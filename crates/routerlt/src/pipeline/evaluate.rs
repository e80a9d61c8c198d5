//! Evaluation of one method: the same held-out episode seeds, in the same order, through the one runtime; the
//! methods differ only in the components plugged into it.

use indicatif::ProgressBar;
use routerlt_core::metrics::{self, RoutingSummary};
use routerlt_core::{
    ControllerId, Controllers, Env, EpisodeTrace, Generalist, PhaseSelector, ProvenanceReport, ResetOptions,
    Runtime, RuntimeConfig, Specialist, StageFlags, TraceRecord, run_episode,
};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;

/// The controllers a method plugs into the runtime.
pub struct Components {
    /// π_VLA + frozen encoder.
    pub generalist: Box<dyn Generalist>,
    /// The bank π_1 … π_M.
    pub specialists: Vec<Box<dyn Specialist>>,
    /// f_φ (learned, privileged or constant).
    pub selector: Box<dyn PhaseSelector>,
}

/// One evaluated episode.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Reset seed.
    pub seed: u64,
    /// Executed steps.
    pub steps: u64,
    /// Stages reached.
    pub stages: StageFlags,
    /// Controller changes.
    pub switches: u32,
    /// Steps with a fault event.
    pub fault_steps: u32,
    /// c_t per executed step.
    pub controllers: Vec<ControllerId>,
    /// ȳ_t = g(y_t) per executed step (privileged).
    pub labels: Vec<ControllerId>,
    /// Privileged phase name at the last step.
    pub final_phase: Option<String>,
    /// The furthest privileged phase reached (phases are ordered): where a failed episode failed. An arm that
    /// reached the item, missed the grasp and rose again ends in "approach" but failed in "pickup".
    pub furthest_phase: Option<String>,
}

/// All episodes of one method.
#[derive(Clone, Debug, Default)]
pub struct MethodEval {
    /// Episodes in evaluation order.
    pub episodes: Vec<EpisodeRecord>,
    /// Provenance audit over the method's traces.
    pub provenance: ProvenanceReport,
}

/// Run the `(seed, reset options)` episodes through `comps` under `cfg`, in order. Traces go to `trace` as JSON lines (episode index = position).
pub fn evaluate(
    env: &mut dyn Env,
    comps: &mut Components,
    cfg: &RuntimeConfig,
    episodes: &[(u64, ResetOptions)],
    mut trace: Option<&mut dyn Write>,
    pb: &ProgressBar,
) -> anyhow::Result<MethodEval> {
    let spec = env.spec().clone();
    let mut rt = Runtime::new(cfg.clone())?;
    let mut out = MethodEval::default();
    let mut all = EpisodeTrace::default();
    for (i, (seed, opts)) in episodes.iter().enumerate() {
        let seed = *seed;
        let mut specs: Vec<&mut dyn Specialist> = comps.specialists.iter_mut().map(|b| b.as_mut() as _).collect();
        let mut ctl = Controllers {
            generalist: comps.generalist.as_mut(),
            specialists: &mut specs,
            selector: comps.selector.as_mut(),
        };
        let mut rec = EpisodeRecord { seed, ..Default::default() };
        let mut furthest: Option<u32> = None;
        let mut ep_trace = EpisodeTrace::default();
        let summary = run_episode(env, &mut rt, &mut ctl, seed, opts, &mut |ctx| {
            let phase = ctx.info.privileged_phase;
            rec.controllers.push(ctx.output.controller);
            rec.labels.push(phase.map_or(ControllerId::GENERALIST, |p| spec.controller_of_phase(p)));
            let name = phase.and_then(|p| spec.phase_names.get(p as usize).cloned());
            rec.final_phase.clone_from(&name);
            furthest = furthest.max(phase);
            ep_trace.push(TraceRecord::new(
                i as u64,
                ctx.output,
                ctx.posterior,
                ctx.action,
                ctx.step.reward,
                ctx.step.terminated || ctx.step.truncated,
                name,
            ));
            true
        })?;
        rec.furthest_phase = furthest.and_then(|p| spec.phase_names.get(p as usize).cloned());
        rec.steps = summary.steps;
        rec.stages = summary.stages;
        rec.switches = summary.switches;
        rec.fault_steps = summary.fault_steps;
        if let Some(w) = trace.as_deref_mut() {
            ep_trace.write_jsonl(w)?;
        }
        all.records.append(&mut ep_trace.records);
        out.episodes.push(rec);
        pb.inc(1);
    }
    out.provenance = all.verify_provenance();
    Ok(out)
}

/// Routing statistics for one specialist: strict (k = 0) and near-boundary (k = tolerance).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SpecialistRouting {
    /// Specialist id (1-based, as in 𝒞).
    pub controller: ControllerId,
    /// Privileged critical phase it owns.
    pub phase: String,
    /// The tolerance used for `near_boundary`.
    pub tolerance: usize,
    /// k = 0.
    pub strict: RoutingSummary,
    /// k = tolerance.
    pub near_boundary: RoutingSummary,
    /// Failed episodes in which this phase never completed.
    pub never_completed: u64,
}

/// Routing analysis of a method over its episodes.
pub fn routing_analysis(
    episodes: &[EpisodeRecord],
    critical_phases: &[String],
    tolerance: usize,
) -> Vec<SpecialistRouting> {
    critical_phases
        .iter()
        .enumerate()
        .map(|(k, phase)| {
            let c = ControllerId::specialist(k);
            let per = |tol| {
                let eps: Vec<_> =
                    episodes.iter().map(|e| metrics::routing_episode(&e.controllers, &e.labels, c, tol)).collect();
                metrics::summarize_routing(&eps)
            };
            let never_completed =
                episodes.iter().filter(|e| !e.stages.success && !phase_completed(phase, &e.stages)).count() as u64;
            SpecialistRouting {
                controller: c,
                phase: phase.clone(),
                tolerance,
                strict: per(0),
                near_boundary: per(tolerance),
                never_completed,
            }
        })
        .collect()
}

/// Whether a critical phase was completed, from the stage flags.
pub fn phase_completed(phase: &str, s: &StageFlags) -> bool {
    match phase {
        "pickup" => s.picked,
        "insertion" => s.inserted,
        _ => s.success,
    }
}

/// Reads one stage flag.
pub type StageFlag = fn(&StageFlags) -> bool;

/// Per-task stage names and how to read them from the flags (report keys).
pub fn stage_names(task: &str) -> Vec<(&'static str, StageFlag)> {
    let pickup: StageFlag = |s| s.picked;
    let fixture: StageFlag = |s| s.at_fixture;
    let inserted: StageFlag = |s| s.inserted;
    if task.starts_with("cable") {
        vec![("pickup", pickup), ("fixture", fixture), ("insertion", inserted)]
    } else {
        vec![("pickup", pickup)]
    }
}

/// Histogram of the phase in which failed episodes failed: the furthest privileged phase each reached.
pub fn failure_phases(episodes: &[EpisodeRecord]) -> BTreeMap<String, u64> {
    phase_histogram(episodes, |e| &e.furthest_phase)
}

/// Histogram of the privileged phase in which failed episodes ended (the last step's phase).
pub fn final_phases(episodes: &[EpisodeRecord]) -> BTreeMap<String, u64> {
    phase_histogram(episodes, |e| &e.final_phase)
}

fn phase_histogram(episodes: &[EpisodeRecord], f: fn(&EpisodeRecord) -> &Option<String>) -> BTreeMap<String, u64> {
    let mut h = BTreeMap::new();
    for e in episodes.iter().filter(|e| !e.stages.success) {
        *h.entry(f(e).clone().unwrap_or_else(|| "none".into())).or_insert(0) += 1;
    }
    h
}
