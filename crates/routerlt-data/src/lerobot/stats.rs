//! Per-feature statistics (`stats/{feature}/{min,max,mean,std,count,q01,q10,q50,q90,q99}`), per episode and for
//! the whole dataset (`meta/stats.json`), computed the way LeRobot's normalizers expect them.
//!
//! Numeric features: exact per-episode statistics (population std, quantiles by linear interpolation as
//! `numpy.quantile`); the dataset-level ones are aggregated from the episodes as LeRobot's `aggregate_stats` does
//! (count-weighted mean, pooled variance, min of mins, count-weighted mean of quantiles), so memory does not grow
//! with the dataset. Images: per-channel 256-bin histograms of `u8` values, reported in `[0, 1]` with shape
//! `[3, 1, 1]`; the writer merges them over the dataset, so image statistics are exact in `stats.json` too.
//!
//! In `meta/episodes` every statistic has the arrow type LeRobot's own writer gives it (numpy's dtype of the
//! reduction, through `tolist()` and `pa.Table.from_pydict`), see [`StatKind`]: `datasets` (which LeRobot loads
//! the episodes table with) takes one schema from the first file, so an episode LeRobot appends in its own file
//! must have exactly our types.

use serde_json::{Value, json};

/// Quantile levels LeRobot stores, with their key names.
pub const QUANTILES: [(f64, &str); 5] = [(0.01, "q01"), (0.10, "q10"), (0.50, "q50"), (0.90, "q90"), (0.99, "q99")];

/// What a feature's values are, which decides how its statistics are stored per episode. LeRobot's writer
/// keeps numpy's dtype of each reduction: `min`/`max` have the feature's dtype, `mean`/`std`/quantiles are
/// float64, `count` int64; image statistics are per channel, nested `[3, 1, 1]` (as in `stats.json`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StatKind {
    /// float32/float64 features: every statistic is `list<double>`.
    Float,
    /// int64 features: `min`/`max` are `list<int64>`.
    Int,
    /// bool features: `min`/`max` are `list<bool>`.
    Bool,
    /// Image (or video) features: `list<list<list<double>>>` of shape `[3, 1, 1]`, values in `[0, 1]`.
    Image,
}

impl StatKind {
    /// The kind of a feature of LeRobot dtype `dtype` (`"float32"`, `"int64"`, `"bool"`, `"image"`, …).
    pub fn of_dtype(dtype: &str) -> Self {
        match dtype {
            "image" | "video" => Self::Image,
            "bool" => Self::Bool,
            d if d.starts_with("int") || d.starts_with("uint") => Self::Int,
            _ => Self::Float,
        }
    }
}

/// Statistics of one feature: one value per component (per channel for images).
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureStats {
    /// Component-wise minimum.
    pub min: Vec<f64>,
    /// Component-wise maximum.
    pub max: Vec<f64>,
    /// Component-wise mean.
    pub mean: Vec<f64>,
    /// Component-wise population standard deviation.
    pub std: Vec<f64>,
    /// Number of frames the statistics cover.
    pub count: u64,
    /// Component-wise quantiles, in the order of [`QUANTILES`].
    pub quantiles: [Vec<f64>; 5],
    /// What the feature's values are: decides the stored types and shapes ([`StatKind`]).
    pub kind: StatKind,
}

fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

impl FeatureStats {
    /// Exact statistics of `rows` frames of `dim` components each (`values.len() == rows * dim`, row-major), of a
    /// feature of `kind` [`StatKind::Float`], `Int` or `Bool` (0/1). Returns `None` for zero rows.
    pub fn of_rows(values: &[f64], dim: usize, kind: StatKind) -> Option<Self> {
        if dim == 0 || values.is_empty() || !values.len().is_multiple_of(dim) {
            return None;
        }
        let rows = values.len() / dim;
        let mut s = Self {
            min: Vec::with_capacity(dim),
            max: Vec::with_capacity(dim),
            mean: Vec::with_capacity(dim),
            std: Vec::with_capacity(dim),
            count: rows as u64,
            quantiles: Default::default(),
            kind,
        };
        let mut col = Vec::with_capacity(rows);
        for d in 0..dim {
            col.clear();
            col.extend(values.iter().skip(d).step_by(dim).copied());
            col.sort_by(f64::total_cmp);
            let mean = col.iter().sum::<f64>() / rows as f64;
            let var = col.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / rows as f64;
            s.min.push(col[0]);
            s.max.push(col[rows - 1]);
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for (i, (q, _)) in QUANTILES.iter().enumerate() {
                s.quantiles[i].push(quantile_sorted(&col, *q));
            }
        }
        Some(s)
    }

