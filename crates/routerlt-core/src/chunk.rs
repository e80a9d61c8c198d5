//! Action chunks: `len × d_a` actions, row-major.

use serde::{Deserialize, Serialize};

/// A chunk of consecutive actions, `len()` rows of `action_dim` values (row-major).
///
/// The VLA proposal ã^VLA_t (H rows), the reference ã_t = ã^VLA_{t,1:C} and a specialist chunk â^k_t are all
/// `ActionChunk`s.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    action_dim: usize,
    data: Vec<f32>,
}

impl ActionChunk {
    /// A chunk from row-major data. Returns `None` if `data.len()` is not a multiple of `action_dim` or
    /// `action_dim == 0`.
    pub fn new(action_dim: usize, data: Vec<f32>) -> Option<Self> {
        (action_dim > 0 && data.len().is_multiple_of(action_dim)).then_some(Self { action_dim, data })
    }

    /// An empty chunk of the given action dimension (buffer to be filled with [`Self::set_rows`]).
    pub fn empty(action_dim: usize) -> Self {
        Self { action_dim, data: Vec::new() }
    }

    /// `len` copies of one action.
    pub fn repeat(action: &[f32], len: usize) -> Self {
        Self { action_dim: action.len(), data: action.repeat(len) }
    }

    /// d_a.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Number of actions (rows).
    pub fn len(&self) -> usize {
        self.data.len().checked_div(self.action_dim).unwrap_or(0)
    }

    /// Whether the chunk holds no action.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Row `i`.
    pub fn action(&self, i: usize) -> &[f32] {
        &self.data[i * self.action_dim..(i + 1) * self.action_dim]
    }

    /// All values, row-major.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// All values, row-major, mutable.
    pub fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Consume into the row-major buffer.
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// Keep the first `n` rows (no-op if shorter).
    pub fn truncate(&mut self, n: usize) {
        self.data.truncate(n * self.action_dim);
    }

    /// Replace the contents with `rows` (row-major, a multiple of d_a), reusing the allocation.
    pub fn set_rows(&mut self, rows: &[f32]) {
        debug_assert_eq!(rows.len() % self.action_dim.max(1), 0);
        self.data.clear();
        self.data.extend_from_slice(rows);
    }

    /// The first `n` rows as a new chunk (ã_t = ã^VLA_{t,1:C}).
    pub fn prefix(&self, n: usize) -> Self {
        let n = n.min(self.len());
        Self { action_dim: self.action_dim, data: self.data[..n * self.action_dim].to_vec() }
    }

    /// Whether every value is finite.
    pub fn is_finite(&self) -> bool {
        self.data.iter().all(|v| v.is_finite())
    }
}
