//! Gradient updates per second of the specialist learner: batch 256, 2×256 MLPs, twin LayerNorm
//! critics; one sample = one critic update (+ the actor update every 2nd call, as in training).
//!
//! `cargo bench -p routerlt-learn --bench specialist_update` (divan reports time per update; updates/s = 1/time).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_core::ControllerId;
use routerlt_learn::replay::{ReplayBuffer, Source, Transition};
use routerlt_learn::specialist::{Learner, SpecialistConfig};

fn main() {
    divan::main();
}

/// (d_z + d_q, C, d_a): Pendulum C = 1 and a pick-place-shaped specialist (d_z 64 + q 8, C = 10, d_a = 7).
#[divan::bench(args = [(3, 1, 1), (72, 10, 7)], sample_count = 20, sample_size = 5)]
fn update_batch256(bencher: divan::Bencher, (ds, c, da): (usize, usize, usize)) {
    let cfg = SpecialistConfig::new(ds, 0, c, vec![-1.0; da], vec![1.0; da]);
    let mut learner = Learner::new(cfg.clone(), &routerlt_learn::default_device()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut buf = ReplayBuffer::new(ds, c, da, 4096);
    let v = |n: usize, rng: &mut ChaCha8Rng| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
    for t in 0..4096 {
        let tr = Transition {
            t,
            state: v(ds, &mut rng),
            reference: v(c * da, &mut rng),
            actions: v(c * da, &mut rng),
            controllers: vec![ControllerId(1); c],
            rewards: v(c, &mut rng),
            done: t % 50 == 0,
            next_state: v(ds, &mut rng),
            next_reference: v(c * da, &mut rng),
            source: Source::Online,
        };
        buf.push(tr).unwrap();
    }
    let batch = buf.sample(256, &mut rng, cfg.gamma, &cfg.action_low, &cfg.action_high);
    bencher.bench_local(|| learner.update(divan::black_box(&batch)));
}