    /// Statistics of an image feature from per-channel histograms of `u8` values, scaled to `[0, 1]`.
    /// `frames` is the number of frames the histogram covers. Returns `None` for an empty histogram.
    pub fn of_histogram(hist: &ChannelHistogram, frames: u64) -> Option<Self> {
        let n: u64 = hist.counts[0].iter().sum();
        if n == 0 {
            return None;
        }
        let mut s = Self {
            min: vec![],
            max: vec![],
            mean: vec![],
            std: vec![],
            count: frames,
            quantiles: Default::default(),
            kind: StatKind::Image,
        };
        for h in &hist.counts {
            let value_at = |rank: u64| -> f64 {
                let mut acc = 0;
                for (v, c) in h.iter().enumerate() {
                    acc += c;
                    if acc > rank {
                        return v as f64;
                    }
                }
                255.0
            };
            let sum: f64 = h.iter().enumerate().map(|(v, c)| v as f64 * *c as f64).sum();
            let mean = sum / n as f64;
            let var =
                h.iter().enumerate().map(|(v, c)| (v as f64 - mean).powi(2) * *c as f64).sum::<f64>() / n as f64;
            s.min.push(value_at(0) / 255.0);
            s.max.push(value_at(n - 1) / 255.0);
            s.mean.push(mean / 255.0);
            s.std.push(var.sqrt() / 255.0);
            for (i, (q, _)) in QUANTILES.iter().enumerate() {
                let pos = q * (n - 1) as f64;
                let (lo, hi) = (pos.floor() as u64, pos.ceil() as u64);
                let (a, b) = (value_at(lo), value_at(hi));
                s.quantiles[i].push((a + (b - a) * (pos - lo as f64)) / 255.0);
            }
        }
        Some(s)
    }

    /// Dataset-level statistics from per-episode ones (LeRobot `aggregate_stats`). `None` for no input.
    pub fn aggregate(parts: &[&FeatureStats]) -> Option<Self> {
        let first = parts.first()?;
        let dim = first.mean.len();
        let total: u64 = parts.iter().map(|p| p.count).sum();
        if total == 0 {
            return None;
        }
        let w = |p: &FeatureStats| p.count as f64 / total as f64;
        let mut s = Self {
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
            mean: vec![0.0; dim],
            std: vec![0.0; dim],
            count: total,
            quantiles: Default::default(),
            kind: first.kind,
        };
        for q in &mut s.quantiles {
            *q = vec![0.0; dim];
        }
        for p in parts {
            for d in 0..dim {
                s.min[d] = s.min[d].min(p.min[d]);
                s.max[d] = s.max[d].max(p.max[d]);
                s.mean[d] += w(p) * p.mean[d];
                for (i, q) in p.quantiles.iter().enumerate() {
                    s.quantiles[i][d] += w(p) * q[d];
                }
            }
        }
        for p in parts {
            for d in 0..dim {
                // Pooled variance: E[var] + Var[mean].
                s.std[d] += w(p) * (p.std[d].powi(2) + (p.mean[d] - s.mean[d]).powi(2));
            }
        }
        for v in &mut s.std {
            *v = v.sqrt();
        }
        Some(s)
    }

    /// The statistics as LeRobot writes them in `stats.json` (images nested as `[3, 1, 1]`).
    pub fn to_json(&self) -> Value {
        let shape = |v: &[f64]| -> Value {
            if self.kind == StatKind::Image {
                json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
            } else {
                json!(v)
            }
        };
        // min/max keep the feature's dtype, as numpy's reductions (and so LeRobot's stats.json) do.
        let extreme = |v: &[f64]| -> Value {
            match self.kind {
                StatKind::Int => json!(v.iter().map(|x| *x as i64).collect::<Vec<_>>()),
                StatKind::Bool => json!(v.iter().map(|x| *x != 0.0).collect::<Vec<_>>()),
                StatKind::Float | StatKind::Image => shape(v),
            }
        };
        let mut m = serde_json::Map::new();
        m.insert("min".into(), extreme(&self.min));
        m.insert("max".into(), extreme(&self.max));
        m.insert("mean".into(), shape(&self.mean));
        m.insert("std".into(), shape(&self.std));
        m.insert("count".into(), json!([self.count]));
        for (i, (_, name)) in QUANTILES.iter().enumerate() {
            m.insert((*name).into(), shape(&self.quantiles[i]));
        }
        Value::Object(m)
    }

    /// `(name, values)` of every statistic, flat, in the column order of the episodes table.
    pub fn named_columns(&self) -> Vec<(&'static str, Vec<f64>)> {
        let mut v = vec![
            ("min", self.min.clone()),
            ("max", self.max.clone()),
            ("mean", self.mean.clone()),
            ("std", self.std.clone()),
        ];
        for (i, (_, name)) in QUANTILES.iter().enumerate() {
            v.push((name, self.quantiles[i].clone()));
        }
        v
    }
}

