//! Chunk-level window construction: executed steps → [`Transition`]s.
//!
//! While the specialist owns control, a window is anchored every Δ_b steps (counted from the start of the
//! ownership segment) and covers the next L ≤ C executed actions. Windows overlap when Δ_b < C and may cross a
//! replan boundary (they follow executed actions, not plans). A window is closed when it holds C actions, when
//! the episode terminates or is truncated (open windows are closed there with L < C), or when ownership ends
//! (the specialist's phase window closes; the window then bootstraps from the first state it does not own).

use super::buffer::{Source, Transition};
use routerlt_core::ControllerId;

/// C and Δ_b.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WindowConfig {
    /// C, the maximum window length.
    pub chunk_len: usize,
    /// Δ_b, the anchor stride in control steps.
    pub anchor_stride: usize,
}

/// One executed control step, as the trainer saw it.
#[derive(Clone, Copy, Debug)]
pub struct StepRecord<'a> {
    /// Control step t.
    pub t: u64,
    /// s_t = (z_t, q_t).
    pub state: &'a [f32],
    /// ã_t (C·d_a values, env units).
    pub reference: &'a [f32],
    /// Whether the specialist owns control at t (its privileged phase window).
    pub owned: bool,
    /// a_t as executed.
    pub action: &'a [f32],
    /// The controller that produced a_t.
    pub controller: ControllerId,
    /// r_t.
    pub reward: f32,
    /// The episode terminated after this step.
    pub terminated: bool,
    /// The episode was truncated (time limit) after this step.
    pub truncated: bool,
    /// s_{t+1}.
    pub next_state: &'a [f32],
    /// ã_{t+1}.
    pub next_reference: &'a [f32],
}

#[derive(Clone, Debug)]
struct Open {
    t: u64,
    state: Vec<f32>,
    reference: Vec<f32>,
    actions: Vec<f32>,
    controllers: Vec<ControllerId>,
    rewards: Vec<f32>,
}

/// Builds chunk transitions from a stream of executed steps of one episode at a time.
#[derive(Clone, Debug)]
pub struct ChunkWindower {
    cfg: WindowConfig,
    source: Source,
    open: Vec<Open>,
    /// Steps since the current ownership segment began (None while not owned).
    segment_pos: Option<usize>,
}

impl ChunkWindower {
    /// A windower for one source of data. `chunk_len` and `anchor_stride` must be ≥ 1.
    pub fn new(cfg: WindowConfig, source: Source) -> Result<Self, crate::Error> {
        if cfg.chunk_len == 0 || cfg.anchor_stride == 0 {
            let field = if cfg.chunk_len == 0 { "chunk_len" } else { "anchor_stride" };
            return Err(crate::Error::config(
                field,
                format!("window config: C ({}) and Δ_b ({}) must be ≥ 1", cfg.chunk_len, cfg.anchor_stride),
            ));
        }
        Ok(Self { cfg, source, open: Vec::new(), segment_pos: None })
    }

    /// Forget any open window (start of a new episode). Windows are closed at episode ends, so this only
    /// matters after an aborted episode.
    pub fn reset(&mut self) {
        self.open.clear();
        self.segment_pos = None;
    }

    /// Number of windows currently open.
    pub fn open_windows(&self) -> usize {
        self.open.len()
    }

    /// Feed one executed step; completed transitions are appended to `out`.
    pub fn push(&mut self, step: &StepRecord<'_>, out: &mut Vec<Transition>) {
        if !step.owned {
            // Ownership ended: close what is open, bootstrapping from s_t (the first state not owned).
            self.close_all(step.state, step.reference, false, out);
            self.segment_pos = None;
            return;
        }
        let pos = self.segment_pos.map_or(0, |p| p + 1);
        self.segment_pos = Some(pos);
        if pos.is_multiple_of(self.cfg.anchor_stride) {
            self.open.push(Open {
                t: step.t,
                state: step.state.to_vec(),
                reference: step.reference.to_vec(),
                actions: Vec::new(),
                controllers: Vec::new(),
                rewards: Vec::new(),
            });
        }
        for w in &mut self.open {
            w.actions.extend_from_slice(step.action);
            w.controllers.push(step.controller);
            w.rewards.push(step.reward);
        }
        let c = self.cfg.chunk_len;
        let source = self.source;
        let mut i = 0;
        while i < self.open.len() {
            if self.open[i].rewards.len() == c {
                let w = self.open.remove(i);
                out.push(finish(w, step.next_state, step.next_reference, step.terminated, source));
            } else {
                i += 1;
            }
        }
        if step.terminated || step.truncated {
            self.close_all(step.next_state, step.next_reference, step.terminated, out);
            self.segment_pos = None;
        }
    }

    fn close_all(&mut self, next_state: &[f32], next_reference: &[f32], done: bool, out: &mut Vec<Transition>) {
        for w in self.open.drain(..) {
            out.push(finish(w, next_state, next_reference, done, self.source));
        }
    }
}

