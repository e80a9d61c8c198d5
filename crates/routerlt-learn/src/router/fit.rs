//! Fitting f_φ (Algorithm 1, "Router fitting" lines 1–3): class-balanced BCE (binary, positive weight
//! (N − N₊)/N₊) or class-balanced CE (multi), Adam, early stopping on validation AUPRC (scikit-learn's average
//! precision from `routerlt_core::metrics`; macro over specialists in the multi case).
//!
//! Decisions (DESIGN §4 leaves them open): class-balanced CE weights class c by N / (|𝒞| · N_c) — the
//! "balanced" weighting, which reduces to the BCE positive weight up to a constant in the binary case — and the
//! weighted loss is normalized by the total weight (as PyTorch's weighted `cross_entropy` does). The BCE is the
//! sample mean (PyTorch's `BCEWithLogitsLoss(pos_weight)`). A class absent from training gets weight 0. The
//! selected epoch is the first one reaching the best validation AUPRC; training stops after `patience` epochs
//! without a strict improvement.

use super::net::SelectorNet;
use super::{LearnedSelector, RouterError, Standardization, router_bail};
use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::{log_sigmoid, log_softmax};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use routerlt_core::metrics::average_precision;
use serde::{Deserialize, Serialize};

/// Binary (one specialist competing with the VLA, one logit) or multi-controller (|𝒞|-way softmax).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SelectorKind {
    /// p_t = σ(f_φ(Z_t)), 𝒞 = {VLA, π_1}.
    Binary,
    /// [p_t]_c = softmax(f_φ(Z_t))_c over |𝒞| ≥ 3 controllers.
    Multi {
        /// |𝒞| = M + 1.
        controllers: usize,
    },
}

impl SelectorKind {
    /// The form used for a bank of |𝒞| controllers: binary for 2, multi for more.
    pub fn for_controllers(controllers: usize) -> Result<Self, RouterError> {
        match controllers {
            0 | 1 => router_bail!("the controller bank needs at least one specialist besides the VLA"),
            2 => Ok(Self::Binary),
            n => Ok(Self::Multi { controllers: n }),
        }
    }

    /// |𝒞|.
    pub fn num_controllers(self) -> usize {
        match self {
            Self::Binary => 2,
            Self::Multi { controllers } => controllers,
        }
    }

    /// Number of logits of f_φ.
    pub fn outputs(self) -> usize {
        match self {
            Self::Binary => 1,
            Self::Multi { controllers } => controllers,
        }
    }
}

/// Optimization settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitConfig {
    /// Width of the shared projection (paper: 64).
    pub hidden: usize,
    /// Maximum epochs.
    pub epochs: usize,
    /// Minibatch size.
    pub batch_size: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Epochs without a strict validation-AUPRC improvement before stopping.
    pub patience: usize,
    /// Seed of the initialization and the minibatch order.
    pub seed: u64,
}

impl Default for FitConfig {
    fn default() -> Self {
        Self { hidden: 64, epochs: 100, batch_size: 256, lr: 1e-3, patience: 15, seed: 0 }
    }
}

/// Decision windows of one split: raw (unstandardized) Z_t and ȳ_t.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WindowedSplit {
    /// d_z.
    pub d_z: usize,
    /// W.
    pub w: usize,
    /// `n · W · d_z` values, window i at `i · W · d_z`, oldest first.
    pub windows: Vec<f32>,
    /// ȳ_t per window: controller index (0 = VLA).
    pub labels: Vec<u8>,
}

impl WindowedSplit {
    /// Number of windows.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// Whether there are no windows.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    fn check(&self, name: &str, d_z: usize, w: usize, controllers: usize) -> Result<(), RouterError> {
        if self.d_z != d_z || self.w != w {
            router_bail!("{name} split has d_z = {}, W = {}; expected d_z = {d_z}, W = {w}", self.d_z, self.w);
        }
        if self.windows.len() != self.labels.len() * w * d_z {
            router_bail!(
                "{name} split: {} values for {} windows of W·d_z = {}",
                self.windows.len(),
                self.len(),
                w * d_z
            );
        }
        if self.is_empty() {
            router_bail!("{name} split has no router decisions");
        }
        if let Some((i, l)) = self.labels.iter().enumerate().find(|(_, l)| **l as usize >= controllers) {
            router_bail!("{name} split: window {i} has label {l}, the bank has {controllers} controllers");
        }
        if let Some(i) = self.windows.iter().position(|v| !v.is_finite()) {
            router_bail!("{name} split: window {} holds a non-finite latent value", i / (w * d_z));
        }
        Ok(())
    }
}

/// One epoch of training.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochStats {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean training loss over the epoch's minibatches.
    pub train_loss: f64,
    /// Validation AUPRC after the epoch (macro over specialists in the multi case).
    pub val_auprc: f64,
}

