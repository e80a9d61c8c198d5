//! [`BcLoader`]: shuffled, seeded mini-batches for behaviour cloning from a [`LeRobotDataset`].
//!
//! A sample is frame t of an episode: its camera images, q_t, the task, and the action chunk
//! `a_t … a_{t+H-1}` with a padding mask (past the episode end the last action is repeated and the mask is 0, as
//! LeRobot's `action_is_pad`).
//!
//! **Caching choice.** Every PNG is decoded exactly once, when the loader is built (in parallel over episodes),
//! into one contiguous `u8` HWC buffer; batches are memcpy gathers from it, so no epoch re-decodes anything.
//! Memory cost: `frames × cameras × H × W × 3` bytes — 24 KiB per frame for two 64×64 cameras, i.e. ≈ 240 MB
//! for 10 000 frames (50 demos of 200 steps) — plus `frames × (d_s + d_a) × 4` bytes of floats. Keeping `u8`
//! rather than `f32` makes the cache 4× smaller; the conversion to `[0, 1]` floats happens per batch in the model
//! code. [`BcLoader::cache_bytes`] reports the exact figure.
//!
//! Batches are framework-free (flat buffers + shapes); `routerlt-learn` turns them into tensors.

use crate::error::{DataError, Result};
use crate::lerobot::LeRobotDataset;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// One mini-batch. Shapes are given in the field docs; all buffers are row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    /// B, the number of samples.
    pub size: usize,
    /// I_t: `[B, cameras, height, width, 3]` RGB `u8`.
    pub images: Vec<u8>,
    /// `[B, cameras, height, width, 3]`.
    pub image_shape: [usize; 5],
    /// q_t: `[B, d_s]`.
    pub state: Vec<f32>,
    /// Index into [`BcLoader::tasks`] of each sample's instruction ℓ: `[B]`.
    pub task_index: Vec<u32>,
    /// ℓ of each sample (the strings of `task_index`): `[B]`.
    pub instructions: Vec<String>,
    /// The action chunk `a_t … a_{t+H-1}`: `[B, H, d_a]`.
    pub actions: Vec<f32>,
    /// `[B, H]`: 1 where the action is real, 0 where it is padding past the episode end.
    pub action_mask: Vec<u8>,
    /// `[B, H, d_a]`.
    pub action_shape: [usize; 3],
    /// `(episode, t)` of each sample, for debugging and per-episode metrics.
    pub origin: Vec<(u32, u32)>,
}

/// Decoded, in-memory training view of a dataset (see the module docs for the memory cost).
#[derive(Clone, Debug)]
pub struct BcLoader {
    horizon: usize,
    cams: usize,
    height: usize,
    width: usize,
    state_dim: usize,
    action_dim: usize,
    tasks: Vec<String>,
    /// Per sample: (episode, t, first sample of its episode, episode length).
    index: Vec<(u32, u32, usize, usize)>,
    images: Vec<u8>,
    state: Vec<f32>,
    action: Vec<f32>,
    task_index: Vec<u32>,
}

