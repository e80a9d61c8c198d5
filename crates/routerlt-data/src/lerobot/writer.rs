//! [`DatasetWriter`]: record episodes from any [`routerlt_core::Env`] into a LeRobotDataset v3.0 directory.
//!
//! The whole dataset is written into `OUT.tmp-<pid>-<n>` and renamed to `OUT` by [`DatasetWriter::finish`]; a
//! process killed mid-write leaves only the temporary directory, never an `OUT` that reads as valid but truncated.
//! Episodes are buffered in memory (PNG-encoded as frames arrive) and written as one parquet row group each, so a
//! reader can fetch an episode without decoding its neighbours. A data file rolls over to the next
//! `file-YYY.parquet` (and after `chunks_size` files to the next `chunk-XXX`) when appending the next episode
//! would take it past `data_files_size_in_mb`; an episode never spans two files (as in LeRobot).

use super::columns::{self as col, camera_key};
use super::image::encode_png;
use super::info::{
    self, CODEBASE_VERSION, DEFAULT_CHUNK_SIZE, DEFAULT_DATA_FILE_SIZE_IN_MB, DEFAULT_DATA_PATH,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB, EPISODES_DIR, Feature, INFO_PATH, Info, STATS_PATH, TASKS_PATH,
};
use super::stats::{ChannelHistogram, FeatureStats, StatKind};
use crate::atomic::{AtomicDir, Existing};
use crate::error::{DataError, Result};
use arrow_array::builder::{BinaryBuilder, ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch, StringArray,
    StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use routerlt_core::{ControllerId, EnvSpec, Observation};
use serde_json::json;
use std::collections::{BTreeMap, HashMap};
use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What a dataset holds: rates, dimensions, cameras. Build it from an [`EnvSpec`] with [`DatasetConfig::from_spec`].
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetConfig {
    /// Frames per second (the env's control rate; LeRobot requires an integer).
    pub fps: u32,
    /// `info.json`'s `robot_type`: the embodiment. LeRobot merges only datasets of one `robot_type`, so it names
    /// the robot, not the task ([`DatasetConfig::from_spec`] starts with the env name; callers that know the
    /// embodiment set it).
    pub robot_type: Option<String>,
    /// Dimension of q_t (`observation.state`).
    pub state_dim: usize,
    /// Names of the state components (optional).
    pub state_names: Option<Vec<String>>,
    /// d_a (`action`).
    pub action_dim: usize,
    /// Names of the action components (optional).
    pub action_names: Option<Vec<String>>,
    /// `(height, width)` of each camera, in observation order (`observation.images.image`, `…image2`, …).
    pub cameras: Vec<(u32, u32)>,
    /// Names of the privileged phases, stored in the `privileged_phase` feature's `names`; a frame's phase is
    /// stored as an index into this list.
    pub phase_names: Vec<String>,
    /// How the recording env's phases map into `phase_names`: env phase `i` (a [`FrameRecord::privileged_phase`])
    /// is stored as `phase_map[i]`. Empty: stored as is (the env's phases are `phase_names`). Set by
    /// [`DatasetConfig::with_phase_vocabulary`].
    pub phase_map: Vec<u32>,
    /// Data files roll over at this size (LeRobot default 100).
    pub data_files_size_in_mb: f64,
    /// Files per chunk directory (LeRobot default 1000).
    pub chunks_size: u64,
}

impl DatasetConfig {
    /// The configuration that records episodes of the env described by `spec`.
    pub fn from_spec(spec: &EnvSpec) -> Result<Self> {
        let fps = spec.control_hz;
        if !(fps >= 1.0 && fps.fract() == 0.0 && fps <= u32::MAX as f32) {
            return Err(DataError::BadInput(format!(
                "env {:?} runs at {fps} Hz; LeRobot datasets need an integer fps",
                spec.name
            )));
        }
        Ok(Self {
            fps: fps as u32,
            robot_type: Some(spec.name.clone()),
            state_dim: spec.proprio_dim,
            state_names: None,
            action_dim: spec.action_dim,
            action_names: None,
            cameras: spec.cameras.iter().map(|c| (c.height, c.width)).collect(),
            phase_names: spec.phase_names.clone(),
            phase_map: Vec::new(),
            data_files_size_in_mb: DEFAULT_DATA_FILE_SIZE_IN_MB,
            chunks_size: DEFAULT_CHUNK_SIZE,
        })
    }

    /// Store phases as indices into `vocabulary` instead of the env's own list, so that datasets of tasks with
    /// different phase lists share one `privileged_phase` schema (LeRobot merges only datasets with equal
    /// features). Every phase of the env must be in `vocabulary`.
    pub fn with_phase_vocabulary(mut self, vocabulary: &[&str]) -> Result<Self> {
        let map = self
            .phase_names
            .iter()
            .map(|p| match vocabulary.iter().position(|v| v == p) {
                Some(i) => Ok(i as u32),
                None => Err(DataError::BadInput(format!(
                    "phase {p:?} is not in the phase vocabulary [{}]",
                    vocabulary.join(", ")
                ))),
            })
            .collect::<Result<Vec<u32>>>()?;
        self.phase_names = vocabulary.iter().map(|v| v.to_string()).collect();
        self.phase_map = map;
        Ok(self)
    }

    fn check(&self) -> Result<()> {
        if self.fps == 0
            || self.chunks_size == 0
            || self.data_files_size_in_mb.is_nan()
            || self.data_files_size_in_mb <= 0.0
        {
            return Err(DataError::BadInput("fps, chunks_size and data_files_size_in_mb must be positive".into()));
        }
        for (what, names, dim) in
            [("state", &self.state_names, self.state_dim), ("action", &self.action_names, self.action_dim)]
        {
            if let Some(n) = names
                && n.len() != dim
            {
                return Err(DataError::BadInput(format!("{} {what} names for dimension {dim}", n.len())));
            }
        }
        if let Some(i) = self.phase_map.iter().find(|i| **i as usize >= self.phase_names.len()) {
            return Err(DataError::BadInput(format!(
                "phase_map stores a phase as {i}, but there are {} phase names",
                self.phase_names.len()
            )));
        }
        Ok(())
    }

    /// `info.json` features of a dataset with this configuration.
    pub fn features(&self) -> BTreeMap<String, Feature> {
        let mut f = BTreeMap::new();
        for (i, (h, w)) in self.cameras.iter().enumerate() {
            f.insert(camera_key(i), Feature::image(*h, *w));
        }
        f.insert(col::STATE.into(), Feature::vector(self.state_dim, self.state_names.clone()));
        f.insert(col::ACTION.into(), Feature::vector(self.action_dim, self.action_names.clone()));
        let mut phase = Feature::scalar("int64");
        if !self.phase_names.is_empty() {
            phase.names = json!({ "phases": self.phase_names });
        }
        f.insert(col::PRIVILEGED_PHASE.into(), phase);
        f.insert(col::CONTROLLER.into(), Feature::scalar("int64"));
        f.insert(col::REWARD.into(), Feature::scalar("float32"));
        f.insert(col::DONE.into(), Feature::scalar("bool"));
        f.insert(col::TIMESTAMP.into(), Feature::scalar("float32"));
        for k in [col::FRAME_INDEX, col::EPISODE_INDEX, col::INDEX, col::TASK_INDEX] {
            f.insert(k.into(), Feature::scalar("int64"));
        }
        f
    }

    fn schema(&self) -> SchemaRef {
        let mut fields = Vec::new();
        for i in 0..self.cameras.len() {
            fields.push(Field::new(camera_key(i), DataType::Struct(image_fields()), true));
        }
        let vec_type =
            |d: usize| DataType::FixedSizeList(Arc::new(Field::new_list_field(DataType::Float32, true)), d as i32);
        fields.push(Field::new(col::STATE, vec_type(self.state_dim), true));
        fields.push(Field::new(col::ACTION, vec_type(self.action_dim), true));
        fields.push(Field::new(col::PRIVILEGED_PHASE, DataType::Int64, true));
        fields.push(Field::new(col::CONTROLLER, DataType::Int64, true));
        fields.push(Field::new(col::REWARD, DataType::Float32, true));
        fields.push(Field::new(col::DONE, DataType::Boolean, true));
        fields.push(Field::new(col::TIMESTAMP, DataType::Float32, true));
        for k in [col::FRAME_INDEX, col::EPISODE_INDEX, col::INDEX, col::TASK_INDEX] {
            fields.push(Field::new(k, DataType::Int64, true));
        }
        // The HF `datasets` feature description: without it `datasets.Dataset.from_parquet` (what LeRobot uses)
        // would see the image structs as plain dicts instead of `Image()` features.
        let mut hf = serde_json::Map::new();
        for f in &fields {
            let v = match f.data_type() {
                DataType::Struct(_) => json!({"_type": "Image"}),
                DataType::FixedSizeList(_, n) => {
                    json!({"feature": {"dtype": "float32", "_type": "Value"}, "length": n, "_type": "Sequence"})
                }
                DataType::Int64 => json!({"dtype": "int64", "_type": "Value"}),
                DataType::Float32 => json!({"dtype": "float32", "_type": "Value"}),
                _ => json!({"dtype": "bool", "_type": "Value"}),
            };
            hf.insert(f.name().clone(), v);
        }
        let meta = HashMap::from([("huggingface".to_string(), json!({"info": {"features": hf}}).to_string())]);
        Arc::new(Schema::new_with_metadata(fields, meta))
    }
}

fn image_fields() -> Fields {
    Fields::from(vec![Field::new("bytes", DataType::Binary, true), Field::new("path", DataType::Utf8, true)])
}

/// One recorded control step: o_t, a_t and what followed.
#[derive(Clone, Copy, Debug)]
pub struct FrameRecord<'a> {
    /// o_t (cameras, q_t, instruction ℓ — the instruction becomes the frame's task).
    pub observation: &'a Observation,
    /// a_t as executed.
    pub action: &'a [f32],
    /// r_t.
    pub reward: f32,
    /// Whether the episode ended after this step (terminated or truncated).
    pub done: bool,
    /// y_t, the privileged phase of o_t (from [`routerlt_core::StepInfo::privileged_phase`]).
    pub privileged_phase: Option<u32>,
    /// c_t, the controller that produced a_t.
    pub controller: ControllerId,
}

