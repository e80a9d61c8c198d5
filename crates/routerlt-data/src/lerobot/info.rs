//! `meta/info.json`: the schema and totals of a LeRobotDataset v3.0 directory.

use crate::error::{DataError, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The only layout version this crate reads and writes.
pub const CODEBASE_VERSION: &str = "v3.0";
/// Max number of files per chunk directory (LeRobot `DEFAULT_CHUNK_SIZE`).
pub const DEFAULT_CHUNK_SIZE: u64 = 1000;
/// Data files roll over at this size (LeRobot `DEFAULT_DATA_FILE_SIZE_IN_MB`).
pub const DEFAULT_DATA_FILE_SIZE_IN_MB: f64 = 100.0;
/// Video files roll over at this size (LeRobot `DEFAULT_VIDEO_FILE_SIZE_IN_MB`; unused: we write no videos).
pub const DEFAULT_VIDEO_FILE_SIZE_IN_MB: f64 = 500.0;
/// `data_path` template of v3.0.
pub const DEFAULT_DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// Relative path of the info file.
pub const INFO_PATH: &str = "meta/info.json";
/// Relative path of the global statistics.
pub const STATS_PATH: &str = "meta/stats.json";
/// Relative path of the task table.
pub const TASKS_PATH: &str = "meta/tasks.parquet";
/// Directory of the episode metadata files.
pub const EPISODES_DIR: &str = "meta/episodes";

/// One entry of `features`: what a column holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    /// `"float32"`, `"int64"`, `"bool"`, `"image"`, `"video"`, `"string"`, …
    pub dtype: String,
    /// Per-frame shape (`[1]` for scalars, `[H, W, 3]` for images).
    pub shape: Vec<usize>,
    /// Component names (a list, a dict, or null — datasets in the wild use all three).
    #[serde(default)]
    pub names: serde_json::Value,
    /// Extra per-feature info (video codec etc.); kept as-is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
}

impl Feature {
    /// A `float32` vector feature with component names.
    pub fn vector(dim: usize, names: Option<Vec<String>>) -> Self {
        Self {
            dtype: "float32".into(),
            shape: vec![dim],
            names: names.map_or(serde_json::Value::Null, |n| serde_json::json!(n)),
            info: None,
        }
    }
    /// A scalar of `dtype`.
    pub fn scalar(dtype: &str) -> Self {
        Self { dtype: dtype.into(), shape: vec![1], names: serde_json::Value::Null, info: None }
    }
    /// An RGB image stored in parquet (PNG bytes).
    pub fn image(height: u32, width: u32) -> Self {
        Self {
            dtype: "image".into(),
            shape: vec![height as usize, width as usize, 3],
            names: serde_json::json!(["height", "width", "channels"]),
            info: None,
        }
    }
    /// Number of values per frame.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// [`Self::numel`], or `None` when the shape's product overflows `usize` (a damaged info.json).
    pub fn checked_numel(&self) -> Option<usize> {
        self.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
    }
}

/// Serialize a size in MB as an integer when whole (how LeRobot writes it) and as a float otherwise.
fn ser_mb<S: serde::Serializer>(v: &f64, s: S) -> std::result::Result<S::Ok, S::Error> {
    if v.fract() == 0.0 && *v >= 0.0 && *v < 9.0e15 { s.serialize_u64(*v as u64) } else { s.serialize_f64(*v) }
}

/// `meta/info.json`. Unknown keys of foreign datasets are kept in `extra` and written back unchanged.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Info {
    /// `"v3.0"`.
    pub codebase_version: String,
    /// Robot type (free text; `null` allowed).
    #[serde(default)]
    pub robot_type: Option<String>,
    /// Number of episodes.
    pub total_episodes: u64,
    /// Number of frames over all episodes.
    pub total_frames: u64,
    /// Number of distinct tasks.
    pub total_tasks: u64,
    /// Max files per chunk directory.
    pub chunks_size: u64,
    /// Data files roll over at this size.
    #[serde(serialize_with = "ser_mb")]
    pub data_files_size_in_mb: f64,
    /// Video files roll over at this size.
    #[serde(serialize_with = "ser_mb", default = "default_video_mb")]
    pub video_files_size_in_mb: f64,
    /// Frames per second (the control rate).
    pub fps: u32,
    /// Named splits, e.g. `{"train": "0:50"}` (episode ranges).
    #[serde(default)]
    pub splits: BTreeMap<String, String>,
    /// Template of data file paths.
    pub data_path: String,
    /// Template of video file paths (`null`: no video features).
    #[serde(default)]
    pub video_path: Option<String>,
    /// Column name → feature.
    pub features: BTreeMap<String, Feature>,
    /// Keys this crate does not interpret.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn default_video_mb() -> f64 {
    DEFAULT_VIDEO_FILE_SIZE_IN_MB
}