impl BcLoader {
    /// Load (and decode) the given episodes of `ds` for action chunks of `horizon` (H ≥ 1) steps.
    /// `episodes = None` loads all of them.
    pub fn new(ds: &LeRobotDataset, episodes: Option<&[u64]>, horizon: usize) -> Result<Self> {
        if horizon == 0 {
            return Err(DataError::BadInput("action horizon H must be ≥ 1".into()));
        }
        let shapes = ds.image_shapes();
        if let Some(s) = shapes.iter().find(|s| **s != shapes[0]) {
            return Err(DataError::invalid(
                ds.root().join(crate::lerobot::info::INFO_PATH),
                format!("cameras of different sizes ({:?} vs {s:?}) cannot be batched together", shapes[0]),
            ));
        }
        let (height, width) = shapes.first().copied().unwrap_or((0, 0));
        let all: Vec<u64> = (0..ds.episodes().len() as u64).collect();
        let wanted = episodes.unwrap_or(&all);
        let frames = ds.read_all()?;
        let mut picked = Vec::with_capacity(wanted.len());
        for &e in wanted {
            picked.push(frames.get(e as usize).ok_or_else(|| {
                DataError::BadInput(format!("episode {e} out of range (dataset has {})", frames.len()))
            })?);
        }
        let cams = ds.image_keys().len();
        let frame_px = cams * height * width * 3;
        let n: usize = picked.iter().map(|e| e.len).sum();
        let mut images = vec![0u8; n * frame_px];
        // Decode in parallel over episodes: each writes its own disjoint slice, so the result is deterministic.
        let threads = std::thread::available_parallelism().map_or(1, |p| p.get()).min(picked.len().max(1));
        let mut slices: Vec<(&crate::lerobot::EpisodeFrames, &mut [u8])> = Vec::new();
        let mut rest = images.as_mut_slice();
        for ep in &picked {
            let (a, b) = rest.split_at_mut(ep.len * frame_px);
            slices.push((ep, a));
            rest = b;
        }
        let per = slices.len().div_ceil(threads);
        std::thread::scope(|s| -> Result<()> {
            let handles: Vec<_> = slices
                .chunks_mut(per.max(1))
                .map(|group| {
                    s.spawn(move || -> Result<()> {
                        for (ep, out) in group.iter_mut() {
                            for t in 0..ep.len {
                                for c in 0..cams {
                                    let rgb = ep.decode_image(ds, c, t)?;
                                    let off = (t * cams + c) * height * width * 3;
                                    out[off..off + rgb.len()].copy_from_slice(&rgb);
                                }
                            }
                        }
                        Ok(())
                    })
                })
                .collect();
            for h in handles {
                h.join().map_err(|_| DataError::DecoderPanicked)??;
            }
            Ok(())
        })?;
        let mut index = Vec::with_capacity(n);
        let (mut state, mut action, mut task_index) = (Vec::new(), Vec::new(), Vec::new());
        for ep in &picked {
            let first = index.len();
            for t in 0..ep.len {
                index.push((ep.episode_index as u32, t as u32, first, ep.len));
            }
            state.extend_from_slice(&ep.state);
            action.extend_from_slice(&ep.action);
            task_index.extend(ep.task_index.iter().map(|t| *t as u32));
        }
        Ok(Self {
            horizon,
            cams,
            height,
            width,
            state_dim: ds.state_dim(),
            action_dim: ds.action_dim(),
            tasks: ds.tasks().to_vec(),
            index,
            images,
            state,
            action,
            task_index,
        })
    }

