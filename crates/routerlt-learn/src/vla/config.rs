//! The generalist's architecture and data layout ([`VlaConfig`], stored as `config.json`) and its size presets.

use super::data::DemoSet;
use super::model::{KEYPOINT_HIDDEN, VlaModel};
use crate::tokenizer::Tokenizer;
use crate::{Error, limits};
use burn::module::Module;
use serde::{Deserialize, Serialize};

/// How the action expert produces the chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "type", deny_unknown_fields)]
pub enum ActionHead {
    /// Direct regression of the normalized chunk (one expert pass).
    Regression,
    /// Flow matching, SmolVLA-style, integrated with `steps` Euler steps at inference.
    Flow {
        /// Euler steps (SmolVLA: 10).
        steps: usize,
    },
}

/// What the prefix's image and language tokens may attend to (issue 19: z_t must not see proprioception).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StateAttention {
    /// Full self-attention over image, keypoint, language and state tokens, so every prefix token can carry
    /// q_t. The serde default: a config without the field describes a generalist trained this way.
    #[default]
    Full,
    /// SmolVLA's block mask: image, keypoint and language tokens do not attend to the state token (which still
    /// attends to them, and which the action expert reads). Their outputs, and so z_t computed from them, are
    /// independent of q_t bit for bit: the phase selector's sole input is then image–language, as the paper states.
    Isolated,
}

/// Activation of a FiLM-modulated stem layer (the keypoint stem's is configurable).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StemActivation {
    /// GELU, as the rest of the model. The serde default: a config without the field describes a GELU stem.
    #[default]
    Gelu,
    /// ReLU, as the spatial-softmax layer of deep visuomotor policies: the stem runs on every pixel of every
    /// camera, and GELU's erf there is the largest elementwise cost of a training step.
    Relu,
}

/// State and action normalization statistics (fitted on the training demonstrations).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    /// Mean of q_t.
    pub state_mean: Vec<f32>,
    /// Std of q_t.
    pub state_std: Vec<f32>,
    /// Mean of a_t.
    pub action_mean: Vec<f32>,
    /// Std of a_t.
    pub action_std: Vec<f32>,
}

/// Architecture and data layout of the generalist (stored as `config.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlaConfig {
    /// Camera names, in observation order.
    pub cameras: Vec<String>,
    /// S: frames are resized to S×S before patching.
    pub image_size: usize,
    /// p: patch side (S must be a multiple of p).
    pub patch: usize,
    /// K: spatial-softmax keypoint tokens per camera.
    pub keypoints: usize,
    /// Hidden width of the per-pixel keypoint stem.
    #[serde(default = "legacy_keypoint_hidden")]
    pub keypoint_hidden: usize,
    /// Activation of the keypoint stem's hidden layer.
    #[serde(default)]
    pub keypoint_activation: StemActivation,
    /// Dimension of q_t.
    pub proprio_dim: usize,
    /// Whether image and language tokens attend to the state token.
    #[serde(default)]
    pub state_attention: StateAttention,
    /// d_a.
    pub action_dim: usize,
    /// H, the proposal horizon.
    pub horizon: usize,
    /// Consecutive actions decoded from one action-expert token: the expert attends over H / this many queries,
    /// each emitting that many actions (1 = SmolVLA's one query per action). Must divide H.
    #[serde(default = "one_action_per_query")]
    pub actions_per_query: usize,
    /// Token width d of the prefix and the expert.
    pub d_model: usize,
    /// Attention heads.
    pub n_heads: usize,
    /// Feed-forward width.
    pub d_ff: usize,
    /// Transformer layers over the prefix.
    pub prefix_layers: usize,
    /// Layers of the action expert.
    pub expert_layers: usize,
    /// Action head.
    pub head: ActionHead,
    /// Vocabulary size of the tokenizer (checked against `tokenizer.json`).
    pub vocab_size: usize,
    /// Language tokens per instruction (checked against `tokenizer.json`).
    pub max_lang_tokens: usize,
    /// Normalization statistics.
    pub normalization: Normalization,
}

fn one_action_per_query() -> usize {
    1
}

/// Keypoint stem width of a config without `keypoint_hidden`: 32, the width such a config's weights have.
fn legacy_keypoint_hidden() -> usize {
    32
}

impl VlaConfig {
    /// Action-expert tokens, H / actions_per_query.
    pub fn action_queries(&self) -> usize {
        self.horizon / self.actions_per_query.max(1)
    }

