//! What pick-place and cable-insertion share: the 7-D action path, the two cameras, observation assembly and
//! the expert's motion primitive.

use crate::SimConfig;
use crate::gripper::{Gripper, clamp7};
use crate::render::{Camera, Renderer};
use crate::world::{SUBSTEPS, World, wrap_pi};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::prelude::*;
use routerlt_core::{CameraSpec, EnvError, EnvSpec, Observation, ResetOptions, check_action};

/// Reset option (`ResetOptions::extra`) of both manipulation tasks that truncates the episode after this many
/// steps instead of the task's `MAX_STEPS` (1..=100000). An isolated evaluation that replays a generalist's rollout
/// up to its phase entry sets it to the replayed steps + `MAX_STEPS`, so the evaluated controller gets the same 300
/// steps after the handover as from a teleported entry state. The spec's `max_steps` stays `MAX_STEPS`.
pub const TIME_LIMIT: &str = "time_limit";

/// The [`TIME_LIMIT`] of `options`, `default` (the task's `MAX_STEPS`) when it is not set.
pub fn parse_time_limit(options: &ResetOptions, default: u32) -> Result<u32, EnvError> {
    match options.extra.get(TIME_LIMIT) {
        None => Ok(default),
        Some(text) => match text.trim().parse::<u32>() {
            Ok(n) if (1..=100_000).contains(&n) => Ok(n),
            _ => Err(EnvError::BadOption(format!("{TIME_LIMIT} {text:?}: expected a step count in 1..=100000"))),
        },
    }
}

/// Camera names, in observation order.
pub const CAMERAS: [&str; 2] = ["agentview", "wrist"];

/// The `layout` reset option: `libero` (default), one nominal layout perturbed per episode as LIBERO's init
/// states are; `random`, a new layout drawn every episode. Returns whether the layout is random.
pub fn random_layout(options: &ResetOptions) -> Result<bool, EnvError> {
    match options.extra.get("layout").map(String::as_str) {
        None | Some("libero") => Ok(false),
        Some("random") => Ok(true),
        Some(other) => Err(EnvError::BadOption(format!("layout {other:?}: expected \"libero\" or \"random\""))),
    }
}

/// The env spec of a 7-D manipulation task.
pub fn manip_spec(name: &str, cfg: &SimConfig, phases: &[&str], critical: &[&str], max_steps: u32) -> EnvSpec {
    EnvSpec {
        name: name.into(),
        action_dim: 7,
        action_low: vec![-1.0; 7],
        action_high: vec![1.0; 7],
        proprio_dim: 8,
        cameras: CAMERAS
            .iter()
            .map(|n| CameraSpec { name: (*n).into(), width: cfg.image_size, height: cfg.image_size })
            .collect(),
        phase_names: phases.iter().map(|s| s.to_string()).collect(),
        critical_phases: critical.iter().map(|s| s.to_string()).collect(),
        control_hz: 20.0,
        max_steps,
    }
}

/// Validate and clamp an action, command the gripper and advance one control step (12 substeps).
/// Returns whether the action was clamped.
pub fn apply_action(spec: &EnvSpec, w: &mut World, g: &mut Gripper, action: &[f32]) -> Result<bool, EnvError> {
    check_action(spec, action)?;
    let (a, clamped) = clamp7(action);
    g.command(w, &a);
    for k in 1..=SUBSTEPS {
        g.drive(w, k);
        w.substep();
    }
    Ok(clamped)
}

/// The fixed agent-view camera of pick-place (the whole table and the basket).
pub fn agentview() -> Camera {
    Camera {
        eye: Vector::new(0.0, -0.62, 0.52),
        target: Vector::new(0.0, 0.03, 0.02),
        up: Vector::Z,
        fov_y: 46f32.to_radians(),
    }
}

/// The fixed agent-view camera of cable-insertion: closer, since connector and port are centimetres across.
pub fn agentview_close() -> Camera {
    Camera {
        eye: Vector::new(0.0, -0.36, 0.3),
        target: Vector::new(0.02, 0.0, 0.03),
        up: Vector::Z,
        fov_y: 46f32.to_radians(),
    }
}

/// The wrist camera, rigidly mounted beside the palm (below it, so the palm never fills the frame) and looking
/// down between the fingers.
pub fn wrist(tcp: Pose) -> Camera {
    Camera {
        eye: tcp * Vector::new(0.0, -0.075, 0.035),
        target: tcp * Vector::new(0.0, 0.0, -0.015),
        up: tcp.rotation * Vector::Z,
        fov_y: 80f32.to_radians(),
    }
}

/// Assemble an observation (rendering both cameras when `cfg.render`).
pub fn observe(
    cfg: &SimConfig,
    r: &mut Renderer,
    agent: &Camera,
    w: &World,
    g: &Gripper,
    t: u32,
    instruction: &str,
) -> Observation {
    let images = if cfg.render {
        let s = cfg.image_size;
        vec![r.render(w, agent, s, CAMERAS[0]), r.render(w, &wrist(g.tcp(w)), s, CAMERAS[1])]
    } else {
        vec![]
    };
    Observation { t: t as u64, images, proprio: g.proprio(w), instruction: instruction.to_string() }
}

/// Expert motion primitive: a saturated proportional step of the TCP towards `pos` and the palm yaw towards
/// `yaw`, with gripper command `grip`. Saturated P-control keeps actions smooth over time, which is what makes
/// expert demonstrations chunk well.
pub fn move_to(w: &World, g: &Gripper, pos: Vector, yaw: f32, grip: f32, gain: f32) -> [f32; 7] {
    let tcp = g.tcp(w);
    let e = (pos - tcp.translation) * (gain / g.p.dpos_scale);
    let eyaw = wrap_pi(yaw - g.yaw(w)) * (gain / g.p.drot_scale);
    // Keep the palm level: correct any tilt about x/y.
    let down = tcp.rotation * -Vector::Z;
    let tilt = down.cross(-Vector::Z) * (gain / g.p.drot_scale);
    [e.x, e.y, e.z, tilt.x, tilt.y, eyaw, grip].map(|v| v.clamp(-1.0, 1.0))
}

/// Add the expert's Gaussian noise (σ in action units) and clamp.
pub fn add_noise(a: [f32; 7], sigma: f32, rng: &mut ChaCha8Rng) -> Vec<f32> {
    if sigma <= 0.0 {
        return a.to_vec();
    }
    let n = Normal::new(0.0f32, sigma).expect("σ validated finite and ≥ 0");
    a.iter().map(|&x| (x + n.sample(rng)).clamp(-1.0, 1.0)).collect()
}

/// Horizontal distance between two points.
pub fn hdist(a: Vector, b: Vector) -> f32 {
    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt()
}
