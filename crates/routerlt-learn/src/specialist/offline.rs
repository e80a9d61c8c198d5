//! Offline transitions from recorded demonstrations (paper §III-B: "an actor–critic pair is first fit on
//! previously collected trajectories").
//!
//! A LeRobot dataset written by `routerlt demos` has the privileged phase of every frame. For π_k the phase
//! windows (frames whose phase is k) become chunk transitions exactly as online ones are built: the frozen
//! generalist is run on each recorded frame to recompute s_t = (z_t, q_t) and the reference ã_t = ã^VLA_{t,1:C}
//! for that anchor, windows are anchored every Δ_b owned frames, and the reward is 1 on the frame whose next
//! frame is past phase k (phase exit, terminal). For the full-trajectory ablation every frame is owned and the
//! reward is the episode's success on its last frame. The recorded action is the controller's: the transitions
//! are owned by π_VLA, like the warm-up's.
//!
//! The recorded `action` of a DART dataset is the expert's noise-free label, not the noisy action that produced
//! the next frame; the TD target then credits the label with the executed transition. The offline fit only needs
//! the critic's ranking of nearby actions from it, and online data dominates the batches later (see the trainer's
//! `offline_fraction`).

use super::online::features;
use crate::Error;
use crate::replay::{ChunkWindower, Source, StepRecord, Transition, WindowConfig};
use routerlt_core::{ControllerId, Generalist, Image, Observation};
use routerlt_data::lerobot::LeRobotDataset;

/// s_t = (z_t, q_t) and ã_t of one frame.
type Features = (Vec<f32>, Vec<f32>);

/// Which frames a demonstration contributes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Window {
    /// π_k's phase window: frames whose stored `privileged_phase` is this value (an index into the dataset's
    /// phase names, which may differ from the env's own order).
    Phase(u32),
    /// Every frame, with the episode's success as the terminal reward.
    FullTrajectory,
}

/// Chunk transitions of the demonstrations' windows (at most `max_episodes` episodes, in order).
pub fn demo_transitions(
    ds: &LeRobotDataset,
    generalist: &mut dyn Generalist,
    window: Window,
    chunk_len: usize,
    anchor_stride: usize,
    max_episodes: usize,
) -> Result<Vec<Transition>, Error> {
    let err = |e: &dyn std::fmt::Display| Error::file(ds.root(), e);
    let mut windower =
        ChunkWindower::new(WindowConfig { chunk_len, anchor_stride }, Source::Offline).map_err(|e| err(&e))?;
    let names: Vec<String> = ds
        .image_keys()
        .iter()
        .map(|k| k.strip_prefix(routerlt_data::lerobot::columns::IMAGE_PREFIX).unwrap_or(k).to_string())
        .collect();
    let (d_s, d_a) = (ds.state_dim(), ds.action_dim());
    let mut out = Vec::new();
    let mut produced = Vec::new();
    for meta in ds.episodes().iter().take(max_episodes) {
        let ep = ds.read_episode(meta.episode_index).map_err(|e| err(&e))?;
        let phases = match (&ep.privileged_phase, window) {
            (Some(p), _) => p.clone(),
            (None, Window::FullTrajectory) => vec![-1; ep.len],
            (None, Window::Phase(_)) => {
                return Err(err(&format!(
                    "episode {} has no privileged_phase column, so its phase windows are unknown",
                    meta.episode_index
                )));
            }
        };
        let owned = |t: usize| match window {
            Window::Phase(k) => phases[t] == i64::from(k),
            Window::FullTrajectory => true,
        };
        if !(0..ep.len).any(owned) {
            continue;
        }
        windower.reset();
        generalist.reset(meta.episode_index);
        let obs_at = |t: usize| -> Result<Observation, Error> {
            let images = (0..names.len())
                .map(|c| {
                    let rgb = ep.decode_image(ds, c, t).map_err(|e| err(&e))?;
                    let (h, w) = ds.image_shapes()[c];
                    Ok(Image { name: names[c].clone(), width: w as u32, height: h as u32, rgb })
                })
                .collect::<Result<Vec<_>, Error>>()?;
            let task = ep.task_index[t];
            let instruction = ds.tasks().get(task as usize).cloned().unwrap_or_default();
            Ok(Observation { t: t as u64, images, proprio: ep.state[t * d_s..(t + 1) * d_s].to_vec(), instruction })
        };
        // The same features as online: one prefix pass of the frozen generalist per frame.
        let mut feats = |obs: &Observation| features(generalist, obs, chunk_len);
        // A demonstration without a recorded outcome is not assumed to have succeeded.
        let success = meta.success.unwrap_or(false);
        let last = ep.len.saturating_sub(1);
        let ended = ep.done.as_ref().and_then(|d| d.last().copied()).unwrap_or(false);
        let mut cached: Option<(usize, Features)> = None;
        let mut prev_owned = false;
        for t in 0..ep.len {
            let here_owned = owned(t);
            // The first frame after an owned one always reaches the windower, which closes its windows there
            // (as online, where the step after ownership ends is pushed), whatever is still open.
            if !here_owned && !prev_owned && windower.open_windows() == 0 {
                continue;
            }
            prev_owned = here_owned;
            let here = match cached.take() {
                Some((ct, f)) if ct == t => f,
                _ => feats(&obs_at(t)?)?,
            };
            // The last frame's action ends the episode: its next state is never bootstrapped from when terminal,
            // and a truncated window bootstraps from the last observation itself.
            let next = if t < last { feats(&obs_at(t + 1)?)? } else { here.clone() };
            let (reward, terminated) = match window {
                Window::Phase(k) => {
                    let exit = here_owned && t < last && phases[t + 1] > i64::from(k);
                    (f32::from(u8::from(exit)), exit)
                }
                Window::FullTrajectory => {
                    let end = t == last;
                    (f32::from(u8::from(end && success)), end && (success || ended))
                }
            };
            windower.push(
                &StepRecord {
                    t: t as u64,
                    state: &here.0,
                    reference: &here.1,
                    owned: here_owned,
                    action: &ep.action[t * d_a..(t + 1) * d_a],
                    controller: ControllerId::GENERALIST,
                    reward,
                    terminated,
                    truncated: t == last && !terminated,
                    next_state: &next.0,
                    next_reference: &next.1,
                },
                &mut produced,
            );
            out.append(&mut produced);
            if terminated {
                break;
            }
            cached = Some((t + 1, next));
        }
    }
    Ok(out)
}
