//! Behaviour of the rapier tasks: determinism, physical precision, bad input, experts, phases.

use routerlt_core::{ControllerId, Env, EnvError, ResetOptions, Step};
use routerlt_sim::cable::{self, CableInsertion};
use routerlt_sim::pick_place::{self, PickPlace};
use routerlt_sim::{SimConfig, SimEnv, height_rule_controller, make_env};

fn no_render() -> SimConfig {
    SimConfig { render: false, ..Default::default() }
}

fn rollout(env: &mut dyn SimEnv, seed: u64, opts: &ResetOptions, steps: usize) -> Vec<Step> {
    env.reset(seed, opts).unwrap();
    let mut out = Vec::new();
    for _ in 0..steps {
        let a = env.expert_action();
        let s = env.step(&a).unwrap();
        let done = s.terminated || s.truncated;
        out.push(s);
        if done {
            break;
        }
    }
    out
}

#[test]
fn same_seed_and_actions_give_bitwise_identical_episodes() {
    for task in ["pick-place", "cable-insertion"] {
        let cfg = SimConfig { image_size: 24, expert_noise: 0.2, render: true };
        let mut a = make_env(task, &cfg).unwrap();
        let mut b = make_env(task, &cfg).unwrap();
        let ra = rollout(a.as_mut(), 11, &ResetOptions::default(), 40);
        let rb = rollout(b.as_mut(), 11, &ResetOptions::default(), 40);
        assert_eq!(ra.len(), rb.len());
        for (x, y) in ra.iter().zip(&rb) {
            assert_eq!(x.observation, y.observation, "{task}: observations differ");
            assert_eq!(x.reward.to_bits(), y.reward.to_bits());
            assert_eq!(x.info, y.info);
        }
        // Re-running on the same instance after other episodes gives the same episode again.
        rollout(a.as_mut(), 12, &ResetOptions::default(), 10);
        let rc = rollout(a.as_mut(), 11, &ResetOptions::default(), 40);
        assert_eq!(ra, rc, "{task}: reset does not restore the episode");
        // A different seed is a different scene.
        let rd = rollout(b.as_mut(), 13, &ResetOptions::default(), 1);
        assert_ne!(ra[0].observation.proprio, rd[0].observation.proprio);
    }
}

/// Push the held connector straight down at the given offset from the port axis.
fn seat_attempt(offset: [f32; 2]) -> (bool, f32) {
    let mut e = CableInsertion::new(&no_render());
    e.reset(0, &ResetOptions { entry_state: Some("insertion".into()), ..Default::default() }).unwrap();
    // Let the grasp settle after the handoff, then place exactly.
    e.place_held_connector(offset, 0.0).unwrap();
    for _ in 0..3 {
        e.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).unwrap();
    }
    e.place_held_connector(offset, 0.0).unwrap();
    let mut inserted = false;
    for _ in 0..15 {
        let s = e.step(&[0.0, 0.0, -0.3, 0.0, 0.0, 0.0, 1.0]).unwrap();
        inserted |= s.info.stages.inserted;
    }
    (inserted, e.connector_pose().unwrap().translation.z)
}

#[test]
fn connector_aligned_within_0_3_mm_seats() {
    for off in [[0.0, 0.0], [0.0003, 0.0], [0.0, -0.0003], [0.0002, 0.0002]] {
        let (inserted, z) = seat_attempt(off);
        assert!(inserted, "offset {off:?}: not seated (plug bottom at {z})");
    }
}

#[test]
fn connector_offset_by_2_mm_jams_on_the_rim() {
    for off in [[0.002, 0.0], [0.0, 0.002], [-0.002, 0.0]] {
        let (inserted, z) = seat_attempt(off);
        assert!(!inserted, "offset {off:?}: seated although 2 mm off");
        assert!(z > cable::PORT_TOP - 0.002, "offset {off:?}: plug went {z} m deep");
    }
}

