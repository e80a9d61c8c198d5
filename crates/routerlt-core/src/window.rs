//! The causal latent window Z_t = [z_{t-(W-1)Δ}; …; z_{t-Δ}; z_t], oldest first.
//!
//! Latents arrive at router decisions (every Δ_r control steps), so Δ must be a multiple of Δ_r. Before enough
//! history exists the oldest available latent (the episode's first) is repeated.

use crate::ConfigError;

/// [`ConfigError::Window`] naming `field`.
fn invalid(field: &'static str, message: String) -> ConfigError {
    ConfigError::Window { field, message }
}

/// Largest W: every routing sample holds W·d_z values, so a W of 10⁵ (a typo) would fill the memory of any
/// machine before the first epoch (the paper uses 2).
pub const MAX_WINDOW: usize = 256;

/// Check (W, Δ, Δ_r): W ≥ 1, Δ_r ≥ 1, Δ a positive multiple of Δ_r.
pub fn validate_window(w: usize, stride: usize, delta_r: usize) -> Result<(), ConfigError> {
    if w == 0 {
        return Err(invalid("window", "W must be at least 1".into()));
    }
    if w > MAX_WINDOW {
        return Err(invalid("window", format!("W = {w} exceeds the supported maximum {MAX_WINDOW}")));
    }
    if delta_r == 0 {
        return Err(invalid("delta_r", "delta_r must be at least 1".into()));
    }
    if stride == 0 || !stride.is_multiple_of(delta_r) {
        return Err(invalid("stride", format!("stride {stride} must be a positive multiple of delta_r {delta_r}")));
    }
    Ok(())
}

/// The control steps whose latents form Z_t, oldest first (with repeat-oldest padding). `t` must be a decision
/// step (a multiple of Δ_r). Router fitting builds its training windows with this, so training and deployment see
/// the same windows.
pub fn window_source_steps(t: usize, w: usize, stride: usize) -> impl Iterator<Item = usize> {
    (0..w).map(move |j| t.saturating_sub((w - 1 - j) * stride))
}

/// Ring buffer of the last decision latents, producing Z_t without allocation.
#[derive(Clone, Debug)]
pub struct LatentWindow {
    w: usize,
    /// Δ / Δ_r: window stride in decisions.
    stride_decisions: usize,
    d_z: usize,
    /// Capacity in latents: (W − 1)·Δ/Δ_r + 1.
    cap: usize,
    ring: Vec<f32>,
    /// Decisions pushed this episode.
    pushed: usize,
    out: Vec<f32>,
}

impl LatentWindow {
    /// W latents of dimension d_z, stride Δ control steps, decisions every Δ_r steps.
    pub fn new(w: usize, stride: usize, delta_r: usize, d_z: usize) -> Result<Self, ConfigError> {
        validate_window(w, stride, delta_r)?;
        if d_z == 0 {
            return Err(invalid("d_z", "d_z must be at least 1".into()));
        }
        let stride_decisions = stride / delta_r;
        let cap = (w - 1) * stride_decisions + 1;
        Ok(Self { w, stride_decisions, d_z, cap, ring: vec![0.0; cap * d_z], pushed: 0, out: vec![0.0; w * d_z] })
    }

    /// W.
    pub fn w(&self) -> usize {
        self.w
    }

    /// d_z.
    pub fn d_z(&self) -> usize {
        self.d_z
    }

    /// Forget the history (start of an episode).
    pub fn reset(&mut self) {
        self.pushed = 0;
    }

    /// Add the latent of the current decision and rebuild Z_t.
    ///
    /// # Panics
    /// If `z.len() != d_z`.
    pub fn push(&mut self, z: &[f32]) {
        assert_eq!(z.len(), self.d_z, "latent has the wrong dimension");
        let slot = self.pushed % self.cap;
        self.ring[slot * self.d_z..(slot + 1) * self.d_z].copy_from_slice(z);
        let i = self.pushed;
        self.pushed += 1;
        for j in 0..self.w {
            let src = i.saturating_sub((self.w - 1 - j) * self.stride_decisions) % self.cap;
            self.out[j * self.d_z..(j + 1) * self.d_z]
                .copy_from_slice(&self.ring[src * self.d_z..(src + 1) * self.d_z]);
        }
    }

    /// Z_t, `W * d_z` values, oldest first. Meaningful after the first push.
    pub fn as_slice(&self) -> &[f32] {
        &self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stride_must_be_multiple_of_delta_r() {
        assert!(LatentWindow::new(2, 10, 5, 1).is_ok());
        assert!(LatentWindow::new(2, 7, 5, 1).unwrap_err().message().contains("multiple"));
        assert!(LatentWindow::new(0, 10, 5, 1).is_err());
    }

    #[test]
    fn repeats_oldest_then_slides() {
        // W = 3, Δ = 2 steps, Δ_r = 1: Z_t = [z_{t-4}, z_{t-2}, z_t].
        let mut win = LatentWindow::new(3, 2, 1, 1).unwrap();
        let mut seen = Vec::new();
        for t in 0..7 {
            win.push(&[t as f32]);
            seen.push(win.as_slice().to_vec());
        }
        assert_eq!(seen[0], vec![0.0, 0.0, 0.0]);
        assert_eq!(seen[1], vec![0.0, 0.0, 1.0]);
        assert_eq!(seen[3], vec![0.0, 1.0, 3.0]);
        assert_eq!(seen[6], vec![2.0, 4.0, 6.0]);
        for (t, w) in seen.iter().enumerate() {
            let expect: Vec<f32> = window_source_steps(t, 3, 2).map(|s| s as f32).collect();
            assert_eq!(w, &expect);
        }
    }

    #[test]
    fn decision_stride_with_delta_r() {
        // W = 2, Δ = 10 steps, Δ_r = 5: decisions at t = 0, 5, 10, …; Z_t = [z_{t-10}, z_t].
        let mut win = LatentWindow::new(2, 10, 5, 1).unwrap();
        for t in (0..=20).step_by(5) {
            win.push(&[t as f32]);
        }
        assert_eq!(win.as_slice(), &[10.0, 20.0]);
    }
}