/// Per-channel histogram of RGB `u8` values.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelHistogram {
    /// `counts[c][v]`: how many pixels have value `v` in channel `c`.
    pub counts: [[u64; 256]; 3],
}

impl Default for ChannelHistogram {
    fn default() -> Self {
        Self { counts: [[0; 256]; 3] }
    }
}

impl ChannelHistogram {
    /// Add an HWC RGB buffer.
    pub fn add_rgb(&mut self, rgb: &[u8]) {
        for px in rgb.chunks_exact(3) {
            self.counts[0][px[0] as usize] += 1;
            self.counts[1][px[1] as usize] += 1;
            self.counts[2][px[2] as usize] += 1;
        }
    }
    /// Merge another histogram into this one.
    pub fn merge(&mut self, other: &Self) {
        for c in 0..3 {
            for v in 0..256 {
                self.counts[c][v] += other.counts[c][v];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn rows_match_numpy() {
        // np.quantile([1,2,3,4], 0.1) == 1.3 ; std (ddof=0) of [1,2,3,4] == sqrt(1.25)
        let s = FeatureStats::of_rows(&[1.0, 10.0, 2.0, 20.0, 3.0, 30.0, 4.0, 40.0], 2, StatKind::Float).unwrap();
        assert_eq!(s.min, vec![1.0, 10.0]);
        assert_eq!(s.max, vec![4.0, 40.0]);
        assert_eq!(s.mean, vec![2.5, 25.0]);
        assert!((s.std[0] - 1.25f64.sqrt()).abs() < 1e-12);
        assert!((s.quantiles[1][0] - 1.3).abs() < 1e-12);
        assert!((s.quantiles[2][1] - 25.0).abs() < 1e-12);
        assert_eq!(s.count, 4);
    }

    #[test]
    fn empty_rows_give_none() {
        assert!(FeatureStats::of_rows(&[], 3, StatKind::Float).is_none());
        assert!(FeatureStats::of_rows(&[1.0, 2.0], 3, StatKind::Float).is_none());
        assert!(FeatureStats::aggregate(&[]).is_none());
    }

    #[test]
    fn histogram_matches_row_stats() {
        let rgb: Vec<u8> = (0..300u32).map(|i| ((i * 37) % 251) as u8).collect();
        let mut h = ChannelHistogram::default();
        h.add_rgb(&rgb);
        let hs = FeatureStats::of_histogram(&h, 1).unwrap();
        let rows: Vec<f64> = rgb.iter().map(|v| *v as f64 / 255.0).collect();
        let rs = FeatureStats::of_rows(&rows, 3, StatKind::Float).unwrap();
        for c in 0..3 {
            assert!((hs.mean[c] - rs.mean[c]).abs() < 1e-12);
            assert!((hs.std[c] - rs.std[c]).abs() < 1e-12);
            assert!((hs.min[c] - rs.min[c]).abs() < 1e-12);
            for q in 0..5 {
                assert!((hs.quantiles[q][c] - rs.quantiles[q][c]).abs() < 1e-12, "q{q} c{c}");
            }
        }
        let j = hs.to_json();
        assert_eq!(j["mean"].as_array().unwrap().len(), 3);
        assert_eq!(j["mean"][0][0].as_array().unwrap().len(), 1);
    }

    proptest! {
        /// Aggregating two halves gives the exact mean/std/min/max of the whole (quantiles are approximate).
        #[test]
        fn aggregate_is_exact_for_moments(a in prop::collection::vec(-1e3f64..1e3, 1..40),
                                          b in prop::collection::vec(-1e3f64..1e3, 1..40)) {
            let sa = FeatureStats::of_rows(&a, 1, StatKind::Float).unwrap();
            let sb = FeatureStats::of_rows(&b, 1, StatKind::Float).unwrap();
            let all: Vec<f64> = a.iter().chain(&b).copied().collect();
            let whole = FeatureStats::of_rows(&all, 1, StatKind::Float).unwrap();
            let agg = FeatureStats::aggregate(&[&sa, &sb]).unwrap();
            prop_assert_eq!(agg.count, whole.count);
            prop_assert_eq!(agg.min[0], whole.min[0]);
            prop_assert_eq!(agg.max[0], whole.max[0]);
            prop_assert!((agg.mean[0] - whole.mean[0]).abs() < 1e-6);
            prop_assert!((agg.std[0] - whole.std[0]).abs() < 1e-6);
        }
    }
}