/// Descend onto the target with a lateral offset along the closing axis, stopping on finger contact (as a
/// force-limited arm would), and close: a grasp scripted by hand, not by the expert.
fn scripted_close(offset_x: f32) -> PickPlace {
    let mut e = PickPlace::new(&no_render());
    e.reset(0, &ResetOptions { task: Some("alphabet soup".into()), ..Default::default() }).unwrap();
    e.place_gripper_at_grasp([offset_x, 0.0], 0.05).unwrap();
    let grasp = e.grasp_height().unwrap();
    for _ in 0..20 {
        let s = e.step(&[0.0, 0.0, -0.3, 0.0, 0.0, 0.0, -1.0]).unwrap();
        if e.fingers_touch_items() || s.observation.proprio[2] <= grasp + 0.0005 {
            break;
        }
    }
    for _ in 0..6 {
        e.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).unwrap();
    }
    e
}

/// [`scripted_close`], then lift 8 cm. Returns whether the item was picked.
fn grasp_attempt(offset_x: f32) -> bool {
    let mut e = scripted_close(offset_x);
    let mut picked = false;
    for _ in 0..8 {
        picked |= e.step(&[0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]).unwrap().info.stages.picked;
    }
    picked
}

/// DAgger labels another policy's states: once *that* policy has closed the gripper on the item (here a scripted
/// grasp the expert never saw), the expert must carry on lifting, not tell it to open and re-approach.
#[test]
fn the_expert_lifts_an_item_another_policy_has_gripped() {
    let mut e = scripted_close(0.0);
    let label = e.expert_action();
    assert!(label[6] > 0.0, "the expert keeps the grip closed: {label:?}");
    assert!(label[2] > 0.0, "and lifts: {label:?}");
}

#[test]
fn centred_grasp_lifts_the_item() {
    assert!(grasp_attempt(0.0));
}

#[test]
fn grasp_offset_by_more_than_half_a_finger_width_fails() {
    // Fingers are 20 mm wide; 12 mm off along the closing axis puts a finger on the can's lid.
    assert!(!grasp_attempt(0.012));
    assert!(!grasp_attempt(-0.012));
}

#[test]
fn bad_actions_are_errors_and_out_of_range_is_clamped() {
    for task in ["pick-place", "cable-insertion"] {
        let mut e = make_env(task, &no_render()).unwrap();
        assert_eq!(e.step(&[0.0; 7]).unwrap_err(), EnvError::NotRunning);
        e.reset(0, &ResetOptions::default()).unwrap();
        assert_eq!(e.step(&[0.0; 6]).unwrap_err(), EnvError::ActionLength { expected: 7, got: 6 });
        assert_eq!(e.step(&[0.0; 8]).unwrap_err(), EnvError::ActionLength { expected: 7, got: 8 });
        let mut nan = [0.0; 7];
        nan[3] = f32::NAN;
        assert_eq!(e.step(&nan).unwrap_err(), EnvError::NonFiniteAction { index: 3 });
        nan[3] = f32::NEG_INFINITY;
        assert_eq!(e.step(&nan).unwrap_err(), EnvError::NonFiniteAction { index: 3 });
        let before = e.step(&[0.0; 7]).unwrap().observation.proprio;
        let s = e.step(&[0.0, 0.0, 5.0, 0.0, 0.0, 0.0, -1.0]).unwrap();
        assert!(s.info.action_clamped);
        // Clamped to +1: at most 1 cm up per step.
        assert!(
            s.observation.proprio[2] - before[2] <= 0.0101,
            "{task}: {} → {}",
            before[2],
            s.observation.proprio[2]
        );
        assert!(!e.step(&[0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0]).unwrap().info.action_clamped);
    }
}

