//! The router stabilizer: a PRE / ACTIVE / POST state machine with hysteresis, dwell and an exit-only occupancy
//! minimum (the paper's Eq. for ψ_t, DESIGN §4).
//!
//! Counters are pure functions of the posterior sequence: n⁺_k counts the consecutive decisions ending now with
//! p_k ≥ τ_enter, n⁻_k those with p_k < τ_exit; neither is reset by a transition. m counts decisions since the most
//! recent entry (the entry decision has m = 0). The binary stabilizer is the multi-specialist one with M = 1.

use crate::{ConfigError, ControllerId};
use serde::{Deserialize, Serialize};
use std::fmt;

/// η = (τ_enter, τ_exit, d_enter, d_exit, d_occ). Reading η refuses unknown fields (an extra `"d_occupancy": 3`
/// next to the five would otherwise be ignored silently); every writer serializes exactly these five.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StabilizerParams {
    /// τ_enter: a decision confirms entry when p_k ≥ τ_enter.
    pub tau_enter: f32,
    /// τ_exit: a decision confirms exit when p_k < τ_exit (τ_exit ≤ τ_enter).
    pub tau_exit: f32,
    /// d_enter: consecutive confirming decisions needed to enter (≥ 1).
    pub d_enter: u32,
    /// d_exit: consecutive confirming decisions needed to exit (≥ 1).
    pub d_exit: u32,
    /// d_occ: minimum decisions since entry before an exit is allowed; never delays an entry.
    pub d_occ: u32,
}

impl Default for StabilizerParams {
    fn default() -> Self {
        Self { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 }
    }
}

/// [`ConfigError::Stabilizer`] naming `field`.
fn invalid(field: &'static str, message: String) -> ConfigError {
    ConfigError::Stabilizer { field, message }
}

impl StabilizerParams {
    /// Check ranges: thresholds finite in [0, 1], τ_exit ≤ τ_enter, d_enter ≥ 1, d_exit ≥ 1.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, v) in [("tau_enter", self.tau_enter), ("tau_exit", self.tau_exit)] {
            if !v.is_finite() || !(0.0..=1.0).contains(&v) {
                return Err(invalid(name, format!("{name} = {v} must be a finite probability in [0, 1]")));
            }
        }
        if self.tau_exit > self.tau_enter {
            return Err(invalid(
                "tau_exit",
                format!("tau_exit = {} must not exceed tau_enter = {}", self.tau_exit, self.tau_enter),
            ));
        }
        if self.d_enter == 0 {
            return Err(invalid("d_enter", "d_enter must be at least 1".into()));
        }
        if self.d_exit == 0 {
            return Err(invalid("d_exit", "d_exit must be at least 1".into()));
        }
        Ok(())
    }
}

/// ψ_t: the stabilizer phase. PRE and POST select the generalist; ACTIVE(k) selects specialist k.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Phase {
    /// No specialist has held control yet.
    #[default]
    Pre,
    /// Specialist `k` holds control.
    Active(ControllerId),
    /// A specialist has held control and returned it.
    Post,
}

impl Phase {
    /// The controller this phase selects (c_t).
    pub fn controller(self) -> ControllerId {
        match self {
            Self::Active(k) => k,
            Self::Pre | Self::Post => ControllerId::GENERALIST,
        }
    }

