//! Behaviour-cloning data in memory: demonstration episodes at the model's image resolution, and seeded
//! mini-batches of (images, state, instruction, action chunk + mask).
//!
//! Frames are stored already resized to the model resolution (`image_size²` per camera, u8 HWC): a 100-episode
//! pick-place set is then tens of MB instead of the GB the full-resolution frames would take.

use super::config::VlaConfig;
use crate::Error;
use crate::tokenizer::Tokenizer;
use burn::tensor::{Device, Tensor, TensorData};
use routerlt_core::Image;

/// One demonstration step: the observation the expert saw and the action it took.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoFrame {
    /// One `image_size × image_size × 3` u8 HWC frame per camera, in [`DemoSet::cameras`] order.
    pub images: Vec<Vec<u8>>,
    /// q_t.
    pub state: Vec<f32>,
    /// a_t.
    pub action: Vec<f32>,
}

/// One demonstration episode.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoEpisode {
    /// ℓ.
    pub task: String,
    /// Frames in time order.
    pub frames: Vec<DemoFrame>,
}

/// A set of demonstrations with a fixed layout.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoSet {
    /// Camera names, in frame order.
    pub cameras: Vec<String>,
    /// Side of the stored square frames.
    pub image_size: usize,
    /// Dimension of q_t.
    pub proprio_dim: usize,
    /// d_a.
    pub action_dim: usize,
    /// The episodes.
    pub episodes: Vec<DemoEpisode>,
}

