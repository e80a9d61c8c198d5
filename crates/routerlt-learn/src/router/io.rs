//! The router checkpoint: `RUN/router/{model.safetensors, config.json}` through [`crate::checkpoint`], with the
//! fitting reports (`metrics.json`, `val_predictions.jsonl`) written in the same atomic folder write so weights,
//! η* and the numbers that selected them can never come from different fits.
//!
//! Tensors: `proj.weight` `[d_z, hidden]`, `proj.bias`, `head.weight` `[W·hidden, outputs]`, `head.bias` (the
//! burn module paths of [`super::SelectorNet`]) and `standardization.mean` / `standardization.std` `[d_z]` — the
//! statistics live with the weights; `config.json` repeats them for readers without a safetensors parser and
//! loading requires the two copies to agree.

use super::{LearnedSelector, RouterError, SelectorWeights, Standardization, WindowSpec, router_bail};
use crate::checkpoint::{self, NamedTensors};
use routerlt_core::StabilizerParams;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `kind` of the checkpoint envelope.
pub const ROUTER_KIND: &str = "router";

/// `config.json` of a router checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterConfig {
    /// W.
    pub w: usize,
    /// Δ in control steps.
    pub stride: usize,
    /// Δ_r in control steps.
    pub delta_r: usize,
    /// d_z.
    pub d_z: usize,
    /// Width of the shared projection.
    pub hidden: usize,
    /// |𝒞| (2 = binary form).
    pub controllers: usize,
    /// μ, σ fitted on the training split's single latents.
    pub standardization: Standardization,
    /// η* chosen by the grid search.
    pub eta: StabilizerParams,
    /// Names of the critical phases, in specialist order (π_1 first), as collected.
    #[serde(default)]
    pub critical_phases: Vec<String>,
}

impl RouterConfig {
    /// (W, Δ, Δ_r).
    pub fn window(&self) -> WindowSpec {
        WindowSpec { w: self.w, stride: self.stride, delta_r: self.delta_r }
    }
}

fn to_tensors(weights: &SelectorWeights, st: &Standardization) -> Result<NamedTensors, RouterError> {
    let mut t = NamedTensors::new();
    let (d, h, o) = (weights.d_z, weights.hidden, weights.outputs);
    let entries = [
        ("proj.weight", vec![d, h], weights.proj_weight.clone()),
        ("proj.bias", vec![h], weights.proj_bias.clone()),
        ("head.weight", vec![weights.w * h, o], weights.head_weight.clone()),
        ("head.bias", vec![o], weights.head_bias.clone()),
        ("standardization.mean", vec![d], st.mean.clone()),
        ("standardization.std", vec![d], st.std.clone()),
    ];
    for (name, shape, data) in entries {
        if t.insert(name, shape.clone(), data).is_none() {
            router_bail!("tensor {name} does not have shape {shape:?}");
        }
    }
    Ok(t)
}

/// Write `dir` (atomically, replacing a previous router): config, weights and the `extra` report files.
pub fn save_router(
    dir: &Path,
    config: &RouterConfig,
    selector: &LearnedSelector,
    extra: &[(&str, Vec<u8>)],
) -> Result<(), RouterError> {
    let w = selector.weights();
    if w.d_z != config.d_z
        || w.w != config.w
        || w.hidden != config.hidden
        || w.num_controllers() != config.controllers
    {
        router_bail!("router config {config:?} does not describe the selector being saved");
    }
    let tensors = to_tensors(w, selector.standardization())?;
    checkpoint::save(dir, ROUTER_KIND, config, &tensors, extra).map_err(|e| RouterError::Invalid(e.to_string()))
}