    /// `"PRE"`, `"ACTIVE"` or `"POST"` (the trace and `stabilize` contract).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Pre => "PRE",
            Self::Active(_) => "ACTIVE",
            Self::Post => "POST",
        }
    }
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The stabilizer over M specialists (M = 1 is the paper's binary form).
#[derive(Clone, Debug)]
pub struct Stabilizer {
    params: StabilizerParams,
    /// n⁺_k per specialist.
    n_plus: Vec<u32>,
    /// n⁻_k per specialist.
    n_minus: Vec<u32>,
    /// m: decisions since the most recent entry.
    m: u32,
    phase: Phase,
}

impl Stabilizer {
    /// A stabilizer in PRE for `num_specialists` specialists (M ≥ 1).
    pub fn new(params: StabilizerParams, num_specialists: usize) -> Result<Self, ConfigError> {
        params.validate()?;
        if num_specialists == 0 {
            return Err(invalid("num_specialists", "the controller bank needs at least one specialist".into()));
        }
        // ControllerId is a u8 with 0 = π_VLA: a larger bank could not name its specialists.
        if num_specialists > usize::from(u8::MAX) {
            return Err(invalid(
                "num_specialists",
                format!("{num_specialists} specialists: the controller bank holds at most 255"),
            ));
        }
        Ok(Self {
            params,
            n_plus: vec![0; num_specialists],
            n_minus: vec![0; num_specialists],
            m: 0,
            phase: Phase::Pre,
        })
    }

    /// η.
    pub fn params(&self) -> &StabilizerParams {
        &self.params
    }

    /// M.
    pub fn num_specialists(&self) -> usize {
        self.n_plus.len()
    }

    /// ψ of the last decision.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Back to PRE with zero counters (start of an episode).
    pub fn reset(&mut self) {
        self.n_plus.fill(0);
        self.n_minus.fill(0);
        self.m = 0;
        self.phase = Phase::Pre;
    }

    /// One router decision on the posterior p_t over 𝒞 (`[p_VLA, p_1, …, p_M]`, length M + 1).
    ///
    /// A non-finite p_k counts as a below-exit decision for specialist k (a fault never enters a specialist).
    ///
    /// # Panics
    /// If `posterior.len() != M + 1` — callers validate external input first ([`Self::check_posterior`]).
    pub fn decide(&mut self, posterior: &[f32]) -> Phase {
        assert_eq!(posterior.len(), self.n_plus.len() + 1, "posterior length must be M + 1");
        let eta = self.params;
        for (k, &p) in posterior[1..].iter().enumerate() {
            let finite = p.is_finite();
            let above = finite && p >= eta.tau_enter;
            let below = !finite || p < eta.tau_exit;
            self.n_plus[k] = if above { self.n_plus[k].saturating_add(1) } else { 0 };
            self.n_minus[k] = if below { self.n_minus[k].saturating_add(1) } else { 0 };
        }
        self.m = self.m.saturating_add(1);
        self.phase = match self.phase {
            Phase::Active(c) => {
                let k = c.specialist_index().expect("ACTIVE holds a specialist");
                if self.n_minus[k] >= eta.d_exit && self.m >= eta.d_occ { Phase::Post } else { self.phase }
            }
            Phase::Pre | Phase::Post => {
                // Highest current p_k among the eligible; ties go to the lower index.
                let mut best: Option<(usize, f32)> = None;
                for (k, &n) in self.n_plus.iter().enumerate() {
                    if n >= eta.d_enter {
                        let p = posterior[k + 1];
                        if best.is_none_or(|(_, bp)| p > bp) {
                            best = Some((k, p));
                        }
                    }
                }
                match best {
                    Some((k, _)) => {
                        self.m = 0;
                        Phase::Active(ControllerId::specialist(k))
                    }
                    None => self.phase,
                }
            }
        };
        self.phase
    }

    /// Binary convenience: p is the specialist probability, the posterior is [1 − p, p].
    pub fn decide_binary(&mut self, p: f32) -> Phase {
        self.decide(&[1.0 - p, p])
    }

    /// Validate an external posterior: length M + 1, every value finite and in [0, 1].
    pub fn check_posterior(&self, posterior: &[f32]) -> Result<(), ConfigError> {
        if posterior.len() != self.n_plus.len() + 1 {
            return Err(ConfigError::Posterior {
                message: format!(
                    "posterior has {} values, the controller bank has {} controllers",
                    posterior.len(),
                    self.n_plus.len() + 1
                ),
            });
        }
        if let Some((i, p)) =
            posterior.iter().enumerate().find(|(_, p)| !p.is_finite() || !(0.0..=1.0).contains(*p))
        {
            return Err(ConfigError::Posterior {
                message: format!("posterior value {i} = {p} is not a probability in [0, 1]"),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn eta(tau_enter: f32, tau_exit: f32, d_enter: u32, d_exit: u32, d_occ: u32) -> StabilizerParams {
        StabilizerParams { tau_enter, tau_exit, d_enter, d_exit, d_occ }
    }

    fn run(params: StabilizerParams, ps: &[f32]) -> String {
        let mut s = Stabilizer::new(params, 1).unwrap();
        ps.iter()
            .map(|&p| match s.decide_binary(p) {
                Phase::Pre => '-',
                Phase::Active(_) => 'A',
                Phase::Post => '+',
            })
            .collect()
    }

    #[test]
    fn dwell_delays_entry_and_exit() {
        let e = eta(0.7, 0.3, 2, 3, 0);
        //            p:   .8   .9   .5   .2   .2   .2   .9   .9
        assert_eq!(run(e, &[0.8, 0.9, 0.5, 0.2, 0.2, 0.2, 0.9, 0.9]), "-AAAA++A");
    }

    #[test]
    fn hysteresis_holds_between_thresholds() {
        let e = eta(0.7, 0.3, 1, 1, 0);
        assert_eq!(run(e, &[0.5, 0.7, 0.5, 0.31, 0.29, 0.5, 0.69]), "-AAA+++");
    }

    #[test]
    fn occupancy_minimum_only_delays_exit() {
        let e = eta(0.5, 0.5, 1, 1, 3);
        // Entry at decision 0 (m = 0); exit allowed from m = 3 on.
        assert_eq!(run(e, &[0.9, 0.1, 0.1, 0.1, 0.1]), "AAA++");
        // Re-entry from POST is immediate even though occupancy would not be satisfied.
        assert_eq!(run(e, &[0.9, 0.1, 0.1, 0.1, 0.9]), "AAA+A");
    }

    #[test]
    fn counters_are_not_reset_by_transitions() {
        // d_exit = 2: after entering on a high p, two lows exit; the lows before entry do not count because the
        // high in between broke the run.
        let e = eta(0.5, 0.5, 1, 2, 0);
        assert_eq!(run(e, &[0.1, 0.9, 0.1, 0.1]), "-AA+");
    }

    #[test]
    fn nan_counts_as_below_exit() {
        let e = eta(0.5, 0.5, 1, 1, 0);
        assert_eq!(run(e, &[f32::NAN, 0.9, f32::NAN]), "-A+");
    }

    #[test]
    fn multi_picks_highest_eligible_and_never_switches_directly() {
        let mut s = Stabilizer::new(eta(0.5, 0.3, 1, 1, 0), 2).unwrap();
        assert_eq!(s.decide(&[0.0, 0.6, 0.7]), Phase::Active(ControllerId(2)));
        // π1 is now more likely but π2 holds until its own exit guard fires …
        assert_eq!(s.decide(&[0.0, 0.8, 0.35]), Phase::Active(ControllerId(2)));
        // … and exit goes to POST first, never straight to π1.
        assert_eq!(s.decide(&[0.0, 0.9, 0.1]), Phase::Post);
        assert_eq!(s.decide(&[0.0, 0.9, 0.1]), Phase::Active(ControllerId(1)));
    }

    #[test]
    fn multi_ties_go_to_lower_index() {
        let mut s = Stabilizer::new(eta(0.5, 0.3, 1, 1, 0), 2).unwrap();
        assert_eq!(s.decide(&[0.0, 0.5, 0.5]), Phase::Active(ControllerId(1)));
    }

    #[test]
    fn validation_names_the_field() {
        assert!(eta(0.3, 0.5, 1, 1, 0).validate().unwrap_err().field() == "tau_exit");
        assert!(eta(1.5, 0.5, 1, 1, 0).validate().unwrap_err().field() == "tau_enter");
        assert!(eta(0.5, 0.5, 0, 1, 0).validate().unwrap_err().field() == "d_enter");
        assert!(eta(0.5, 0.5, 1, 0, 0).validate().unwrap_err().field() == "d_exit");
        assert!(eta(f32::NAN, 0.5, 1, 1, 0).validate().is_err());
    }
}