#[derive(Default)]
struct EpisodeBuffer {
    /// Index into `tasks` while buffering; the global task index once the episode is written.
    task_index: Vec<i64>,
    tasks: Vec<String>,
    images: Vec<Vec<Vec<u8>>>,
    hist: Vec<ChannelHistogram>,
    state: Vec<f32>,
    action: Vec<f32>,
    phase: Vec<i64>,
    controller: Vec<i64>,
    reward: Vec<f32>,
    done: Vec<bool>,
    png_bytes: u64,
}

impl EpisodeBuffer {
    fn len(&self) -> usize {
        self.task_index.len()
    }
}

/// Metadata of one written episode (a row of `meta/episodes/…parquet`).
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeRecord {
    /// Episode index.
    pub episode_index: u64,
    /// Distinct task strings of the episode, in order of appearance.
    pub tasks: Vec<String>,
    /// Number of frames.
    pub length: u64,
    /// Global index of its first frame.
    pub dataset_from_index: u64,
    /// One past the global index of its last frame.
    pub dataset_to_index: u64,
    /// Data file chunk.
    pub chunk_index: u64,
    /// Data file index within the chunk.
    pub file_index: u64,
    /// Whether the episode reached task success (our column `success`).
    pub success: bool,
    stats: BTreeMap<String, FeatureStats>,
}

