//! Between core's types and the wire messages, validating everything that arrives.
//!
//! A remote peer is untrusted input: every observation, chunk and prefix is checked against the shapes agreed at
//! the handshake before it reaches the runtime, and each error names the message field that was wrong (a missing
//! camera, a short image buffer, a non-finite proprio value), so a broken server is diagnosed from one line.

use crate::pb;
use routerlt_core::{
    CameraSpec, EnvSpec, Image, Observation, PrefixTokens, ResetOptions, StageFlags, Step, StepInfo,
};

/// A wire message that does not match the agreed shapes, naming the message field.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// A required message is absent (e.g. `step response observation`).
    #[error("{0} is missing")]
    Missing(&'static str),
    /// `field` (e.g. `observation.proprio[1]`) breaks the agreed shapes; `problem` says how (e.g. `is not finite`).
    #[error("{field} {problem}")]
    Invalid {
        /// The message field, as a path into the message.
        field: String,
        /// What is wrong with it, as a predicate on the field.
        problem: String,
    },
}

fn err<T>(field: impl Into<String>, problem: String) -> Result<T, WireError> {
    Err(WireError::Invalid { field: field.into(), problem })
}

/// core → wire.
pub fn env_spec_to_pb(s: &EnvSpec) -> pb::EnvSpec {
    pb::EnvSpec {
        name: s.name.clone(),
        action_dim: s.action_dim as u32,
        action_low: s.action_low.clone(),
        action_high: s.action_high.clone(),
        proprio_dim: s.proprio_dim as u32,
        cameras: s.cameras.iter().map(camera_to_pb).collect(),
        phase_names: s.phase_names.clone(),
        critical_phases: s.critical_phases.clone(),
        control_hz: s.control_hz,
        max_steps: s.max_steps,
    }
}

fn camera_to_pb(c: &CameraSpec) -> pb::CameraSpec {
    pb::CameraSpec { name: c.name.clone(), width: c.width, height: c.height }
}

/// wire → core, checking that the spec is self-consistent (bounds per action component, finite rate, critical
/// phases among the phase names).
pub fn env_spec_from_pb(s: &pb::EnvSpec) -> Result<EnvSpec, WireError> {
    let d = s.action_dim as usize;
    if d == 0 {
        return err("env spec action_dim", "is 0".into());
    }
    if s.action_low.len() != d || s.action_high.len() != d {
        return err(
            "env spec action_low",
            format!("has {} and action_high {} values, action_dim is {d}", s.action_low.len(), s.action_high.len()),
        );
    }
    if let Some(i) = (0..d).find(|&i| {
        !(s.action_low[i].is_finite() && s.action_high[i].is_finite()) || s.action_low[i] > s.action_high[i]
    }) {
        return err(format!("env spec action bound {i}"), "is not a finite interval".into());
    }
    if !(s.control_hz.is_finite() && s.control_hz > 0.0) {
        return err("env spec control_hz", format!("must be positive, got {}", s.control_hz));
    }
    for c in &s.cameras {
        if c.name.is_empty() || c.width == 0 || c.height == 0 {
            return err(format!("env spec camera {:?}", c.name), "has an empty name or a zero size".into());
        }
    }
    if let Some(c) = s.critical_phases.iter().find(|c| !s.phase_names.contains(c)) {
        return err(
            format!("env spec critical phase {c:?}"),
            format!("is not among phase_names {:?}", s.phase_names),
        );
    }
    Ok(EnvSpec {
        name: s.name.clone(),
        action_dim: d,
        action_low: s.action_low.clone(),
        action_high: s.action_high.clone(),
        proprio_dim: s.proprio_dim as usize,
        cameras: s
            .cameras
            .iter()
            .map(|c| CameraSpec { name: c.name.clone(), width: c.width, height: c.height })
            .collect(),
        phase_names: s.phase_names.clone(),
        critical_phases: s.critical_phases.clone(),
        control_hz: s.control_hz,
        max_steps: s.max_steps,
    })
}

/// core → wire (RGB, 3 channels).
pub fn observation_to_pb(o: &Observation) -> pb::Observation {
    pb::Observation {
        t: o.t,
        images: o
            .images
            .iter()
            .map(|i| pb::Image {
                name: i.name.clone(),
                height: i.height,
                width: i.width,
                channels: 3,
                data: i.rgb.clone(),
            })
            .collect(),
        proprio: o.proprio.clone(),
        instruction: o.instruction.clone(),
    }
}

