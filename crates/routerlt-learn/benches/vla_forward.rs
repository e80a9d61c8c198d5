//! Batch-1 inference of the embedded generalist: one prefix pass (encode = prefix + RL token) and one full
//! proposal (prefix + action expert), default-profile architecture with seeded random weights (timing does not
//! depend on the weight values).
//!
//! `cargo bench -p routerlt-learn --bench vla_forward`

use routerlt_core::{ActionChunk, Encoding, Generalist, Image, Observation};
use routerlt_learn::encoder::{EncoderConfig, FrozenEncoder, RlTokenEncoder};
use routerlt_learn::tokenizer::Tokenizer;
use routerlt_learn::vla::{
    ActionHead, EmbeddedGeneralist, KEYPOINT_HIDDEN, Normalization, Profile, StateAttention, StemActivation, Vla,
    VlaConfig, VlaModel, profile_keypoints, profile_sizes,
};

fn generalist(head: ActionHead) -> (EmbeddedGeneralist, Observation) {
    let (image_size, patch, d_model, n_heads, d_ff, prefix_layers, expert_layers) = profile_sizes(Profile::Default);
    let tokenizer = Tokenizer::build(["pick up the tomato sauce and place it in the basket"], Some(12));
    let cfg = VlaConfig {
        cameras: vec!["agentview".into(), "wrist".into()],
        image_size,
        patch,
        keypoints: profile_keypoints(Profile::Default),
        keypoint_hidden: KEYPOINT_HIDDEN,
        keypoint_activation: StemActivation::Relu,
        proprio_dim: 8,
        state_attention: StateAttention::Isolated,
        action_dim: 7,
        horizon: 50,
        actions_per_query: 1,
        d_model,
        n_heads,
        d_ff,
        prefix_layers,
        expert_layers,
        head,
        vocab_size: tokenizer.vocab_size(),
        max_lang_tokens: tokenizer.max_len(),
        normalization: Normalization {
            state_mean: vec![0.0; 8],
            state_std: vec![1.0; 8],
            action_mean: vec![0.0; 7],
            action_std: vec![1.0; 7],
        },
    };
    let model = VlaModel::new(&cfg, 0, &routerlt_learn::default_device());
    let vla = Vla { cfg, tokenizer, model };
    let ecfg = EncoderConfig::for_vla(&vla, false, 64);
    let enc = FrozenEncoder::new(ecfg.clone(), RlTokenEncoder::new(&ecfg, 0, &routerlt_learn::default_device()));
    let g = EmbeddedGeneralist::new(vla, enc).unwrap();
    let obs = Observation {
        t: 0,
        images: ["agentview", "wrist"].iter().map(|n| Image::black(*n, 64, 64)).collect(),
        proprio: vec![0.1; 8],
        instruction: "pick up the tomato sauce and place it in the basket".into(),
    };
    (g, obs)
}

fn main() {
    divan::main();
}

/// `encode`: image resize + patchify, prefix transformer, RL-token encoder → z_t.
#[divan::bench]
fn encode_prefix_and_z(bencher: divan::Bencher) {
    let (mut g, obs) = generalist(ActionHead::Regression);
    let mut enc = Encoding::default();
    bencher.bench_local(|| g.encode(divan::black_box(&obs), &mut enc).unwrap());
}

/// `propose` from a cached encoding (regression head: one expert pass).
#[divan::bench]
fn propose_regression_from_encoding(bencher: divan::Bencher) {
    let (mut g, obs) = generalist(ActionHead::Regression);
    let mut enc = Encoding::default();
    g.encode(&obs, &mut enc).unwrap();
    let mut chunk = ActionChunk::empty(7);
    bencher.bench_local(|| g.propose(divan::black_box(&obs), &enc, &mut chunk).unwrap());
}

/// Full proposal on a fresh observation: encode + propose (regression head).
#[divan::bench]
fn full_proposal_regression(bencher: divan::Bencher) {
    let (mut g, obs) = generalist(ActionHead::Regression);
    let mut enc = Encoding::default();
    let mut chunk = ActionChunk::empty(7);
    bencher.bench_local(|| {
        g.encode(divan::black_box(&obs), &mut enc).unwrap();
        g.propose(&obs, &enc, &mut chunk).unwrap();
    });
}

/// Full proposal with the flow head (10 Euler steps of the expert).
#[divan::bench]
fn full_proposal_flow10(bencher: divan::Bencher) {
    let (mut g, obs) = generalist(ActionHead::Flow { steps: 10 });
    let mut enc = Encoding::default();
    let mut chunk = ActionChunk::empty(7);
    bencher.bench_local(|| {
        g.encode(divan::black_box(&obs), &mut enc).unwrap();
        g.propose(&obs, &enc, &mut chunk).unwrap();
    });
}