#[test]
fn bad_reset_options_are_errors() {
    let mut pp = make_env("pick-place", &no_render()).unwrap();
    let bad = |o: ResetOptions, e: &mut dyn SimEnv| matches!(e.reset(0, &o), Err(EnvError::BadOption(_)));
    assert!(bad(ResetOptions { task: Some("pizza".into()), ..Default::default() }, pp.as_mut()));
    assert!(bad(ResetOptions { entry_state: Some("insertion".into()), ..Default::default() }, pp.as_mut()));
    assert!(bad(ResetOptions { init_state: Some(vec![0.0]), ..Default::default() }, pp.as_mut()));
    let mut ci = make_env("cable-insertion", &no_render()).unwrap();
    assert!(bad(ResetOptions { protocol: Some("teleop".into()), ..Default::default() }, ci.as_mut()));
    assert!(bad(ResetOptions { entry_state: Some("place".into()), ..Default::default() }, ci.as_mut()));
    assert!(make_env("nope", &no_render()).is_err());
    assert!(make_env("pendulum", &SimConfig { expert_noise: f32::NAN, ..Default::default() }).is_err());
}

#[test]
fn instruction_names_the_target_and_cameras_have_the_configured_size() {
    let cfg = SimConfig { image_size: 32, ..Default::default() };
    let mut e = PickPlace::new(&cfg);
    let (obs, info) =
        e.reset(5, &ResetOptions { task: Some("tomato sauce".into()), ..Default::default() }).unwrap();
    assert_eq!(obs.instruction, "pick up the tomato sauce and place it in the basket");
    assert_eq!(obs.images.len(), 2);
    assert_eq!(obs.proprio.len(), 8);
    assert_eq!(info.privileged_phase, Some(0));
    for (img, name) in obs.images.iter().zip(["agentview", "wrist"]) {
        assert_eq!((img.name.as_str(), img.width, img.height, img.rgb.len()), (name, 32, 32, 32 * 32 * 3));
    }
    // The scene is not a flat colour: table, basket and items all show up.
    let mut colours: Vec<&[u8]> = obs.images[0].rgb.chunks(3).collect();
    colours.sort();
    colours.dedup();
    assert!(colours.len() > 20, "only {} distinct colours", colours.len());
}

#[test]
fn pick_place_expert_solves_most_seeds_with_phases_in_order() {
    let mut e = make_env("pick-place", &no_render()).unwrap();
    let spec = e.spec().clone();
    assert_eq!(spec.controller_of_phase(spec.phase_index("pickup").unwrap()), ControllerId::specialist(0));
    assert_eq!(spec.controller_of_phase(spec.phase_index("transport").unwrap()), ControllerId::GENERALIST);
    let mut ok = 0;
    for seed in 0..20 {
        let steps = rollout(e.as_mut(), 100 + seed, &ResetOptions::default(), 300);
        let last = steps.last().unwrap();
        if last.info.stages.success {
            ok += 1;
            assert!(last.terminated && last.reward == 1.0);
            let mut seen = [false; 4];
            for s in &steps {
                seen[s.info.privileged_phase.unwrap() as usize] = true;
            }
            assert_eq!(seen, [true; 4], "seed {seed}: a phase never showed");
            assert!(steps.iter().any(|s| s.info.stages.picked));
        }
    }
    assert!(ok >= 19, "expert solved only {ok}/20");
}

#[test]
fn cable_expert_solves_most_seeds_and_labels_match_the_height_rule() {
    for protocol in ["operator-aligned", "autonomous"] {
        let mut e = make_env("cable-insertion", &no_render()).unwrap();
        let spec = e.spec().clone();
        let opts = ResetOptions { protocol: Some(protocol.into()), ..Default::default() };
        let mut ok = 0;
        for seed in 0..10 {
            let (obs0, info0) = e.reset(200 + seed, &opts).unwrap();
            assert_eq!(height_rule_controller(&obs0, &info0), ControllerId::GENERALIST);
            let mut owners = Vec::new();
            loop {
                let a = e.expert_action();
                let s = e.step(&a).unwrap();
                let oracle = height_rule_controller(&s.observation, &s.info);
                assert_eq!(oracle, spec.controller_of_phase(s.info.privileged_phase.unwrap()));
                if owners.last() != Some(&oracle) {
                    owners.push(oracle);
                }
                if s.terminated || s.truncated {
                    ok += s.info.stages.success as u32;
                    break;
                }
            }
            assert!(
                owners.contains(&ControllerId::specialist(0)),
                "{protocol} seed {seed}: π1 never owned control"
            );
        }
        assert!(ok >= 8, "{protocol}: expert solved only {ok}/10");
    }
}