/// wire → core, checking the frames against `cameras` (names, order, sizes, byte counts) and the proprio
/// against `proprio_dim`. An env that renders no images (empty list) is accepted: physics-only runs.
pub fn observation_from_pb(
    o: pb::Observation,
    cameras: &[CameraSpec],
    proprio_dim: usize,
) -> Result<Observation, WireError> {
    if !o.images.is_empty() && o.images.len() != cameras.len() {
        return err(
            "observation.images",
            format!(
                "has {} frames, the spec names {} cameras ({})",
                o.images.len(),
                cameras.len(),
                camera_list(cameras)
            ),
        );
    }
    let mut images = Vec::with_capacity(o.images.len());
    for (i, (img, cam)) in o.images.into_iter().zip(cameras).enumerate() {
        if img.name != cam.name {
            return err(
                format!("observation.images[{i}]"),
                format!("is {:?}, the spec expects {:?}", img.name, cam.name),
            );
        }
        if img.width != cam.width || img.height != cam.height || img.channels != 3 {
            return err(
                format!("observation.images[{i}] ({})", img.name),
                format!(
                    "is {}×{}×{}, the spec expects {}×{}×3 (H×W×C)",
                    img.height, img.width, img.channels, cam.height, cam.width
                ),
            );
        }
        let want = img.height as usize * img.width as usize * 3;
        if img.data.len() != want {
            return err(
                format!("observation.images[{i}] ({})", img.name),
                format!("has {} bytes, {}×{}×3 needs {want}", img.data.len(), img.height, img.width),
            );
        }
        images.push(Image { name: img.name, width: img.width, height: img.height, rgb: img.data });
    }
    if o.proprio.len() != proprio_dim {
        return err("observation.proprio", format!("has {} values, the spec says {proprio_dim}", o.proprio.len()));
    }
    if let Some(i) = o.proprio.iter().position(|v| !v.is_finite()) {
        return err(format!("observation.proprio[{i}]"), "is not finite".into());
    }
    Ok(Observation { t: o.t, images, proprio: o.proprio, instruction: o.instruction })
}

fn camera_list(cameras: &[CameraSpec]) -> String {
    let v: Vec<String> = cameras.iter().map(|c| format!("{} {}×{}", c.name, c.width, c.height)).collect();
    if v.is_empty() { "none".into() } else { v.join(", ") }
}

/// core → wire.
pub fn info_to_pb(i: &StepInfo) -> pb::StepInfo {
    pb::StepInfo {
        privileged_phase: i.privileged_phase,
        stages: Some(pb::StageFlags {
            picked: i.stages.picked,
            at_fixture: i.stages.at_fixture,
            inserted: i.stages.inserted,
            success: i.stages.success,
        }),
        state: i.state.clone().unwrap_or_default(),
        has_state: i.state.is_some(),
        action_clamped: i.action_clamped,
    }
}

/// wire → core; a phase index outside `phase_names` is an error (an oracle would route on garbage).
pub fn info_from_pb(i: Option<pb::StepInfo>, phase_names: &[String]) -> Result<StepInfo, WireError> {
    let i = i.unwrap_or_default();
    if let Some(p) = i.privileged_phase
        && p as usize >= phase_names.len()
    {
        return err("info.privileged_phase", format!("is {p}, the spec has {} phases", phase_names.len()));
    }
    let s = i.stages.unwrap_or_default();
    Ok(StepInfo {
        privileged_phase: i.privileged_phase,
        stages: StageFlags { picked: s.picked, at_fixture: s.at_fixture, inserted: s.inserted, success: s.success },
        state: i.has_state.then_some(i.state),
        action_clamped: i.action_clamped,
    })
}

/// core → wire.
pub fn reset_options_to_pb(o: &ResetOptions) -> pb::ResetOptions {
    pb::ResetOptions {
        task: o.task.clone(),
        protocol: o.protocol.clone(),
        entry_state: o.entry_state.clone(),
        init_state: o.init_state.clone().unwrap_or_default(),
        has_init_state: o.init_state.is_some(),
        extra: o.extra.clone().into_iter().collect(),
    }
}

/// wire → core.
pub fn reset_options_from_pb(o: Option<pb::ResetOptions>) -> ResetOptions {
    let o = o.unwrap_or_default();
    ResetOptions {
        task: o.task,
        protocol: o.protocol,
        entry_state: o.entry_state,
        init_state: o.has_init_state.then_some(o.init_state),
        extra: o.extra.into_iter().collect(),
    }
}

/// core → wire.
pub fn step_to_pb(s: &Step) -> pb::StepResponse {
    pb::StepResponse {
        observation: Some(observation_to_pb(&s.observation)),
        reward: s.reward,
        terminated: s.terminated,
        truncated: s.truncated,
        info: Some(info_to_pb(&s.info)),
    }
}

/// wire → core, validated against `spec`.
pub fn step_from_pb(r: pb::StepResponse, spec: &EnvSpec) -> Result<Step, WireError> {
    let o = r.observation.ok_or(WireError::Missing("step response observation"))?;
    if !r.reward.is_finite() {
        return err("step response reward", format!("is {}", r.reward));
    }
    Ok(Step {
        observation: observation_from_pb(o, &spec.cameras, spec.proprio_dim)?,
        reward: r.reward,
        terminated: r.terminated,
        truncated: r.truncated,
        info: info_from_pb(r.info, &spec.phase_names)?,
    })
}

/// core → wire.
pub fn prefix_to_pb(p: &PrefixTokens) -> pb::PrefixTokens {
    pb::PrefixTokens { len: p.len as u32, dim: p.dim as u32, data: p.data.clone() }
}

