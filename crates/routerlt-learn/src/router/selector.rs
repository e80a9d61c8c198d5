//! The deploy-time phase selector: f_φ as plain f32 loops, implementing [`routerlt_core::PhaseSelector`].
//!
//! The burn module ([`super::net::SelectorNet`]) is what training differentiates; this is what the runtime
//! calls at every router decision. At batch 1 a framework dispatch costs more than the ~8 k multiply-adds of
//! the model, so the deploy path is framework-free. The input standardization is folded into the projection
//! when the selector is built (W' = W / σ, b' = b − (μ / σ)·W) so a forward touches each input once; the
//! stored checkpoint keeps μ and σ unfolded.

use super::{RouterError, Standardization, router_bail};
use routerlt_core::{PhaseSelector, SelectorInput};

/// The parameters φ of f_φ, laid out as burn's row-major `Linear` keeps them (`[d_in, d_out]`).
#[derive(Clone, Debug, PartialEq)]
pub struct SelectorWeights {
    /// d_z.
    pub d_z: usize,
    /// W.
    pub w: usize,
    /// Width of the shared projection (paper: 64).
    pub hidden: usize,
    /// Number of logits: 1 (binary form, Eq. router) or |𝒞| (multi-controller softmax).
    pub outputs: usize,
    /// Shared projection weight, `[d_z, hidden]`.
    pub proj_weight: Vec<f32>,
    /// Shared projection bias, `[hidden]`.
    pub proj_bias: Vec<f32>,
    /// Head weight over the concatenated projections, `[W · hidden, outputs]`.
    pub head_weight: Vec<f32>,
    /// Head bias, `[outputs]`.
    pub head_bias: Vec<f32>,
}

impl SelectorWeights {
    /// Check every buffer against the declared shape and that all values are finite.
    pub fn validate(&self) -> Result<(), RouterError> {
        if self.d_z == 0 || self.w == 0 || self.hidden == 0 || self.outputs == 0 {
            router_bail!(
                "selector shape d_z = {}, W = {}, hidden = {}, outputs = {} has a zero dimension",
                self.d_z,
                self.w,
                self.hidden,
                self.outputs
            );
        }
        if self.outputs == 2 {
            router_bail!("a two-controller selector uses the binary form (one logit), not a 2-way softmax");
        }
        let checks = [
            ("proj.weight", self.proj_weight.len(), self.d_z * self.hidden),
            ("proj.bias", self.proj_bias.len(), self.hidden),
            ("head.weight", self.head_weight.len(), self.w * self.hidden * self.outputs),
            ("head.bias", self.head_bias.len(), self.outputs),
        ];
        for (name, got, want) in checks {
            if got != want {
                router_bail!("tensor {name} has {got} values, the selector shape needs {want}");
            }
        }
        for (name, v) in [
            ("proj.weight", &self.proj_weight),
            ("proj.bias", &self.proj_bias),
            ("head.weight", &self.head_weight),
            ("head.bias", &self.head_bias),
        ] {
            if v.iter().any(|x| !x.is_finite()) {
                router_bail!("tensor {name} holds a non-finite value");
            }
        }
        Ok(())
    }

    /// |𝒞|: 2 for the binary form, `outputs` otherwise.
    pub fn num_controllers(&self) -> usize {
        if self.outputs == 1 { 2 } else { self.outputs }
    }
}

/// f_φ ready to run: weights with the standardization folded in, plus scratch space so a forward allocates
/// nothing.
#[derive(Clone, Debug)]
pub struct LearnedSelector {
    weights: SelectorWeights,
    standardization: Standardization,
    /// `[d_z, hidden]`: W / σ (per input row).
    folded_weight: Vec<f32>,
    /// `[hidden]`: b − Σ_i (μ_i / σ_i) W_i.
    folded_bias: Vec<f32>,
    hidden_buf: Vec<f32>,
    logits: Vec<f32>,
}