/// What fitting did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// Every epoch run.
    pub epochs: Vec<EpochStats>,
    /// The selected epoch φ* (1-based).
    pub best_epoch: usize,
    /// Validation AUPRC at φ*.
    pub best_val_auprc: f64,
    /// Whether training stopped before `epochs` because of the patience rule.
    pub stopped_early: bool,
    /// Loss weight of each controller class (binary: `[1, (N − N₊)/N₊]`).
    pub class_weights: Vec<f64>,
    /// Training windows.
    pub train_windows: usize,
    /// Validation windows.
    pub val_windows: usize,
}

/// Validation AUPRC of posteriors (`n · |𝒞|` values) against labels: AP of p_1 (binary) or the macro mean of
/// AP(ȳ = k, p_k) over specialists with at least one validation positive. `None` when no specialist has one.
pub fn val_auprc(posteriors: &[f32], labels: &[u8], controllers: usize) -> Option<f64> {
    let mut aps = Vec::new();
    for k in 1..controllers {
        let y: Vec<bool> = labels.iter().map(|&l| l as usize == k).collect();
        let s: Vec<f32> = posteriors.chunks_exact(controllers).map(|p| p[k]).collect();
        if let Some(ap) = average_precision(&y, &s) {
            aps.push(ap);
        }
    }
    (!aps.is_empty()).then(|| aps.iter().sum::<f64>() / aps.len() as f64)
}

/// Posteriors of `selector` on every window of `split` (`n · |𝒞|` values).
pub fn predict_split(selector: &mut LearnedSelector, split: &WindowedSplit) -> Vec<f32> {
    let c = selector.weights().num_controllers();
    let mut out = vec![0.0; split.len() * c];
    let stride = split.w * split.d_z;
    for (win, p) in split.windows.chunks_exact(stride).zip(out.chunks_exact_mut(c)) {
        selector.predict(win, p);
    }
    out
}

fn nothing_to_learn(split: &'static str, label: &'static str) -> RouterError {
    RouterError::NoDecisionLabelled { split, label, consequence: "the selector has nothing to learn" }
}

fn class_weights(labels: &[u8], kind: SelectorKind) -> Result<Vec<f64>, RouterError> {
    let c = kind.num_controllers();
    let mut counts = vec![0usize; c];
    for &l in labels {
        counts[l as usize] += 1;
    }
    let n = labels.len() as f64;
    match kind {
        SelectorKind::Binary => {
            let pos = counts[1];
            if pos == 0 {
                return Err(nothing_to_learn("training", "π_1"));
            }
            if counts[0] == 0 {
                return Err(nothing_to_learn("training", "VLA"));
            }
            Ok(vec![1.0, (n - pos as f64) / pos as f64])
        }
        SelectorKind::Multi { .. } => {
            if counts[1..].iter().all(|&k| k == 0) {
                return Err(nothing_to_learn("training", "with a specialist"));
            }
            Ok(counts.iter().map(|&k| if k == 0 { 0.0 } else { n / (c as f64 * k as f64) }).collect())
        }
    }
}

