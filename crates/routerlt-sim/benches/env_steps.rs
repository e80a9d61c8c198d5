//! Env throughput: steps per second physics-only and with both 64×64 cameras, and the cost of a reset.
//! `cargo bench -p routerlt-sim --bench env_steps`

use routerlt_core::ResetOptions;
use routerlt_sim::{SimConfig, SimEnv, make_env};

fn main() {
    divan::main();
}

const STEPS: usize = 100;

fn env(task: &str, render: bool) -> Box<dyn SimEnv> {
    let mut e = make_env(task, &SimConfig { render, ..Default::default() }).unwrap();
    e.reset(7, &ResetOptions::default()).unwrap();
    e
}

/// Run `STEPS` expert steps (resetting when an episode ends); divan reports per-iteration time, so
/// steps/s = STEPS / time.
fn run(e: &mut dyn SimEnv, seed: &mut u64) {
    for _ in 0..STEPS {
        let a = e.expert_action();
        let s = e.step(&a).unwrap();
        if s.terminated || s.truncated {
            *seed += 1;
            e.reset(*seed, &ResetOptions::default()).unwrap();
        }
    }
}

#[divan::bench(args = ["pick-place", "cable-insertion"], sample_count = 20)]
fn steps_physics_only(bencher: divan::Bencher, task: &str) {
    let mut e = env(task, false);
    let mut seed = 7;
    bencher.counter(divan::counter::ItemsCount::new(STEPS)).bench_local(|| run(e.as_mut(), &mut seed));
}

#[divan::bench(args = ["pick-place", "cable-insertion"], sample_count = 20)]
fn steps_with_two_cameras_64(bencher: divan::Bencher, task: &str) {
    let mut e = env(task, true);
    let mut seed = 7;
    bencher.counter(divan::counter::ItemsCount::new(STEPS)).bench_local(|| run(e.as_mut(), &mut seed));
}

#[divan::bench(args = ["pick-place", "cable-insertion"], sample_count = 20)]
fn reset(bencher: divan::Bencher, task: &str) {
    let mut e = make_env(task, &SimConfig::default()).unwrap();
    let mut seed = 0;
    bencher.bench_local(|| {
        seed += 1;
        e.reset(seed, &ResetOptions::default()).unwrap()
    });
}

#[divan::bench(sample_count = 50)]
fn pendulum_step(bencher: divan::Bencher) {
    let mut e = make_env("pendulum", &SimConfig::default()).unwrap();
    e.reset(0, &ResetOptions::default()).unwrap();
    bencher.bench_local(|| {
        let s = e.step(&[0.5]).unwrap();
        if s.truncated {
            e.reset(0, &ResetOptions::default()).unwrap();
        }
        s.reward
    });
}
