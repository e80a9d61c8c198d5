//! Episode traces: one JSON line per executed step (DESIGN §5), and the provenance check anyone can run on them.

use crate::{ControllerId, Phase, StepOutput};
use serde::{Deserialize, Serialize};
use std::io::{self, BufRead, Write};

/// A line of a trace file that could not be read or is not a trace record.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TraceError {
    /// The line (1-based).
    pub line: usize,
    /// What was wrong (the I/O or serde error).
    pub message: String,
}

impl std::fmt::Display for TraceError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "line {}: {}", self.line, self.message)
    }
}

impl std::error::Error for TraceError {}

/// p_t as recorded: the specialist probability (binary) or the full posterior (multi).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PosteriorRecord {
    /// Binary bank: p_t = P(π_1).
    Binary(f32),
    /// Multi-specialist bank: [p_VLA, p_1, …, p_M].
    Multi(Vec<f32>),
}

impl PosteriorRecord {
    /// From a posterior over 𝒞. Non-finite values are written as JSON `null` by serde_json, so they are
    /// replaced by NaN-free sentinels: -1 marks "no valid posterior".
    pub fn from_posterior(p: &[f32]) -> Self {
        let clean = |v: f32| if v.is_finite() { v } else { -1.0 };
        if p.len() == 2 { Self::Binary(clean(p[1])) } else { Self::Multi(p.iter().map(|&v| clean(v)).collect()) }
    }
}

/// One executed step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraceRecord {
    /// Episode index within the evaluation.
    pub episode: u64,
    /// Control step t.
    pub t: u64,
    /// c_t (0 = VLA).
    pub controller: ControllerId,
    /// ψ_t: "PRE" | "ACTIVE" | "POST".
    pub phase: String,
    /// p_t of the latest decision.
    pub p: PosteriorRecord,
    /// Whether t was a router decision.
    pub decision: bool,
    /// Provenance: the plan the action came from.
    pub plan_id: u64,
    /// Provenance: the plan's controller.
    pub plan_controller: ControllerId,
    /// Provenance: the step the plan was queued at.
    pub plan_created_at: u64,
    /// Provenance: the action's index within its plan.
    pub action_index: u32,
    /// Whether the plan is a fault fallback.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fallback: bool,
    /// a_t as executed.
    pub action: Vec<f32>,
    /// r_t.
    pub reward: f32,
    /// terminated || truncated after this step.
    pub done: bool,
    /// y_t's name where the env provides it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub privileged_phase: Option<String>,
    /// Fault events of this step.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub faults: Vec<String>,
}

impl TraceRecord {
    /// Build a record from a runtime step and the env's response.
    pub fn new(
        episode: u64,
        out: &StepOutput,
        posterior: &[f32],
        action: &[f32],
        reward: f32,
        done: bool,
        privileged_phase: Option<String>,
    ) -> Self {
        Self {
            episode,
            t: out.t,
            controller: out.controller,
            phase: out.phase.as_str().to_string(),
            p: PosteriorRecord::from_posterior(posterior),
            decision: out.decision,
            plan_id: out.provenance.plan_id,
            plan_controller: out.provenance.controller,
            plan_created_at: out.provenance.created_at,
            action_index: out.provenance.index,
            fallback: out.provenance.fallback,
            action: action.to_vec(),
            reward,
            done,
            privileged_phase,
            faults: out.faults.names().map(String::from).collect(),
        }
    }

    /// The stabilizer phase as an enum (ACTIVE carries the controller).
    pub fn phase(&self) -> Option<Phase> {
        match self.phase.as_str() {
            "PRE" => Some(Phase::Pre),
            "ACTIVE" => Some(Phase::Active(self.controller)),
            "POST" => Some(Phase::Post),
            _ => None,
        }
    }
}

/// The trace of one or more episodes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeTrace {
    /// Records in execution order.
    pub records: Vec<TraceRecord>,
}

