//! The action-boundary manager: a queue of the current plan's unexecuted actions, each tagged with provenance.
//!
//! Algorithm 1 only ever refills an empty queue, so the queue holds the suffix of exactly one plan. On an
//! ownership change the runtime clears it (the stale suffix is dropped, never executed); the audit in
//! [`ActionQueue::audit`] fails loudly if an action from a superseded plan or an inactive controller would reach
//! the actuator.

use crate::ControllerId;
use serde::{Deserialize, Serialize};
use std::fmt;

/// Where an executed action came from: `(plan_id, controller, created_at, index)`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Provenance {
    /// Monotone plan counter within an episode (the first plan is 0).
    pub plan_id: u64,
    /// The controller whose chunk this is.
    pub controller: ControllerId,
    /// Control step at which the plan was queued.
    pub created_at: u64,
    /// Position of the action within its plan (0 = first).
    pub index: u32,
    /// The plan is a fault fallback queued by the runtime on behalf of the current owner (a non-finite specialist
    /// chunk replaced by the generalist's reference, or a hold action after a failed generalist call).
    pub fallback: bool,
}

/// An executed action that should never have been executed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ProvenanceViolation {
    /// The action belongs to a plan older than the newest one.
    SupersededPlan {
        /// The action's plan.
        plan_id: u64,
        /// The newest plan at execution time.
        newest: u64,
    },
    /// The action belongs to a controller that does not own control now.
    InactiveController {
        /// The plan's controller.
        plan_controller: ControllerId,
        /// The owner c_t.
        current: ControllerId,
    },
}

impl fmt::Display for ProvenanceViolation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::SupersededPlan { plan_id, newest } => {
                write!(f, "executed an action of superseded plan {plan_id} (newest plan is {newest})")
            }
            Self::InactiveController { plan_controller, current } => {
                write!(f, "executed an action of {plan_controller} while {current} owns control")
            }
        }
    }
}

impl std::error::Error for ProvenanceViolation {}

/// The queue 𝒬 of Algorithm 1.
#[derive(Clone, Debug)]
pub struct ActionQueue {
    action_dim: usize,
    /// Rows of the current plan, row-major; rows before `head` are executed.
    rows: Vec<f32>,
    head: usize,
    plan: Option<Provenance>,
    next_plan_id: u64,
}

impl ActionQueue {
    /// An empty queue for d_a-dimensional actions.
    pub fn new(action_dim: usize) -> Self {
        Self { action_dim, rows: Vec::new(), head: 0, plan: None, next_plan_id: 0 }
    }

    /// Number of queued (unexecuted) actions.
    pub fn len(&self) -> usize {
        (self.rows.len() / self.action_dim.max(1)).saturating_sub(self.head)
    }

    /// Whether nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Drop the unexecuted suffix (ownership changed). The plan stays the newest one until the next push.
    pub fn clear(&mut self) {
        self.rows.clear();
        self.head = 0;
    }

    /// Forget everything, including the plan counter (start of an episode).
    pub fn reset(&mut self) {
        self.clear();
        self.plan = None;
        self.next_plan_id = 0;
    }

    /// The newest plan's id, if any plan was queued this episode.
    pub fn newest_plan(&self) -> Option<u64> {
        self.plan.map(|p| p.plan_id)
    }

    /// Queue a new plan (row-major `rows`, a non-empty multiple of d_a). Returns its id.
    ///
    /// # Panics
    /// If the queue is not empty (Algorithm 1 refills only an empty queue) or `rows` is malformed.
    pub fn push_plan(&mut self, controller: ControllerId, created_at: u64, rows: &[f32], fallback: bool) -> u64 {
        assert!(self.is_empty(), "a plan may only be queued into an empty queue");
        assert!(
            !rows.is_empty() && rows.len().is_multiple_of(self.action_dim),
            "plan rows must be a multiple of d_a"
        );
        let plan_id = self.next_plan_id;
        self.next_plan_id += 1;
        self.rows.clear();
        self.rows.extend_from_slice(rows);
        self.head = 0;
        self.plan = Some(Provenance { plan_id, controller, created_at, index: 0, fallback });
        plan_id
    }

    /// Pop the front action: its provenance and values.
    pub fn pop_front(&mut self) -> Option<(Provenance, &[f32])> {
        if self.is_empty() {
            return None;
        }
        let mut prov = self.plan.expect("a non-empty queue has a plan");
        prov.index = self.head as u32;
        let start = self.head * self.action_dim;
        self.head += 1;
        Some((prov, &self.rows[start..start + self.action_dim]))
    }

    /// Check that an action about to be executed comes from the newest plan of the current owner.
    pub fn audit(&self, prov: &Provenance, current: ControllerId) -> Result<(), ProvenanceViolation> {
        let newest = self.newest_plan().unwrap_or(0);
        if prov.plan_id != newest {
            return Err(ProvenanceViolation::SupersededPlan { plan_id: prov.plan_id, newest });
        }
        if prov.controller != current && !prov.fallback {
            return Err(ProvenanceViolation::InactiveController { plan_controller: prov.controller, current });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pops_in_order_with_indices() {
        let mut q = ActionQueue::new(2);
        let id = q.push_plan(ControllerId(1), 7, &[1.0, 2.0, 3.0, 4.0], false);
        assert_eq!(id, 0);
        let (p0, a0) = q.pop_front().map(|(p, a)| (p, a.to_vec())).unwrap();
        assert_eq!((p0.index, p0.created_at, a0), (0, 7, vec![1.0, 2.0]));
        let (p1, a1) = q.pop_front().map(|(p, a)| (p, a.to_vec())).unwrap();
        assert_eq!((p1.index, a1), (1, vec![3.0, 4.0]));
        assert!(q.pop_front().is_none());
    }

    #[test]
    fn audit_rejects_superseded_and_inactive() {
        let mut q = ActionQueue::new(1);
        q.push_plan(ControllerId(0), 0, &[0.0, 0.0], false);
        let (old, _) = q.pop_front().unwrap();
        q.clear();
        q.push_plan(ControllerId(1), 1, &[1.0], false);
        assert!(matches!(q.audit(&old, ControllerId(0)), Err(ProvenanceViolation::SupersededPlan { .. })));
        let (new, _) = q.pop_front().unwrap();
        assert!(q.audit(&new, ControllerId(1)).is_ok());
        assert!(matches!(q.audit(&new, ControllerId(0)), Err(ProvenanceViolation::InactiveController { .. })));
    }

    #[test]
    #[should_panic(expected = "empty queue")]
    fn refill_of_non_empty_queue_panics() {
        let mut q = ActionQueue::new(1);
        q.push_plan(ControllerId(0), 0, &[0.0, 0.0], false);
        q.push_plan(ControllerId(0), 0, &[0.0], false);
    }
}
