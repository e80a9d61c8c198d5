//! The bridge end to end on loopback: the embedded pick-place env and a scripted generalist served by the Rust
//! servers, driven through the clients and the core runtime — the same path a remote LIBERO and SmolVLA take.

use routerlt_bridge::pb;
use routerlt_bridge::{
    ClientConfig, EnvExpectation, MeanPool, PROTOCOL_VERSION, RemoteEnv, RemoteGeneralist, ServeOptions, serve_env,
    serve_generalist,
};
use routerlt_core::*;
use std::time::Duration;

fn pick_place() -> Box<dyn routerlt_sim::SimEnv> {
    let cfg = routerlt_sim::SimConfig { image_size: 32, ..Default::default() };
    routerlt_sim::make_env("pick-place", &cfg).unwrap()
}

fn butter() -> ResetOptions {
    ResetOptions { task: Some("butter".into()), ..Default::default() }
}

fn fast(addr: std::net::SocketAddr) -> ClientConfig {
    ClientConfig {
        connect_timeout: Duration::from_secs(2),
        reset_timeout: Duration::from_secs(20),
        call_timeout: Duration::from_secs(10),
        ..ClientConfig::env(&addr.to_string())
    }
}

#[test]
fn remote_pick_place_replays_the_local_env_bitwise_through_a_phase_transition() {
    let server = serve_env(pick_place(), &ServeOptions::default()).unwrap();
    let mut remote = RemoteEnv::connect(fast(server.addr())).unwrap();
    let mut local = pick_place();
    assert_eq!(remote.spec(), local.spec());
    let (ro, ri) = remote.reset(7, &butter()).unwrap();
    let (lo, li) = local.reset(7, &butter()).unwrap();
    assert_eq!((ro, ri.clone()), (lo, li.clone()));
    let start = ri.privileged_phase;
    let mut changed_at = None;
    for t in 0..200 {
        let a = local.expert_action();
        let l = local.step(&a).unwrap();
        let r = remote.step(&a).unwrap();
        assert_eq!(r, l, "step {t}");
        if changed_at.is_none() && r.info.privileged_phase != start {
            changed_at = Some(t);
        }
        if changed_at.is_some() && t >= 20 {
            break;
        }
    }
    assert!(changed_at.is_some(), "the expert never left phase {start:?} within 200 steps");
}

#[test]
fn step_before_reset_and_bad_actions_are_errors_not_panics() {
    let server = serve_env(pick_place(), &ServeOptions::default()).unwrap();
    let mut remote = RemoteEnv::connect(fast(server.addr())).unwrap();
    assert_eq!(remote.step(&[0.0; 7]), Err(EnvError::NotRunning));
    remote.reset(1, &butter()).unwrap();
    assert_eq!(remote.step(&[0.0; 3]), Err(EnvError::ActionLength { expected: 7, got: 3 }));
    assert_eq!(remote.step(&[0.0, f32::NAN, 0., 0., 0., 0., 0.]), Err(EnvError::NonFiniteAction { index: 1 }));
    let e = remote.expert_action().unwrap_err().to_string();
    assert!(e.contains("no scripted expert"), "{e}");
    let bad = ResetOptions { task: Some("a unicorn".into()), ..Default::default() };
    assert!(matches!(remote.reset(1, &bad), Err(EnvError::BadOption(_))), "{:?}", remote.reset(1, &bad));
}

#[test]
fn a_server_killed_mid_episode_is_a_clear_error_and_a_restarted_one_is_redialled() {
    let server = serve_env(pick_place(), &ServeOptions::default()).unwrap();
    let addr = server.addr();
    let mut remote = RemoteEnv::connect(fast(addr)).unwrap();
    remote.reset(3, &butter()).unwrap();
    for _ in 0..3 {
        remote.step(&[0.0; 7]).unwrap();
    }
    server.stop();
    let e = remote.step(&[0.0; 7]).unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("step 3 of remote episode") && msg.contains("episode is lost"), "{msg}");
    assert!(msg.contains(&addr.to_string()), "{msg}");
    // Nothing to resume: later steps refuse until a reset.
    assert_eq!(remote.step(&[0.0; 7]), Err(EnvError::NotRunning));
    // While the server is down, reset fails cleanly too.
    assert!(matches!(remote.reset(3, &butter()), Err(EnvError::Backend(_))));
    // A server back on the same port: reset re-runs the handshake and the episode works again.
    let opts = ServeOptions { addr, ..Default::default() };
    let _server = serve_env(pick_place(), &opts).unwrap();
    remote.reset(3, &butter()).unwrap();
    remote.step(&[0.0; 7]).unwrap();
}

