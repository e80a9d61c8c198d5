//! Building each method's components from a run directory. Methods differ only in what is plugged into the
//! one runtime: the selector (constant, privileged, height rule, learned) and the specialist bank.
//!
//! Run-directory layout: `vla/`, `encoder/`, `encoder-image-only/`, `specialist-<phase>/`,
//! `specialist-full-trajectory/`, `routing/`, `router/`, `router-relabel/` (with its union routing set in
//! `router-relabel/routing/`); the image-only ablation is the sibling run `image-only/`
//! (its own `encoder` → `../encoder-image-only`, specialists, routing labels and router).

use super::evaluate::{Components, PrivilegedPose};
use super::method::Method;
use crate::pipeline::run_dir::RunDir;
use anyhow::Context;
use routerlt_core::{
    ConstantSelector, ControllerId, EnvSpec, PhaseSelector, PrivilegedSelector, ReferenceSpecialist, ResetOptions,
    RuleSelector, RuntimeConfig, Specialist, StabilizerParams,
};
use routerlt_learn::Device;
use routerlt_sim::Task;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The evaluation protocol of a task (paper §V).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Protocol {
    /// C_VLA.
    pub c_vla: usize,
    /// C.
    pub c_spec: usize,
    /// Δ_r.
    pub delta_r: usize,
    /// W.
    pub window: usize,
    /// Δ in control steps (0.5 s).
    pub stride: usize,
    /// Near-boundary tolerance k of the routing analysis.
    pub tolerance: usize,
}

impl Protocol {
    /// Pick-place (paper §V-A, simulation at 20 Hz): C_VLA = 10, C = 5, Δ_r = 1, W = 2, Δ = 0.5 s.
    ///
    /// Cable insertion: the paper's real-robot values (C_VLA = 35, C = 10, Δ_r = 5) are counted in steps of the
    /// Trossen arm's control rate, and C_VLA = 35 was chosen to keep "the default simulation replanning period in
    /// wall-clock time" — 10 steps at 20 Hz = 0.5 s — so that rate is 35 / 0.5 s = 70 Hz. The embedded cable scene
    /// runs at 20 Hz, so every period is translated to the same wall-clock time and rounded to the nearest step:
    /// C_VLA = 0.5 s · 20 Hz = 10, C = 10 / 70 Hz = 0.143 s → 2.86 → 3, Δ_r = 5 / 70 Hz = 0.071 s → 1.43 → 1.
    /// Every method, the VLA baseline included, then replans the generalist every 10 steps: the routed methods
    /// no longer run the generalist open-loop for 1.75 s while the baseline replans every 0.5 s.
    pub fn for_task(task: Task, control_hz: f32) -> Self {
        let stride = (0.5 * control_hz).round().max(1.0) as usize;
        if task == Task::CableInsertion {
            // Periods in seconds of the paper's 70 Hz hardware loop (see above), translated to this scene's rate.
            let steps = |seconds: f32| (seconds * control_hz).round().max(1.0) as usize;
            let delta_r = steps(5.0 / 70.0);
            Self {
                c_vla: steps(35.0 / 70.0),
                c_spec: steps(10.0 / 70.0),
                delta_r,
                window: 2,
                stride: stride.div_ceil(delta_r) * delta_r,
                tolerance: 2,
            }
        } else {
            Self { c_vla: 10, c_spec: 5, delta_r: 1, window: 2, stride, tolerance: 2 }
        }
    }
}

/// The pick-place items the paper evaluates on (§V-A), in the order held-out episodes cycle through them.
pub const PICK_PLACE_EVAL_ITEMS: [&str; 3] = ["tomato sauce", "butter", "chocolate pudding"];

/// First reset seed of the held-out evaluation episodes (10¹²): no training or recording stage uses a seed at or
/// above it.
pub const HELD_OUT_SEED_BASE: u64 = 1_000_000_000_000;

/// The held-out evaluation episodes of a task: fixed seeds, fixed order, the same for every method.
/// Pick-place cycles the paper's three objects ([`PICK_PLACE_EVAL_ITEMS`]).
pub fn held_out_episodes(task: Task, n: usize, base_seed: u64, protocol: Option<&str>) -> Vec<(u64, ResetOptions)> {
    (0..n)
        .map(|i| {
            let mut o = ResetOptions::default();
            if task == Task::PickPlace {
                o.task = Some(PICK_PLACE_EVAL_ITEMS[i % PICK_PLACE_EVAL_ITEMS.len()].to_string());
            }
            o.protocol = protocol.map(String::from);
            // Callers refuse a base whose last seed overflows (`eval --episode-seed`); never a panic here.
            (base_seed.wrapping_add(i as u64), o)
        })
        .collect()
}