/// Fit f_φ on `train`, early-stopped on `val`. `standardization` must be fitted on the training split's
/// single latents ([`Standardization::fit`]); it is applied to both splits and stored in the returned selector.
/// The net trains with autodiff enabled on `device`. `on_epoch` sees every epoch (progress reporting).
pub fn fit_selector(
    train: &WindowedSplit,
    val: &WindowedSplit,
    standardization: &Standardization,
    kind: SelectorKind,
    cfg: &FitConfig,
    device: &Device,
    on_epoch: &mut dyn FnMut(&EpochStats),
) -> Result<(LearnedSelector, FitReport), RouterError> {
    let (d, w, c) = (train.d_z, train.w, kind.num_controllers());
    if cfg.hidden == 0 || cfg.epochs == 0 || cfg.batch_size == 0 || !(cfg.lr.is_finite() && cfg.lr > 0.0) {
        router_bail!("fit config needs hidden, epochs, batch_size ≥ 1 and a positive learning rate: {cfg:?}");
    }
    train.check("training", d, w, c)?;
    val.check("validation", d, w, c)?;
    standardization.validate(d)?;
    let weights_per_class = class_weights(&train.labels, kind)?;
    if val_auprc(&vec![0.0; val.len() * c], &val.labels, c).is_none() {
        return Err(RouterError::NoDecisionLabelled {
            split: "validation",
            label: "with a specialist",
            consequence: "AUPRC early stopping is undefined",
        });
    }

    let mut train_x = train.windows.clone();
    standardization.apply(&mut train_x);
    let mut val_std = val.clone();
    standardization.apply(&mut val_std.windows);

    let device = device.clone().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let init = SelectorNet::init(d, w, cfg.hidden, kind.outputs(), &mut rng);
    let mut net = SelectorNet::from_weights(&init, &device);
    let mut optim = crate::kernels::adam::adam(crate::kernels::adam::DEFAULT_EPSILON, None);

    let mut order: Vec<usize> = (0..train.len()).collect();
    let (mut best, mut best_epoch, mut best_auprc) = (init, 0usize, f64::NEG_INFINITY);
    let mut epochs = Vec::new();
    let mut since_best = 0usize;
    let stride = w * d;
    let (mut xb, mut yb) = (Vec::new(), Vec::new());
    for epoch in 1..=cfg.epochs {
        order.shuffle(&mut rng);
        let (mut loss_sum, mut batches) = (0.0f64, 0usize);
        for chunk in order.chunks(cfg.batch_size) {
            let b = chunk.len();
            xb.clear();
            yb.clear();
            for &i in chunk {
                xb.extend_from_slice(&train_x[i * stride..(i + 1) * stride]);
            }
            let x = Tensor::<3>::from_data(TensorData::new(xb.clone(), [b, w, d]), &device);
            let logits = net.forward(x);
            let loss = match kind {
                SelectorKind::Binary => {
                    // ℓ = −[w₊ y log σ(x) + (1 − y) log σ(−x)], averaged over the batch.
                    let pw = weights_per_class[1] as f32;
                    let (mut a, mut bneg) = (Vec::with_capacity(b), Vec::with_capacity(b));
                    for &i in chunk {
                        let y = train.labels[i] == 1;
                        a.push(if y { pw } else { 0.0 });
                        bneg.push(if y { 0.0 } else { 1.0 });
                    }
                    let a = Tensor::<2>::from_data(TensorData::new(a, [b, 1]), &device);
                    let bneg = Tensor::<2>::from_data(TensorData::new(bneg, [b, 1]), &device);
                    let pos_term = log_sigmoid(logits.clone()).mul(a);
                    let neg_term = log_sigmoid(logits.neg()).mul(bneg);
                    pos_term.add(neg_term).sum().neg().div_scalar(b as f32)
                }
                SelectorKind::Multi { .. } => {
                    // ℓ = −Σ_i w_{y_i} log p_{y_i} / Σ_i w_{y_i}.
                    yb.resize(b * c, 0.0f32);
                    yb.fill(0.0);
                    let mut wsum = 0.0f64;
                    for (r, &i) in chunk.iter().enumerate() {
                        let l = train.labels[i] as usize;
                        yb[r * c + l] = weights_per_class[l] as f32;
                        wsum += weights_per_class[l];
                    }
                    if wsum <= 0.0 {
                        continue;
                    }
                    let y = Tensor::<2>::from_data(TensorData::new(yb.clone(), [b, c]), &device);
                    log_softmax(logits, 1).mul(y).sum().neg().div_scalar(wsum as f32)
                }
            };
            loss_sum += loss
                .clone()
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .map(|v| v[0] as f64)
                .unwrap_or(f64::NAN);
            batches += 1;
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optim.step(cfg.lr, net, grads);
        }
        let weights = net.to_weights(d, w);
        let mut sel = LearnedSelector::new(weights.clone(), Standardization::identity(d))?;
        let post = predict_split(&mut sel, &val_std);
        let auprc = val_auprc(&post, &val.labels, c).unwrap_or(f64::NAN);
        let stats = EpochStats { epoch, train_loss: loss_sum / batches.max(1) as f64, val_auprc: auprc };
        on_epoch(&stats);
        epochs.push(stats);
        if auprc > best_auprc {
            (best, best_epoch, best_auprc) = (weights, epoch, auprc);
            since_best = 0;
        } else {
            since_best += 1;
            if since_best >= cfg.patience {
                break;
            }
        }
    }
    if best_epoch == 0 {
        router_bail!("training diverged: no epoch produced a finite validation AUPRC");
    }
    let stopped_early = epochs.len() < cfg.epochs;
    let selector = LearnedSelector::new(best, standardization.clone())?;
    let report = FitReport {
        epochs,
        best_epoch,
        best_val_auprc: best_auprc,
        stopped_early,
        class_weights: weights_per_class,
        train_windows: train.len(),
        val_windows: val.len(),
    };
    Ok((selector, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binary_class_weight_is_negatives_over_positives() {
        let w = class_weights(&[0, 0, 0, 1], SelectorKind::Binary).unwrap();
        assert_eq!(w, vec![1.0, 3.0]);
        assert!(class_weights(&[0, 0], SelectorKind::Binary).is_err());
    }

    #[test]
    fn multi_class_weights_are_balanced() {
        let w = class_weights(&[0, 0, 1, 2], SelectorKind::Multi { controllers: 4 }).unwrap();
        assert_eq!(w, vec![4.0 / 8.0, 1.0, 1.0, 0.0]);
    }

    #[test]
    fn macro_auprc_skips_specialists_without_positives() {
        // 3 controllers; only π_1 appears in the labels.
        let post = [0.8, 0.1, 0.1, 0.2, 0.7, 0.1, 0.3, 0.6, 0.1];
        let ap = val_auprc(&post, &[0, 1, 1], 3).unwrap();
        assert!((ap - 1.0).abs() < 1e-12);
        assert_eq!(val_auprc(&post, &[0, 0, 0], 3), None);
    }
}