/// What [`DatasetWriter::finish`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetSummary {
    /// The committed dataset directory.
    pub root: PathBuf,
    /// Number of episodes.
    pub episodes: u64,
    /// Number of frames.
    pub frames: u64,
    /// Episodes recorded as successful.
    pub successes: u64,
    /// Number of data files.
    pub data_files: u64,
    /// Total size of all files, bytes.
    pub bytes_on_disk: u64,
}

struct OpenFile {
    writer: ArrowWriter<File>,
    path: PathBuf,
    episodes: u64,
}

/// Writes a LeRobotDataset v3.0 directory, episode by episode. See the module docs for the layout guarantees.
pub struct DatasetWriter {
    dir: AtomicDir,
    existing: Existing,
    config: DatasetConfig,
    schema: SchemaRef,
    props: WriterProperties,
    tasks: Vec<String>,
    task_ids: HashMap<String, i64>,
    episodes: Vec<EpisodeRecord>,
    frames: u64,
    buf: EpisodeBuffer,
    file: Option<OpenFile>,
    chunk: u64,
    file_index: u64,
    data_files: u64,
    /// Dataset-level per-camera histograms (exact image statistics for `stats.json`).
    global_hist: Vec<ChannelHistogram>,
}

impl DatasetWriter {
    /// Start a dataset that will appear at `root` on [`finish`](Self::finish). With [`Existing::Fail`] an
    /// existing `root` is an error now (not after an hour of collection).
    pub fn create(root: impl AsRef<Path>, config: DatasetConfig, existing: Existing) -> Result<Self> {
        let root = root.as_ref();
        config.check()?;
        if existing == Existing::Fail && root.exists() {
            return Err(DataError::io(
                root,
                std::io::Error::new(std::io::ErrorKind::AlreadyExists, "already exists"),
            ));
        }
        let dir = AtomicDir::begin(root).map_err(|e| DataError::io(root, e))?;
        let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
        Ok(Self {
            dir,
            existing,
            schema: config.schema(),
            config,
            props,
            tasks: vec![],
            task_ids: HashMap::new(),
            episodes: vec![],
            frames: 0,
            buf: EpisodeBuffer::default(),
            file: None,
            chunk: 0,
            file_index: 0,
            data_files: 0,
            global_hist: vec![],
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DatasetConfig {
        &self.config
    }

    /// Frames buffered in the current (unfinished) episode.
    pub fn pending_frames(&self) -> usize {
        self.buf.len()
    }

    /// Episodes written so far.
    pub fn episodes(&self) -> &[EpisodeRecord] {
        &self.episodes
    }

    /// Append a frame to the current episode (PNG-encodes the cameras now).
    pub fn add_frame(&mut self, f: &FrameRecord<'_>) -> Result<()> {
        let c = &self.config;
        let obs = f.observation;
        if obs.proprio.len() != c.state_dim {
            return Err(DataError::BadInput(format!(
                "observation has {} proprio values, the dataset has state_dim {}",
                obs.proprio.len(),
                c.state_dim
            )));
        }
        if f.action.len() != c.action_dim {
            return Err(DataError::BadInput(format!(
                "action has {} components, the dataset has action_dim {}",
                f.action.len(),
                c.action_dim
            )));
        }
        if obs.images.len() != c.cameras.len() {
            return Err(DataError::BadInput(format!(
                "observation has {} camera images, the dataset has {} cameras",
                obs.images.len(),
                c.cameras.len()
            )));
        }
        if let Some(i) = f.action.iter().chain(&obs.proprio).position(|v| !v.is_finite()) {
            return Err(DataError::BadInput(format!("non-finite value at position {i} of action ++ proprio")));
        }
        let phase = match f.privileged_phase {
            None => -1,
            Some(p) if c.phase_map.is_empty() => i64::from(p),
            Some(p) => match c.phase_map.get(p as usize) {
                Some(stored) => i64::from(*stored),
                None => {
                    return Err(DataError::BadInput(format!(
                        "privileged phase {p}, but the recording env has {} phases",
                        c.phase_map.len()
                    )));
                }
            },
        };
        if self.buf.images.is_empty() {
            self.buf.images = vec![vec![]; c.cameras.len()];
            self.buf.hist = vec![ChannelHistogram::default(); c.cameras.len()];
        }
        let mut pngs = Vec::with_capacity(obs.images.len());
        for (i, (img, (h, w))) in obs.images.iter().zip(&c.cameras).enumerate() {
            if img.height != *h || img.width != *w {
                return Err(DataError::BadInput(format!(
                    "camera {i} ({}) image is {}x{}, the dataset declares {w}x{h}",
                    img.name, img.width, img.height
                )));
            }
            pngs.push(encode_png(img.width, img.height, &img.rgb)?);
        }
        for (i, (png, img)) in pngs.into_iter().zip(&obs.images).enumerate() {
            self.buf.png_bytes += png.len() as u64;
            self.buf.images[i].push(png);
            self.buf.hist[i].add_rgb(&img.rgb);
        }
        // Tasks get their global index only when the episode is kept, so a discarded episode leaves no task.
        let local = match self.buf.tasks.iter().position(|t| *t == obs.instruction) {
            Some(i) => i,
            None => {
                self.buf.tasks.push(obs.instruction.clone());
                self.buf.tasks.len() - 1
            }
        };
        self.buf.task_index.push(local as i64);
        self.buf.state.extend_from_slice(&obs.proprio);
        self.buf.action.extend_from_slice(f.action);
        self.buf.phase.push(phase);
        self.buf.controller.push(f.controller.index() as i64);
        self.buf.reward.push(f.reward);
        self.buf.done.push(f.done);
        Ok(())
    }

    /// Drop the frames of the current episode (e.g. a failed demonstration when only successes are kept).
    pub fn discard_episode(&mut self) {
        self.buf = EpisodeBuffer::default();
    }

    /// Write the buffered frames as the next episode. `success`: whether it reached task success.
    pub fn end_episode(&mut self, success: bool) -> Result<&EpisodeRecord> {
        let mut buf = std::mem::take(&mut self.buf);
        let n = buf.len();
        if n == 0 {
            return Err(DataError::BadInput("end_episode with no frames".into()));
        }
        let global: Vec<i64> = buf
            .tasks
            .iter()
            .map(|task| {
                *self.task_ids.entry(task.clone()).or_insert_with(|| {
                    self.tasks.push(task.clone());
                    self.tasks.len() as i64 - 1
                })
            })
            .collect();
        for t in &mut buf.task_index {
            *t = global[*t as usize];
        }
        let ep = self.episodes.len() as u64;
        let from = self.frames;
        let fps = self.config.fps as f32;
        let frame_index: Vec<i64> = (0..n as i64).collect();
        let timestamp: Vec<f32> = (0..n).map(|i| i as f32 / fps).collect();
        let index: Vec<i64> = (from as i64..(from + n as u64) as i64).collect();

        // Roll over before writing when this episode would push the current file past the limit.
        let limit = (self.config.data_files_size_in_mb * 1024.0 * 1024.0) as u64;
        let estimate = buf.png_bytes + (n * 4 * (self.config.state_dim + self.config.action_dim + 8)) as u64;
        if let Some(f) = &self.file
            && f.episodes > 0
            && f.writer.bytes_written() as u64 + estimate > limit
        {
            self.close_file()?;
            (self.chunk, self.file_index) =
                info::next_chunk_file(self.chunk, self.file_index, self.config.chunks_size);
        }
        if self.file.is_none() {
            self.open_file()?;
        }

        let mut cols: Vec<ArrayRef> = Vec::new();
        for cam in &buf.images {
            let mut b = BinaryBuilder::with_capacity(n, cam.iter().map(Vec::len).sum());
            for png in cam {
                b.append_value(png);
            }
            let paths: ArrayRef = Arc::new(StringArray::new_null(n));
            cols.push(Arc::new(StructArray::new(image_fields(), vec![Arc::new(b.finish()), paths], None)));
        }
        let item = Arc::new(Field::new_list_field(DataType::Float32, true));
        let fixed = |d: usize, v: &[f32]| -> ArrayRef {
            Arc::new(FixedSizeListArray::new(
                item.clone(),
                d as i32,
                Arc::new(Float32Array::from(v.to_vec())),
                None,
            ))
        };
        cols.push(fixed(self.config.state_dim, &buf.state));
        cols.push(fixed(self.config.action_dim, &buf.action));
        cols.push(Arc::new(Int64Array::from(buf.phase.clone())));
        cols.push(Arc::new(Int64Array::from(buf.controller.clone())));
        cols.push(Arc::new(Float32Array::from(buf.reward.clone())));
        cols.push(Arc::new(BooleanArray::from(buf.done.clone())));
        cols.push(Arc::new(Float32Array::from(timestamp.clone())));
        cols.push(Arc::new(Int64Array::from(frame_index.clone())));
        cols.push(Arc::new(Int64Array::from(vec![ep as i64; n])));
        cols.push(Arc::new(Int64Array::from(index.clone())));
        cols.push(Arc::new(Int64Array::from(buf.task_index.clone())));
        let batch = RecordBatch::try_new(self.schema.clone(), cols)
            .map_err(|e| DataError::BadInput(format!("episode {ep}: {e}")))?;
        let file = self.file.as_mut().expect("opened above");
        file.writer.write(&batch).map_err(|e| DataError::parquet(&file.path, e))?;
        // One row group per episode: readers can fetch an episode alone.
        file.writer.flush().map_err(|e| DataError::parquet(&file.path, e))?;
        file.episodes += 1;

        let mut stats = BTreeMap::new();
        let as_f64 = |v: &[f32]| v.iter().map(|x| *x as f64).collect::<Vec<_>>();
        let ints = |v: &[i64]| v.iter().map(|x| *x as f64).collect::<Vec<_>>();
        let mut put = |k: &str, s: Option<FeatureStats>| {
            if let Some(s) = s {
                stats.insert(k.to_string(), s);
            }
        };
        self.global_hist.resize(buf.hist.len(), ChannelHistogram::default());
        for (i, h) in buf.hist.iter().enumerate() {
            self.global_hist[i].merge(h);
            put(&camera_key(i), FeatureStats::of_histogram(h, n as u64));
        }
        use StatKind::{Bool, Float, Int};
        put(col::STATE, FeatureStats::of_rows(&as_f64(&buf.state), self.config.state_dim, Float));
        put(col::ACTION, FeatureStats::of_rows(&as_f64(&buf.action), self.config.action_dim, Float));
        put(col::PRIVILEGED_PHASE, FeatureStats::of_rows(&ints(&buf.phase), 1, Int));
        put(col::CONTROLLER, FeatureStats::of_rows(&ints(&buf.controller), 1, Int));
        put(col::REWARD, FeatureStats::of_rows(&as_f64(&buf.reward), 1, Float));
        let done: Vec<f64> = buf.done.iter().map(|d| f64::from(u8::from(*d))).collect();
        put(col::DONE, FeatureStats::of_rows(&done, 1, Bool));
        put(col::TIMESTAMP, FeatureStats::of_rows(&as_f64(&timestamp), 1, Float));
        put(col::FRAME_INDEX, FeatureStats::of_rows(&ints(&frame_index), 1, Int));
        put(col::EPISODE_INDEX, FeatureStats::of_rows(&vec![ep as f64; n], 1, Int));
        put(col::INDEX, FeatureStats::of_rows(&ints(&index), 1, Int));
        put(col::TASK_INDEX, FeatureStats::of_rows(&ints(&buf.task_index), 1, Int));

        self.frames += n as u64;
        self.episodes.push(EpisodeRecord {
            episode_index: ep,
            tasks: buf.tasks,
            length: n as u64,
            dataset_from_index: from,
            dataset_to_index: from + n as u64,
            chunk_index: self.chunk,
            file_index: self.file_index,
            success,
            stats,
        });
        Ok(self.episodes.last().expect("just pushed"))
    }

    fn open_file(&mut self) -> Result<()> {
        let rel = info::format_chunk_path(DEFAULT_DATA_PATH, self.chunk, self.file_index);
        let path = self.dir.path().join(&rel);
        if let Some(p) = path.parent() {
            fs::create_dir_all(p).map_err(|e| DataError::io(p, e))?;
        }
        let f = File::create(&path).map_err(|e| DataError::io(&path, e))?;
        let writer = ArrowWriter::try_new(f, self.schema.clone(), Some(self.props.clone()))
            .map_err(|e| DataError::parquet(&path, e))?;
        self.file = Some(OpenFile { writer, path, episodes: 0 });
        self.data_files += 1;
        Ok(())
    }

    fn close_file(&mut self) -> Result<()> {
        if let Some(f) = self.file.take() {
            f.writer.close().map_err(|e| DataError::parquet(&f.path, e))?;
        }
        Ok(())
    }

    /// Write the metadata and commit the directory. A non-empty current episode is an error (end or discard it
    /// first), and so is a dataset without episodes (nothing is created).
    pub fn finish(mut self) -> Result<DatasetSummary> {
        if self.buf.len() > 0 {
            return Err(DataError::BadInput(format!(
                "finish with {} frames of an unfinished episode (call end_episode or discard_episode)",
                self.buf.len()
            )));
        }
        if self.episodes.is_empty() {
            return Err(DataError::BadInput("no episodes to write".into()));
        }
        self.close_file()?;
        let root = self.dir.path().to_path_buf();
        write_tasks(&root.join(TASKS_PATH), &self.tasks)?;
        let ep_rel = info::format_chunk_path(
            &format!("{EPISODES_DIR}/chunk-{{chunk_index:03d}}/file-{{file_index:03d}}.parquet"),
            0,
            0,
        );
        write_episodes(&root.join(&ep_rel), &self.episodes, &self.config.features())?;

        let mut global = serde_json::Map::new();
        for key in self.config.features().keys() {
            let parts: Vec<&FeatureStats> = self.episodes.iter().filter_map(|e| e.stats.get(key)).collect();
            let cam = (0..self.global_hist.len()).find(|i| camera_key(*i) == *key);
            let agg = if let Some(i) = cam {
                FeatureStats::of_histogram(&self.global_hist[i], self.frames)
            } else {
                FeatureStats::aggregate(&parts)
            };
            if let Some(s) = agg {
                global.insert(key.clone(), s.to_json());
            }
        }
        write_json(&root.join(STATS_PATH), &serde_json::Value::Object(global))?;

        let n_ep = self.episodes.len() as u64;
        let info = Info {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: self.config.robot_type.clone(),
            total_episodes: n_ep,
            total_frames: self.frames,
            total_tasks: self.tasks.len() as u64,
            chunks_size: self.config.chunks_size,
            data_files_size_in_mb: self.config.data_files_size_in_mb,
            video_files_size_in_mb: DEFAULT_VIDEO_FILE_SIZE_IN_MB,
            fps: self.config.fps,
            splits: BTreeMap::from([("train".to_string(), format!("0:{n_ep}"))]),
            data_path: DEFAULT_DATA_PATH.into(),
            video_path: None,
            features: self.config.features(),
            extra: BTreeMap::new(),
        };
        write_json(&root.join(INFO_PATH), &serde_json::to_value(&info).expect("info serializes"))?;
        let bytes_on_disk = dir_size(&root)?;
        let successes = self.episodes.iter().filter(|e| e.success).count() as u64;
        let target = self.dir.target().to_path_buf();
        let root = self.dir.commit(self.existing).map_err(|e| DataError::io(&target, e))?;
        Ok(DatasetSummary {
            root,
            episodes: n_ep,
            frames: self.frames,
            successes,
            data_files: self.data_files,
            bytes_on_disk,
        })
    }
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    if let Some(p) = path.parent() {
        fs::create_dir_all(p).map_err(|e| DataError::io(p, e))?;
    }
    let s = serde_json::to_string_pretty(v).map_err(|e| DataError::json(path, e))?;
    fs::write(path, s).map_err(|e| DataError::io(path, e))
}

fn write_batch(path: &Path, batch: &RecordBatch) -> Result<()> {
    if let Some(p) = path.parent() {
        fs::create_dir_all(p).map_err(|e| DataError::io(p, e))?;
    }
    let f = File::create(path).map_err(|e| DataError::io(path, e))?;
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
    let mut w = ArrowWriter::try_new(f, batch.schema(), Some(props)).map_err(|e| DataError::parquet(path, e))?;
    w.write(batch).map_err(|e| DataError::parquet(path, e))?;
    w.close().map_err(|e| DataError::parquet(path, e))?;
    Ok(())
}

/// `meta/tasks.parquet` as pandas writes LeRobot's `DataFrame({"task_index": …}, index=Index(tasks, name="task"))`:
/// a `task_index` column, the index as a `task` column, and the pandas metadata so `pd.read_parquet` restores
/// `task` as the index.
fn write_tasks(path: &Path, tasks: &[String]) -> Result<()> {
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": null}
        ],
        "creator": {"library": "routerlt", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    let schema = Schema::new_with_metadata(
        vec![Field::new(col::TASK_INDEX, DataType::Int64, true), Field::new("task", DataType::Utf8, true)],
        HashMap::from([("pandas".to_string(), pandas.to_string())]),
    );
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from((0..tasks.len() as i64).collect::<Vec<_>>())),
            Arc::new(StringArray::from(tasks.to_vec())),
        ],
    )
    .map_err(|e| DataError::BadInput(format!("tasks table: {e}")))?;
    write_batch(path, &batch)
}

