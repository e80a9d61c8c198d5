//! Once an expert episode reaches the place phase, the phase must stay there. A held item lowered into the basket
//! is less than `PICK_LIFT` above its rest height, so it does not count as picked, and the "gripper near the item"
//! pickup test would claim it: privileged routing would hand the place phase's last steps to the pickup
//! specialist, and the image-only specialist holds the item there until the time limit (with that labelling, 35 of
//! the 52 image-only RouteRLT failures of a pick-place reproduction).

use routerlt_core::ResetOptions;
use routerlt_sim::pick_place::PHASES;
use routerlt_sim::{SimConfig, make_env};

#[test]
fn the_phase_never_falls_back_from_place_to_pickup() {
    let place = PHASES.iter().position(|p| *p == "place").unwrap() as u32;
    let cfg = SimConfig { render: false, ..SimConfig::default() };
    let mut env = make_env("pick-place", &cfg).unwrap();
    let mut successes = 0;
    for (i, item) in ["tomato sauce", "butter", "chocolate pudding"].iter().enumerate() {
        for s in 0..4u64 {
            let seed = 1_000_000 + 10 * i as u64 + s;
            let opts = ResetOptions { task: Some((*item).into()), ..Default::default() };
            env.reset(seed, &opts).unwrap();
            let mut phases = Vec::new();
            loop {
                let a = env.expert_action();
                let st = env.step(&a).unwrap();
                phases.push(st.info.privileged_phase.unwrap());
                successes += usize::from(st.info.stages.success);
                if st.terminated || st.truncated {
                    break;
                }
            }
            if let Some(first) = phases.iter().position(|&p| p == place) {
                assert!(
                    phases[first..].iter().all(|&p| p == place),
                    "{item} seed {seed}: phases after reaching place {:?}",
                    &phases[first..]
                );
            }
        }
    }
    assert!(successes >= 10, "the expert succeeded in {successes} of 12 episodes");
}