#[test]
fn a_stale_episode_id_is_refused_by_a_restarted_server() {
    let server = serve_env(pick_place(), &ServeOptions::default()).unwrap();
    let addr = server.addr();
    let mut remote = RemoteEnv::connect(fast(addr)).unwrap();
    remote.reset(3, &butter()).unwrap();
    server.stop();
    // Restarted before the client noticed: the old episode id is unknown there.
    let _server = serve_env(pick_place(), &ServeOptions { addr, ..Default::default() }).unwrap();
    let msg = remote.step(&[0.0; 7]).unwrap_err().to_string();
    assert!(msg.contains("episode is lost"), "{msg}");
    remote.reset(3, &butter()).unwrap();
    remote.step(&[0.0; 7]).unwrap();
}

#[test]
fn protocol_version_mismatch_is_refused_at_the_handshake() {
    let opts = ServeOptions { protocol_version: PROTOCOL_VERSION + 1, ..Default::default() };
    let server = serve_env(pick_place(), &opts).unwrap();
    let e = RemoteEnv::connect(fast(server.addr())).unwrap_err().to_string();
    assert!(e.contains("handshake") && e.contains(&format!("v{PROTOCOL_VERSION}")), "{e}");
    let g = serve_generalist(Box::new(Scripted::default()), gen_spec(), &opts).unwrap();
    let e = RemoteGeneralist::connect(fast(g.addr()), Box::new(MeanPool { dim: D })).unwrap_err().to_string();
    assert!(e.contains("handshake") && e.contains(&format!("v{}", PROTOCOL_VERSION + 1)), "{e}");
}

#[test]
fn shape_expectations_are_checked_at_the_handshake() {
    let server = serve_env(pick_place(), &ServeOptions::default()).unwrap();
    let expect = EnvExpectation {
        action_dim: Some(6),
        cameras: Some(vec![CameraSpec { name: "agentview".into(), width: 128, height: 128 }]),
        ..Default::default()
    };
    let e = RemoteEnv::connect_expecting(fast(server.addr()), expect).unwrap_err().to_string();
    assert!(e.contains("action_dim is 7, expected 6") && e.contains("cameras are ["), "{e}");
}

#[test]
fn nothing_listening_is_a_transport_error() {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    drop(l);
    let e = RemoteEnv::connect(fast(addr)).unwrap_err();
    assert!(e.is_transport(), "{e}");
}

const D: usize = 8;
const H: usize = 12;

/// A generalist with a fixed prefix and a chunk that steers toward the expert's direction of the step index;
/// it can be told to stall (past the client's deadline) or to emit NaNs at given steps.
#[derive(Default)]
struct Scripted {
    stall_at: Option<u64>,
    nan_at: Option<u64>,
    encodes: u64,
}

impl Generalist for Scripted {
    fn spec(&self) -> GeneralistSpec {
        GeneralistSpec { horizon: H, action_dim: 7, latent_dim: D }
    }
    fn encode(&mut self, obs: &Observation, out: &mut Encoding) -> Result<(), ControllerError> {
        self.encodes += 1;
        if self.stall_at == Some(obs.t) {
            std::thread::sleep(Duration::from_millis(500));
        }
        out.prefix = PrefixTokens { len: 3, dim: D, data: (0..3 * D).map(|i| i as f32 + obs.t as f32).collect() };
        out.z = vec![0.0; D];
        Ok(())
    }
    fn propose(&mut self, obs: &Observation, _e: &Encoding, out: &mut ActionChunk) -> Result<(), ControllerError> {
        let v = if self.nan_at == Some(obs.t) { f32::NAN } else { 0.1 };
        *out = ActionChunk::repeat(&[v, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0], H);
        Ok(())
    }
}

fn gen_spec() -> pb::GeneralistSpec {
    pb::GeneralistSpec {
        name: "scripted".into(),
        horizon: H as u32,
        action_dim: 7,
        prefix_dim: D as u32,
        max_prefix_len: 16,
        cameras: vec![
            pb::CameraSpec { name: "agentview".into(), width: 32, height: 32 },
            pb::CameraSpec { name: "wrist".into(), width: 32, height: 32 },
        ],
        state_dim: 8,
    }
}

fn runtime(spec: &EnvSpec) -> Runtime {
    Runtime::new(RuntimeConfig {
        delta_r: 1,
        c_vla: 10,
        c_spec: 5,
        window: 2,
        stride: 10,
        latent_dim: D,
        eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
        num_specialists: 1,
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        hold_action: None,
    })
    .unwrap()
}