/// Result of checking a trace's provenance.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProvenanceReport {
    /// Episodes checked.
    pub episodes_checked: u64,
    /// Steps checked.
    pub steps_checked: u64,
    /// Human-readable violations (empty when clean).
    pub violations: Vec<String>,
}

impl EpisodeTrace {
    /// Append a record.
    pub fn push(&mut self, r: TraceRecord) {
        self.records.push(r);
    }

    /// Write JSON lines.
    pub fn write_jsonl(&self, w: &mut dyn Write) -> io::Result<()> {
        for r in &self.records {
            serde_json::to_writer(&mut *w, r)?;
            w.write_all(b"\n")?;
        }
        Ok(())
    }

    /// Read JSON lines; the error names the line.
    pub fn read_jsonl(r: &mut dyn BufRead) -> Result<Self, TraceError> {
        let mut records = Vec::new();
        for (i, line) in r.lines().enumerate() {
            let err = |e: &dyn std::fmt::Display| TraceError { line: i + 1, message: e.to_string() };
            let line = line.map_err(|e| err(&e))?;
            if line.trim().is_empty() {
                continue;
            }
            records.push(serde_json::from_str(&line).map_err(|e| err(&e))?);
        }
        Ok(Self { records })
    }

    /// Verify from the trace alone that no executed action came from a superseded plan or an inactive
    /// controller: within an episode plan ids only grow, a plan's actions execute consecutively from index 0
    /// starting at its creation step, every executed plan was issued at or after the step its controller last took
    /// ownership, and the plan's controller is the step's owner (unless a flagged fallback).
    ///
    /// This reads nothing but the records, so it is independent of the runtime's own assertion (which aborts an
    /// episode before a trace could show the violation): a trace edited, replayed or produced by another runtime
    /// (the bridge's) is checked by the same rules.
    pub fn verify_provenance(&self) -> ProvenanceReport {
        let mut rep = ProvenanceReport::default();
        let mut prev: Option<&TraceRecord> = None;
        // The step at which the current owner took control within this trace; unknown at an episode's first record
        // (a trace may start mid-episode), so only a change seen in the trace starts the stale-action rule.
        let mut owner_since: Option<u64> = None;
        for r in &self.records {
            let new_episode = prev.is_none_or(|p| p.episode != r.episode);
            if new_episode {
                rep.episodes_checked += 1;
                owner_since = None;
            } else if prev.is_some_and(|p| p.controller != r.controller) {
                owner_since = Some(r.t);
            }
            rep.steps_checked += 1;
            let mut bad = |msg: String| rep.violations.push(format!("episode {} t {}: {msg}", r.episode, r.t));
            if r.plan_controller != r.controller && !r.fallback {
                bad(format!("action of {} executed while {} owns control", r.plan_controller, r.controller));
            }
            let continues = !new_episode && prev.is_some_and(|p| p.plan_id == r.plan_id);
            if continues {
                let p = prev.expect("checked");
                // A plan that starts at its creation step is checked below; one that goes on must have been issued
                // at or after its owner took control (one violation per step: not when the owner check fired).
                if let Some(since) = owner_since
                    && r.plan_created_at < since
                    && (r.plan_controller == r.controller || r.fallback)
                {
                    bad(format!(
                        "stale action: plan {} was issued at t {} before {} took control at t {since}",
                        r.plan_id, r.plan_created_at, r.controller
                    ));
                }
                // Checked: a damaged trace may hold u32::MAX / u64::MAX here.
                if p.action_index.checked_add(1) != Some(r.action_index) || p.t.checked_add(1) != Some(r.t) {
                    bad(format!("plan {} resumed out of order", r.plan_id));
                }
            } else {
                if !new_episode && prev.is_some_and(|p| r.plan_id <= p.plan_id) {
                    bad(format!("plan {} executed after a newer plan", r.plan_id));
                }
                if r.action_index != 0 || r.plan_created_at != r.t {
                    bad(format!(
                        "plan {} starts at index {} (created at {}, executed at {})",
                        r.plan_id, r.action_index, r.plan_created_at, r.t
                    ));
                }
            }
            prev = Some(r);
        }
        rep
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One executed step of `plan` (issued at `created` by `plan_ctrl`) while `owner` owns control.
    fn step(t: u64, owner: u8, plan: u64, plan_ctrl: u8, created: u64) -> TraceRecord {
        TraceRecord {
            episode: 0,
            t,
            controller: ControllerId(owner),
            phase: if owner == 0 { "PRE".into() } else { "ACTIVE".into() },
            p: PosteriorRecord::Binary(0.0),
            decision: true,
            plan_id: plan,
            plan_controller: ControllerId(plan_ctrl),
            plan_created_at: created,
            action_index: (t - created) as u32,
            fallback: false,
            action: vec![0.0; 2],
            reward: 0.0,
            done: false,
            privileged_phase: None,
            faults: Vec::new(),
        }
    }

    /// VLA plan 0 at t 0..3, π_1 takes over at t 3 with plan 1, the VLA takes back at t 5 with plan 2.
    fn clean() -> EpisodeTrace {
        EpisodeTrace {
            records: vec![
                step(0, 0, 0, 0, 0),
                step(1, 0, 0, 0, 0),
                step(2, 0, 0, 0, 0),
                step(3, 1, 1, 1, 3),
                step(4, 1, 1, 1, 3),
                step(5, 0, 2, 0, 5),
                step(6, 0, 2, 0, 5),
            ],
        }
    }

    #[test]
    fn a_clean_trace_has_no_violation_and_round_trips_through_json_lines() {
        let tr = clean();
        let rep = tr.verify_provenance();
        assert_eq!((rep.episodes_checked, rep.steps_checked), (1, 7));
        assert!(rep.violations.is_empty(), "{:?}", rep.violations);
        let mut buf = Vec::new();
        tr.write_jsonl(&mut buf).unwrap();
        assert_eq!(EpisodeTrace::read_jsonl(&mut buf.as_slice()).unwrap(), tr);
    }

    #[test]
    fn a_stale_action_and_an_inactive_controllers_action_are_both_reported() {
        let mut tr = clean();
        // t 3: π_1 owns control but the VLA's plan 0 goes on (its suffix was not dropped at the switch).
        tr.records[3] = step(3, 1, 0, 0, 0);
        // t 6: the VLA owns again and executes an action of a plan it issued before π_1 took control.
        let mut stale = step(6, 0, 2, 0, 2);
        stale.action_index = 1;
        tr.records[6] = stale;
        let v = tr.verify_provenance().violations;
        assert!(v.iter().any(|m| m.starts_with("episode 0 t 3: action of") && m.contains("owns control")), "{v:?}");
        assert!(v.iter().any(|m| m.starts_with("episode 0 t 6: stale action: plan 2")), "{v:?}");
        // A flagged fallback of the owner is the runtime's documented exception, not a violation.
        let mut fb = clean();
        fb.records[4].plan_controller = ControllerId(0);
        fb.records[4].fallback = true;
        fb.records[4].plan_id = 2;
        fb.records[4].plan_created_at = 4;
        fb.records[4].action_index = 0;
        fb.records[5].plan_id = 3;
        fb.records[6].plan_id = 3;
        assert!(fb.verify_provenance().violations.is_empty(), "{:?}", fb.verify_provenance().violations);
    }

    #[test]
    fn out_of_order_and_reissued_plans_are_reported_and_bad_lines_are_named() {
        let mut tr = clean();
        tr.records[4].action_index = 3;
        tr.records[5].plan_id = 0;
        let v = tr.verify_provenance().violations;
        assert!(v.iter().any(|m| m.contains("t 4: plan 1 resumed out of order")), "{v:?}");
        assert!(v.iter().any(|m| m.contains("t 5: plan 0 executed after a newer plan")), "{v:?}");
        let err = EpisodeTrace::read_jsonl(&mut "\n{\"episode\": 0}\n".as_bytes()).unwrap_err();
        assert_eq!(err.line, 2, "{err}");
        assert!(err.to_string().starts_with("line 2:"), "{err}");
    }
}
