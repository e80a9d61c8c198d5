//! Behaviour-cloning steps of the default-profile generalist (batch 32, one gradient shard, five actions per
//! query), one benchmark per keypoint stem so that their ratio is measured side by side in one run. The data are
//! seeded random frames: a step's cost does not depend on the pixel values.
//!
//! `cargo bench -p routerlt-learn --bench vla_train`

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_learn::tokenizer::Tokenizer;
use routerlt_learn::vla::{
    ActionHead, DemoEpisode, DemoFrame, DemoSet, Profile, StemActivation, VlaTrainConfig, config_for,
    profile_sizes, train_vla,
};

/// Optimizer steps per benchmark iteration (× 32 samples).
const STEPS: usize = 4;

fn demos() -> DemoSet {
    let size = profile_sizes(Profile::Default).0;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut set = DemoSet::new(vec!["agentview".into(), "wrist".into()], size, 8, 7);
    for e in 0..4 {
        let frames = (0..60)
            .map(|_| DemoFrame {
                images: (0..2).map(|_| (0..size * size * 3).map(|_| rng.random::<u8>()).collect()).collect(),
                state: (0..8).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                action: (0..7).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
            })
            .collect();
        let task = format!("pick up the item {e} and place it in the basket");
        set.push(DemoEpisode { task, frames }).expect("frames match the layout");
    }
    set
}

fn steps(bencher: divan::Bencher, hidden: usize, act: StemActivation) {
    let demos = demos();
    let tok = Tokenizer::build(demos.tasks(), None);
    let mut cfg = config_for(&demos, &tok, Profile::Default, ActionHead::Regression, 50);
    cfg.actions_per_query = 5;
    (cfg.keypoint_hidden, cfg.keypoint_activation) = (hidden, act);
    let tc = VlaTrainConfig { steps: STEPS, batch_size: 32, lr: 2e-3, seed: 0, grad_shards: 1 };
    bencher.counter(divan::counter::ItemsCount::new(STEPS * 32)).bench(|| {
        train_vla(cfg.clone(), tok.clone(), &demos, None, &tc, &routerlt_learn::default_device(), |_, _| {})
            .expect("training runs")
    });
}

fn main() {
    divan::main();
}

/// The 32-unit GELU keypoint stem: the demo profile's generalist, and any config without the stem fields.
#[divan::bench(sample_count = 5)]
fn bc_steps_stem_gelu32(bencher: divan::Bencher) {
    steps(bencher, 32, StemActivation::Gelu);
}

/// The default profile's stem: 16 hidden units, ReLU.
#[divan::bench(sample_count = 5)]
fn bc_steps_stem_relu16(bencher: divan::Bencher) {
    steps(bencher, 16, StemActivation::Relu);
}

/// A narrower stem, for the trend.
#[divan::bench(sample_count = 5)]
fn bc_steps_stem_relu8(bencher: divan::Bencher) {
    steps(bencher, 8, StemActivation::Relu);
}