fn rollout(g: &mut RemoteGeneralist, env: &mut RemoteEnv, steps: u64) -> Vec<StepOutput> {
    let mut rt = runtime(&env.spec().clone());
    let mut spec_ref = ReferenceSpecialist { chunk_len: 5 };
    let mut bank: Vec<&mut dyn Specialist> = vec![&mut spec_ref];
    let mut sel = ConstantSelector { num_controllers: 2, controller: ControllerId::GENERALIST };
    let mut ctl = Controllers { generalist: g, specialists: &mut bank, selector: &mut sel };
    let mut outs = Vec::new();
    run_episode(env, &mut rt, &mut ctl, 5, &butter(), &mut |c| {
        outs.push(*c.output);
        (outs.len() as u64) < steps
    })
    .unwrap();
    outs
}

#[test]
fn the_runtime_routes_a_remote_generalist_on_a_remote_env_with_one_prefix_pass_per_refill() {
    let env_srv = serve_env(pick_place(), &ServeOptions::default()).unwrap();
    let g_srv = serve_generalist(Box::new(Scripted::default()), gen_spec(), &ServeOptions::default()).unwrap();
    let mut env = RemoteEnv::connect(fast(env_srv.addr())).unwrap();
    let mut g = RemoteGeneralist::connect(fast(g_srv.addr()), Box::new(MeanPool { dim: D })).unwrap();
    routerlt_bridge::check_compatible(g.remote_spec(), env.spec()).unwrap();
    let outs = rollout(&mut g, &mut env, 25);
    assert_eq!(outs.len(), 25);
    assert!(outs.iter().all(|o| !o.faults.any() || o.faults.names().all(|n| n == "clamped")));
    let (enc, prop, reused) = g.call_counts();
    assert_eq!(enc, 25, "one Encode per decision (Δ_r = 1)");
    assert_eq!(prop, 3, "refills at t = 0, 10, 20 (C_VLA = 10)");
    assert_eq!(reused, 3, "each refill reused its decision's prefix pass");
}

#[test]
fn a_late_or_non_finite_generalist_answer_is_a_recorded_fault_never_an_action() {
    let env_srv = serve_env(pick_place(), &ServeOptions::default()).unwrap();
    let scripted = Scripted { stall_at: Some(4), nan_at: Some(10), ..Default::default() };
    let g_srv = serve_generalist(Box::new(scripted), gen_spec(), &ServeOptions::default()).unwrap();
    let mut env = RemoteEnv::connect(fast(env_srv.addr())).unwrap();
    let cfg = ClientConfig { call_timeout: Duration::from_millis(350), ..fast(g_srv.addr()) };
    let mut g = RemoteGeneralist::connect(cfg, Box::new(MeanPool { dim: D })).unwrap();
    let outs = rollout(&mut g, &mut env, 14);
    assert!(outs[4].faults.encode_failed, "a late Encode is a fault: {:?}", outs[4].faults);
    assert!(outs[10].faults.bad_proposal && outs[10].faults.hold, "{:?}", outs[10].faults);
    // The stalled call may delay the next one on the same server; from there on every call is in time.
    assert!(outs.iter().skip(6).all(|o| !o.faults.encode_failed));
}

#[test]
fn a_generalist_server_that_dies_turns_into_faults_and_comes_back_after_restart() {
    let env_srv = serve_env(pick_place(), &ServeOptions::default()).unwrap();
    let g_srv = serve_generalist(Box::new(Scripted::default()), gen_spec(), &ServeOptions::default()).unwrap();
    let gaddr = g_srv.addr();
    let mut env = RemoteEnv::connect(fast(env_srv.addr())).unwrap();
    let mut g = RemoteGeneralist::connect(fast(gaddr), Box::new(MeanPool { dim: D })).unwrap();
    assert!(rollout(&mut g, &mut env, 3).iter().all(|o| !o.faults.encode_failed));
    g_srv.stop();
    let outs = rollout(&mut g, &mut env, 3);
    assert!(outs.iter().all(|o| o.faults.encode_failed && o.faults.hold), "{:?}", outs[0].faults);
    let _g_srv = serve_generalist(
        Box::new(Scripted::default()),
        gen_spec(),
        &ServeOptions { addr: gaddr, ..Default::default() },
    )
    .unwrap();
    let outs = rollout(&mut g, &mut env, 3);
    assert!(outs.iter().skip(1).all(|o| !o.faults.encode_failed), "{:?}", outs[1].faults);
}

#[test]
fn a_malformed_observation_is_refused_by_the_generalist_server_with_the_field_named() {
    let g_srv = serve_generalist(Box::new(Scripted::default()), gen_spec(), &ServeOptions::default()).unwrap();
    let mut g = RemoteGeneralist::connect(fast(g_srv.addr()), Box::new(MeanPool { dim: D })).unwrap();
    let obs = Observation { t: 0, images: vec![], proprio: vec![0.0; 3], instruction: String::new() };
    let e = g.encode(&obs, &mut Encoding::default()).unwrap_err().to_string();
    assert!(e.contains("observation.proprio has 3 values"), "{e}");
}
