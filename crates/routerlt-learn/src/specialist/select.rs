//! Critic re-ranking of the deployed chunk (beyond the paper; `SpecialistConfig::select_candidates`).
//!
//! The actor ends training held close to its reference by λ_ref (BENCHMARKS §1.3: ‖μ − ã‖² / (C·d_a) stays at
//! 0.002–0.004), so whatever the critics learned about which *nearby* chunk succeeds only reaches the executed
//! action through a small gradient step. Re-ranking uses it directly: of a fixed set of candidates — the actor's
//! mean μ, the reference ã, and μ + σ·ε_j — the chunk executed is the one with the highest min(Q_1, Q_2). The
//! perturbations are the exploration noise the critics were trained on (σ = `action_std`, or `action_std_dims` per component), so every candidate is
//! an action of the kind the replay buffer holds, and the pessimistic min of the twins is what the TD target
//! itself trusts. The ε_j are drawn once from the specialist's seed, so the choice is a pure function of
//! (s, ã): the same episode replays bitwise on any worker.

use super::config::SpecialistConfig;
use super::nets::TwinCritic;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Salt of the perturbations' RNG (so they are not the weight initialisation's stream).
const SALT: u64 = 0x5e1e_c7ed_c4a1_0002;

/// The fixed candidate perturbations of one specialist.
#[derive(Clone, Debug, PartialEq)]
pub struct CriticSelect {
    /// Candidates scored per decision (μ, ã and `n − 2` perturbations).
    n: usize,
    /// `(n − 2) × C·d_a` standard-normal draws.
    eps: Vec<f32>,
    /// σ per chunk element (the exploration noise of its component).
    sigma: Vec<f32>,
    dc: usize,
}

impl CriticSelect {
    /// The selector of `cfg`, `None` when re-ranking is off (`select_candidates` 0).
    pub fn of(cfg: &SpecialistConfig) -> Option<Self> {
        let n = cfg.select_candidates;
        if n == 0 {
            return None;
        }
        let dc = cfg.chunk_dim();
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ SALT);
        let eps = (0..n.saturating_sub(2) * dc).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
        let sigma = (0..dc).map(|i| cfg.exploration_std(i % cfg.action_dim)).collect();
        Some(Self { n, eps, sigma, dc })
    }

    /// The candidates, row-major `n × C·d_a`, normalised units: μ, ã (clamped to [−1, 1]), then μ + σ·ε_j
    /// clamped.
    pub fn candidates(&self, mu: &[f32], reference: &[f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.n * self.dc);
        out.extend_from_slice(mu);
        out.extend(reference.iter().map(|v| v.clamp(-1.0, 1.0)));
        for e in self.eps.chunks(self.dc) {
            out.extend(mu.iter().zip(e).zip(&self.sigma).map(|((m, e), s)| (m + s * e).clamp(-1.0, 1.0)));
        }
        out
    }

    /// The chosen chunk (normalised units) for state `state`: the candidate with the largest min(Q_1, Q_2)
    /// (ties: the earlier, so μ wins a tie). `reference` is ã in normalised units.
    pub fn choose(
        &self,
        critic: &TwinCritic,
        device: &Device,
        state: &[f32],
        mu: &[f32],
        reference: &[f32],
    ) -> Vec<f32> {
        let cands = self.candidates(mu, reference);
        let ds = state.len();
        let states: Vec<f32> = (0..self.n).flat_map(|_| state.iter().copied()).collect();
        let s = Tensor::<2>::from_data(TensorData::new(states, [self.n, ds]), device);
        let a = Tensor::<2>::from_data(TensorData::new(cands.clone(), [self.n, self.dc]), device);
        let (q1, q2) = critic.forward(s, a);
        let q = q1.min_pair(q2).into_data().try_to_vec::<f32>().unwrap_or_default();
        let best = best_index(&q);
        cands[best * self.dc..(best + 1) * self.dc].to_vec()
    }
}

/// Index of the largest finite value (ties: the first; none finite: 0, the actor's mean).
pub fn best_index(q: &[f32]) -> usize {
    let mut best = 0;
    let mut top = f32::NEG_INFINITY;
    for (i, &v) in q.iter().enumerate() {
        if v.is_finite() && v > top {
            top = v;
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::default_device;

    fn cfg(n: usize) -> SpecialistConfig {
        let mut c = SpecialistConfig::new(3, 2, 2, vec![-1.0, -2.0], vec![1.0, 2.0]);
        c.actor_hidden = vec![8];
        c.critic_hidden = vec![8];
        c.select_candidates = n;
        c
    }

    #[test]
    fn off_means_no_selector_and_the_candidates_are_mean_reference_then_fixed_perturbations() {
        assert!(CriticSelect::of(&cfg(0)).is_none());
        let s = CriticSelect::of(&cfg(5)).unwrap();
        let mu = [0.1, -0.2, 0.3, 0.95];
        let c = s.candidates(&mu, &[2.0, 0.0, 0.0, -3.0]);
        assert_eq!(c.len(), 5 * 4);
        assert_eq!(&c[..4], &mu);
        assert_eq!(&c[4..8], &[1.0, 0.0, 0.0, -1.0], "the reference is clamped into the action box");
        assert!(c.iter().all(|v| (-1.0..=1.0).contains(v)));
        // Perturbations are σ-sized around μ and the same for every selector of this config.
        let d: f32 = c[8..].iter().zip(mu.iter().cycle()).map(|(a, m)| (a - m).abs()).sum::<f32>() / 12.0;
        assert!(d > 0.0 && d < 0.5, "{d}");
        assert_eq!(CriticSelect::of(&cfg(5)).unwrap(), s);
        let mut other = cfg(5);
        other.seed = 9;
        assert_ne!(CriticSelect::of(&other).unwrap(), s, "the perturbations come from the specialist's seed");
    }

    #[test]
    fn the_best_index_is_the_first_largest_finite_value() {
        assert_eq!(best_index(&[0.1, 0.5, 0.5, 0.2]), 1);
        assert_eq!(best_index(&[f32::NAN, 0.3, f32::INFINITY]), 1);
        assert_eq!(best_index(&[f32::NAN]), 0);
        assert_eq!(best_index(&[0.2, 0.2]), 0, "a tie keeps the actor's mean");
    }

    #[test]
    fn the_chosen_chunk_is_the_candidate_the_pessimistic_critic_scores_highest() {
        let c = cfg(6);
        let critic = TwinCritic::new(&c, &mut ChaCha8Rng::seed_from_u64(3), &default_device());
        let s = CriticSelect::of(&c).unwrap();
        let (state, mu, r) = ([0.1, 0.2, 0.3, 0.0, 1.0], [0.1, 0.2, -0.1, 0.4], [0.0, 0.1, 0.0, 0.3]);
        let chosen = s.choose(&critic, &default_device(), &state, &mu, &r);
        let cands = s.candidates(&mu, &r);
        let score = |a: &[f32]| {
            let st = Tensor::<2>::from_data(TensorData::new(state.to_vec(), [1, 5]), &default_device());
            let at = Tensor::<2>::from_data(TensorData::new(a.to_vec(), [1, 4]), &default_device());
            let (q1, q2) = critic.forward(st, at);
            q1.min_pair(q2).into_data().try_to_vec::<f32>().unwrap()[0]
        };
        let best = cands.chunks(4).map(score).fold(f32::NEG_INFINITY, f32::max);
        assert!(cands.chunks(4).any(|a| a == chosen.as_slice()));
        assert!((score(&chosen) - best).abs() < 1e-6, "{} vs {best}", score(&chosen));
    }
}
