//! Controller identities: the bank 𝒞 = {π_VLA} ∪ {π_1, …, π_M}.

use serde::{Deserialize, Serialize};
use std::fmt;

/// Index into the controller bank 𝒞. `0` is the generalist π_VLA; `k ≥ 1` is specialist π_k.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ControllerId(pub u8);

impl ControllerId {
    /// π_VLA, the frozen generalist.
    pub const GENERALIST: Self = Self(0);

    /// π_{k+1} for a zero-based specialist index `k` (so `specialist(0)` is π_1).
    pub fn specialist(k: usize) -> Self {
        Self(u8::try_from(k + 1).expect("at most 255 specialists"))
    }

    /// Whether this is the generalist.
    pub fn is_generalist(self) -> bool {
        self.0 == 0
    }

    /// Zero-based specialist index (`None` for the generalist).
    pub fn specialist_index(self) -> Option<usize> {
        (self.0 > 0).then(|| self.0 as usize - 1)
    }

    /// Position in a posterior vector over 𝒞.
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

impl fmt::Display for ControllerId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.is_generalist() { write!(f, "VLA") } else { write!(f, "π{}", self.0) }
    }
}
