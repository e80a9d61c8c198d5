//! Algorithm 1 with scripted generalist, specialists and selector.

mod common;

use common::*;
use routerlt_core::*;

fn ids(v: &[u8]) -> Vec<ControllerId> {
    v.iter().map(|&x| ControllerId(x)).collect()
}

struct Run {
    actions: Vec<Vec<f32>>,
    outs: Vec<StepOutput>,
    vla: ScriptedVla,
}

fn run(cfg: RuntimeConfig, schedule: Vec<ControllerId>, steps: u64, horizon: usize, c: usize) -> Run {
    let mut rt = Runtime::new(cfg).unwrap();
    let mut vla = ScriptedVla { horizon, ..Default::default() };
    let mut s1 = ScriptedSpecialist { k: 1, c, nan: false };
    let mut sel = ScheduleSelector { schedule, m: 1 };
    let (mut actions, mut outs) = (Vec::new(), Vec::new());
    for t in 0..steps {
        let mut specs: [&mut dyn Specialist; 1] = [&mut s1];
        let mut ctl = Controllers { generalist: &mut vla, specialists: &mut specs, selector: &mut sel };
        let out = rt.step(&mut ctl, &obs(t), None).unwrap();
        actions.push(rt.action().to_vec());
        outs.push(out);
    }
    Run { actions, outs, vla }
}

#[test]
fn switch_in_mid_chunk_takes_effect_at_the_next_action() {
    // C_VLA = 10, switch to π1 at t = 3 (mid-chunk), back at t = 6.
    let sched = ids(&[0, 0, 0, 1, 1, 1, 0, 0, 0, 0, 0, 0]);
    let r = run(config(1, 10, 5, 1), sched, 12, 20, 5);
    // t = 0..2 from the VLA plan created at 0.
    for t in 0..3 {
        assert_eq!(r.actions[t], vec![1000.0, t as f32]);
    }
    // t = 3: the stale VLA suffix is gone; π1's chunk built on z_3 executes immediately.
    assert_eq!(r.actions[3], vec![2003.0, 0.0]);
    assert_eq!(r.actions[5], vec![2003.0, 2.0]);
    // t = 6: back to a fresh VLA proposal at once, not at the next replan boundary.
    assert_eq!(r.actions[6], vec![1006.0, 0.0]);
    assert_eq!(r.outs[6].controller, ControllerId::GENERALIST);
    assert_eq!(r.outs[6].phase, Phase::Post);
}

#[test]
fn generalist_forwards_follow_algorithm_1() {
    // Δ_r = 1: one prefix pass per step (decision), shared with the refill on the same observation.
    let sched = ids(&[0, 0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0]);
    let r = run(config(1, 4, 3, 1), sched, 12, 8, 3);
    assert_eq!(r.vla.encodes, 12);
    assert!(r.outs.iter().all(|o| o.generalist_forwards == 1));
    // Proposals: refills only. VLA plans at 0 (4 long) → refill at … let the trace count them.
    let refills = r.outs.iter().filter(|o| o.new_plan).count() as u32;
    assert_eq!(r.vla.proposals, refills);
    // Plans: VLA@0 (t0–2, cut by the switch), π1@3 (3–5), π1@6 (6–8), VLA@9 (9–11).
    let starts: Vec<u64> = r.outs.iter().filter(|o| o.new_plan).map(|o| o.t).collect();
    assert_eq!(starts, vec![0, 3, 6, 9]);
}

#[test]
fn decision_interval_holds_the_controller_between_decisions() {
    // Δ_r = 5: the schedule says π1 at t = 2 but no decision happens until t = 5.
    let sched = ids(&[0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0]);
    let mut cfg = config(5, 10, 5, 1);
    cfg.stride = 5;
    let r = run(cfg, sched, 15, 20, 5);
    let ctrl: Vec<u8> = r.outs.iter().map(|o| o.controller.0).collect();
    assert_eq!(ctrl, vec![0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0]);
    // Prefix passes: decisions at 0, 5, 10 (each shared with the refill there); no other refill was needed.
    assert_eq!(r.vla.encodes, 3);
    assert_eq!(r.outs.iter().filter(|o| o.decision).count(), 3);
}

#[test]
fn refill_between_decisions_costs_one_forward() {
    // Δ_r = 10, C_VLA = 3: refills at 3, 6, 9 are not decisions and need their own prefix pass.
    let mut cfg = config(10, 3, 3, 1);
    cfg.stride = 10;
    let r = run(cfg, vec![], 10, 5, 3);
    assert_eq!(r.vla.encodes, 4);
    assert_eq!(r.vla.proposals, 4);
}