    /// Number of samples (frames).
    pub fn len(&self) -> usize {
        self.index.len()
    }
    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }
    /// Task strings by task index.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }
    /// H.
    pub fn horizon(&self) -> usize {
        self.horizon
    }
    /// Bytes held by the decoded cache (images + floats + indices).
    pub fn cache_bytes(&self) -> usize {
        self.images.len()
            + 4 * (self.state.len() + self.action.len() + self.task_index.len())
            + self.index.len() * std::mem::size_of::<(u32, u32, usize, usize)>()
    }

    /// The sample order of `epoch`: a permutation of `0..len()` that depends only on `(seed, epoch)`.
    pub fn permutation(&self, seed: u64, epoch: u64) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.len()).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        order.shuffle(&mut rng);
        order
    }

    /// The mini-batches of `epoch` in order (the last one may be smaller unless `drop_last`).
    pub fn epoch(
        &self,
        seed: u64,
        epoch: u64,
        batch_size: usize,
        drop_last: bool,
    ) -> impl Iterator<Item = Batch> + '_ {
        let order = self.permutation(seed, epoch);
        let bs = batch_size.max(1);
        let n = if drop_last { order.len() / bs * bs } else { order.len() };
        (0..n.div_ceil(bs)).map(move |b| self.batch(&order[b * bs..((b + 1) * bs).min(n)]))
    }

    /// Gather the samples `ids` (indices below [`len`](Self::len)) into a batch.
    ///
    /// # Panics
    /// If an id is out of range (a programming error, not bad data).
    pub fn batch(&self, ids: &[usize]) -> Batch {
        let (h, da) = (self.horizon, self.action_dim);
        let frame_px = self.cams * self.height * self.width * 3;
        let mut b = Batch {
            size: ids.len(),
            images: Vec::with_capacity(ids.len() * frame_px),
            image_shape: [ids.len(), self.cams, self.height, self.width, 3],
            state: Vec::with_capacity(ids.len() * self.state_dim),
            task_index: Vec::with_capacity(ids.len()),
            instructions: Vec::with_capacity(ids.len()),
            actions: Vec::with_capacity(ids.len() * h * da),
            action_mask: Vec::with_capacity(ids.len() * h),
            action_shape: [ids.len(), h, da],
            origin: Vec::with_capacity(ids.len()),
        };
        for &i in ids {
            let (ep, t, first, len) = self.index[i];
            b.images.extend_from_slice(&self.images[i * frame_px..(i + 1) * frame_px]);
            b.state.extend_from_slice(&self.state[i * self.state_dim..(i + 1) * self.state_dim]);
            b.task_index.push(self.task_index[i]);
            b.instructions.push(self.tasks[self.task_index[i] as usize].clone());
            for k in 0..h {
                let real = (t as usize) + k < len;
                let j = first + ((t as usize) + k).min(len - 1);
                b.actions.extend_from_slice(&self.action[j * da..(j + 1) * da]);
                b.action_mask.push(u8::from(real));
            }
            b.origin.push((ep, t));
        }
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lerobot::tests::{config, write_synthetic};

    #[test]
    fn chunks_pad_with_the_last_action_and_mask_it() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("ds");
        let (_, written) = write_synthetic(&root, config(4, 6), &[3, 5], 3);
        let ds = LeRobotDataset::open(&root).unwrap();
        let l = BcLoader::new(&ds, None, 4).unwrap();
        assert_eq!(l.len(), 8);
        assert!(l.cache_bytes() >= 8 * 2 * 4 * 6 * 3);
        // Sample 1 = episode 0, t = 1: actions a_1, a_2, then padding (a_2 repeated).
        let b = l.batch(&[1, 3]);
        assert_eq!(b.action_mask[..4], [1, 1, 0, 0]);
        let a = &written[0].1;
        assert_eq!(&b.actions[0..2], &a[1][..]);
        assert_eq!(&b.actions[2..4], &a[2][..]);
        assert_eq!(&b.actions[6..8], &a[2][..], "padding repeats the last action");
        assert_eq!(b.action_mask[4..], [1, 1, 1, 1], "episode 1 t=0 has 5 real steps");
        assert_eq!(b.origin, vec![(0, 1), (1, 0)]);
        let px = 2 * 4 * 6 * 3;
        assert_eq!(&b.images[px..px + 4 * 6 * 3], &written[1].0[0].images[0].rgb[..]);
        assert_eq!(&b.images[px + 72..2 * px], &written[1].0[0].images[1].rgb[..]);
        assert_eq!(&b.state[3..6], &written[1].0[0].proprio[..]);
        assert_eq!(b.instructions[1], "pick up the milk");
        assert_eq!(b.image_shape, [2, 2, 4, 6, 3]);
    }

    #[test]
    fn epochs_are_seeded_permutations() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("ds");
        write_synthetic(&root, config(2, 2), &[4, 4, 3], 4);
        let ds = LeRobotDataset::open(&root).unwrap();
        let l = BcLoader::new(&ds, Some(&[0, 2]), 2).unwrap();
        assert_eq!(l.len(), 7);
        let p0 = l.permutation(7, 0);
        assert_eq!(p0, l.permutation(7, 0));
        assert_ne!(p0, l.permutation(7, 1));
        let mut s = p0.clone();
        s.sort();
        assert_eq!(s, (0..7).collect::<Vec<_>>());
        let sizes: Vec<usize> = l.epoch(7, 0, 3, false).map(|b| b.size).collect();
        assert_eq!(sizes, vec![3, 3, 1]);
        assert_eq!(l.epoch(7, 0, 3, true).count(), 2);
        let seen: Vec<(u32, u32)> = l.epoch(7, 0, 3, false).flat_map(|b| b.origin).collect();
        assert!(seen.iter().all(|(e, _)| *e == 0 || *e == 2));
        assert!(BcLoader::new(&ds, Some(&[9]), 2).is_err());
        assert!(BcLoader::new(&ds, None, 0).is_err());
    }
}