#[test]
fn entry_states_start_in_their_phase() {
    let mut pp = make_env("pick-place", &no_render()).unwrap();
    let (obs, info) =
        pp.reset(3, &ResetOptions { entry_state: Some("pickup".into()), ..Default::default() }).unwrap();
    assert_eq!((obs.t, info.privileged_phase), (0, Some(1)));
    let mut ci = make_env("cable-insertion", &no_render()).unwrap();
    let (obs, info) =
        ci.reset(3, &ResetOptions { entry_state: Some("pickup".into()), ..Default::default() }).unwrap();
    assert_eq!((obs.t, info.privileged_phase), (0, Some(1)));
    let (obs, info) =
        ci.reset(3, &ResetOptions { entry_state: Some("insertion".into()), ..Default::default() }).unwrap();
    assert_eq!((obs.t, info.privileged_phase), (0, Some(3)));
    assert!(info.stages.at_fixture && !info.stages.inserted);
    // From the insertion entry the expert finishes the job.
    let mut done = false;
    for _ in 0..pick_place::MAX_STEPS {
        let a = ci.expert_action();
        let s = ci.step(&a).unwrap();
        if s.terminated || s.truncated {
            done = s.info.stages.success;
            break;
        }
    }
    assert!(done);
}

#[test]
fn pick_place_state_is_the_target_pose_then_the_tcp_pose() {
    let mut e = PickPlace::new(&no_render());
    let (obs, info) = e.reset(3, &ResetOptions::default()).unwrap();
    let check = |state: &Option<Vec<f64>>, e: &PickPlace, tcp: &[f32]| {
        let x = state.as_ref().expect("pick-place exposes its state");
        let p = e.target_pose().unwrap().translation;
        assert_eq!(x.len(), 8, "item xyz, item yaw, TCP xyz, TCP yaw");
        assert_eq!(&x[..3], &[f64::from(p.x), f64::from(p.y), f64::from(p.z)]);
        for (a, b) in x[4..7].iter().zip(tcp) {
            assert!((a - f64::from(*b)).abs() < 1e-6, "TCP {a} vs proprio {b}");
        }
        assert!(x[7].is_finite() && x[7].abs() <= std::f64::consts::PI + 1e-6, "TCP yaw {}", x[7]);
    };
    check(&info.state, &e, &obs.proprio[..3]);
    let a = e.expert_action();
    let s = e.step(&a).unwrap();
    check(&s.info.state, &e, &s.observation.proprio[..3]);
}

/// LIBERO-style init states: one nominal layout per task, perturbed by at most the jitter per episode; another
/// task is another layout; `layout=random` is not tied to the task; unknown layouts are refused.
#[test]
fn pick_place_layouts_are_per_task_and_init_states_only_perturb_them() {
    let mut e = PickPlace::new(&no_render());
    let target_xy = |e: &mut PickPlace, seed: u64, item: &str, layout: Option<&str>| {
        let mut o = ResetOptions { task: Some(item.into()), ..Default::default() };
        if let Some(l) = layout {
            o.extra.insert("layout".into(), l.into());
        }
        e.reset(seed, &o).unwrap();
        let p = e.target_pose().unwrap().translation;
        (p.x, p.y)
    };
    let r = pick_place::INIT_JITTER_POS * 2.0_f32.sqrt() * 2.0 + 1e-3;
    let a: Vec<_> = (0..8).map(|s| target_xy(&mut e, s, "ketchup", None)).collect();
    for p in &a[1..] {
        assert!(((p.0 - a[0].0).powi(2) + (p.1 - a[0].1).powi(2)).sqrt() <= r, "{p:?} vs {:?}", a[0]);
    }
    assert!(a.windows(2).any(|w| w[0] != w[1]), "init states must differ");
    let b = target_xy(&mut e, 0, "milk", None);
    let spread =
        |v: &[(f32, f32)]| v.iter().map(|p| (p.0 - v[0].0).abs().max((p.1 - v[0].1).abs())).fold(0.0, f32::max);
    let rand: Vec<_> = (0..8).map(|s| target_xy(&mut e, s, "ketchup", Some("random"))).collect();
    assert!(spread(&rand) > r, "random layouts must move the target beyond the jitter");
    assert!(a[0] != b);
    let mut bad = ResetOptions::default();
    bad.extra.insert("layout".into(), "lab".into());
    assert!(matches!(e.reset(0, &bad), Err(EnvError::BadOption(m)) if m.contains("layout")));
}