impl LearnedSelector {
    /// Build from φ and the training-split standardization.
    pub fn new(weights: SelectorWeights, standardization: Standardization) -> Result<Self, RouterError> {
        weights.validate()?;
        standardization.validate(weights.d_z)?;
        let h = weights.hidden;
        let mut folded_weight = weights.proj_weight.clone();
        let mut folded_bias: Vec<f64> = weights.proj_bias.iter().map(|b| *b as f64).collect();
        for i in 0..weights.d_z {
            let (m, s) = (standardization.mean[i], standardization.std[i]);
            let row = &mut folded_weight[i * h..(i + 1) * h];
            for (j, w) in row.iter_mut().enumerate() {
                folded_bias[j] -= (m as f64 / s as f64) * *w as f64;
                *w /= s;
            }
        }
        Ok(Self {
            hidden_buf: vec![0.0; weights.w * h],
            logits: vec![0.0; weights.outputs],
            folded_weight,
            folded_bias: folded_bias.iter().map(|b| *b as f32).collect(),
            weights,
            standardization,
        })
    }

    /// φ.
    pub fn weights(&self) -> &SelectorWeights {
        &self.weights
    }

    /// The stored standardization (μ, σ).
    pub fn standardization(&self) -> &Standardization {
        &self.standardization
    }

    /// W.
    pub fn window_len(&self) -> usize {
        self.weights.w
    }

    /// d_z.
    pub fn latent_dim(&self) -> usize {
        self.weights.d_z
    }

    /// f_φ(Z_t): the raw logits for a window of `W · d_z` unstandardized latents, oldest first. A window of the
    /// wrong length gives non-finite logits (the runtime counts those as a below-exit decision).
    pub fn logits(&mut self, window: &[f32]) -> &[f32] {
        let (d, h, w) = (self.weights.d_z, self.weights.hidden, self.weights.w);
        if window.len() != w * d {
            self.logits.fill(f32::NAN);
            return &self.logits;
        }
        for (z, hid) in window.chunks_exact(d).zip(self.hidden_buf.chunks_exact_mut(h)) {
            if h == PAPER_HIDDEN {
                project_fixed::<PAPER_HIDDEN>(z, &self.folded_weight, &self.folded_bias, hid);
            } else {
                project(z, &self.folded_weight, &self.folded_bias, hid);
            }
        }
        let o = self.weights.outputs;
        self.logits.copy_from_slice(&self.weights.head_bias);
        for (x, row) in self.hidden_buf.iter().zip(self.weights.head_weight.chunks_exact(o)) {
            for (l, wv) in self.logits.iter_mut().zip(row) {
                *l += x * wv;
            }
        }
        &self.logits
    }

    /// p_t for a window: `[1 − σ(ℓ), σ(ℓ)]` in the binary form, softmax(ℓ) in the multi form.
    pub fn predict(&mut self, window: &[f32], out: &mut [f32]) {
        let binary = self.weights.outputs == 1;
        let logits = self.logits(window);
        if binary {
            let p = sigmoid(logits[0]);
            if let [p0, p1] = out {
                *p0 = 1.0 - p;
                *p1 = p;
            } else {
                out.fill(f32::NAN);
            }
        } else if out.len() == logits.len() {
            softmax_into(logits, out);
        } else {
            out.fill(f32::NAN);
        }
    }
}

impl PhaseSelector for LearnedSelector {
    fn num_controllers(&self) -> usize {
        self.weights.num_controllers()
    }

    /// Reads only the window: z_t is the router's sole input (the observation and privileged info are ignored).
    fn posterior(&mut self, input: &SelectorInput<'_>, out: &mut [f32]) {
        if input.w != self.weights.w || input.d_z != self.weights.d_z {
            out.fill(f32::NAN);
            return;
        }
        self.predict(input.window, out);
    }
}

/// The paper's projection width; the deploy forward has a register-blocked path for it.
const PAPER_HIDDEN: usize = 64;

/// relu(b + zᵀW) for any width. Input-major accumulation: the inner loop is an axpy over contiguous outputs,
/// which vectorizes without reassociating a reduction.
fn project(z: &[f32], weight: &[f32], bias: &[f32], out: &mut [f32]) {
    let h = out.len();
    out.copy_from_slice(bias);
    for (x, row) in z.iter().zip(weight.chunks_exact(h)) {
        for (a, w) in out.iter_mut().zip(row) {
            *a += x * w;
        }
    }
    for a in out.iter_mut() {
        *a = a.max(0.0);
    }
}

