//! Causal latent windows Z_t (DESIGN §4 "Latent window").
//!
//! Z_t = [z_{t-(W-1)Δ}, …, z_t], oldest first, Δ in control steps and a multiple of Δ_r, so every member of the
//! window is itself a router-decision latent. Before enough history exists the oldest available latent (the
//! episode's first decision) is repeated — the same rule core's `LatentWindow` applies at deployment, so the
//! selector is fitted on exactly the inputs it will see.

use super::{RouterError, router_bail};
use routerlt_core::{validate_window, window_source_steps};
use serde::{Deserialize, Serialize};

/// W, Δ and Δ_r.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct WindowSpec {
    /// W: number of latents in the window (paper: 2).
    pub w: usize,
    /// Δ: stride between window members, in control steps (paper: 0.5 s = 10 steps at 20 Hz).
    pub stride: usize,
    /// Δ_r: router query interval in control steps (`t mod Δ_r == 0` is a decision).
    pub delta_r: usize,
}

impl WindowSpec {
    /// Check W ≥ 1, Δ_r ≥ 1, Δ ≥ 1 and Δ a multiple of Δ_r (DESIGN §4: a config error otherwise), with core's
    /// rule so a spec the runtime would reject is rejected here too.
    pub fn validate(&self) -> Result<(), RouterError> {
        validate_window(self.w, self.stride, self.delta_r)
            .map_err(|e| RouterError::Invalid(format!("window spec: {}", e.message())))
    }

    /// Δ / Δ_r: the stride counted in decisions.
    pub fn stride_decisions(&self) -> usize {
        self.stride / self.delta_r
    }

    /// Whether control step `t` is a router decision.
    pub fn is_decision(&self, t: u64) -> bool {
        t.is_multiple_of(self.delta_r as u64)
    }

    /// Write the windows of one episode: `latents` holds the decision latents z_0, z_{Δ_r}, z_{2Δ_r}, … (`n · d_z`
    /// values, in decision order); `out` receives `n · W · d_z` values, the window of decision j at
    /// `j · W · d_z`, oldest member first.
    pub fn episode_windows(&self, latents: &[f32], d_z: usize, out: &mut Vec<f32>) -> Result<(), RouterError> {
        self.validate()?;
        if d_z == 0 || !latents.len().is_multiple_of(d_z) {
            router_bail!("latent buffer of {} values is not a whole number of d_z = {d_z} latents", latents.len());
        }
        let n = latents.len() / d_z;
        out.reserve(n * self.w * d_z);
        for j in 0..n {
            // core's own step arithmetic, mapped back to decision indices (every source step is a decision
            // because Δ is a multiple of Δ_r).
            for step in window_source_steps(j * self.delta_r, self.w, self.stride) {
                let src = step / self.delta_r;
                out.extend_from_slice(&latents[src * d_z..(src + 1) * d_z]);
            }
        }
        Ok(())
    }
}

impl Default for WindowSpec {
    /// W = 2, Δ = 10 steps (0.5 s at 20 Hz), Δ_r = 5.
    fn default() -> Self {
        Self { w: 2, stride: 10, delta_r: 5 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_repeats_oldest_then_slides() {
        let spec = WindowSpec { w: 3, stride: 4, delta_r: 2 };
        // decisions at t = 0, 2, 4, 6, 8 → latent value = decision index
        let z: Vec<f32> = (0..5).map(|i| i as f32).collect();
        let mut out = Vec::new();
        spec.episode_windows(&z, 1, &mut out).unwrap();
        // stride 4 steps = 2 decisions: window j = [j-4, j-2, j] clamped at 0
        assert_eq!(out, vec![0., 0., 0., 0., 0., 1., 0., 0., 2., 0., 1., 3., 0., 2., 4.]);
    }

    #[test]
    fn windows_equal_core_latent_window_at_every_decision() {
        let spec = WindowSpec { w: 3, stride: 10, delta_r: 5 };
        let d_z = 2;
        let z: Vec<f32> = (0..2 * 9).map(|i| (i as f32).sin()).collect();
        let mut out = Vec::new();
        spec.episode_windows(&z, d_z, &mut out).unwrap();
        let mut lw = routerlt_core::LatentWindow::new(spec.w, spec.stride, spec.delta_r, d_z).unwrap();
        for (j, zj) in z.chunks_exact(d_z).enumerate() {
            lw.push(zj);
            assert_eq!(lw.as_slice(), &out[j * 3 * d_z..(j + 1) * 3 * d_z], "decision {j}");
        }
    }

    #[test]
    fn stride_not_multiple_of_delta_r_is_rejected() {
        let spec = WindowSpec { w: 2, stride: 5, delta_r: 2 };
        let err = spec.validate().unwrap_err();
        assert!(err.to_string().contains("multiple"), "{err}");
    }

    #[test]
    fn ragged_latents_are_rejected() {
        let spec = WindowSpec::default();
        assert!(spec.episode_windows(&[0.0; 5], 2, &mut Vec::new()).is_err());
    }
}