/// wire → core: `len × dim` values, `dim` as agreed, `len` within the bound, every value finite.
pub fn prefix_from_pb(p: Option<pb::PrefixTokens>, dim: usize, max_len: usize) -> Result<PrefixTokens, WireError> {
    let p = p.ok_or(WireError::Missing("response prefix tokens"))?;
    let (len, d) = (p.len as usize, p.dim as usize);
    if d != dim {
        return err("prefix.dim", format!("is {d}, the generalist spec says {dim}"));
    }
    if len == 0 || len > max_len {
        return err("prefix.len", format!("is {len}, the generalist spec allows 1..={max_len}"));
    }
    if p.data.len() != len * d {
        return err("prefix.data", format!("has {} values, {len}×{d} needs {}", p.data.len(), len * d));
    }
    if let Some(i) = p.data.iter().position(|v| !v.is_finite()) {
        return err(format!("prefix.data[{i}] (token {}, channel {})", i / d, i % d), "is not finite".into());
    }
    Ok(PrefixTokens { len, dim: d, data: p.data })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> EnvSpec {
        EnvSpec {
            name: "x".into(),
            action_dim: 2,
            action_low: vec![-1.0; 2],
            action_high: vec![1.0; 2],
            proprio_dim: 3,
            cameras: vec![CameraSpec { name: "agentview".into(), width: 4, height: 2 }],
            phase_names: vec!["a".into(), "b".into()],
            critical_phases: vec!["b".into()],
            control_hz: 20.0,
            max_steps: 10,
        }
    }

    fn obs() -> Observation {
        Observation {
            t: 3,
            images: vec![Image { name: "agentview".into(), width: 4, height: 2, rgb: (0..24).collect() }],
            proprio: vec![0.1, 0.2, 0.3],
            instruction: "pick".into(),
        }
    }

    #[test]
    fn spec_and_observation_round_trip() {
        let s = spec();
        assert_eq!(env_spec_from_pb(&env_spec_to_pb(&s)).unwrap(), s);
        let o = obs();
        assert_eq!(observation_from_pb(observation_to_pb(&o), &s.cameras, 3).unwrap(), o);
        let info = StepInfo {
            privileged_phase: Some(1),
            stages: StageFlags { picked: true, ..Default::default() },
            state: Some(vec![1.0]),
            action_clamped: true,
        };
        assert_eq!(info_from_pb(Some(info_to_pb(&info)), &s.phase_names).unwrap(), info);
        let mut ro = ResetOptions { task: Some("butter".into()), init_state: Some(vec![]), ..Default::default() };
        ro.extra.insert("k".into(), "v".into());
        assert_eq!(reset_options_from_pb(Some(reset_options_to_pb(&ro))), ro);
    }

    #[test]
    fn bad_observations_name_the_field() {
        let s = spec();
        let mut o = observation_to_pb(&obs());
        o.images[0].data.pop();
        assert!(observation_from_pb(o, &s.cameras, 3).unwrap_err().to_string().contains("has 23 bytes"));
        let mut o = observation_to_pb(&obs());
        o.images[0].name = "wrist".into();
        assert!(observation_from_pb(o, &s.cameras, 3).unwrap_err().to_string().contains("images[0] is \"wrist\""));
        let mut o = observation_to_pb(&obs());
        o.images[0].width = 5;
        assert!(observation_from_pb(o, &s.cameras, 3).unwrap_err().to_string().contains("2×5×3"));
        let mut o = observation_to_pb(&obs());
        o.proprio[1] = f32::NAN;
        assert!(observation_from_pb(o, &s.cameras, 3).unwrap_err().to_string().contains("proprio[1]"));
        let o = observation_to_pb(&obs());
        assert!(observation_from_pb(o, &s.cameras, 8).unwrap_err().to_string().contains("proprio has 3 values"));
        let info = pb::StepInfo { privileged_phase: Some(2), ..Default::default() };
        assert!(
            info_from_pb(Some(info), &s.phase_names).unwrap_err().to_string().contains("privileged_phase is 2")
        );
    }

    #[test]
    fn bad_specs_and_prefixes_are_refused() {
        let mut s = env_spec_to_pb(&spec());
        s.action_low.pop();
        assert!(env_spec_from_pb(&s).unwrap_err().to_string().contains("action_low has 1"));
        let mut s = env_spec_to_pb(&spec());
        s.critical_phases = vec!["grasp".into()];
        assert!(env_spec_from_pb(&s).unwrap_err().to_string().contains("\"grasp\""));
        let p = pb::PrefixTokens { len: 2, dim: 3, data: vec![0.0; 6] };
        assert_eq!(prefix_from_pb(Some(p.clone()), 3, 4).unwrap().len, 2);
        assert!(prefix_from_pb(Some(p.clone()), 4, 4).unwrap_err().to_string().contains("prefix.dim is 3"));
        assert!(prefix_from_pb(Some(p.clone()), 3, 1).unwrap_err().to_string().contains("prefix.len is 2"));
        let mut q = p;
        q.data[4] = f32::INFINITY;
        assert!(prefix_from_pb(Some(q), 3, 4).unwrap_err().to_string().contains("token 1, channel 1"));
        assert!(prefix_from_pb(None, 3, 4).is_err());
    }
}