/// [`project`] with the width known at compile time: the accumulator is a local array the compiler keeps in
/// vector registers across the whole input loop instead of reloading and storing it for every input.
fn project_fixed<const H: usize>(z: &[f32], weight: &[f32], bias: &[f32], out: &mut [f32]) {
    let mut acc = [0.0f32; H];
    acc.copy_from_slice(&bias[..H]);
    for (x, row) in z.iter().zip(weight.chunks_exact(H)) {
        let row: &[f32; H] = row.try_into().unwrap_or(&[0.0; H]);
        for (a, w) in acc.iter_mut().zip(row) {
            *a += x * w;
        }
    }
    for (o, a) in out.iter_mut().zip(acc) {
        *o = a.max(0.0);
    }
}

/// σ(x), stable for large |x|.
pub fn sigmoid(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// softmax(logits) into `out` (max-shifted).
pub fn softmax_into(logits: &[f32], out: &mut [f32]) {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for (o, l) in out.iter_mut().zip(logits) {
        *o = (l - max).exp();
        sum += *o;
    }
    for o in out.iter_mut() {
        *o /= sum;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(outputs: usize) -> SelectorWeights {
        SelectorWeights {
            d_z: 2,
            w: 2,
            hidden: 2,
            outputs,
            proj_weight: vec![1.0, 0.0, 0.0, 1.0],
            proj_bias: vec![0.0, -1.0],
            head_weight: (0..4 * outputs).map(|i| i as f32 * 0.1 - 0.2).collect(),
            head_bias: vec![0.05; outputs],
        }
    }

    #[test]
    fn forward_matches_hand_computation() {
        let mut s = LearnedSelector::new(tiny(1), Standardization::identity(2)).unwrap();
        // window [z_old = (1, 3), z_now = (-2, 0.5)] → hidden [relu(1), relu(2), relu(-2), relu(-0.5)] = [1, 2, 0, 0]
        let l = s.logits(&[1.0, 3.0, -2.0, 0.5])[0];
        // head weights [-0.2, -0.1, 0.0, 0.1]
        assert!((l - (0.05 - 0.2 - 0.2)).abs() < 1e-6, "{l}");
    }

    #[test]
    fn folded_standardization_equals_explicit() {
        let st = Standardization { mean: vec![0.5, -1.0], std: vec![2.0, 0.25] };
        let mut folded = LearnedSelector::new(tiny(3), st.clone()).unwrap();
        let mut plain = LearnedSelector::new(tiny(3), Standardization::identity(2)).unwrap();
        let raw = [1.0, 3.0, -2.0, 0.5];
        let mut standardized = raw;
        st.apply(&mut standardized);
        let a = folded.logits(&raw).to_vec();
        let b = plain.logits(&standardized).to_vec();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn posterior_sums_to_one_and_bad_window_is_non_finite() {
        let mut s = LearnedSelector::new(tiny(3), Standardization::identity(2)).unwrap();
        let mut p = [0.0; 3];
        s.predict(&[0.1, 0.2, 0.3, 0.4], &mut p);
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        s.predict(&[0.1, 0.2, 0.3], &mut p);
        assert!(p.iter().all(|v| v.is_nan()));
    }

    #[test]
    fn fixed_width_projection_equals_generic() {
        let z: Vec<f32> = (0..5).map(|i| i as f32 * 0.3 - 0.7).collect();
        let w: Vec<f32> = (0..5 * 64).map(|i| ((i * 37) % 11) as f32 * 0.1 - 0.5).collect();
        let b: Vec<f32> = (0..64).map(|i| (i % 3) as f32 * 0.2 - 0.2).collect();
        let (mut x, mut y) = (vec![0.0; 64], vec![0.0; 64]);
        project(&z, &w, &b, &mut x);
        project_fixed::<64>(&z, &w, &b, &mut y);
        assert_eq!(x, y);
    }

    #[test]
    fn two_way_softmax_is_rejected() {
        assert!(LearnedSelector::new(tiny(2), Standardization::identity(2)).is_err());
    }
}