/// A specialist must emit the protocol's C actions per chunk: one trained with another C would otherwise be
/// replaced by the reference at every step (the runtime's fallback for a bad chunk), silently.
pub fn check_chunk(s: Box<dyn Specialist>, dir: &Path, c: usize) -> anyhow::Result<Box<dyn Specialist>> {
    if s.chunk_len() != c {
        anyhow::bail!(
            "{}: the specialist emits chunks of C = {}, the protocol deploys C = {c}; retrain it with --chunk {c}",
            dir.display(),
            s.chunk_len()
        );
    }
    Ok(s)
}

/// Folder of a trained specialist.
pub fn specialist_dir(run: &Path, phase: &str) -> PathBuf {
    RunDir::new(run).specialist(phase)
}

/// Load a trained specialist for deployment (deterministic mean action). A privileged-pose learner (the design
/// table's upper bound, [`crate::pipeline::privileged`]) is refused: it reads the simulator's state, so only the
/// oracle-routed evaluations that put the pose into its q_t ([`build`]) may run it.
pub fn load_specialist(dir: &Path, device: &Device) -> anyhow::Result<Box<dyn Specialist>> {
    let (s, privileged) = load_specialist_any(dir, device)?;
    if privileged {
        crate::usage_bail!(
            "{}: a privileged-pose specialist (trained with --privileged-pose) reads the simulator's target pose; \
             only `eval --method oracle-rlt` runs it",
            dir.display()
        );
    }
    Ok(s)
}

/// Load a trained specialist and say whether it reads the privileged pose.
fn load_specialist_any(dir: &Path, device: &Device) -> anyhow::Result<(Box<dyn Specialist>, bool)> {
    let s = routerlt_learn::specialist::RlSpecialist::load(dir, device)
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("loading the specialist from {}", dir.display()))?;
    let privileged = s.config().privileged_pose;
    Ok((Box::new(s), privileged))
}

/// The run's trained specialists of the critical `phases`, in specialist order, each checked to emit C = `c_spec`.
/// Privileged-pose specialists are refused ([`load_specialist`]).
pub fn trained_bank(
    run: &Path,
    phases: &[String],
    c_spec: usize,
    device: &Device,
) -> anyhow::Result<Vec<Box<dyn Specialist>>> {
    Ok(load_bank(run, phases, c_spec, device, false)?.0)
}

/// The bank of [`trained_bank`], and whether it reads the privileged pose; with `allow_pose` such specialists are
/// loaded (then every specialist must read it, since one q_t is handed to all), without it refused.
fn load_bank(
    run: &Path,
    phases: &[String],
    c_spec: usize,
    device: &Device,
    allow_pose: bool,
) -> anyhow::Result<(Vec<Box<dyn Specialist>>, bool)> {
    let mut bank = Vec::new();
    let mut reads = Vec::new();
    for p in phases {
        let dir = specialist_dir(run, p);
        let (s, privileged) =
            if allow_pose { load_specialist_any(&dir, device)? } else { (load_specialist(&dir, device)?, false) };
        bank.push(check_chunk(s, &dir, c_spec)?);
        reads.push(privileged);
    }
    let any = reads.iter().any(|&r| r);
    if any && !reads.iter().all(|&r| r) {
        crate::usage_bail!(
            "{}: some specialists read the privileged pose and some do not; one q_t is handed to all",
            run.display()
        );
    }
    Ok((bank, any))
}

/// The protocol's runtime configuration on `spec` for latents of `d_z`, with privileged routing's η (every
/// learned-router method replaces η, W, Δ and Δ_r with its router's).
pub fn runtime_config(proto: &Protocol, spec: &EnvSpec, d_z: usize) -> RuntimeConfig {
    RuntimeConfig {
        delta_r: proto.delta_r,
        c_vla: proto.c_vla,
        c_spec: proto.c_spec,
        window: proto.window,
        stride: proto.stride,
        latent_dim: d_z,
        eta: StabilizerParams { tau_enter: 0.5, tau_exit: 0.5, d_enter: 1, d_exit: 1, d_occ: 0 },
        num_specialists: spec.critical_phases.len().max(1),
        action_low: spec.action_low.clone(),
        action_high: spec.action_high.clone(),
        hold_action: None,
    }
}