/// Read `dir`: the config, and the deploy-time selector with every tensor's name and shape checked.
pub fn load_router(dir: &Path) -> Result<(RouterConfig, LearnedSelector), RouterError> {
    let ckpt =
        checkpoint::load::<RouterConfig>(dir, ROUTER_KIND).map_err(|e| RouterError::Invalid(e.to_string()))?;
    let cfg = ckpt.config;
    let file = ckpt.weights_path.display();
    cfg.window()
        .validate()
        .map_err(|e| RouterError::Invalid(format!("{}: {e}", dir.join("config.json").display())))?;
    eta_ok(&cfg.eta).map_err(|e| RouterError::Invalid(format!("{}: {e}", dir.join("config.json").display())))?;
    let outputs = if cfg.controllers == 2 { 1 } else { cfg.controllers };
    let mut tensors = ckpt.tensors;
    let mut take = |name: &str, shape: Vec<usize>| -> Result<Vec<f32>, RouterError> {
        match tensors.remove(name) {
            None => router_bail!("{file}: tensor {name} is missing"),
            Some(t) if t.shape != shape => {
                router_bail!("{file}: tensor {name} has shape {:?}, the config needs {shape:?}", t.shape)
            }
            Some(t) => Ok(t.data),
        }
    };
    let (d, h) = (cfg.d_z, cfg.hidden);
    let weights = SelectorWeights {
        d_z: d,
        w: cfg.w,
        hidden: h,
        outputs,
        proj_weight: take("proj.weight", vec![d, h])?,
        proj_bias: take("proj.bias", vec![h])?,
        head_weight: take("head.weight", vec![cfg.w * h, outputs])?,
        head_bias: take("head.bias", vec![outputs])?,
    };
    let st = Standardization {
        mean: take("standardization.mean", vec![d])?,
        std: take("standardization.std", vec![d])?,
    };
    if let Some(extra) = tensors.names().next() {
        router_bail!("{file}: unexpected tensor {extra}");
    }
    if st != cfg.standardization {
        router_bail!("{file}: the standardization tensors disagree with config.json's standardization");
    }
    let selector = LearnedSelector::new(weights, st).map_err(|e| RouterError::Invalid(format!("{file}: {e}")))?;
    Ok((cfg, selector))
}

fn eta_ok(eta: &StabilizerParams) -> Result<(), RouterError> {
    eta.validate().map_err(|e| RouterError::Invalid(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::router::SelectorNet;
    use rand::SeedableRng;

    fn fixture() -> (RouterConfig, LearnedSelector) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let w = SelectorNet::init(3, 2, 4, 1, &mut rng);
        let st = Standardization { mean: vec![0.1, 0.2, 0.3], std: vec![1.0, 2.0, 3.0] };
        let cfg = RouterConfig {
            w: 2,
            stride: 10,
            delta_r: 5,
            d_z: 3,
            hidden: 4,
            controllers: 2,
            standardization: st.clone(),
            eta: StabilizerParams::default(),
            critical_phases: vec!["pickup".into()],
        };
        (cfg, LearnedSelector::new(w, st).unwrap())
    }

    #[test]
    fn round_trip_preserves_forward() {
        let dir = tempfile::tempdir().unwrap();
        let (cfg, mut sel) = fixture();
        let path = dir.path().join("router");
        save_router(&path, &cfg, &sel, &[("metrics.json", b"{}".to_vec())]).unwrap();
        let (cfg2, mut sel2) = load_router(&path).unwrap();
        assert_eq!(cfg, cfg2);
        let x = [0.5, -1.0, 2.0, 0.0, 0.3, -0.7];
        assert_eq!(sel.logits(&x), sel2.logits(&x));
        assert!(path.join("metrics.json").exists());
    }

    #[test]
    fn shape_mismatch_names_file_and_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let (mut cfg, sel) = fixture();
        let path = dir.path().join("router");
        save_router(&path, &cfg, &sel, &[]).unwrap();
        // Rewrite the config with a different hidden width: the weights no longer fit.
        cfg.hidden = 5;
        let env = serde_json::json!({"kind": "router", "format_version": 1, "config": cfg});
        std::fs::write(path.join("config.json"), serde_json::to_vec(&env).unwrap()).unwrap();
        let err = load_router(&path).unwrap_err().to_string();
        assert!(err.contains("model.safetensors") && err.contains("proj.weight"), "{err}");
    }
}
