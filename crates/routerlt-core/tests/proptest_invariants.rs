//! Property tests: stabilizer guards and queue provenance under random schedules.

mod common;

use common::*;
use proptest::prelude::*;
use routerlt_core::*;

fn eta_strategy() -> impl Strategy<Value = StabilizerParams> {
    (0.0f32..=1.0, 0.0f32..=1.0, 1u32..5, 1u32..5, 0u32..6).prop_map(|(a, b, d_enter, d_exit, d_occ)| {
        StabilizerParams { tau_enter: a.max(b), tau_exit: a.min(b), d_enter, d_exit, d_occ }
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Binary guards: every entry is preceded by d_enter confirming decisions; every exit by d_exit confirming
    /// decisions with m ≥ d_occ; no transition happens otherwise; ACTIVE never re-enters.
    #[test]
    fn binary_guards(eta in eta_strategy(), ps in prop::collection::vec(prop_oneof![0.0f32..=1.0, Just(f32::NAN)], 1..120)) {
        let mut s = Stabilizer::new(eta, 1).unwrap();
        let mut prev = Phase::Pre;
        let mut last_entry = 0usize;
        for (i, &p) in ps.iter().enumerate() {
            let ph = s.decide_binary(p);
            let run_above = ps[..=i].iter().rev().take_while(|&&q| q.is_finite() && q >= eta.tau_enter).count();
            let run_below = ps[..=i].iter().rev().take_while(|&&q| !q.is_finite() || q < eta.tau_exit).count();
            match (prev, ph) {
                (Phase::Pre | Phase::Post, Phase::Active(_)) => {
                    prop_assert!(run_above >= eta.d_enter as usize);
                    last_entry = i;
                }
                (Phase::Active(_), Phase::Post) => {
                    prop_assert!(run_below >= eta.d_exit as usize);
                    prop_assert!(i - last_entry >= eta.d_occ as usize);
                }
                (Phase::Active(_), Phase::Active(_)) => {
                    // Held: the exit guard must not have been satisfied.
                    prop_assert!(!(run_below >= eta.d_exit as usize && i - last_entry >= eta.d_occ as usize));
                }
                (Phase::Pre | Phase::Post, other) => {
                    prop_assert!(run_above < eta.d_enter as usize);
                    prop_assert_eq!(other, prev);
                }
                (Phase::Active(_), Phase::Pre) => prop_assert!(false, "never back to PRE"),
            }
            prev = ph;
        }
    }

    /// d_occ never delays an entry: the phase sequence with any d_occ enters at the same decisions as with 0
    /// up to the first exit.
    #[test]
    fn occupancy_never_delays_entry(eta in eta_strategy(), ps in prop::collection::vec(0.0f32..=1.0, 1..80)) {
        let mut a = Stabilizer::new(eta, 1).unwrap();
        let mut b = Stabilizer::new(StabilizerParams { d_occ: 0, ..eta }, 1).unwrap();
        for &p in &ps {
            let (pa, pb) = (a.decide_binary(p), b.decide_binary(p));
            if pb == Phase::Post { break; }
            prop_assert_eq!(pa, pb);
        }
    }

    /// Multi: never a direct specialist→specialist switch; re-entry from POST is possible.
    #[test]
    fn multi_never_switches_directly(eta in eta_strategy(), ps in prop::collection::vec(prop::collection::vec(0.0f32..=1.0, 3), 1..100)) {
        let mut s = Stabilizer::new(eta, 3).unwrap();
        let mut prev = Phase::Pre;
        for raw in &ps {
            let total: f32 = raw.iter().sum::<f32>() + 1e-3;
            let post: Vec<f32> = std::iter::once(1e-3 / total).chain(raw.iter().map(|v| v / total)).collect();
            let ph = s.decide(&post);
            if let (Phase::Active(a), Phase::Active(b)) = (prev, ph) {
                prop_assert_eq!(a, b);
            }
            prev = ph;
        }
    }

    /// Under random ownership schedules, Δ_r and chunk lengths, the audit never fires, every executed action
    /// belongs to the newest plan of the current controller, and the trace verifies clean.
    #[test]
    fn queue_provenance(
        sched in prop::collection::vec(0u8..3, 1..60),
        delta_r in 1usize..4,
        c_vla in 1usize..8,
        c in 1usize..6,
    ) {
        let schedule: Vec<ControllerId> = sched.iter().map(|&k| ControllerId(k)).collect();
        let mut cfg = config(delta_r, c_vla, c, 2);
        cfg.stride = delta_r;
        let mut rt = Runtime::new(cfg).unwrap();
        let mut vla = ScriptedVla { horizon: 8, ..Default::default() };
        let mut s1 = ScriptedSpecialist { k: 1, c, nan: false };
        let mut s2 = ScriptedSpecialist { k: 2, c, nan: false };
        let mut sel = ScheduleSelector { schedule: schedule.clone(), m: 2 };
        let mut trace = EpisodeTrace::default();
        let mut newest_plan_created = 0;
        for t in 0..schedule.len() as u64 {
            let mut specs: [&mut dyn Specialist; 2] = [&mut s1, &mut s2];
            let mut ctl = Controllers { generalist: &mut vla, specialists: &mut specs, selector: &mut sel };
            let out = rt.step(&mut ctl, &obs(t), None).unwrap();
            if out.new_plan { newest_plan_created = t; }
            prop_assert_eq!(out.provenance.controller, out.controller);
            prop_assert_eq!(out.provenance.created_at, newest_plan_created);
            // The action value encodes its producer: 1000 + t for the VLA, 2000·k + z for π_k.
            let a0 = rt.action()[0];
            let producer = if a0 >= 2000.0 { ((a0 - (a0 % 2000.0)) / 2000.0) as u8 } else { 0 };
            prop_assert_eq!(producer, out.controller.0);
            trace.push(TraceRecord::new(0, &out, rt.posterior(), rt.action(), 0.0, false, None));
        }
        let rep = trace.verify_provenance();
        prop_assert!(rep.violations.is_empty(), "{:?}", rep.violations);
    }
}

#[test]
fn trace_verifier_catches_a_superseded_action() {
    let rec = |t: u64, plan_id: u64, created: u64, idx: u32| TraceRecord {
        episode: 0,
        t,
        controller: ControllerId(0),
        phase: "PRE".into(),
        p: PosteriorRecord::Binary(0.0),
        decision: true,
        plan_id,
        plan_controller: ControllerId(0),
        plan_created_at: created,
        action_index: idx,
        fallback: false,
        action: vec![0.0],
        reward: 0.0,
        done: false,
        privileged_phase: None,
        faults: vec![],
    };
    let trace = EpisodeTrace { records: vec![rec(0, 0, 0, 0), rec(1, 1, 1, 0), rec(2, 0, 0, 2)] };
    let rep = trace.verify_provenance();
    assert_eq!((rep.episodes_checked, rep.steps_checked), (1, 3));
    assert!(rep.violations.iter().any(|v| v.contains("t 2") && v.contains("after a newer plan")), "{rep:?}");
    let clean = EpisodeTrace { records: trace.records[..2].to_vec() };
    assert!(clean.verify_provenance().violations.is_empty());
    let mut io = Vec::new();
    trace.write_jsonl(&mut io).unwrap();
    let back = EpisodeTrace::read_jsonl(&mut io.as_slice()).unwrap();
    assert_eq!(back, trace);
}