fn finish(w: Open, next_state: &[f32], next_reference: &[f32], done: bool, source: Source) -> Transition {
    Transition {
        t: w.t,
        state: w.state,
        reference: w.reference,
        actions: w.actions,
        controllers: w.controllers,
        rewards: w.rewards,
        done,
        next_state: next_state.to_vec(),
        next_reference: next_reference.to_vec(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A scripted episode of `n` steps; step t has state [t], action [t], reward t, and is owned iff owned(t).
    fn run(
        c: usize,
        stride: usize,
        n: u64,
        owned: impl Fn(u64) -> bool,
        terminated_at: Option<u64>,
    ) -> Vec<Transition> {
        let mut w =
            ChunkWindower::new(WindowConfig { chunk_len: c, anchor_stride: stride }, Source::Online).unwrap();
        let mut out = Vec::new();
        let refs: Vec<Vec<f32>> = (0..=n).map(|t| vec![t as f32 * 10.0; c]).collect();
        for t in 0..n {
            let s = [t as f32];
            let s1 = [t as f32 + 1.0];
            let term = terminated_at == Some(t);
            w.push(
                &StepRecord {
                    t,
                    state: &s,
                    reference: &refs[t as usize],
                    owned: owned(t),
                    action: &[t as f32],
                    controller: ControllerId(1),
                    reward: t as f32,
                    terminated: term,
                    truncated: !term && t + 1 == n,
                    next_state: &s1,
                    next_reference: &refs[t as usize + 1],
                },
                &mut out,
            );
            if term {
                break;
            }
        }
        assert_eq!(w.open_windows(), 0, "episode end must close every window");
        out
    }

    #[test]
    fn overlapping_windows_hand_computed() {
        // C = 3, Δ_b = 2, 6 steps, terminated after step 4.
        let out = run(3, 2, 6, |_| true, Some(4));
        let spans: Vec<(u64, Vec<f32>, bool, f32)> =
            out.iter().map(|t| (t.t, t.actions.clone(), t.done, t.next_state[0])).collect();
        assert_eq!(
            spans,
            vec![
                (0, vec![0.0, 1.0, 2.0], false, 3.0),
                (2, vec![2.0, 3.0, 4.0], true, 5.0),
                (4, vec![4.0], true, 5.0),
            ]
        );
        // Each window's anchor reference is ã_t and the bootstrap reference is ã_{t+L}.
        assert_eq!(out[0].reference, vec![0.0; 3]);
        assert_eq!(out[0].next_reference, vec![30.0; 3]);
    }

    #[test]
    fn truncation_closes_windows_without_done() {
        let out = run(4, 1, 3, |_| true, None);
        assert_eq!(out.len(), 3);
        assert!(out.iter().all(|t| !t.done));
        assert_eq!(out.iter().map(Transition::len).collect::<Vec<_>>(), vec![3, 2, 1]);
    }

    #[test]
    fn anchors_only_while_owned_and_close_at_ownership_end() {
        // Owned on steps 2..=4 only; C = 2, Δ_b = 1.
        let out = run(2, 1, 8, |t| (2..=4).contains(&t), None);
        let spans: Vec<(u64, usize, f32)> = out.iter().map(|t| (t.t, t.len(), t.next_state[0])).collect();
        assert_eq!(spans, vec![(2, 2, 4.0), (3, 2, 5.0), (4, 1, 5.0)]);
        assert!(out.iter().all(|t| !t.done));
    }

    #[test]
    fn zero_stride_is_rejected() {
        assert!(ChunkWindower::new(WindowConfig { chunk_len: 2, anchor_stride: 0 }, Source::Online).is_err());
    }

    proptest! {
        #[test]
        fn window_invariants(c in 1usize..6, stride in 1usize..6, n in 1u64..40, term in proptest::option::of(0u64..40),
                             lo in 0u64..40, hi in 0u64..40) {
            let owned = |t: u64| t >= lo.min(hi) && t <= lo.max(hi);
            let out = run(c, stride, n, owned, term);
            let end = term.map_or(n, |e| (e + 1).min(n));
            for tr in &out {
                // 1 ≤ L ≤ C, anchored on an owned step, aligned to Δ_b within its segment.
                prop_assert!(!tr.is_empty() && tr.len() <= c);
                prop_assert!(owned(tr.t));
                prop_assert_eq!((tr.t - lo.min(hi)) % stride as u64, 0);
                // Only executed, owned actions, consecutive from the anchor.
                for (i, a) in tr.actions.iter().enumerate() {
                    prop_assert_eq!(*a, (tr.t + i as u64) as f32);
                    prop_assert!(owned(tr.t + i as u64));
                }
                prop_assert!(tr.t + (tr.len() as u64) <= end);
                // s' is the state right after the last covered action.
                prop_assert_eq!(tr.next_state[0], (tr.t + tr.len() as u64) as f32);
                // L < C only where the window was cut by the episode end or the end of ownership.
                if tr.len() < c {
                    let after = tr.t + tr.len() as u64;
                    prop_assert!(after == end || !owned(after));
                }
                // done only on the terminal step.
                prop_assert_eq!(tr.done, term.is_some_and(|e| e + 1 == tr.t + tr.len() as u64 && e < n));
            }
            // Every owned anchor position produced exactly one window.
            let anchors = (0..end).filter(|&t| owned(t) && (t - lo.min(hi)) % stride as u64 == 0).count();
            prop_assert_eq!(out.len(), anchors);
        }
    }
}