    /// Patches per camera, (S/p)².
    pub fn patches_per_camera(&self) -> usize {
        (self.image_size / self.patch).pow(2)
    }

    /// Patch tokens over all cameras.
    pub fn patch_tokens(&self) -> usize {
        self.cameras.len() * self.patches_per_camera()
    }

    /// Image tokens over all cameras: the patch tokens, then the keypoint tokens.
    pub fn image_tokens(&self) -> usize {
        self.cameras.len() * (self.patches_per_camera() + self.keypoints)
    }

    /// L, the prefix length: image tokens, language tokens, one state token.
    pub fn prefix_len(&self) -> usize {
        self.image_tokens() + self.max_lang_tokens + 1
    }

    /// Position of the state token inside the prefix (the last).
    pub fn state_index(&self) -> usize {
        self.prefix_len() - 1
    }

    /// Range of the language tokens inside the prefix (the RL-token encoder's image-only ablation drops it).
    pub fn lang_range(&self) -> std::ops::Range<usize> {
        self.image_tokens()..self.image_tokens() + self.max_lang_tokens
    }

    /// Values per patch, p²·3.
    pub fn patch_dim(&self) -> usize {
        self.patch * self.patch * 3
    }

    /// Check internal consistency; the message names the offending field.
    pub fn validate(&self) -> Result<(), Error> {
        let pos =
            |v: usize, n: &str| if v == 0 { Err(Error::config(n, format!("`{n}` must be ≥ 1"))) } else { Ok(()) };
        pos(self.image_size, "image_size")?;
        pos(self.patch, "patch")?;
        pos(self.proprio_dim, "proprio_dim")?;
        pos(self.action_dim, "action_dim")?;
        pos(self.horizon, "horizon")?;
        pos(self.actions_per_query, "actions_per_query")?;
        if !self.horizon.is_multiple_of(self.actions_per_query) {
            return Err(Error::config(
                "actions_per_query",
                format!(
                    "`actions_per_query` {} does not divide `horizon` {}",
                    self.actions_per_query, self.horizon
                ),
            ));
        }
        pos(self.n_heads, "n_heads")?;
        pos(self.d_ff, "d_ff")?;
        pos(self.prefix_layers, "prefix_layers")?;
        pos(self.expert_layers, "expert_layers")?;
        pos(self.max_lang_tokens, "max_lang_tokens")?;
        pos(self.keypoints, "keypoints")?;
        pos(self.keypoint_hidden, "keypoint_hidden")?;
        if self.cameras.is_empty() {
            return Err(Error::config("cameras", "`cameras` must name at least one camera"));
        }
        if !self.image_size.is_multiple_of(self.patch) {
            return Err(Error::config(
                "image_size",
                format!("`image_size` {} is not a multiple of `patch` {}", self.image_size, self.patch),
            ));
        }
        if self.d_model == 0 || !self.d_model.is_multiple_of(self.n_heads) {
            return Err(Error::config(
                "d_model",
                format!("`d_model` {} must be a positive multiple of `n_heads` {}", self.d_model, self.n_heads),
            ));
        }
        if let ActionHead::Flow { steps: 0 } = self.head {
            return Err(Error::config("head.steps", "`head.steps` must be ≥ 1"));
        }
        limits::check_at_most(&[
            (self.image_size, MAX_IMAGE_SIZE, "image_size"),
            (self.keypoints, limits::MAX_WIDTH, "keypoints"),
            (self.keypoint_hidden, limits::MAX_WIDTH, "keypoint_hidden"),
            (self.d_model, limits::MAX_WIDTH, "d_model"),
            (self.d_ff, limits::MAX_WIDTH, "d_ff"),
            (self.n_heads, limits::MAX_WIDTH, "n_heads"),
            (self.prefix_layers, limits::MAX_LAYERS, "prefix_layers"),
            (self.expert_layers, limits::MAX_LAYERS, "expert_layers"),
            (self.horizon, limits::MAX_WIDTH, "horizon"),
            (self.max_lang_tokens, limits::MAX_WIDTH, "max_lang_tokens"),
            (self.vocab_size, limits::MAX_VOCAB, "vocab_size"),
            (self.proprio_dim, limits::MAX_WIDTH, "proprio_dim"),
            (self.action_dim, limits::MAX_WIDTH, "action_dim"),
            (self.cameras.len(), 16, "cameras"),
        ])?;
        limits::check_param_budget(VlaModel::skeleton(self, &crate::default_device()).num_params())?;
        let n = &self.normalization;
        if n.state_mean.len() != self.proprio_dim || n.state_std.len() != self.proprio_dim {
            return Err(Error::config(
                "normalization.state_*",
                "`normalization.state_*` must have `proprio_dim` values",
            ));
        }
        if n.action_mean.len() != self.action_dim || n.action_std.len() != self.action_dim {
            return Err(Error::config(
                "normalization.action_*",
                "`normalization.action_*` must have `action_dim` values",
            ));
        }
        if n.state_std.iter().chain(&n.action_std).any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(Error::config("normalization.*_std", "`normalization.*_std` must be finite and > 0"));
        }
        Ok(())
    }
}