/// The list item field of the episodes table: named `element`, as pyarrow reads back the lists that LeRobot's
/// writer (`pq.ParquetWriter`, Parquet-compliant nested types) stores, so the two files' types compare equal.
fn element(t: DataType) -> Arc<Field> {
    Arc::new(Field::new("element", t, true))
}

/// A `list<element: T>` column with one list per row, from a builder of `T`.
fn list_of<B: arrow_array::builder::ArrayBuilder>(
    values: B,
    item: DataType,
    rows: &[Vec<f64>],
    push: impl Fn(&mut B, f64),
) -> ArrayRef {
    let mut b = ListBuilder::new(values).with_field(element(item));
    for r in rows {
        for v in r {
            push(b.values(), *v);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

/// One statistic of one feature over all episodes, typed as LeRobot's writer types it ([`StatKind`]).
pub(crate) fn stat_column(kind: StatKind, stat: &str, rows: &[Vec<f64>]) -> ArrayRef {
    use arrow_array::builder::{BooleanBuilder, Float64Builder, Int64Builder};
    let extreme = stat == "min" || stat == "max";
    match kind {
        StatKind::Int if extreme => {
            list_of(Int64Builder::new(), DataType::Int64, rows, |b, v| b.append_value(v as i64))
        }
        StatKind::Bool if extreme => {
            list_of(BooleanBuilder::new(), DataType::Boolean, rows, |b, v| b.append_value(v != 0.0))
        }
        StatKind::Image => {
            // [c][0][0]: each channel's value is a (1, 1) array, as in stats.json.
            let inner = DataType::List(element(DataType::Float64));
            let mid = DataType::List(element(inner.clone()));
            let mut b = ListBuilder::new(
                ListBuilder::new(ListBuilder::new(Float64Builder::new()).with_field(element(DataType::Float64)))
                    .with_field(element(inner)),
            )
            .with_field(element(mid));
            for r in rows {
                for v in r {
                    b.values().values().values().append_value(*v);
                    b.values().values().append(true);
                    b.values().append(true);
                }
                b.append(true);
            }
            Arc::new(b.finish())
        }
        _ => list_of(Float64Builder::new(), DataType::Float64, rows, |b, v| b.append_value(v)),
    }
}

fn write_episodes(path: &Path, eps: &[EpisodeRecord], features: &BTreeMap<String, Feature>) -> Result<()> {
    let mut fields = Vec::new();
    let mut cols: Vec<ArrayRef> = Vec::new();
    let mut int_col = |fields: &mut Vec<Field>, name: &str, f: &dyn Fn(&EpisodeRecord) -> u64| {
        fields.push(Field::new(name, DataType::Int64, true));
        cols.push(Arc::new(Int64Array::from(eps.iter().map(|e| f(e) as i64).collect::<Vec<_>>())));
    };
    int_col(&mut fields, col::EPISODE_INDEX, &|e| e.episode_index);
    int_col(&mut fields, "data/chunk_index", &|e| e.chunk_index);
    int_col(&mut fields, "data/file_index", &|e| e.file_index);
    int_col(&mut fields, "dataset_from_index", &|e| e.dataset_from_index);
    int_col(&mut fields, "dataset_to_index", &|e| e.dataset_to_index);
    int_col(&mut fields, "length", &|e| e.length);
    int_col(&mut fields, "meta/episodes/chunk_index", &|_| 0);
    int_col(&mut fields, "meta/episodes/file_index", &|_| 0);
    let mut tasks = ListBuilder::new(StringBuilder::new()).with_field(element(DataType::Utf8));
    for e in eps {
        for t in &e.tasks {
            tasks.values().append_value(t);
        }
        tasks.append(true);
    }
    let tasks = tasks.finish();
    fields.push(Field::new("tasks", tasks.data_type().clone(), true));
    cols.push(Arc::new(tasks));
    fields.push(Field::new("success", DataType::Boolean, true));
    cols.push(Arc::new(BooleanArray::from(eps.iter().map(|e| e.success).collect::<Vec<_>>())));
    for key in features.keys() {
        if eps.iter().any(|e| !e.stats.contains_key(key)) {
            continue;
        }
        let kind = eps[0].stats[key].kind;
        let names = eps[0].stats[key].named_columns();
        for (i, (stat, _)) in names.iter().enumerate() {
            let rows: Vec<Vec<f64>> = eps.iter().map(|e| e.stats[key].named_columns().swap_remove(i).1).collect();
            let a = stat_column(kind, stat, &rows);
            fields.push(Field::new(format!("stats/{key}/{stat}"), a.data_type().clone(), true));
            cols.push(a);
        }
        let counts: Vec<Vec<f64>> = eps.iter().map(|e| vec![e.stats[key].count as f64]).collect();
        let a = list_of(arrow_array::builder::Int64Builder::new(), DataType::Int64, &counts, |b, v| {
            b.append_value(v as i64)
        });
        fields.push(Field::new(format!("stats/{key}/count"), a.data_type().clone(), true));
        cols.push(a);
    }
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
        .map_err(|e| DataError::BadInput(format!("episodes table: {e}")))?;
    write_batch(path, &batch)
}

fn dir_size(dir: &Path) -> Result<u64> {
    let mut total = 0;
    for e in fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let e = e.map_err(|e| DataError::io(dir, e))?;
        let m = e.metadata().map_err(|err| DataError::io(e.path(), err))?;
        total += if m.is_dir() { dir_size(&e.path())? } else { m.len() };
    }
    Ok(total)
}
