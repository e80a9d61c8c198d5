//! [`LeRobotDataset`]: open a LeRobotDataset v3.0 directory (ours or anyone's with PNG-in-parquet images) and
//! read its episodes.
//!
//! Opening validates the metadata against itself and the filesystem (version, features, task table, episode
//! index ranges, every referenced data file present), so a dataset that opens has no dangling references;
//! reading an episode validates its rows (count, `frame_index` 0..len, `index` from..to). Every error names the
//! file and what is wrong or unsupported.

use super::columns::{self as col, bools, column, f32s, i64s, image_bytes, vectors};
use super::image::decode_png;
use super::info::{EPISODES_DIR, Info, TASKS_PATH};
use crate::error::{DataError, Result};
use arrow_array::cast::AsArray;
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

/// A row of the episodes table.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeMeta {
    /// Episode index.
    pub episode_index: u64,
    /// Task strings of the episode.
    pub tasks: Vec<String>,
    /// Number of frames.
    pub length: u64,
    /// Global index of the first frame.
    pub from: u64,
    /// One past the global index of the last frame.
    pub to: u64,
    /// Data file chunk.
    pub chunk_index: u64,
    /// Data file index within the chunk.
    pub file_index: u64,
    /// Our `success` column, when present.
    pub success: Option<bool>,
}

/// The frames of one episode, columnar. Images stay PNG-encoded; decode with [`EpisodeFrames::decode_image`].
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeFrames {
    /// Episode index.
    pub episode_index: u64,
    /// Number of frames.
    pub len: usize,
    /// `timestamp` per frame.
    pub timestamp: Vec<f32>,
    /// `task_index` per frame.
    pub task_index: Vec<i64>,
    /// q_t, row-major `len × state_dim`.
    pub state: Vec<f32>,
    /// a_t, row-major `len × action_dim`.
    pub action: Vec<f32>,
    /// PNG bytes, `images[camera][frame]`, cameras in [`LeRobotDataset::image_keys`] order.
    pub images: Vec<Vec<Vec<u8>>>,
    /// y_t (`-1` = none), when the dataset has the column.
    pub privileged_phase: Option<Vec<i64>>,
    /// c_t, when the dataset has the column.
    pub controller: Option<Vec<i64>>,
    /// r_t, when the dataset has the column.
    pub reward: Option<Vec<f32>>,
    /// done after a_t, when the dataset has the column.
    pub done: Option<Vec<bool>>,
}

/// An opened dataset.
#[derive(Clone, Debug)]
pub struct LeRobotDataset {
    root: PathBuf,
    info: Info,
    tasks: Vec<String>,
    episodes: Vec<EpisodeMeta>,
    image_keys: Vec<String>,
    image_shapes: Vec<(usize, usize)>,
    state_dim: usize,
    action_dim: usize,
}

fn open_parquet(path: &Path) -> Result<Vec<RecordBatch>> {
    let f = File::open(path).map_err(|e| DataError::io(path, e))?;
    let file_len = f.metadata().map_err(|e| DataError::io(path, e))?.len();
    let builder = ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| DataError::parquet(path, e))?;
    // The parquet crate asserts (panics) on a column chunk with a negative offset or size when it reads it: check
    // the footer's chunk ranges against the file first, so a damaged file is an error naming it.
    for (g, rg) in builder.metadata().row_groups().iter().enumerate() {
        for (c, col) in rg.columns().iter().enumerate() {
            let start = col.dictionary_page_offset().unwrap_or_else(|| col.data_page_offset());
            let len = col.compressed_size();
            let fits =
                start >= 0 && len >= 0 && (start as u64).checked_add(len as u64).is_some_and(|e| e <= file_len);
            if !fits {
                return Err(DataError::invalid(
                    path,
                    format!("row group {g} column {c}: chunk at {start} of {len} bytes lies outside the file"),
                ));
            }
        }
    }
    let reader = builder.with_batch_size(8192).build().map_err(|e| DataError::parquet(path, e))?;
    reader.collect::<std::result::Result<Vec<_>, _>>().map_err(|e| DataError::parquet(path, e.into()))
}

fn strings(a: &dyn Array, name: &str, file: &Path) -> Result<Vec<String>> {
    match a.data_type() {
        DataType::Utf8 => Ok(a.as_string::<i32>().iter().map(|s| s.unwrap_or_default().to_string()).collect()),
        DataType::LargeUtf8 => Ok(a.as_string::<i64>().iter().map(|s| s.unwrap_or_default().to_string()).collect()),
        t => Err(DataError::invalid(file, format!("column {name:?} has type {t}, expected string"))),
    }
}