/// Cable-insertion's init states perturb one nominal layout (connector and port within their jitter of the
/// nominal poses); `layout=random` restores the wide draw; unknown layouts are refused.
#[test]
fn cable_init_states_only_perturb_the_nominal_layout() {
    let mut e = CableInsertion::new(&no_render());
    let draw = |e: &mut CableInsertion, seed: u64, layout: Option<&str>| {
        let mut o = ResetOptions::default();
        if let Some(l) = layout {
            o.extra.insert("layout".into(), l.into());
        }
        e.reset(seed, &o).unwrap();
        let c = e.connector_pose().unwrap();
        let p = e.port().unwrap();
        (c.translation.x, c.translation.y, routerlt_sim::world::yaw_of(c.rotation), p.x, p.y)
    };
    let settle = 2e-3;
    let nominal: Vec<_> = (0..12).map(|s| draw(&mut e, s, None)).collect();
    for d in &nominal {
        assert!((d.0 - cable::CONNECTOR_NOMINAL[0]).abs() <= cable::INIT_JITTER_POS + settle, "{d:?}");
        assert!((d.1 - cable::CONNECTOR_NOMINAL[1]).abs() <= cable::INIT_JITTER_POS + settle, "{d:?}");
        assert!(d.2.abs() <= cable::INIT_JITTER_YAW + 0.01, "{d:?}");
        assert!((d.3 - cable::PORT_NOMINAL[0]).abs() <= cable::INIT_JITTER_PORT, "{d:?}");
        assert!((d.4 - cable::PORT_NOMINAL[1]).abs() <= cable::INIT_JITTER_PORT, "{d:?}");
    }
    assert!(nominal.windows(2).all(|w| w[0] != w[1]), "init states must differ");
    let wide: Vec<_> = (0..12).map(|s| draw(&mut e, s, Some("random"))).collect();
    let out_of_jitter = |d: &(f32, f32, f32, f32, f32)| {
        (d.0 - cable::CONNECTOR_NOMINAL[0]).abs().max((d.1 - cable::CONNECTOR_NOMINAL[1]).abs())
            > cable::INIT_JITTER_POS + settle
    };
    assert!(wide.iter().any(out_of_jitter), "layout=random must reach beyond the jitter");
    let mut bad = ResetOptions::default();
    bad.extra.insert("layout".into(), "lab".into());
    assert!(matches!(e.reset(0, &bad), Err(EnvError::BadOption(m)) if m.contains("layout")));
}

