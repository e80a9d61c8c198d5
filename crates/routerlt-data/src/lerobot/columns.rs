//! Column names of the data files and typed access to arrow columns, tolerant of the encodings found in datasets
//! written by other tools (`list` vs `fixed_size_list`, `float64` vs `float32`, `int32` vs `int64`,
//! `binary` vs `large_binary`).

use crate::error::{DataError, Result};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use std::path::Path;

/// Seconds since the episode start, `frame_index / fps`.
pub const TIMESTAMP: &str = "timestamp";
/// Frame index within the episode (0-based).
pub const FRAME_INDEX: &str = "frame_index";
/// Episode index within the dataset.
pub const EPISODE_INDEX: &str = "episode_index";
/// Frame index within the dataset (global).
pub const INDEX: &str = "index";
/// Row of `meta/tasks.parquet`.
pub const TASK_INDEX: &str = "task_index";
/// q_t.
pub const STATE: &str = "observation.state";
/// a_t.
pub const ACTION: &str = "action";
/// Prefix of camera features.
pub const IMAGE_PREFIX: &str = "observation.images.";
/// y_t: privileged phase index into the env's phase names, `-1` when the env has none.
pub const PRIVILEGED_PHASE: &str = "privileged_phase";
/// c_t: the controller that produced a_t (`0` = π_VLA, `k` = π_k).
pub const CONTROLLER: &str = "controller";
/// r_t, the reward received for a_t.
pub const REWARD: &str = "next.reward";
/// Whether the transition after a_t ended the episode (terminated or truncated).
pub const DONE: &str = "next.done";

/// LeRobot's key for camera `i` in observation order: `image` for the first (agent view), `image2`, `image3`, …
/// for the others (as in the LIBERO datasets on the Hub).
pub fn camera_key(i: usize) -> String {
    if i == 0 { format!("{IMAGE_PREFIX}image") } else { format!("{IMAGE_PREFIX}image{}", i + 1) }
}

pub(crate) fn column<'a>(batch: &'a RecordBatch, name: &str, file: &Path) -> Result<&'a ArrayRef> {
    batch.column_by_name(name).ok_or_else(|| DataError::invalid(file, format!("no column {name:?}")))
}

fn no_nulls(a: &dyn Array, name: &str, file: &Path) -> Result<()> {
    if a.null_count() > 0 {
        return Err(DataError::invalid(file, format!("column {name:?} has {} null values", a.null_count())));
    }
    Ok(())
}

/// An integer column as `i64`.
pub(crate) fn i64s(a: &ArrayRef, name: &str, file: &Path) -> Result<Vec<i64>> {
    no_nulls(a.as_ref(), name, file)?;
    Ok(match a.data_type() {
        DataType::Int64 => a.as_primitive::<Int64Type>().values().to_vec(),
        DataType::Int32 => a.as_primitive::<Int32Type>().values().iter().map(|v| *v as i64).collect(),
        t => return Err(DataError::invalid(file, format!("column {name:?} has type {t}, expected int64"))),
    })
}

/// A float scalar column as `f32`.
pub(crate) fn f32s(a: &ArrayRef, name: &str, file: &Path) -> Result<Vec<f32>> {
    no_nulls(a.as_ref(), name, file)?;
    Ok(match a.data_type() {
        DataType::Float32 => a.as_primitive::<Float32Type>().values().to_vec(),
        DataType::Float64 => a.as_primitive::<Float64Type>().values().iter().map(|v| *v as f32).collect(),
        t => return Err(DataError::invalid(file, format!("column {name:?} has type {t}, expected float32"))),
    })
}

/// A boolean column.
pub(crate) fn bools(a: &ArrayRef, name: &str, file: &Path) -> Result<Vec<bool>> {
    no_nulls(a.as_ref(), name, file)?;
    match a.data_type() {
        DataType::Boolean => Ok(a.as_boolean().iter().map(|v| v.unwrap_or(false)).collect()),
        t => Err(DataError::invalid(file, format!("column {name:?} has type {t}, expected bool"))),
    }
}

