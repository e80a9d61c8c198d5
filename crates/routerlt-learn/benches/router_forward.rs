//! Batch-1 forward of the deploy-time phase selector f_φ (budget: ≤ 1 µs median at d_z = 64, W = 2).
//!
//! `cargo bench -p routerlt-learn --bench router_forward`

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_learn::router::{LearnedSelector, SelectorNet, Standardization};

fn main() {
    divan::main();
}

fn selector(d_z: usize, outputs: usize) -> (LearnedSelector, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let weights = SelectorNet::init(d_z, 2, 64, outputs, &mut rng);
    let st = Standardization {
        mean: (0..d_z).map(|_| rng.random_range(-1.0..1.0)).collect(),
        std: (0..d_z).map(|_| rng.random_range(0.5..2.0)).collect(),
    };
    let window = (0..2 * d_z).map(|_| rng.random_range(-2.0..2.0)).collect();
    (LearnedSelector::new(weights, st).unwrap(), window)
}

/// Binary form (one logit → [1 − p, p]).
#[divan::bench(args = [64, 128])]
fn binary_batch1(bencher: divan::Bencher, d_z: usize) {
    let (mut sel, window) = selector(d_z, 1);
    let mut out = [0.0f32; 2];
    bencher.bench_local(|| {
        sel.predict(divan::black_box(&window), &mut out);
        divan::black_box(out[1])
    });
}

/// Multi form, |𝒞| = 3 (softmax).
#[divan::bench(args = [64])]
fn multi3_batch1(bencher: divan::Bencher, d_z: usize) {
    let (mut sel, window) = selector(d_z, 3);
    let mut out = [0.0f32; 3];
    bencher.bench_local(|| {
        sel.predict(divan::black_box(&window), &mut out);
        divan::black_box(out[0])
    });
}
