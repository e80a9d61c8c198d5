//! The encoder's training data: the frozen VLA's prefix tokens, cached once ([`PrefixCache`]).

use super::config::EncoderConfig;
use crate::vla::{DemoSet, Vla};
use burn::tensor::{Int, Tensor, TensorData};

/// What a prefix position holds, in the VLA's prefix order (patch tokens, keypoint tokens, language, state).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TokenKind {
    /// An image patch token.
    Patch,
    /// A spatial-softmax keypoint token: an expected (x, y) in one camera, the prefix's sub-pixel position signal.
    Keypoint,
    /// A language token.
    Language,
    /// The state token (q_t).
    State,
}

impl TokenKind {
    /// The name in `metrics.json` (its serde name) and in the stage's summary line.
    pub fn name(self) -> &'static str {
        match self {
            TokenKind::Patch => "patch",
            TokenKind::Keypoint => "keypoint",
            TokenKind::Language => "language",
            TokenKind::State => "state",
        }
    }

    /// Every kind, in prefix order.
    pub const ALL: [TokenKind; 4] = [TokenKind::Patch, TokenKind::Keypoint, TokenKind::Language, TokenKind::State];

    /// The kind of each prefix position of `vla`, `[L]`.
    pub fn of_prefix(vla: &Vla) -> Vec<TokenKind> {
        let c = &vla.cfg;
        (0..c.prefix_len())
            .map(|i| {
                if i < c.patch_tokens() {
                    TokenKind::Patch
                } else if i < c.image_tokens() {
                    TokenKind::Keypoint
                } else if c.lang_range().contains(&i) {
                    TokenKind::Language
                } else {
                    TokenKind::State
                }
            })
            .collect()
    }
}

/// Prefix tokens of every frame of a demo set, computed once with the frozen VLA: [N, L_in, d] row-major.
pub struct PrefixCache {
    /// N frames.
    pub n: usize,
    /// Tokens per frame (L_in).
    pub len: usize,
    /// Width d.
    pub dim: usize,
    /// Values.
    pub data: Vec<f32>,
    /// The kind of each of the L_in kept positions (what the per-kind reconstruction report and the keypoint
    /// weight read).
    pub kinds: Vec<TokenKind>,
}

/// Run the frozen VLA's prefix over up to `max_frames` evenly spaced frames of `demos` and keep the encoder's
/// input tokens.
pub fn prefix_cache(vla: &Vla, cfg: &EncoderConfig, demos: &DemoSet, max_frames: usize) -> PrefixCache {
    let total = demos.num_frames();
    let n = total.min(max_frames.max(1));
    let stride = (total / n.max(1)).max(1);
    let keep = cfg.input_indices();
    let device = vla.model.device();
    let idx_t = Tensor::<1, Int>::from_data(
        TensorData::new(keep.iter().map(|&i| i as i64).collect(), [keep.len()]),
        &device,
    );
    let mut data = Vec::with_capacity(n * keep.len() * cfg.d_prefix);
    let frames: Vec<(usize, usize)> = (0..n).filter_map(|i| demos.locate(i * stride)).collect();
    for chunk in frames.chunks(64) {
        let mut input = crate::vla::PrefixInput::default();
        for &(e, t) in chunk {
            let ep = &demos.episodes[e];
            let f = &ep.frames[t];
            input.push(&vla.cfg, &f.images, &vla.tokenizer.encode(&ep.task), &f.state);
        }
        let p = vla.prefix_tokens(&input).select(1, idx_t.clone());
        data.extend(p.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default());
    }
    let all = TokenKind::of_prefix(vla);
    let kinds = keep.iter().map(|&i| all[i]).collect();
    PrefixCache { n: frames.len(), len: keep.len(), dim: cfg.d_prefix, data, kinds }
}

/// MSE of the trivial mean-token predictor (per-position mean of `train`) on `eval`.
pub fn mean_token_mse(train: &PrefixCache, eval: &PrefixCache) -> f32 {
    mean_token_errors(train, eval).0
}

/// The mean-token predictor's MSE on `eval`, and its squared error per position `[L_in]` summed over frames and
/// channels, from one pass (the MSE sums in the same order as it always did, so it is the same bits).
pub(super) fn mean_token_errors(train: &PrefixCache, eval: &PrefixCache) -> (f32, Vec<f64>) {
    let w = train.len * train.dim;
    let mut mean = vec![0f64; w];
    for i in 0..train.n {
        for (m, v) in mean.iter_mut().zip(&train.data[i * w..(i + 1) * w]) {
            *m += f64::from(*v);
        }
    }
    mean.iter_mut().for_each(|m| *m /= train.n.max(1) as f64);
    let (mut se, mut per_position) = (0f64, vec![0f64; train.len]);
    for i in 0..eval.n {
        for (k, (m, v)) in mean.iter().zip(&eval.data[i * w..(i + 1) * w]).enumerate() {
            let e = (f64::from(*v) - m).powi(2);
            se += e;
            per_position[k / train.dim.max(1)] += e;
        }
    }
    ((se / (eval.n * w).max(1) as f64) as f32, per_position)
}