#[test]
fn a_recorded_pickup_entry_puts_the_tcp_at_its_offset_and_yaw_from_the_item() {
    use routerlt_sim::pick_place::ENTRY_OFFSET;
    let mut pp = make_env("pick-place", &no_render()).unwrap();
    let mut opts =
        ResetOptions { task: Some("butter".into()), entry_state: Some("pickup".into()), ..Default::default() };
    opts.extra.insert(ENTRY_OFFSET.into(), "0.012,-0.008,0.03,0.2".into());
    let (_, info) = pp.reset(3, &opts).unwrap();
    let s = info.state.expect("pick-place reports the target and TCP poses");
    assert_eq!(s.len(), 8);
    // The offset is in the item's frame: rotate the world offset back by the item's yaw.
    let (sin, cos) = s[3].sin_cos();
    let (dx, dy) = (s[4] - s[0], s[5] - s[1]);
    let (x, y) = (cos * dx + sin * dy, -sin * dx + cos * dy);
    assert!((x - 0.012).abs() < 1e-4 && (y + 0.008).abs() < 1e-4, "{s:?}");
    assert!((s[6] - s[2] - 0.03).abs() < 1e-4, "{s:?}");
    let dyaw =
        (s[7] - s[3] + std::f64::consts::FRAC_PI_2).rem_euclid(std::f64::consts::PI) - std::f64::consts::FRAC_PI_2;
    assert!((dyaw - 0.2).abs() < 1e-3, "yaw offset {dyaw}");
    // Out-of-range or malformed offsets are a bad option naming the key.
    for bad in ["0.5,0,0", "0,0", "a,b,c", "0,0,0,9"] {
        opts.extra.insert(ENTRY_OFFSET.into(), bad.into());
        match pp.reset(3, &opts) {
            Err(EnvError::BadOption(m)) => assert!(m.contains(ENTRY_OFFSET), "{m}"),
            other => panic!("{bad}: {other:?}"),
        }
    }
}

#[test]
fn the_time_limit_option_moves_the_truncation_step_and_bad_values_are_named() {
    use routerlt_sim::manip::TIME_LIMIT;
    for (task, item, max_steps) in [
        ("pick-place", Some("butter"), routerlt_sim::pick_place::MAX_STEPS),
        ("cable-insertion", None, routerlt_sim::cable::MAX_STEPS),
    ] {
        let mut env = make_env(task, &no_render()).unwrap();
        let steps_until_truncated = |env: &mut Box<dyn routerlt_sim::SimEnv>, opts: &ResetOptions| {
            env.reset(5, opts).unwrap();
            let still = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
            let mut n = 0u32;
            loop {
                n += 1;
                let s = env.step(&still).unwrap();
                assert!(!s.terminated, "{task}: holding still above the table ends nothing");
                if s.truncated {
                    return n;
                }
            }
        };
        let mut opts = ResetOptions { task: item.map(String::from), ..Default::default() };
        assert_eq!(steps_until_truncated(&mut env, &opts), max_steps, "{task}");
        opts.extra.insert(TIME_LIMIT.into(), "17".into());
        assert_eq!(steps_until_truncated(&mut env, &opts), 17, "{task}");
        assert_eq!(env.spec().max_steps, max_steps, "{task}: the spec's horizon is unchanged");
        for bad in ["0", "-3", "x", "100001"] {
            opts.extra.insert(TIME_LIMIT.into(), bad.into());
            match env.reset(5, &opts) {
                Err(EnvError::BadOption(m)) => assert!(m.contains(TIME_LIMIT) && m.contains(bad), "{task}: {m}"),
                other => panic!("{task} {bad}: {other:?}"),
            }
        }
    }
}

#[test]
fn cable_info_state_is_the_connector_then_the_tcp_as_pick_places_item_then_tcp() {
    let mut env = make_env("cable-insertion", &no_render()).unwrap();
    let opts = ResetOptions { entry_state: Some("pickup".into()), ..Default::default() };
    let (_, info) = env.reset(3, &opts).unwrap();
    let s = info.state.expect("cable exposes info.state");
    assert_eq!(s.len(), 8);
    // The pickup entry is the expert's pre-grasp pose ± 2 mm: the TCP straight above the connector.
    let lateral = ((s[4] - s[0]).powi(2) + (s[5] - s[1]).powi(2)).sqrt();
    assert!(lateral < 0.01, "TCP {:?} vs connector {:?}: {lateral} m apart laterally", &s[4..7], &s[..3]);
    assert!(s[6] > s[2], "the TCP is above the plug's bottom");
    let step = env.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]).unwrap();
    assert_eq!(step.info.state.map(|s| s.len()), Some(8), "every step carries it");
}