fn floats_flat(values: &ArrayRef, name: &str, file: &Path) -> Result<Vec<f32>> {
    match values.data_type() {
        DataType::Float32 => Ok(values.as_primitive::<Float32Type>().values().to_vec()),
        DataType::Float64 => Ok(values.as_primitive::<Float64Type>().values().iter().map(|v| *v as f32).collect()),
        t => Err(DataError::invalid(file, format!("column {name:?} holds {t}, expected float32 values"))),
    }
}

/// A vector column (`fixed_size_list`, `list` or `large_list` of floats) as a flat row-major `f32` buffer of
/// `rows * dim` values; every row must have exactly `dim` components.
pub(crate) fn vectors(a: &ArrayRef, dim: usize, name: &str, file: &Path) -> Result<Vec<f32>> {
    no_nulls(a.as_ref(), name, file)?;
    let bad_len = |row: usize, got: usize| {
        DataError::invalid(
            file,
            format!("column {name:?} row {row} has {got} components, info.json declares {dim}"),
        )
    };
    match a.data_type() {
        DataType::FixedSizeList(_, n) => {
            let l = a.as_fixed_size_list();
            if *n as usize != dim {
                return Err(bad_len(0, *n as usize));
            }
            let v = l.values().slice(l.offset() * dim, l.len() * dim);
            floats_flat(&v, name, file)
        }
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            let offs = l.value_offsets();
            for (row, w) in offs.windows(2).enumerate() {
                if (w[1] - w[0]) as usize != dim {
                    return Err(bad_len(row, (w[1] - w[0]) as usize));
                }
            }
            let start = offs[0] as usize;
            let v = l.values().slice(start, offs[offs.len() - 1] as usize - start);
            floats_flat(&v, name, file)
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            let offs = l.value_offsets();
            for (row, w) in offs.windows(2).enumerate() {
                if (w[1] - w[0]) as usize != dim {
                    return Err(bad_len(row, (w[1] - w[0]) as usize));
                }
            }
            let start = offs[0] as usize;
            let v = l.values().slice(start, offs[offs.len() - 1] as usize - start);
            floats_flat(&v, name, file)
        }
        // A one-component feature is often stored as a plain scalar column.
        DataType::Float32 | DataType::Float64 if dim == 1 => floats_flat(a, name, file),
        t => {
            Err(DataError::invalid(file, format!("column {name:?} has type {t}, expected a list of {dim} floats")))
        }
    }
}

/// An `image` column (`struct {bytes: binary, path: string}`) as the encoded bytes of each row.
pub(crate) fn image_bytes(a: &ArrayRef, name: &str, file: &Path) -> Result<Vec<Vec<u8>>> {
    let DataType::Struct(_) = a.data_type() else {
        return Err(DataError::invalid(
            file,
            format!("column {name:?} has type {}, expected struct<bytes: binary, path: string>", a.data_type()),
        ));
    };
    let s = a.as_struct();
    let bytes = s
        .column_by_name("bytes")
        .ok_or_else(|| DataError::invalid(file, format!("image column {name:?} has no \"bytes\" field")))?;
    let paths = s.column_by_name("path");
    let mut out = Vec::with_capacity(s.len());
    for row in 0..s.len() {
        let value: Option<&[u8]> = match bytes.data_type() {
            DataType::Binary => bytes.as_binary::<i32>().is_valid(row).then(|| bytes.as_binary::<i32>().value(row)),
            DataType::LargeBinary => {
                bytes.as_binary::<i64>().is_valid(row).then(|| bytes.as_binary::<i64>().value(row))
            }
            t => {
                return Err(DataError::invalid(file, format!("image column {name:?}.bytes has type {t}")));
            }
        };
        match value {
            Some(b) if s.is_valid(row) => out.push(b.to_vec()),
            _ => {
                let path = paths
                    .filter(|p| matches!(p.data_type(), DataType::Utf8) && p.is_valid(row))
                    .map(|p| p.as_string::<i32>().value(row).to_string());
                return Err(match path {
                    Some(p) => DataError::unsupported(
                        file,
                        format!(
                            "{name:?} row {row} references an external image file {p:?} instead of \
                             embedding its bytes; only embedded images are read"
                        ),
                    ),
                    None => DataError::invalid(file, format!("{name:?} row {row} has no image bytes")),
                });
            }
        }
    }
    Ok(out)
}