fn oracle_selector(task: Task, spec: &EnvSpec) -> Box<dyn PhaseSelector> {
    let m = spec.critical_phases.len() + 1;
    if task == Task::CableInsertion {
        // The paper's cable oracle is the scripted end-effector-height rule, not the phase label.
        Box::new(RuleSelector::new(m, |input| match input.privileged {
            Some(info) => routerlt_sim::height_rule_controller(input.observation, info),
            None => ControllerId::GENERALIST,
        }))
    } else {
        Box::new(PrivilegedSelector::from_spec(spec))
    }
}

/// A generalist trained for another env would run, fault on every step and still "complete" an evaluation:
/// refuse one whose cameras, proprioception or action width differ from the env's. Cameras match in order, each
/// named either as the env names it or by its LeRobot dataset key at that position (`observation.images.image`,
/// `…image2`: what a generalist trained on a LeRobot dataset records).
pub fn check_fits_env(cfg: &routerlt_learn::vla::VlaConfig, spec: &EnvSpec, file: &Path) -> anyhow::Result<()> {
    let env_cams: Vec<&str> = spec.cameras.iter().map(|c| c.name.as_str()).collect();
    let same = cfg.cameras.len() == env_cams.len()
        && cfg
            .cameras
            .iter()
            .zip(&env_cams)
            .enumerate()
            .all(|(i, (c, e))| c == e || *c == routerlt_data::lerobot::columns::camera_key(i));
    if !same {
        crate::usage_bail!(
            "{}: the generalist reads cameras {:?}, the env {} renders {env_cams:?}",
            file.display(),
            cfg.cameras,
            spec.name
        );
    }
    if (cfg.action_dim, cfg.proprio_dim) != (spec.action_dim, spec.proprio_dim) {
        crate::usage_bail!(
            "{}: the generalist has action_dim {} and proprio_dim {}, the env {} has {} and {}",
            file.display(),
            cfg.action_dim,
            cfg.proprio_dim,
            spec.name,
            spec.action_dim,
            spec.proprio_dim
        );
    }
    Ok(())
}