/// Area-average resize of an RGB frame to `size × size` (u8 HWC). Box filtering keeps thin objects visible at
/// low resolution, which nearest-neighbour sampling would alias away.
pub fn resize_rgb(rgb: &[u8], width: usize, height: usize, size: usize) -> Result<Vec<u8>, Error> {
    if width == 0 || height == 0 || rgb.len() != width * height * 3 {
        return Err(Error::Demo(format!("image buffer has {} bytes, expected {width}×{height}×3", rgb.len())));
    }
    let mut out = vec![0u8; size * size * 3];
    for oy in 0..size {
        let y0 = oy * height / size;
        let y1 = ((oy + 1) * height / size).max(y0 + 1);
        for ox in 0..size {
            let x0 = ox * width / size;
            let x1 = ((ox + 1) * width / size).max(x0 + 1);
            let mut acc = [0u32; 3];
            for y in y0..y1 {
                for x in x0..x1 {
                    let i = (y * width + x) * 3;
                    for c in 0..3 {
                        acc[c] += u32::from(rgb[i + c]);
                    }
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as u32;
            for c in 0..3 {
                out[(oy * size + ox) * 3 + c] = ((acc[c] + n / 2) / n) as u8;
            }
        }
    }
    Ok(out)
}

/// Resize one observation's camera frames to the model resolution. Cameras are matched by position (LeRobot's
/// `observation.images.image`, `image2`, … are the env's cameras in [`routerlt_core::EnvSpec::cameras`] order);
/// `cameras` gives the count and the names used in error messages.
pub fn frames_of(images: &[Image], cameras: &[String], size: usize) -> Result<Vec<Vec<u8>>, Error> {
    if images.len() != cameras.len() {
        return Err(Error::Demo(format!(
            "observation has {} cameras, the model expects {}",
            images.len(),
            cameras.len()
        )));
    }
    images
        .iter()
        .zip(cameras)
        .map(|(im, name)| {
            resize_rgb(&im.rgb, im.width as usize, im.height as usize, size)
                .map_err(|e| Error::Demo(format!("camera `{}` (model camera `{name}`): {e}", im.name)))
        })
        .collect()
}

impl DemoSet {
    /// An empty set with the given layout.
    pub fn new(cameras: Vec<String>, image_size: usize, proprio_dim: usize, action_dim: usize) -> Self {
        Self { cameras, image_size, proprio_dim, action_dim, episodes: Vec::new() }
    }

    /// Append an episode after checking every frame against the layout.
    pub fn push(&mut self, episode: DemoEpisode) -> Result<(), Error> {
        let e = self.episodes.len();
        if episode.frames.is_empty() {
            return Err(Error::Demo(format!("episode {e} has no frames")));
        }
        let img = self.image_size * self.image_size * 3;
        for (t, f) in episode.frames.iter().enumerate() {
            if f.images.len() != self.cameras.len() || f.images.iter().any(|i| i.len() != img) {
                return Err(Error::Demo(format!("episode {e} frame {t}: images do not match the camera layout")));
            }
            if f.state.len() != self.proprio_dim || f.action.len() != self.action_dim {
                return Err(Error::Demo(format!(
                    "episode {e} frame {t}: state/action have {}/{} values, expected {}/{}",
                    f.state.len(),
                    f.action.len(),
                    self.proprio_dim,
                    self.action_dim
                )));
            }
            if f.state.iter().chain(&f.action).any(|v| !v.is_finite()) {
                return Err(Error::Demo(format!("episode {e} frame {t}: non-finite state or action")));
            }
        }
        self.episodes.push(episode);
        Ok(())
    }

    /// Total number of frames (= training samples).
    pub fn num_frames(&self) -> usize {
        self.episodes.iter().map(|e| e.frames.len()).sum()
    }

    /// Every task string (with repeats), for building the tokenizer.
    pub fn tasks(&self) -> impl Iterator<Item = &str> {
        self.episodes.iter().map(|e| e.task.as_str())
    }

    /// (episode, frame) of the `i`-th frame in episode order.
    pub fn locate(&self, mut i: usize) -> Option<(usize, usize)> {
        for (e, ep) in self.episodes.iter().enumerate() {
            if i < ep.frames.len() {
                return Some((e, i));
            }
            i -= ep.frames.len();
        }
        None
    }

    /// Per-dimension mean and std of states and actions over every frame. The std is floored at 1e-2: a component
    /// that is constant up to solver jitter (the palm-tilt correction of the manipulation experts, ~1e-4) would
    /// otherwise be scaled up into unit-variance noise that the loss spends its capacity on.
    pub fn stats(&self) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
        fn ms(rows: Vec<&[f32]>, d: usize) -> (Vec<f32>, Vec<f32>) {
            let n = rows.len().max(1) as f64;
            let mut m = vec![0f64; d];
            for r in &rows {
                for (a, &v) in m.iter_mut().zip(r.iter()) {
                    *a += f64::from(v);
                }
            }
            m.iter_mut().for_each(|a| *a /= n);
            let mut s = vec![0f64; d];
            for r in &rows {
                for ((a, &v), mu) in s.iter_mut().zip(r.iter()).zip(&m) {
                    *a += (f64::from(v) - mu).powi(2);
                }
            }
            (m.iter().map(|&v| v as f32).collect(), s.iter().map(|&v| ((v / n).sqrt() as f32).max(1e-2)).collect())
        }
        let frames = || self.episodes.iter().flat_map(|e| e.frames.iter());
        let (sm, ss) = ms(frames().map(|f| f.state.as_slice()).collect(), self.proprio_dim);
        let (am, asd) = ms(frames().map(|f| f.action.as_slice()).collect(), self.action_dim);
        (sm, ss, am, asd)
    }

    /// Read a LeRobotDataset v3.0 directory (`routerlt demos` output): every episode (or the first
    /// `max_episodes`), frames decoded and resized to `image_size`. Cameras are the dataset's image keys in order.
    pub fn from_lerobot(
        root: &std::path::Path,
        image_size: usize,
        max_episodes: Option<usize>,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<Self, Error> {
        let err = Error::Data;
        let ds = routerlt_data::lerobot::LeRobotDataset::open(root).map_err(err)?;
        let mut set = DemoSet::new(ds.image_keys().to_vec(), image_size, ds.state_dim(), ds.action_dim());
        // Each data file once: a recorder packs hundreds of episodes into one parquet file, and re-reading it per
        // episode makes loading quadratic in the episode count (26 s for 300 demonstrations).
        let mut episodes = ds.read_all().map_err(err)?;
        let n = max_episodes.unwrap_or(episodes.len()).min(episodes.len());
        episodes.truncate(n);
        // PNG decoding dominates what is left; episodes are decoded in parallel and pushed in order.
        let workers = std::thread::available_parallelism().map_or(1, |w| w.get()).clamp(1, 8);
        let decode = |ep: &routerlt_data::lerobot::EpisodeFrames| -> Result<DemoEpisode, Error> {
            let e = ep.episode_index;
            let task = ep
                .task_index
                .first()
                .and_then(|&t| ds.tasks().get(t as usize))
                .cloned()
                .ok_or_else(|| Error::Demo(format!("{}: episode {e} has no task", root.display())))?;
            let (sd, ad) = (ds.state_dim(), ds.action_dim());
            let mut frames = Vec::with_capacity(ep.len);
            for t in 0..ep.len {
                let mut images = Vec::with_capacity(ds.image_shapes().len());
                for (c, &(h, w)) in ds.image_shapes().iter().enumerate() {
                    let rgb = ep.decode_image(&ds, c, t).map_err(err)?;
                    images.push(resize_rgb(&rgb, w, h, image_size)?);
                }
                frames.push(DemoFrame {
                    images,
                    state: ep.state[t * sd..(t + 1) * sd].to_vec(),
                    action: ep.action[t * ad..(t + 1) * ad].to_vec(),
                });
            }
            Ok(DemoEpisode { task, frames })
        };
        let mut done = 0;
        for batch in episodes.chunks(workers * 4) {
            // Each worker decodes a contiguous part; joining the parts in order keeps the episode order.
            let part = batch.len().div_ceil(workers);
            let decoded: Vec<Result<DemoEpisode, Error>> = std::thread::scope(|sc| {
                let handles: Vec<_> = batch
                    .chunks(part)
                    .map(|eps| {
                        let decode = &decode;
                        sc.spawn(move || eps.iter().map(decode).collect::<Vec<_>>())
                    })
                    .collect();
                handles
                    .into_iter()
                    .flat_map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
                    .collect()
            });
            for ep in decoded {
                set.push(ep?).map_err(|e| Error::Demo(format!("{}: {e}", root.display())))?;
                done += 1;
                progress(done, n);
            }
        }
        Ok(set)
    }

    /// Split off the last `n` episodes (held-out validation).
    pub fn split_tail(&mut self, n: usize) -> DemoSet {
        let keep = self.episodes.len().saturating_sub(n);
        let tail = self.episodes.split_off(keep);
        DemoSet {
            episodes: tail,
            ..DemoSet::new(self.cameras.clone(), self.image_size, self.proprio_dim, self.action_dim)
        }
    }
}

/// Host-side inputs for a batch, already normalized / patchified / one-hot.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PrefixInput {
    /// Batch size B.
    pub batch: usize,
    /// [B, n_img, p²·3].
    pub patches: Vec<f32>,
    /// [B, L_ℓ, V].
    pub lang: Vec<f32>,
    /// [B, q].
    pub state: Vec<f32>,
}

impl PrefixInput {
    /// Append one sample. `frames`: one S×S×3 u8 frame per camera; `tokens`: L_ℓ ids; `state`: raw q_t.
    pub fn push(&mut self, cfg: &VlaConfig, frames: &[Vec<u8>], tokens: &[u32], state: &[f32]) {
        let (s, p) = (cfg.image_size, cfg.patch);
        let g = s / p;
        for f in frames {
            for py in 0..g {
                for px in 0..g {
                    for y in 0..p {
                        for x in 0..p {
                            let i = ((py * p + y) * s + px * p + x) * 3;
                            for c in 0..3 {
                                // Pixels to ~zero mean, unit-ish scale.
                                self.patches.push((f32::from(f[i + c]) / 255.0 - 0.5) * 4.0);
                            }
                        }
                    }
                }
            }
        }
        let v = cfg.vocab_size;
        for &t in tokens {
            let start = self.lang.len();
            self.lang.resize(start + v, 0.0);
            self.lang[start + (t as usize).min(v - 1)] = 1.0;
        }
        let n = &cfg.normalization;
        self.state.extend(state.iter().zip(&n.state_mean).zip(&n.state_std).map(|((q, m), s)| (q - m) / s));
        self.batch += 1;
    }

    /// Move to tensors on `device`.
    pub fn tensors(&self, cfg: &VlaConfig, device: &Device) -> (Tensor<3>, Tensor<3>, Tensor<2>) {
        let b = self.batch;
        (
            Tensor::from_data(
                TensorData::new(self.patches.clone(), [b, cfg.patch_tokens(), cfg.patch_dim()]),
                device,
            ),
            Tensor::from_data(TensorData::new(self.lang.clone(), [b, cfg.max_lang_tokens, cfg.vocab_size]), device),
            Tensor::from_data(TensorData::new(self.state.clone(), [b, cfg.proprio_dim]), device),
        )
    }
}

/// Weight of horizon step k in the behaviour-cloning loss, 1 / (1 + k/10): the first C_VLA actions are the ones a
/// chunked policy executes open-loop, the tail is replanned before it runs.
pub fn horizon_weight(k: usize) -> f32 {
    1.0 / (1.0 + k as f32 / 10.0)
}

/// Build the prefix input and the target chunk for the given (episode, frame) samples.
pub(super) fn make_batch(
    cfg: &VlaConfig,
    tok: &Tokenizer,
    demos: &DemoSet,
    samples: &[(usize, usize)],
) -> (PrefixInput, Vec<f32>, Vec<f32>) {
    let (h, da) = (cfg.horizon, cfg.action_dim);
    let n = &cfg.normalization;
    let mut input = PrefixInput::default();
    let mut actions = Vec::with_capacity(samples.len() * h * da);
    let mut mask = Vec::with_capacity(samples.len() * h);
    for &(e, t) in samples {
        let ep = &demos.episodes[e];
        let f = &ep.frames[t];
        input.push(cfg, &f.images, &tok.encode(&ep.task), &f.state);
        for k in 0..h {
            // Past the episode end the chunk repeats the last action with mask 0 (LeRobot's action_is_pad).
            let (j, m) =
                if t + k < ep.frames.len() { (t + k, horizon_weight(k)) } else { (ep.frames.len() - 1, 0.0) };
            let a = &ep.frames[j].action;
            actions.extend(a.iter().zip(&n.action_mean).zip(&n.action_std).map(|((a, m), s)| (a - m) / s));
            mask.push(m);
        }
    }
    (input, actions, mask)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes episodes of lengths `lens` (16×16 frames, two cameras, tasks in turn) into one data file and
    /// returns, per episode, its task and its (frames, states, actions) as recorded.
    #[allow(clippy::type_complexity)]
    fn write_dataset(
        root: &std::path::Path,
        lens: &[usize],
    ) -> Vec<(String, Vec<(Vec<Vec<u8>>, Vec<f32>, Vec<f32>)>)> {
        use rand::{Rng, SeedableRng};
        use routerlt_core::{ControllerId, Observation};
        use routerlt_data::lerobot::{DatasetConfig, DatasetWriter, FrameRecord};
        let cfg = DatasetConfig {
            fps: 20,
            robot_type: None,
            state_dim: 3,
            state_names: None,
            action_dim: 2,
            action_names: None,
            cameras: vec![(16, 16), (16, 16)],
            phase_names: vec!["approach".into(), "pickup".into()],
            phase_map: vec![],
            data_files_size_in_mb: 100.0,
            chunks_size: 1000,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut w = DatasetWriter::create(root, cfg, routerlt_data::Existing::Fail).unwrap();
        let tasks = ["pick up the butter", "pick up the milk", "pick up the ketchup"];
        let mut out = Vec::new();
        for (e, &len) in lens.iter().enumerate() {
            let mut frames = Vec::new();
            for t in 0..len {
                let images: Vec<Image> = ["agentview", "wrist"]
                    .iter()
                    .map(|n| Image {
                        name: (*n).into(),
                        width: 16,
                        height: 16,
                        rgb: (0..16 * 16 * 3).map(|_| rng.random::<u8>()).collect(),
                    })
                    .collect();
                let state: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
                let action = vec![rng.random_range(-1.0..1.0), t as f32];
                let ob = Observation {
                    t: t as u64,
                    images: images.clone(),
                    proprio: state.clone(),
                    instruction: tasks[e % 3].into(),
                };
                w.add_frame(&FrameRecord {
                    observation: &ob,
                    action: &action,
                    reward: 0.0,
                    done: t + 1 == len,
                    privileged_phase: Some(0),
                    controller: ControllerId(0),
                })
                .unwrap();
                frames.push((images.into_iter().map(|i| i.rgb).collect(), state, action));
            }
            w.end_episode(true).unwrap();
            out.push((tasks[e % 3].to_string(), frames));
        }
        w.finish().unwrap();
        out
    }

    #[test]
    fn from_lerobot_keeps_every_episode_in_order_through_parallel_decoding() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("ds");
        // More episodes than one decoding batch on any machine with ≤ 2 cores, lengths all different.
        let lens: Vec<usize> = (0..11).map(|e| 2 + (e * 7) % 5 + e / 3).collect();
        let written = write_dataset(&root, &lens);
        let set = DemoSet::from_lerobot(&root, 8, None, |_, _| {}).unwrap();
        assert_eq!(set.episodes.len(), lens.len());
        for (e, (ep, (task, frames))) in set.episodes.iter().zip(&written).enumerate() {
            assert_eq!(&ep.task, task, "episode {e}");
            assert_eq!(ep.frames.len(), frames.len(), "episode {e}");
            for (t, (f, (imgs, state, action))) in ep.frames.iter().zip(frames).enumerate() {
                assert_eq!((&f.state, &f.action), (state, action), "episode {e} frame {t}");
                for (c, img) in imgs.iter().enumerate() {
                    assert_eq!(
                        f.images[c],
                        resize_rgb(img, 16, 16, 8).unwrap(),
                        "episode {e} frame {t} camera {c}"
                    );
                }
            }
        }
        let first = DemoSet::from_lerobot(&root, 8, Some(3), |_, _| {}).unwrap();
        assert_eq!(first.episodes, set.episodes[..3].to_vec());
    }

    #[test]
    fn resize_averages_boxes() {
        // 2×2 → 1×1: the mean of four pixels, rounded.
        let rgb = [0, 0, 0, 255, 255, 255, 0, 0, 0, 255, 255, 255];
        assert_eq!(resize_rgb(&rgb, 2, 2, 1).unwrap(), vec![128, 128, 128]);
        assert_eq!(resize_rgb(&rgb, 2, 2, 2).unwrap(), rgb.to_vec());
        assert!(resize_rgb(&rgb[..5], 2, 2, 1).is_err());
    }

    #[test]
    fn push_rejects_wrong_layout() {
        let mut s = DemoSet::new(vec!["a".into()], 2, 1, 1);
        let f = DemoFrame { images: vec![vec![0; 12]], state: vec![0.0], action: vec![0.0] };
        s.push(DemoEpisode { task: "t".into(), frames: vec![f.clone()] }).unwrap();
        let bad = DemoFrame { state: vec![0.0, 1.0], ..f.clone() };
        assert!(s.push(DemoEpisode { task: "t".into(), frames: vec![bad] }).is_err());
        let nan = DemoFrame { action: vec![f32::NAN], ..f };
        assert!(s.push(DemoEpisode { task: "t".into(), frames: vec![nan] }).is_err());
        assert_eq!(s.locate(0), Some((0, 0)));
        assert_eq!(s.locate(1), None);
    }
}
