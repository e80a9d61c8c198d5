//! Every demonstration of a task must turn the same way. Chocolate pudding's nominal yaw is ≈ π/2 from the
//! gripper's start, half its symmetry period, so an expert turning to the grasp yaw nearest the gripper's
//! *current* yaw would split its demonstrations, under the ±0.3 rad init perturbation, between turns of about +1.5
//! and −1.3 rad. A behaviour-cloned policy averages the two: trained on such demonstrations it picks the pudding in
//! 1–2 of 20 held-out episodes, against 19–20 of 20 for butter.

use routerlt_core::ResetOptions;
use routerlt_sim::pick_place::ITEMS;
use routerlt_sim::{SimConfig, make_env};

/// The expert's summed yaw command (rad) until it first closes the gripper, and whether the episode succeeded.
fn turn_and_success(env: &mut dyn routerlt_sim::SimEnv, item: &str, seed: u64) -> (f32, bool) {
    let opts = ResetOptions { task: Some(item.into()), ..Default::default() };
    env.reset(seed, &opts).unwrap();
    let (mut turn, mut closed, mut success) = (0.0f32, false, false);
    for _ in 0..300 {
        let a = env.expert_action();
        if a[6] > 0.0 {
            closed = true;
        }
        if !closed {
            // drot is scaled by 0.1 rad per unit (pick-place's gripper).
            turn += a[5] * 0.1;
        }
        let st = env.step(&a).unwrap();
        success |= st.info.stages.success;
        if st.terminated || st.truncated {
            break;
        }
    }
    (turn, success)
}

#[test]
fn every_demonstration_of_a_task_turns_the_same_way() {
    let cfg = SimConfig { render: false, ..SimConfig::default() };
    let mut env = make_env("pick-place", &cfg).unwrap();
    for item in ITEMS.iter().filter(|i| i.yaw_period() > 0.0) {
        let turns: Vec<f32> = (0..12).map(|s| turn_and_success(env.as_mut(), item.name, 1_000_000 + s).0).collect();
        let (lo, hi) = turns.iter().fold((f32::MAX, f32::MIN), |(lo, hi), &t| (lo.min(t), hi.max(t)));
        // The init perturbation moves the item's yaw by at most ±0.3 rad, so one task's turns span ≤ 0.6 rad
        // (plus the expert's 0.02 rad alignment tolerance); two branches would be ≥ π/2 apart.
        assert!(hi - lo < 0.7, "{}: turns {turns:?} take two directions", item.name);
    }
}

#[test]
fn the_expert_still_picks_and_places_the_pudding() {
    let cfg = SimConfig { render: false, ..SimConfig::default() };
    let mut env = make_env("pick-place", &cfg).unwrap();
    let ok = (0..10).filter(|&s| turn_and_success(env.as_mut(), "chocolate pudding", 1_000_000 + s).1).count();
    assert!(ok >= 9, "expert succeeded {ok}/10");
}
