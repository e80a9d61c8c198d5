//! Scripted controllers shared by the integration tests: every action encodes who produced it and when.

#![allow(dead_code)]

use routerlt_core::*;

/// A generalist whose proposal rows are `[1000 + created_at, i]` and whose z_t is `[t]`; counts its calls.
#[derive(Default)]
pub struct ScriptedVla {
    pub encodes: u32,
    pub proposals: u32,
    pub horizon: usize,
    pub nan_proposals_left: u32,
}

impl Generalist for ScriptedVla {
    fn spec(&self) -> GeneralistSpec {
        GeneralistSpec { horizon: self.horizon, action_dim: 2, latent_dim: 1 }
    }
    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        self.encodes += 1;
        out.z.clear();
        out.z.push(obs.t as f32);
        Ok(())
    }
    fn propose(&mut self, obs: &Observation, _e: &Encoding, out: &mut ActionChunk) -> Result<(), ControllerError> {
        self.proposals += 1;
        let mut rows = Vec::new();
        for i in 0..self.horizon {
            rows.extend([1000.0 + obs.t as f32, i as f32]);
        }
        if self.nan_proposals_left > 0 {
            self.nan_proposals_left -= 1;
            rows[0] = f32::NAN;
        }
        *out = ActionChunk::new(2, rows).unwrap();
        Ok(())
    }
}

/// A specialist whose rows are `[2000·k + z, i]`.
pub struct ScriptedSpecialist {
    pub k: u8,
    pub c: usize,
    pub nan: bool,
}

impl Specialist for ScriptedSpecialist {
    fn chunk_len(&self) -> usize {
        self.c
    }
    fn act(
        &mut self,
        z: &[f32],
        _q: &[f32],
        r: &ActionChunk,
        out: &mut ActionChunk,
    ) -> Result<(), ControllerError> {
        assert_eq!(r.len(), self.c, "the reference is the first C actions of the proposal");
        let mut rows = Vec::new();
        for i in 0..self.c {
            rows.extend([2000.0 * f32::from(self.k) + z[0], i as f32]);
        }
        if self.nan {
            rows[1] = f32::INFINITY;
        }
        *out = ActionChunk::new(2, rows).unwrap();
        Ok(())
    }
}

/// Posterior from a schedule indexed by the step t = z_t.
pub struct ScheduleSelector {
    pub schedule: Vec<ControllerId>,
    pub m: usize,
}

impl PhaseSelector for ScheduleSelector {
    fn num_controllers(&self) -> usize {
        self.m + 1
    }
    fn posterior(&mut self, input: &SelectorInput<'_>, out: &mut [f32]) {
        let t = *input.window.last().unwrap() as usize;
        let c = self.schedule.get(t).copied().unwrap_or_default();
        out.fill(0.0);
        out[c.index()] = 1.0;
    }
}

pub fn config(delta_r: usize, c_vla: usize, c_spec: usize, m: usize) -> RuntimeConfig {
    RuntimeConfig {
        delta_r,
        c_vla,
        c_spec,
        window: 2,
        stride: delta_r,
        latent_dim: 1,
        eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
        num_specialists: m,
        action_low: vec![-1e6, -1e6],
        action_high: vec![1e6, 1e6],
        hold_action: None,
    }
}

pub fn obs(t: u64) -> Observation {
    Observation { t, ..Default::default() }
}