/// Components and runtime configuration of `method` on `task` from `run`, its models loaded onto `device`.
pub fn build(
    method: Method,
    run: &Path,
    task: Task,
    spec: &EnvSpec,
    proto: &Protocol,
    device: &Device,
) -> anyhow::Result<(Components, RuntimeConfig)> {
    if method == Method::RouterLtImageOnly {
        return build(Method::RouterLt, RunDir::new(run).image_only().root(), task, spec, proto, device);
    }
    let encoder = RunDir::new(run).encoder();
    let generalist = routerlt_learn::vla::EmbeddedGeneralist::load(&RunDir::new(run).vla(), &encoder, device)
        .with_context(|| {
            format!("loading the generalist from {} and {}", RunDir::new(run).vla().display(), encoder.display())
        })?;
    check_fits_env(
        &generalist.vla().cfg,
        spec,
        &RunDir::new(run).vla().join(routerlt_learn::checkpoint::CONFIG_FILE),
    )?;
    let gspec = routerlt_core::Generalist::spec(&generalist);
    let d_z = gspec.latent_dim;
    if let Method::Vla(k) = method
        && k > gspec.horizon
    {
        anyhow::bail!("{method}: K = {k} exceeds the generalist's horizon H = {} (C_VLA ≤ H)", gspec.horizon);
    }
    let phases = &spec.critical_phases;
    let m = phases.len().max(1);
    let mut cfg = runtime_config(proto, spec, d_z);
    let reference_bank = || {
        (0..m).map(|_| Box::new(ReferenceSpecialist { chunk_len: proto.c_spec }) as Box<dyn Specialist>).collect()
    };
    let trained_bank = || trained_bank(run, phases, proto.c_spec, device);
    let mut privileged_pose = None;
    let (specialists, selector): (Vec<Box<dyn Specialist>>, Box<dyn PhaseSelector>) = match method {
        Method::Vla(k) => {
            cfg.c_vla = k;
            (
                reference_bank(),
                Box::new(ConstantSelector { num_controllers: m + 1, controller: ControllerId::GENERALIST }),
            )
        }
        Method::OracleSelfRoute => (reference_bank(), oracle_selector(task, spec)),
        Method::OracleRlt => {
            let (bank, reads) = load_bank(run, phases, proto.c_spec, device, true)?;
            if reads {
                privileged_pose =
                    Some(PrivilegedPose { task, generalist_proprio: generalist.vla().cfg.proprio_dim });
            }
            (bank, oracle_selector(task, spec))
        }
        Method::RouterLt | Method::RouterLtImageOnly | Method::RouterLtRelabel => {
            let dir = run.join(if method == Method::RouterLtRelabel { "router-relabel" } else { "router" });
            let (rcfg, selector) = routerlt_learn::router::load_router(&dir)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("loading the router from {}", dir.display()))?;
            cfg.eta = rcfg.eta;
            cfg.window = rcfg.w;
            cfg.stride = rcfg.stride;
            cfg.delta_r = rcfg.delta_r;
            (trained_bank()?, Box::new(selector))
        }
        Method::FullTrajectoryRl => {
            cfg.num_specialists = 1;
            let dir = run.join("specialist-full-trajectory");
            let spec = check_chunk(load_specialist(&dir, device)?, &dir, proto.c_spec)?;
            (vec![spec], Box::new(ConstantSelector { num_controllers: 2, controller: ControllerId::specialist(0) }))
        }
    };
    Ok((Components { generalist: Box::new(generalist), specialists, selector, privileged_pose }, cfg))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_generalist_of_another_env_layout_is_refused_naming_its_config() {
        use routerlt_learn::vla::{DemoSet, Profile, config_for};
        let sim = routerlt_sim::SimConfig { image_size: 8, ..Default::default() };
        let spec = routerlt_sim::make_env("pick-place", &sim).unwrap().spec().clone();
        let cams = |names: &[&str]| names.iter().map(|n| n.to_string()).collect::<Vec<_>>();
        let cfg = |cameras: Vec<String>, action_dim: usize| {
            let demos = DemoSet::new(cameras, 64, spec.proprio_dim, action_dim);
            let tok = routerlt_learn::tokenizer::Tokenizer::build(["pick"], None);
            config_for(&demos, &tok, Profile::Tiny, routerlt_learn::vla::ActionHead::Regression, 10)
        };
        let file = Path::new("RUN/vla/config.json");
        let fits = |c| check_fits_env(&c, &spec, file);
        // The env's names and the LeRobot keys of the same positions both fit.
        fits(cfg(cams(&["agentview", "wrist"]), 7)).unwrap();
        fits(cfg(cams(&["observation.images.image", "observation.images.image2"]), 7)).unwrap();
        for bad in [
            cfg(cams(&["observation.images.image", "observation.images.wrist"]), 7),
            cfg(cams(&["wrist", "agentview"]), 7),
            cfg(cams(&["agentview"]), 7),
            cfg(cams(&["agentview", "wrist"]), 6),
        ] {
            let e = fits(bad).unwrap_err();
            assert!(e.downcast_ref::<crate::UsageError>().is_some() && e.to_string().contains("config.json"));
        }
    }

    #[test]
    fn cable_periods_are_the_papers_wall_clock_periods_at_the_scenes_rate() {
        // 70 Hz hardware: 35, 10 and 5 steps are 0.5 s, 0.143 s and 0.071 s.
        let p = Protocol::for_task(Task::CableInsertion, 20.0);
        assert_eq!((p.c_vla, p.c_spec, p.delta_r, p.stride), (10, 3, 1, 10));
        // At the hardware rate itself the paper's integers come back.
        let hw = Protocol::for_task(Task::CableInsertion, 70.0);
        assert_eq!((hw.c_vla, hw.c_spec, hw.delta_r), (35, 10, 5));
        // The VLA baseline's cadence (vla@10) is the routed methods' cadence on the embedded scene.
        assert_eq!(p.c_vla, Protocol::for_task(Task::PickPlace, 20.0).c_vla);
    }

    #[test]
    fn a_specialist_of_another_chunk_length_is_refused_naming_its_folder() {
        let ok = check_chunk(Box::new(ReferenceSpecialist { chunk_len: 5 }), Path::new("RUN/specialist-pickup"), 5);
        assert!(ok.is_ok());
        let e = check_chunk(Box::new(ReferenceSpecialist { chunk_len: 10 }), Path::new("RUN/specialist-pickup"), 5)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("RUN/specialist-pickup") && e.contains("C = 10") && e.contains("C = 5"), "{e}");
    }
}
