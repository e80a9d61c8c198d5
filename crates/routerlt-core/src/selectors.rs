//! Selectors and controllers that need no learning: the privileged (oracle) selector, the constant selector of
//! the VLA@K baselines, a rule selector, and the self-route "specialist" that replays the generalist's reference.
//!
//! Oracle routing and learned routing differ only in the [`PhaseSelector`] plugged into the same runtime.

use crate::{ActionChunk, ControllerError, ControllerId, EnvSpec, PhaseSelector, SelectorInput, Specialist};

fn one_hot(out: &mut [f32], c: ControllerId) {
    out.fill(0.0);
    if let Some(slot) = out.get_mut(c.index()) {
        *slot = 1.0;
    }
}

/// The oracle: p_t = one-hot of g(y_t), read from the env's privileged phase label.
#[derive(Clone, Debug)]
pub struct PrivilegedSelector {
    /// g: controller per phase index.
    map: Vec<ControllerId>,
    num_controllers: usize,
}

impl PrivilegedSelector {
    /// g from the env's phase names and critical phases.
    pub fn from_spec(spec: &EnvSpec) -> Self {
        let map = (0..spec.phase_names.len() as u32).map(|p| spec.controller_of_phase(p)).collect();
        Self { map, num_controllers: spec.critical_phases.len() + 1 }
    }
}

impl PhaseSelector for PrivilegedSelector {
    fn num_controllers(&self) -> usize {
        self.num_controllers
    }

    fn posterior(&mut self, input: &SelectorInput<'_>, out: &mut [f32]) {
        let c = input
            .privileged
            .and_then(|i| i.privileged_phase)
            .and_then(|p| self.map.get(p as usize).copied())
            .unwrap_or(ControllerId::GENERALIST);
        one_hot(out, c);
    }
}

/// Always the generalist: with C_VLA = K this is the VLA@K baseline.
#[derive(Clone, Copy, Debug)]
pub struct ConstantSelector {
    /// |𝒞|.
    pub num_controllers: usize,
    /// The controller always selected.
    pub controller: ControllerId,
}

impl PhaseSelector for ConstantSelector {
    fn num_controllers(&self) -> usize {
        self.num_controllers
    }

    fn posterior(&mut self, _input: &SelectorInput<'_>, out: &mut [f32]) {
        one_hot(out, self.controller);
    }
}

/// A hand-written rule (e.g. the cable task's end-effector-height oracle) as a selector.
pub struct RuleSelector<F> {
    num_controllers: usize,
    rule: F,
}

impl<F: FnMut(&SelectorInput<'_>) -> ControllerId> RuleSelector<F> {
    /// A selector over `num_controllers` controllers that picks `rule(input)`.
    pub fn new(num_controllers: usize, rule: F) -> Self {
        Self { num_controllers, rule }
    }
}

impl<F: FnMut(&SelectorInput<'_>) -> ControllerId> PhaseSelector for RuleSelector<F> {
    fn num_controllers(&self) -> usize {
        self.num_controllers
    }

    fn posterior(&mut self, input: &SelectorInput<'_>, out: &mut [f32]) {
        let c = (self.rule)(input);
        one_hot(out, c);
    }
}

/// The "oracle self-route" controller: it owns the critical phase but executes the generalist's own reference
/// ã_t, so the only difference from VLA@K is the replan at the privileged boundaries.
#[derive(Clone, Copy, Debug)]
pub struct ReferenceSpecialist {
    /// C.
    pub chunk_len: usize,
}

impl Specialist for ReferenceSpecialist {
    fn chunk_len(&self) -> usize {
        self.chunk_len
    }

    fn act(
        &mut self,
        _z: &[f32],
        _proprio: &[f32],
        reference: &ActionChunk,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError> {
        out.set_rows(reference.prefix(self.chunk_len).as_slice());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Observation, StepInfo};

    fn spec() -> EnvSpec {
        EnvSpec {
            name: "t".into(),
            action_dim: 1,
            action_low: vec![-1.0],
            action_high: vec![1.0],
            proprio_dim: 0,
            cameras: vec![],
            phase_names: ["approach", "pickup", "transport", "insertion"].map(String::from).to_vec(),
            critical_phases: vec!["pickup".into(), "insertion".into()],
            control_hz: 20.0,
            max_steps: 10,
        }
    }

    #[test]
    fn privileged_selector_applies_g() {
        let mut sel = PrivilegedSelector::from_spec(&spec());
        let obs = Observation::default();
        let mut out = [0.0; 3];
        for (phase, want) in [(0, 0), (1, 1), (2, 0), (3, 2)] {
            let info = StepInfo { privileged_phase: Some(phase), ..Default::default() };
            let input = SelectorInput { window: &[], w: 1, d_z: 0, observation: &obs, privileged: Some(&info) };
            sel.posterior(&input, &mut out);
            assert_eq!(out.iter().position(|&p| p == 1.0), Some(want));
        }
    }
}
