//! E_φ ([`RlTokenEncoder`]) and its parallel reconstruction decoder ([`RlTokenDecoder`]), burn modules.

use super::config::EncoderConfig;
use crate::kernels::transformer;
use crate::vla::seeded_init;
use burn::module::{Module, Param};
use burn::nn::transformer::{TransformerEncoder, TransformerEncoderConfig};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

/// E_φ: prefix tokens → z_t.
#[derive(Module, Debug)]
pub struct RlTokenEncoder {
    /// Prefix token d → d_z.
    pub in_proj: Linear,
    /// Position embedding of the kept prefix tokens, [L_in, d_z].
    pub pos_emb: Param<Tensor<2>>,
    /// e_rl, the learned RL token, [1, d_z].
    pub rl_token_emb: Param<Tensor<2>>,
    /// Self-attention over [prefix; e_rl].
    pub tf: TransformerEncoder,
    /// Final norm (z_t is its output at the e_rl position).
    pub norm: LayerNorm,
}

/// The parallel reconstruction decoder (training only).
#[derive(Module, Debug)]
pub struct RlTokenDecoder {
    /// Learned per-position queries, [L_in, d_z].
    pub query_emb: Param<Tensor<2>>,
    /// z_t → conditioning token.
    pub z_proj: Linear,
    /// Self-attention over [z_t; queries].
    pub tf: TransformerEncoder,
    /// d_z → d.
    pub out: Linear,
}

impl RlTokenEncoder {
    /// The device the parameters live on (see `VlaModel::device`).
    pub fn device(&self) -> Device {
        self.in_proj.weight.lazy_device()
    }

    /// Fresh, seeded parameters.
    pub fn new(cfg: &EncoderConfig, seed: u64, device: &Device) -> Self {
        seeded_init(Self::skeleton(cfg, device), seed)
    }

    /// The architecture with uninitialized (lazy) parameters: what a checkpoint is loaded into, so its tensors
    /// are checked before anything config-sized is allocated (see `VlaModel::skeleton`).
    pub fn skeleton(cfg: &EncoderConfig, device: &Device) -> Self {
        let l_in = cfg.input_indices().len();
        Self {
            in_proj: LinearConfig::new(cfg.d_prefix, cfg.d_z).init(device),
            pos_emb: Initializer::Zeros.init([l_in, cfg.d_z], device),
            rl_token_emb: Initializer::Zeros.init([1, cfg.d_z], device),
            tf: TransformerEncoderConfig::new(cfg.d_z, cfg.d_ff, cfg.n_heads, cfg.layers)
                .with_dropout(0.0)
                .with_norm_first(true)
                .with_layer_norm_eps(crate::kernels::LAYER_NORM_EPS)
                .init(device),
            norm: LayerNormConfig::new(cfg.d_z).with_epsilon(crate::kernels::LAYER_NORM_EPS).init(device),
        }
    }

    /// z_t [B, d_z] from the kept prefix tokens [B, L_in, d].
    pub fn forward(&self, tokens: Tensor<3>) -> Tensor<2> {
        let [b, l, _] = tokens.dims();
        let x = self.in_proj.forward(tokens) + self.pos_emb.val().unsqueeze::<3>();
        let d_z = x.dims()[2];
        let e = self.rl_token_emb.val().unsqueeze::<3>().expand([b, 1, d_z]);
        let h = transformer::encoder(&self.tf, Tensor::cat(vec![x, e], 1), None);
        crate::kernels::model_layer_norm(&self.norm, h.narrow(1, l, 1)).reshape([b, d_z])
    }
}

impl RlTokenDecoder {
    /// Fresh, seeded parameters.
    pub fn new(cfg: &EncoderConfig, seed: u64, device: &Device) -> Self {
        let l_in = cfg.input_indices().len();
        let m = Self {
            query_emb: Initializer::Zeros.init([l_in, cfg.d_z], device),
            z_proj: LinearConfig::new(cfg.d_z, cfg.d_z).init(device),
            tf: TransformerEncoderConfig::new(cfg.d_z, cfg.d_ff, cfg.n_heads, cfg.decoder_layers)
                .with_dropout(0.0)
                .with_norm_first(true)
                .with_layer_norm_eps(crate::kernels::LAYER_NORM_EPS)
                .init(device),
            out: LinearConfig::new(cfg.d_z, cfg.d_prefix).init(device),
        };
        seeded_init(m, seed)
    }

    /// Reconstructed prefix tokens [B, L_in, d] from z_t [B, d_z].
    pub fn forward(&self, z: Tensor<2>) -> Tensor<3> {
        let [b, d_z] = z.dims();
        let l = self.query_emb.dims()[0];
        let q = self.query_emb.val().unsqueeze::<3>().expand([b, l, d_z]);
        let c = self.z_proj.forward(z).unsqueeze_dim::<3>(1);
        let h = transformer::encoder(&self.tf, Tensor::cat(vec![c, q], 1), None);
        self.out.forward(h.narrow(1, 1, l))
    }
}

#[derive(Module, Debug)]
pub(super) struct AutoEncoder {
    pub(super) enc: RlTokenEncoder,
    pub(super) dec: RlTokenDecoder,
}