/// Largest camera image side (pixels) a VLA config may ask for: the patch tokens grow with its square.
pub const MAX_IMAGE_SIZE: usize = 512;

/// Model size presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Profile {
    /// For tests: trains in seconds.
    Tiny,
    /// The benchmark's generalist (≤ 8 min of training on 2 cores).
    Default,
}

/// Keypoint tokens per camera of a [`Profile`].
pub fn profile_keypoints(p: Profile) -> usize {
    match p {
        Profile::Tiny => 4,
        Profile::Default => 8,
    }
}

/// Sizes of a [`Profile`]: (image_size, patch, d_model, n_heads, d_ff, prefix_layers, expert_layers).
pub fn profile_sizes(p: Profile) -> (usize, usize, usize, usize, usize, usize, usize) {
    match p {
        Profile::Tiny => (16, 8, 32, 2, 64, 1, 1),
        Profile::Default => (32, 8, 64, 4, 128, 2, 2),
    }
}

/// A [`VlaConfig`] for a data layout, with normalization fitted on `demos` and the tokenizer's vocabulary.
pub fn config_for(
    demos: &DemoSet,
    tokenizer: &Tokenizer,
    profile: Profile,
    head: ActionHead,
    horizon: usize,
) -> VlaConfig {
    let (image_size, patch, d_model, n_heads, d_ff, prefix_layers, expert_layers) = profile_sizes(profile);
    let (state_mean, state_std, action_mean, action_std) = demos.stats();
    VlaConfig {
        cameras: demos.cameras.clone(),
        image_size,
        patch,
        keypoints: profile_keypoints(profile),
        keypoint_hidden: KEYPOINT_HIDDEN,
        keypoint_activation: StemActivation::Relu,
        proprio_dim: demos.proprio_dim,
        state_attention: StateAttention::Isolated,
        action_dim: demos.action_dim,
        horizon,
        actions_per_query: 1,
        d_model,
        n_heads,
        d_ff,
        prefix_layers,
        expert_layers,
        head,
        vocab_size: tokenizer.vocab_size(),
        max_lang_tokens: tokenizer.max_len(),
        normalization: Normalization { state_mean, state_std, action_mean, action_std },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vla::tests::tiny_vla;

    #[test]
    fn config_validation_names_fields() {
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let mut c = t.vla.cfg.clone();
        c.patch = 5;
        assert!(c.validate().unwrap_err().to_string().contains("patch"));
        let mut c = t.vla.cfg.clone();
        c.normalization.action_std[0] = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("std"));
        let mut c = t.vla.cfg.clone();
        c.actions_per_query = 3; // H = 4
        assert!(c.validate().unwrap_err().to_string().contains("actions_per_query"));
        let mut c = t.vla.cfg.clone();
        c.keypoint_hidden = 0;
        assert!(c.validate().unwrap_err().to_string().contains("keypoint_hidden"));
    }

    #[test]
    fn configs_without_the_keypoint_stem_fields_load_as_the_first_stem() {
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let mut v = serde_json::to_value(&t.vla.cfg).unwrap();
        let o = v.as_object_mut().unwrap();
        o.remove("keypoint_hidden");
        o.remove("keypoint_activation");
        let back: VlaConfig = serde_json::from_value(v).unwrap();
        assert_eq!((back.keypoint_hidden, back.keypoint_activation), (32, StemActivation::Gelu));
    }

    #[test]
    fn configs_without_actions_per_query_load_as_one_query_per_action() {
        let (t, _) = tiny_vla(ActionHead::Regression, 1, 3);
        let mut v = serde_json::to_value(&t.vla.cfg).unwrap();
        v.as_object_mut().unwrap().remove("actions_per_query");
        let back: VlaConfig = serde_json::from_value(v).unwrap();
        assert_eq!(back.actions_per_query, 1);
        assert_eq!(back, t.vla.cfg);
    }
}
