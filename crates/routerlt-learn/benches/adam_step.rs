//! One Adam step over a whole model, burn's `Adam` (a step composed of thirteen tensor ops per parameter) beside
//! `kernels::adam` (one pass per parameter), on the models the trainers step: the specialist's twin critic and
//! actor (pick-place shape, 2×256) and the default-profile generalist. The two optimizers give the same floats
//! (`kernels::adam::tests::fused_steps_are_burns_bitwise`); only the time differs. Every sample steps from a state
//! that already holds moments (the fused pass covers every step after a parameter's first).
//!
//! The specialist's learner steps a clone of its networks (`self.critic.clone()`), so their parameters are shared
//! when the step runs and the fused pass copies each one before writing: `fused` here holds a clone too, as the
//! learner does; `fused_owned` hands the only copy over (the generalist's and the encoder's trainers do), so the
//! pass writes in place. The generalist's step clips the gradient norm at 1, as its trainer does.
//!
//! `cargo bench -p routerlt-learn --bench adam_step`

use burn::grad_clipping::GradientClippingConfig;
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::Tensor;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use routerlt_learn::kernels::adam::{DEFAULT_EPSILON, adam};
use routerlt_learn::specialist::SpecialistConfig;
use routerlt_learn::specialist::nets::{Actor, TwinCritic};
use routerlt_learn::tokenizer::Tokenizer;
use routerlt_learn::vla::{
    ActionHead, DemoEpisode, DemoFrame, DemoSet, Profile, VlaModel, config_for, profile_sizes,
};
use std::cell::RefCell;

fn main() {
    divan::main();
}

/// Σ ‖p‖² over a module's parameters: its gradient 2p reaches every parameter at the cost of one cheap backward.
struct SquaredNorm(Option<Tensor<1>>);

impl ModuleVisitor for SquaredNorm {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let s = param.val().square().sum();
        self.0 = Some(match self.0.take() {
            Some(acc) => acc + s,
            None => s,
        });
    }
}

fn grads<M: Module>(model: &M) -> GradientsParams {
    let mut v = SquaredNorm(None);
    model.visit(&mut v);
    let loss = v.0.expect("a model with parameters");
    GradientsParams::from_grads(loss.backward(), model)
}

/// `optim`'s step over `model`, timed without the backward that makes its gradients. With `shared` a clone of the
/// model is alive while it steps (the specialist learner's case).
fn bench_step<M: Module>(bencher: divan::Bencher, model: M, mut optim: ModuleOptimizer, shared: bool) {
    // Two untimed steps first: the first builds the moments (burn's own step on both sides).
    let mut model = Some(model);
    for _ in 0..2 {
        let m = model.take().expect("the model");
        let g = grads(&m);
        model = Some(optim.step(1e-4, m, g));
    }
    let model = RefCell::new(model);
    let optim = RefCell::new(optim);
    bencher.with_inputs(|| grads(model.borrow().as_ref().expect("the model"))).bench_local_values(|g| {
        let m = model.borrow_mut().take().expect("the model");
        let held = shared.then(|| m.clone());
        let stepped = optim.borrow_mut().step(1e-4, m, g);
        drop(held);
        *model.borrow_mut() = Some(stepped);
    });
}

fn burn_adam(epsilon: f32, clip: Option<GradientClippingConfig>) -> ModuleOptimizer {
    AdamConfig::new().with_epsilon(epsilon).with_grad_clipping(clip).init()
}

fn specialist_nets() -> (Actor, TwinCritic) {
    // The pick-place pickup specialist: d_z 64 + q 8, C = 5, d_a = 7, 2×256.
    let cfg = SpecialistConfig::new(72, 0, 5, vec![-1.0; 7], vec![1.0; 7]);
    let device = routerlt_learn::default_device().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    (Actor::new(&cfg, &mut rng, &device), TwinCritic::new(&cfg, &mut rng, &device))
}

fn generalist() -> VlaModel {
    let size = profile_sizes(Profile::Default).0;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut set = DemoSet::new(vec!["agentview".into(), "wrist".into()], size, 8, 7);
    let frames = (0..4)
        .map(|_| DemoFrame {
            images: (0..2).map(|_| (0..size * size * 3).map(|_| rng.random::<u8>()).collect()).collect(),
            state: vec![0.0; 8],
            action: vec![0.0; 7],
        })
        .collect();
    set.push(DemoEpisode { task: "pick up the item and place it in the basket".into(), frames })
        .expect("frames match the layout");
    let tok = Tokenizer::build(set.tasks(), None);
    let cfg = config_for(&set, &tok, Profile::Default, ActionHead::Regression, 50);
    VlaModel::new(&cfg, 0, &routerlt_learn::default_device().autodiff())
}

/// The optimizer of a benchmark's variant: burn's for "burn", ours for the others.
fn optimizer(name: &str, epsilon: f32, clip: Option<GradientClippingConfig>) -> ModuleOptimizer {
    if name == "burn" { burn_adam(epsilon, clip) } else { adam(epsilon, clip) }
}

/// The specialist's networks, stepped as its learner steps them (a clone alive) except under "fused_owned".
#[divan::bench(args = ["burn", "fused", "fused_owned"], sample_count = 30, sample_size = 1)]
fn critic(bencher: divan::Bencher, name: &str) {
    bench_step(bencher, specialist_nets().1, optimizer(name, 1e-8, None), name != "fused_owned");
}

#[divan::bench(args = ["burn", "fused", "fused_owned"], sample_count = 30, sample_size = 1)]
fn actor(bencher: divan::Bencher, name: &str) {
    bench_step(bencher, specialist_nets().0, optimizer(name, 1e-8, None), name != "fused_owned");
}

/// The generalist's trainer hands its only copy over and clips the gradient norm at 1.
#[divan::bench(args = ["burn", "fused"], sample_count = 20, sample_size = 1)]
fn generalist_step(bencher: divan::Bencher, name: &str) {
    let optim = optimizer(name, DEFAULT_EPSILON, Some(GradientClippingConfig::Norm(1.0)));
    bench_step(bencher, generalist(), optim, false);
}
