//! Input standardization of f_φ: per-dimension mean and standard deviation of the training split's single
//! latents (paper §III: "fitted on the training split over single latents and stored with the weights").
//!
//! Fitting on single latents rather than windows keeps every window position on the same scale, which the tied
//! projection requires.

use super::{RouterError, router_bail};
use serde::{Deserialize, Serialize};

/// Below this a dimension is treated as constant: it is centred but not scaled, so it cannot blow up.
const MIN_STD: f64 = 1e-6;

/// μ and σ per latent dimension.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Standardization {
    /// μ, d_z values.
    pub mean: Vec<f32>,
    /// σ, d_z values (constant dimensions stored as 1).
    pub std: Vec<f32>,
}

impl Standardization {
    /// The identity transform for d_z dimensions.
    pub fn identity(d_z: usize) -> Self {
        Self { mean: vec![0.0; d_z], std: vec![1.0; d_z] }
    }

    /// Fit on `latents` (`n · d_z` values, one latent per row). Accumulates in f64, population σ.
    pub fn fit(latents: &[f32], d_z: usize) -> Result<Self, RouterError> {
        if d_z == 0 || latents.is_empty() || !latents.len().is_multiple_of(d_z) {
            router_bail!(
                "cannot fit standardization: {} values is not a non-empty set of d_z = {d_z} latents",
                latents.len()
            );
        }
        if let Some(i) = latents.iter().position(|v| !v.is_finite()) {
            router_bail!("cannot fit standardization: latent {} dimension {} is not finite", i / d_z, i % d_z);
        }
        let n = (latents.len() / d_z) as f64;
        let mut sum = vec![0.0f64; d_z];
        for row in latents.chunks_exact(d_z) {
            for (s, v) in sum.iter_mut().zip(row) {
                *s += *v as f64;
            }
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let mut sq = vec![0.0f64; d_z];
        for row in latents.chunks_exact(d_z) {
            for ((s, v), m) in sq.iter_mut().zip(row).zip(&mean) {
                let d = *v as f64 - m;
                *s += d * d;
            }
        }
        let std = sq.iter().map(|s| (s / n).sqrt()).map(|s| if s < MIN_STD { 1.0 } else { s as f32 }).collect();
        Ok(Self { mean: mean.iter().map(|m| *m as f32).collect(), std })
    }

    /// d_z.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Check shapes and values (used when loading a checkpoint).
    pub fn validate(&self, d_z: usize) -> Result<(), RouterError> {
        if self.mean.len() != d_z || self.std.len() != d_z {
            router_bail!(
                "standardization has {} means and {} stds, expected d_z = {d_z} of each",
                self.mean.len(),
                self.std.len()
            );
        }
        if self.mean.iter().any(|m| !m.is_finite()) || self.std.iter().any(|s| !s.is_finite() || *s <= 0.0) {
            router_bail!("standardization holds a non-finite mean or a non-positive std");
        }
        Ok(())
    }

    /// (z − μ) / σ in place, for a buffer of whole latents (a window is W latents back to back).
    pub fn apply(&self, values: &mut [f32]) {
        let d = self.dim();
        for row in values.chunks_exact_mut(d) {
            for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
                *v = (*v - m) / s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fitted_transform_has_zero_mean_unit_std() {
        let z = [1.0, 10.0, 3.0, 10.0, 5.0, 10.0];
        let s = Standardization::fit(&z, 2).unwrap();
        assert_eq!(s.mean, vec![3.0, 10.0]);
        assert!((s.std[0] - (8.0f32 / 3.0).sqrt()).abs() < 1e-6);
        assert_eq!(s.std[1], 1.0, "a constant dimension is centred, not scaled");
        let mut w = z.to_vec();
        s.apply(&mut w);
        assert!((w[0] + w[2] + w[4]).abs() < 1e-6);
        assert_eq!(w[1], 0.0);
    }

    #[test]
    fn non_finite_latent_is_named() {
        let err = Standardization::fit(&[0.0, f32::NAN], 1).unwrap_err();
        assert!(err.to_string().contains("latent 1"), "{err}");
    }
}