impl Info {
    /// Read and check `root/meta/info.json`: must be v3.0 and must not declare video features.
    pub fn load(root: &Path) -> Result<Self> {
        let path = root.join(INFO_PATH);
        let bytes = std::fs::read(&path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound && root.join("meta/episodes.jsonl").exists() {
                DataError::unsupported(
                    &path,
                    "missing, but meta/episodes.jsonl exists: this looks like a \
                     LeRobotDataset v2.x; convert it with lerobot's convert_dataset_v21_to_v30",
                )
            } else {
                DataError::io(&path, e)
            }
        })?;
        // Check the version before the full schema, so a v2.1 file gets a version error, not a missing-field one.
        let raw: serde_json::Value = serde_json::from_slice(&bytes).map_err(|e| DataError::json(&path, e))?;
        match raw.get("codebase_version").and_then(|v| v.as_str()) {
            Some(CODEBASE_VERSION) => {}
            Some(v) => {
                return Err(DataError::unsupported(
                    &path,
                    format!(
                        "codebase_version {v:?}; only {CODEBASE_VERSION:?} is read (convert v2.x datasets \
                         with lerobot's convert_dataset_v21_to_v30)"
                    ),
                ));
            }
            None => return Err(DataError::invalid(&path, "no string field \"codebase_version\"")),
        }
        let info: Info = serde_json::from_value(raw).map_err(|e| DataError::json(&path, e))?;
        info.check(&path)?;
        Ok(info)
    }

    fn check(&self, path: &Path) -> Result<()> {
        if let Some((name, _)) = self.features.iter().find(|(_, f)| f.dtype == "video") {
            return Err(DataError::unsupported(
                path,
                format!(
                    "feature {name:?} is video-backed (dtype \"video\", mp4 under videos/); only images stored \
                     in parquet (dtype \"image\") are read — re-encode it with video=False"
                ),
            ));
        }
        if self.chunks_size == 0 {
            return Err(DataError::invalid(path, "chunks_size is 0"));
        }
        if self.fps == 0 {
            return Err(DataError::invalid(path, "fps is 0"));
        }
        for (name, f) in &self.features {
            if f.dtype == "image" && (f.shape.len() != 3 || f.shape[2] != 3) {
                return Err(DataError::unsupported(
                    path,
                    format!("image feature {name:?} has shape {:?}; only [height, width, 3] RGB is read", f.shape),
                ));
            }
        }
        Ok(())
    }

    /// Relative path of data file (`chunk`, `file`), from the `data_path` template.
    pub fn data_file(&self, chunk: u64, file: u64) -> String {
        format_chunk_path(&self.data_path, chunk, file)
    }

    /// The names the `privileged_phase` feature's values index (`names.phases`), if the dataset declares them.
    /// Phases are compared by name across datasets: ours index one vocabulary shared by all tasks, and older
    /// datasets their own task's list.
    pub fn phase_names(&self) -> Option<Vec<String>> {
        let names = self.features.get(super::columns::PRIVILEGED_PHASE)?.names.get("phases")?.as_array()?;
        names.iter().map(|n| n.as_str().map(str::to_string)).collect()
    }

    /// Names of the image features, sorted (so `observation.images.image` precedes `…image2`).
    pub fn image_keys(&self) -> Vec<String> {
        self.features.iter().filter(|(_, f)| f.dtype == "image").map(|(k, _)| k.clone()).collect()
    }
}

/// Expand a LeRobot path template: `{chunk_index:03d}` and `{file_index:03d}` (any zero-padded width).
pub fn format_chunk_path(template: &str, chunk: u64, file: u64) -> String {
    let mut out = String::with_capacity(template.len() + 8);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let field = &rest[open + 1..open + close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        // `format!` refuses widths above u16::MAX; a damaged template cannot ask for more than LeRobot's own
        // paths could ever need.
        let width: usize = spec.trim_start_matches('0').trim_end_matches('d').parse().unwrap_or(0).min(64);
        match name {
            "chunk_index" => out.push_str(&format!("{chunk:0width$}")),
            "file_index" => out.push_str(&format!("{file:0width$}")),
            _ => out.push_str(&rest[open..open + close + 1]),
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    out
}

/// `(chunk, file)` after `(chunk, file)`: files fill a chunk directory up to `chunks_size`, then the next chunk.
pub fn next_chunk_file(chunk: u64, file: u64, chunks_size: u64) -> (u64, u64) {
    if file + 1 >= chunks_size { (chunk + 1, 0) } else { (chunk, file + 1) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn template_expands_like_python_format() {
        assert_eq!(format_chunk_path(DEFAULT_DATA_PATH, 2, 17), "data/chunk-002/file-017.parquet");
        assert_eq!(format_chunk_path("x/{chunk_index}/{file_index:05d}.p", 3, 4), "x/3/00004.p");
    }

    #[test]
    fn chunk_rolls_over_at_chunks_size() {
        assert_eq!(next_chunk_file(0, 0, 1000), (0, 1));
        assert_eq!(next_chunk_file(0, 999, 1000), (1, 0));
        assert_eq!(next_chunk_file(4, 1, 2), (5, 0));
    }

    #[test]
    fn size_in_mb_serializes_as_int_when_whole() {
        let mut s = serde_json::Serializer::new(Vec::new());
        ser_mb(&100.0, &mut s).unwrap();
        assert_eq!(s.into_inner(), b"100");
        let mut s = serde_json::Serializer::new(Vec::new());
        ser_mb(&0.5, &mut s).unwrap();
        assert_eq!(s.into_inner(), b"0.5");
    }
}