impl LeRobotDataset {
    /// Open and validate the dataset at `root`.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if !root.is_dir() {
            return Err(DataError::io(
                &root,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such directory"),
            ));
        }
        let info = Info::load(&root)?;
        let info_path = root.join(super::info::INFO_PATH);
        let feature = |k: &str| {
            info.features.get(k).ok_or_else(|| DataError::invalid(&info_path, format!("no feature {k:?}")))
        };
        let dim = |k: &str| {
            feature(k)?.checked_numel().ok_or_else(|| {
                DataError::invalid(&info_path, format!("feature {k:?}: the shape's product overflows"))
            })
        };
        let state_dim = dim(col::STATE)?;
        let action_dim = dim(col::ACTION)?;
        let image_keys = info.image_keys();
        let image_shapes =
            image_keys.iter().map(|k| (info.features[k].shape[0], info.features[k].shape[1])).collect();

        let tasks = Self::load_tasks(&root.join(TASKS_PATH))?;
        if tasks.len() as u64 != info.total_tasks {
            return Err(DataError::invalid(
                &info_path,
                format!("total_tasks is {}, {TASKS_PATH} has {} tasks", info.total_tasks, tasks.len()),
            ));
        }
        let episodes = Self::load_episodes(&root)?;
        let ds = Self { root, info, tasks, episodes, image_keys, image_shapes, state_dim, action_dim };
        ds.check_episodes(&info_path)?;
        Ok(ds)
    }

    fn load_tasks(path: &Path) -> Result<Vec<String>> {
        let mut pairs = Vec::new();
        for b in open_parquet(path)? {
            let idx = i64s(column(&b, col::TASK_INDEX, path)?, col::TASK_INDEX, path)?;
            // pandas writes a named index as a column of that name, an unnamed one as `__index_level_0__`.
            let name =
                ["task", "__index_level_0__"].into_iter().find(|n| b.column_by_name(n).is_some()).ok_or_else(
                    || DataError::invalid(path, "no task string column (\"task\" or \"__index_level_0__\")"),
                )?;
            let s = strings(b.column_by_name(name).expect("found").as_ref(), name, path)?;
            pairs.extend(idx.into_iter().zip(s));
        }
        pairs.sort();
        let mut tasks = Vec::with_capacity(pairs.len());
        for (i, (idx, s)) in pairs.into_iter().enumerate() {
            if idx != i as i64 {
                return Err(DataError::invalid(path, format!("task_index values are not 0..{}", i + 1)));
            }
            tasks.push(s);
        }
        Ok(tasks)
    }

    fn load_episodes(root: &Path) -> Result<Vec<EpisodeMeta>> {
        let dir = root.join(EPISODES_DIR);
        let mut files = Vec::new();
        let chunks = std::fs::read_dir(&dir).map_err(|e| DataError::io(&dir, e))?;
        for c in chunks {
            let c = c.map_err(|e| DataError::io(&dir, e))?.path();
            if c.is_dir() {
                for f in std::fs::read_dir(&c).map_err(|e| DataError::io(&c, e))? {
                    let f = f.map_err(|e| DataError::io(&c, e))?.path();
                    if f.extension().is_some_and(|x| x == "parquet") {
                        files.push(f);
                    }
                }
            }
        }
        files.sort();
        if files.is_empty() {
            return Err(DataError::invalid(&dir, "no episodes parquet file (expected chunk-000/file-000.parquet)"));
        }
        let mut eps = Vec::new();
        for path in &files {
            for b in open_parquet(path)? {
                let get = |n: &str| -> Result<Vec<i64>> { i64s(column(&b, n, path)?, n, path) };
                let ep = get(col::EPISODE_INDEX)?;
                let len = get("length")?;
                let from = get("dataset_from_index")?;
                let to = get("dataset_to_index")?;
                let chunk = get("data/chunk_index")?;
                let file = get("data/file_index")?;
                let success = match b.column_by_name("success") {
                    Some(a) => Some(bools(a, "success", path)?),
                    None => None,
                };
                let tasks: Vec<Vec<String>> = match b.column_by_name("tasks") {
                    Some(a) => match a.data_type() {
                        DataType::List(_) => {
                            let l = a.as_list::<i32>();
                            (0..l.len())
                                .map(|i| strings(l.value(i).as_ref(), "tasks", path))
                                .collect::<Result<_>>()?
                        }
                        t => return Err(DataError::invalid(path, format!("column \"tasks\" has type {t}"))),
                    },
                    None => vec![vec![]; ep.len()],
                };
                for i in 0..ep.len() {
                    let vals = [ep[i], len[i], from[i], to[i], chunk[i], file[i]];
                    if vals.iter().any(|v| *v < 0) {
                        return Err(DataError::invalid(path, format!("row {i} has a negative index: {vals:?}")));
                    }
                    eps.push(EpisodeMeta {
                        episode_index: ep[i] as u64,
                        tasks: tasks[i].clone(),
                        length: len[i] as u64,
                        from: from[i] as u64,
                        to: to[i] as u64,
                        chunk_index: chunk[i] as u64,
                        file_index: file[i] as u64,
                        success: success.as_ref().map(|s| s[i]),
                    });
                }
            }
        }
        eps.sort_by_key(|e| e.episode_index);
        Ok(eps)
    }

    fn check_episodes(&self, info_path: &Path) -> Result<()> {
        let ep_file = self.root.join(EPISODES_DIR);
        if self.episodes.len() as u64 != self.info.total_episodes {
            return Err(DataError::invalid(
                info_path,
                format!(
                    "total_episodes is {}, {EPISODES_DIR} lists {}",
                    self.info.total_episodes,
                    self.episodes.len()
                ),
            ));
        }
        let mut next_from = 0;
        for (i, e) in self.episodes.iter().enumerate() {
            if e.episode_index != i as u64 {
                return Err(DataError::invalid(&ep_file, format!("episode indices are not 0..{}", i + 1)));
            }
            if e.to < e.from || e.to - e.from != e.length || e.from != next_from {
                return Err(DataError::invalid(
                    &ep_file,
                    format!(
                        "episode {i}: dataset_from_index {} .. dataset_to_index {} does not match length {} \
                         starting at {next_from}",
                        e.from, e.to, e.length
                    ),
                ));
            }
            next_from = e.to;
            let data = self.data_path(e);
            if !data.is_file() {
                return Err(DataError::invalid(
                    &data,
                    format!("missing data file (referenced by episode {i} in {EPISODES_DIR})"),
                ));
            }
        }
        if next_from != self.info.total_frames {
            return Err(DataError::invalid(
                info_path,
                format!("total_frames is {}, episodes cover {next_from} frames", self.info.total_frames),
            ));
        }
        Ok(())
    }

    /// The dataset directory.
    pub fn root(&self) -> &Path {
        &self.root
    }
    /// `meta/info.json`.
    pub fn info(&self) -> &Info {
        &self.info
    }
    /// Task strings by `task_index`.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }
    /// Episode metadata by episode index.
    pub fn episodes(&self) -> &[EpisodeMeta] {
        &self.episodes
    }
    /// Image feature names (sorted), the order of [`EpisodeFrames::images`].
    pub fn image_keys(&self) -> &[String] {
        &self.image_keys
    }
    /// `(height, width)` of each image feature.
    pub fn image_shapes(&self) -> &[(usize, usize)] {
        &self.image_shapes
    }
    /// Dimension of `observation.state`.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }
    /// Dimension of `action`.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn data_path(&self, e: &EpisodeMeta) -> PathBuf {
        self.root.join(self.info.data_file(e.chunk_index, e.file_index))
    }

    /// Read every episode, each data file once, in episode order.
    pub fn read_all(&self) -> Result<Vec<EpisodeFrames>> {
        let mut by_file: BTreeMap<(u64, u64), Vec<u64>> = BTreeMap::new();
        for e in &self.episodes {
            by_file.entry((e.chunk_index, e.file_index)).or_default().push(e.episode_index);
        }
        let mut out: Vec<Option<EpisodeFrames>> = vec![None; self.episodes.len()];
        for ((c, f), eps) in by_file {
            let path = self.root.join(self.info.data_file(c, f));
            let mut got = self.read_file(&path, &eps)?;
            for e in eps {
                out[e as usize] = got.remove(&e);
            }
        }
        Ok(out.into_iter().map(|e| e.expect("read_file returns every requested episode")).collect())
    }

    /// Read one episode.
    pub fn read_episode(&self, episode: u64) -> Result<EpisodeFrames> {
        let e = self.episodes.get(episode as usize).ok_or_else(|| {
            DataError::BadInput(format!("episode {episode} out of range (dataset has {})", self.episodes.len()))
        })?;
        let path = self.data_path(e);
        let mut got = self.read_file(&path, &[episode])?;
        Ok(got.remove(&episode).expect("read_file returns every requested episode"))
    }

    fn read_file(&self, path: &Path, wanted: &[u64]) -> Result<BTreeMap<u64, EpisodeFrames>> {
        let mut out: BTreeMap<u64, EpisodeFrames> = wanted
            .iter()
            .map(|e| {
                (
                    *e,
                    EpisodeFrames {
                        episode_index: *e,
                        len: 0,
                        timestamp: vec![],
                        task_index: vec![],
                        state: vec![],
                        action: vec![],
                        images: vec![vec![]; self.image_keys.len()],
                        privileged_phase: None,
                        controller: None,
                        reward: None,
                        done: None,
                    },
                )
            })
            .collect();
        let mut frame_idx: BTreeMap<u64, Vec<i64>> = BTreeMap::new();
        let mut global_idx: BTreeMap<u64, Vec<i64>> = BTreeMap::new();
        for b in open_parquet(path)? {
            let ep = i64s(column(&b, col::EPISODE_INDEX, path)?, col::EPISODE_INDEX, path)?;
            let rows: Vec<usize> = (0..ep.len()).filter(|r| out.contains_key(&(ep[*r] as u64))).collect();
            if rows.is_empty() {
                continue;
            }
            let fi = i64s(column(&b, col::FRAME_INDEX, path)?, col::FRAME_INDEX, path)?;
            let gi = i64s(column(&b, col::INDEX, path)?, col::INDEX, path)?;
            let ts = f32s(column(&b, col::TIMESTAMP, path)?, col::TIMESTAMP, path)?;
            let ti = i64s(column(&b, col::TASK_INDEX, path)?, col::TASK_INDEX, path)?;
            let st = vectors(column(&b, col::STATE, path)?, self.state_dim, col::STATE, path)?;
            let ac = vectors(column(&b, col::ACTION, path)?, self.action_dim, col::ACTION, path)?;
            let imgs: Vec<Vec<Vec<u8>>> = self
                .image_keys
                .iter()
                .map(|k| image_bytes(column(&b, k, path)?, k, path))
                .collect::<Result<_>>()?;
            let opt_i64 = |n: &str| b.column_by_name(n).map(|a| i64s(a, n, path)).transpose();
            let phase = opt_i64(col::PRIVILEGED_PHASE)?;
            let ctl = opt_i64(col::CONTROLLER)?;
            let rew = b.column_by_name(col::REWARD).map(|a| f32s(a, col::REWARD, path)).transpose()?;
            let done = b.column_by_name(col::DONE).map(|a| bools(a, col::DONE, path)).transpose()?;
            for r in rows {
                let e = ep[r] as u64;
                let o = out.get_mut(&e).expect("filtered");
                o.len += 1;
                o.timestamp.push(ts[r]);
                o.task_index.push(ti[r]);
                o.state.extend_from_slice(&st[r * self.state_dim..(r + 1) * self.state_dim]);
                o.action.extend_from_slice(&ac[r * self.action_dim..(r + 1) * self.action_dim]);
                for (c, im) in imgs.iter().enumerate() {
                    o.images[c].push(im[r].clone());
                }
                macro_rules! opt_push {
                    ($field:ident, $src:expr) => {
                        if let Some(v) = &$src {
                            o.$field.get_or_insert_with(Vec::new).push(v[r]);
                        }
                    };
                }
                opt_push!(privileged_phase, phase);
                opt_push!(controller, ctl);
                opt_push!(reward, rew);
                opt_push!(done, done);
                frame_idx.entry(e).or_default().push(fi[r]);
                global_idx.entry(e).or_default().push(gi[r]);
            }
        }
        for (e, o) in &out {
            let meta = &self.episodes[*e as usize];
            if o.len as u64 != meta.length {
                return Err(DataError::invalid(
                    path,
                    format!("episode {e} has {} rows, {EPISODES_DIR} says length {}", o.len, meta.length),
                ));
            }
            let fi = frame_idx.remove(e).unwrap_or_default();
            let gi = global_idx.remove(e).unwrap_or_default();
            if fi.iter().enumerate().any(|(i, v)| *v != i as i64)
                || gi.iter().enumerate().any(|(i, v)| *v != (meta.from + i as u64) as i64)
            {
                return Err(DataError::invalid(
                    path,
                    format!(
                        "episode {e}: frame_index is not 0..{} or index is not {}..{}",
                        meta.length, meta.from, meta.to
                    ),
                ));
            }
            if let Some(t) = o.task_index.iter().find(|t| **t < 0 || **t as usize >= self.tasks.len()) {
                return Err(DataError::invalid(path, format!("episode {e}: task_index {t} not in {TASKS_PATH}")));
            }
        }
        Ok(out)
    }
}

impl EpisodeFrames {
    /// Decode the PNG of camera `camera` at `frame` to HWC RGB8, checked against `(height, width)`.
    pub fn decode_image(&self, ds: &LeRobotDataset, camera: usize, frame: usize) -> Result<Vec<u8>> {
        let (h, w) = ds.image_shapes[camera];
        let file = ds.data_path(&ds.episodes[self.episode_index as usize]);
        let what = format!("{} of episode {} frame {frame}", ds.image_keys[camera], self.episode_index);
        decode_png(&self.images[camera][frame], h, w, &file, &what)
    }
}