#[test]
fn faults_never_reach_the_actuator() {
    let mut rt = Runtime::new(config(1, 5, 2, 1)).unwrap();
    let mut vla = ScriptedVla { horizon: 5, nan_proposals_left: 1, ..Default::default() };
    let mut s1 = ScriptedSpecialist { k: 1, c: 2, nan: true };
    let mut sel = ScheduleSelector { schedule: ids(&[0, 1, 1]), m: 1 };
    let mut faults = Vec::new();
    for t in 0..3 {
        let mut specs: [&mut dyn Specialist; 1] = [&mut s1];
        let mut ctl = Controllers { generalist: &mut vla, specialists: &mut specs, selector: &mut sel };
        let out = rt.step(&mut ctl, &obs(t), None).unwrap();
        assert!(rt.action().iter().all(|v| v.is_finite()));
        faults.push(out.faults);
        if t == 1 {
            // π1's non-finite chunk was replaced by the generalist reference, flagged as a fallback.
            assert!(out.provenance.fallback && out.provenance.controller.is_generalist());
            assert_eq!(rt.action(), &[1001.0, 0.0]);
        }
    }
    assert!(faults[0].bad_proposal, "the NaN proposal was discarded and the generalist replanned");
    assert!(!faults[0].hold);
    assert!(faults[1].bad_specialist_chunk);
}

#[test]
fn actions_are_clamped_and_reported() {
    let mut cfg = config(1, 5, 2, 1);
    cfg.action_high = vec![500.0, 500.0];
    let mut rt = Runtime::new(cfg).unwrap();
    let mut vla = ScriptedVla { horizon: 5, ..Default::default() };
    let mut s1 = ScriptedSpecialist { k: 1, c: 2, nan: false };
    let mut sel = ScheduleSelector { schedule: vec![], m: 1 };
    let mut specs: [&mut dyn Specialist; 1] = [&mut s1];
    let mut ctl = Controllers { generalist: &mut vla, specialists: &mut specs, selector: &mut sel };
    let out = rt.step(&mut ctl, &obs(0), None).unwrap();
    assert!(out.faults.clamped);
    assert_eq!(rt.action(), &[500.0, 0.0]);
}

#[test]
fn mismatched_bank_is_an_error_not_a_panic() {
    let mut rt = Runtime::new(config(1, 5, 2, 2)).unwrap();
    let mut vla = ScriptedVla { horizon: 5, ..Default::default() };
    let mut s1 = ScriptedSpecialist { k: 1, c: 2, nan: false };
    let mut sel = ScheduleSelector { schedule: vec![], m: 2 };
    let mut specs: [&mut dyn Specialist; 1] = [&mut s1];
    let mut ctl = Controllers { generalist: &mut vla, specialists: &mut specs, selector: &mut sel };
    assert!(matches!(rt.step(&mut ctl, &obs(0), None), Err(RuntimeError::Mismatch(_))));
}

#[test]
fn a_specialist_of_another_chunk_length_is_refused_before_anything_runs() {
    // The config deploys C = 3; the specialist was built for C = 5.
    let mut rt = Runtime::new(config(1, 5, 3, 1)).unwrap();
    let mut vla = ScriptedVla { horizon: 5, ..Default::default() };
    let mut s1 = ScriptedSpecialist { k: 1, c: 5, nan: false };
    let mut sel = ScheduleSelector { schedule: vec![], m: 1 };
    let mut specs: [&mut dyn Specialist; 1] = [&mut s1];
    let mut ctl = Controllers { generalist: &mut vla, specialists: &mut specs, selector: &mut sel };
    let e = rt.check_controllers(&ctl).unwrap_err();
    assert!(e.to_string().contains("specialist 1 emits chunks of C = 5, the config has C = 3"), "{e}");
    // A step refuses it too, before the generalist is asked for anything.
    assert!(matches!(rt.step(&mut ctl, &obs(0), None), Err(RuntimeError::Mismatch(_))));
    assert_eq!(vla.encodes, 0);
    // The matching length passes.
    let mut ok = ScriptedSpecialist { k: 1, c: 3, nan: false };
    let mut specs: [&mut dyn Specialist; 1] = [&mut ok];
    let ctl = Controllers { generalist: &mut vla, specialists: &mut specs, selector: &mut sel };
    rt.check_controllers(&ctl).unwrap();
}

#[test]
fn invalid_config_names_the_field() {
    let mut cfg = config(5, 5, 2, 1);
    cfg.stride = 7;
    let err = Runtime::new(cfg).err().unwrap();
    assert!(matches!(err, ConfigError::Runtime { field: "stride", .. }), "{err}");
    assert!(err.message().contains("multiple of delta_r"));
    let mut cfg = config(1, 0, 2, 1);
    cfg.c_vla = 0;
    assert_eq!(Runtime::new(cfg).err().unwrap().field(), "c_vla");
}
