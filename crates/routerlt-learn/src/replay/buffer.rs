//! Transitions, the ring buffer that holds them, mixed offline/online sampling and batch assembly.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use routerlt_core::ControllerId;
use std::fmt;
use std::io::Read;
use std::path::Path;

/// Where a transition came from: the offline dataset (demos, VLA rollouts) or online fine-tuning.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// Previously collected trajectories.
    Offline,
    /// Collected during online fine-tuning.
    Online,
}

/// One chunk-level transition: anchored at step `t`, covering the next L ≤ C executed actions.
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    /// Control step of the anchor.
    pub t: u64,
    /// s_t = (z_t, q_t), `d_z + d_q` values.
    pub state: Vec<f32>,
    /// ã_t, the VLA reference at the anchor, C·d_a values (env units).
    pub reference: Vec<f32>,
    /// The L executed actions a_t … a_{t+L−1}, L·d_a values (env units, as clamped and applied).
    pub actions: Vec<f32>,
    /// The controller that produced each executed action (L entries).
    pub controllers: Vec<ControllerId>,
    /// r_t … r_{t+L−1}.
    pub rewards: Vec<f32>,
    /// The window ended in a terminal state (no bootstrap); a time-limit truncation is *not* done.
    pub done: bool,
    /// s_{t+L} = (z_{t+L}, q_{t+L}).
    pub next_state: Vec<f32>,
    /// ã_{t+L}, the reference the current actor is conditioned on at s_{t+L}.
    pub next_reference: Vec<f32>,
    /// Offline or online.
    pub source: Source,
}

impl Transition {
    /// L, the number of executed actions covered.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Whether the window covers no action (never produced by [`super::ChunkWindower`]).
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// (Σ_{i<L} γ^i r_i, γ^L (1 − done)): the realised part of the chunk target and the bootstrap factor.
pub fn chunk_return(rewards: &[f32], gamma: f32, done: bool) -> (f32, f32) {
    let mut sum = 0.0f64;
    let mut discount = 1.0f64;
    for &r in rewards {
        sum += discount * r as f64;
        discount *= gamma as f64;
    }
    (sum as f32, if done { 0.0 } else { discount as f32 })
}

/// A bad replay file or a transition whose shape does not match the buffer.
#[derive(Debug)]
pub enum ReplayError {
    /// A transition's field has the wrong length.
    Shape(String),
    /// A transition holds a NaN or an infinity.
    NonFinite(String),
    /// Reading or writing the replay file failed.
    Io(std::path::PathBuf, std::io::Error),
    /// The replay file is malformed.
    Format(std::path::PathBuf, String),
}

impl fmt::Display for ReplayError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Shape(s) => write!(f, "transition shape mismatch: {s}"),
            Self::NonFinite(s) => write!(f, "non-finite transition: {s}"),
            Self::Io(p, e) => write!(f, "{}: {e}", p.display()),
            Self::Format(p, s) => write!(f, "{}: malformed replay file: {s}", p.display()),
        }
    }
}

impl std::error::Error for ReplayError {}

/// A fixed-capacity ring buffer of transitions with one shape (d_s, C, d_a).
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayBuffer {
    state_dim: usize,
    chunk_len: usize,
    action_dim: usize,
    capacity: usize,
    items: Vec<Transition>,
    /// Next slot to overwrite once full.
    head: usize,
    /// Transitions ever pushed.
    pushed: u64,
}

/// A training mini-batch, row-major, normalised action units, ready for the learner.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    /// B.
    pub size: usize,
    /// s, `[B, d_s]`.
    pub state: Vec<f32>,
    /// ã, `[B, C·d_a]` (normalised).
    pub reference: Vec<f32>,
    /// The executed chunk, `[B, C·d_a]` (normalised; rows past L repeat the last executed action).
    pub action: Vec<f32>,
    /// Σ_{i<L} γ^i r, `[B]`.
    pub reward_sum: Vec<f32>,
    /// γ^L (1 − done), `[B]`.
    pub bootstrap: Vec<f32>,
    /// s', `[B, d_s]`.
    pub next_state: Vec<f32>,
    /// ã', `[B, C·d_a]` (normalised).
    pub next_reference: Vec<f32>,
    /// Whether each row came from an offline transition, `[B]`.
    pub offline: Vec<bool>,
}

const MAGIC: &[u8; 8] = b"RLTRPLY1";

impl ReplayBuffer {
    /// An empty buffer for states of `state_dim`, chunks of `chunk_len × action_dim`.
    pub fn new(state_dim: usize, chunk_len: usize, action_dim: usize, capacity: usize) -> Self {
        Self { state_dim, chunk_len, action_dim, capacity: capacity.max(1), items: Vec::new(), head: 0, pushed: 0 }
    }

    /// Number of stored transitions.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether no transition is stored.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Transitions ever pushed (including overwritten ones).
    pub fn pushed(&self) -> u64 {
        self.pushed
    }

    /// The stored transitions (in slot order, not insertion order once the ring has wrapped).
    pub fn items(&self) -> &[Transition] {
        &self.items
    }

    /// Append, overwriting the oldest once full. Rejects transitions of the wrong shape.
    pub fn push(&mut self, tr: Transition) -> Result<(), ReplayError> {
        self.check(&tr)?;
        if self.items.len() < self.capacity {
            self.items.push(tr);
        } else {
            self.items[self.head] = tr;
            self.head = (self.head + 1) % self.capacity;
        }
        self.pushed += 1;
        Ok(())
    }

    fn check(&self, tr: &Transition) -> Result<(), ReplayError> {
        let l = tr.rewards.len();
        let chunk = self.chunk_len * self.action_dim;
        let bad = |what: &str, got: usize, want: usize| {
            Err(ReplayError::Shape(format!("transition at t={}: {what} has {got} values, expected {want}", tr.t)))
        };
        if l == 0 || l > self.chunk_len {
            return bad("rewards (L)", l, self.chunk_len);
        }
        if tr.state.len() != self.state_dim {
            return bad("state", tr.state.len(), self.state_dim);
        }
        if tr.next_state.len() != self.state_dim {
            return bad("next_state", tr.next_state.len(), self.state_dim);
        }
        if tr.reference.len() != chunk {
            return bad("reference", tr.reference.len(), chunk);
        }
        if tr.next_reference.len() != chunk {
            return bad("next_reference", tr.next_reference.len(), chunk);
        }
        if tr.actions.len() != l * self.action_dim {
            return bad("actions", tr.actions.len(), l * self.action_dim);
        }
        if tr.controllers.len() != l {
            return bad("controllers", tr.controllers.len(), l);
        }
        // A NaN would pass the clamp of the action normalization and poison every later update: refuse it here,
        // where offline demonstrations and online rollouts both enter.
        for (what, v) in [
            ("state", &tr.state),
            ("next_state", &tr.next_state),
            ("reference", &tr.reference),
            ("next_reference", &tr.next_reference),
            ("actions", &tr.actions),
            ("rewards", &tr.rewards),
        ] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(ReplayError::NonFinite(format!("transition at t={}: {what}[{i}] = {}", tr.t, v[i])));
            }
        }
        Ok(())
    }

    /// Assemble a batch from `picks` (normalising actions with `low`/`high`).
    pub fn batch_of(&self, picks: &[&Transition], gamma: f32, low: &[f32], high: &[f32]) -> Batch {
        assemble(picks, self.chunk_len, self.action_dim, gamma, low, high)
    }

    /// A uniform batch of `n` transitions (with replacement).
    pub fn sample(&self, n: usize, rng: &mut ChaCha8Rng, gamma: f32, low: &[f32], high: &[f32]) -> Batch {
        let picks: Vec<&Transition> = (0..n).map(|_| &self.items[rng.random_range(0..self.items.len())]).collect();
        self.batch_of(&picks, gamma, low, high)
    }

    /// Write the buffer to `path` atomically (temp file + rename).
    pub fn save(&self, path: &Path) -> Result<(), ReplayError> {
        let io = |e| ReplayError::Io(path.to_path_buf(), e);
        let mut buf = Vec::with_capacity(64 + self.items.len() * 4 * (2 * self.state_dim + 4 * self.chunk_len));
        buf.extend_from_slice(MAGIC);
        for v in [self.state_dim, self.chunk_len, self.action_dim, self.capacity, self.head, self.items.len()] {
            buf.extend_from_slice(&(v as u64).to_le_bytes());
        }
        buf.extend_from_slice(&self.pushed.to_le_bytes());
        for tr in &self.items {
            buf.extend_from_slice(&tr.t.to_le_bytes());
            buf.push(tr.rewards.len() as u8);
            buf.push(tr.done as u8);
            buf.push(matches!(tr.source, Source::Online) as u8);
            buf.extend(tr.controllers.iter().map(|c| c.0));
            for v in [&tr.state, &tr.reference, &tr.actions, &tr.rewards, &tr.next_state, &tr.next_reference] {
                for x in v.iter() {
                    buf.extend_from_slice(&x.to_le_bytes());
                }
            }
        }
        crate::specialist::atomic_write(path, &buf).map_err(io)
    }

    /// Read a buffer written by [`Self::save`]; the shape must match `(state_dim, chunk_len, action_dim)`.
    pub fn load(path: &Path, state_dim: usize, chunk_len: usize, action_dim: usize) -> Result<Self, ReplayError> {
        let mut bytes = Vec::new();
        std::fs::File::open(path)
            .and_then(|mut f| f.read_to_end(&mut bytes))
            .map_err(|e| ReplayError::Io(path.to_path_buf(), e))?;
        let fmt_err = |s: String| ReplayError::Format(path.to_path_buf(), s);
        let mut r = Reader { bytes: &bytes, pos: 0 };
        if r.take(8).map_err(&fmt_err)? != MAGIC {
            return Err(fmt_err("bad magic (not a routerlt replay file)".into()));
        }
        let mut hdr = [0usize; 6];
        for h in &mut hdr {
            *h = r.u64().map_err(&fmt_err)? as usize;
        }
        let [sd, cl, ad, capacity, head, n] = hdr;
        if (sd, cl, ad) != (state_dim, chunk_len, action_dim) {
            return Err(fmt_err(format!(
                "shape (d_s {sd}, C {cl}, d_a {ad}) differs from the expected (d_s {state_dim}, C {chunk_len}, d_a {action_dim})"
            )));
        }
        if n > capacity || (head >= capacity.max(1)) {
            return Err(fmt_err(format!("{n} items / head {head} exceed capacity {capacity}")));
        }
        let pushed = r.u64().map_err(&fmt_err)?;
        let mut buf = Self::new(sd, cl, ad, capacity);
        buf.head = head;
        buf.pushed = pushed;
        buf.items.reserve(n);
        for _ in 0..n {
            let t = r.u64().map_err(&fmt_err)?;
            let l = r.take(1).map_err(&fmt_err)?[0] as usize;
            let done = r.take(1).map_err(&fmt_err)?[0] != 0;
            let source = if r.take(1).map_err(&fmt_err)?[0] != 0 { Source::Online } else { Source::Offline };
            let controllers = r.take(l).map_err(&fmt_err)?.iter().map(|&c| ControllerId(c)).collect();
            let tr = Transition {
                t,
                state: r.f32s(sd).map_err(&fmt_err)?,
                reference: r.f32s(cl * ad).map_err(&fmt_err)?,
                actions: r.f32s(l * ad).map_err(&fmt_err)?,
                rewards: r.f32s(l).map_err(&fmt_err)?,
                next_state: r.f32s(sd).map_err(&fmt_err)?,
                next_reference: r.f32s(cl * ad).map_err(&fmt_err)?,
                controllers,
                done,
                source,
            };
            buf.check(&tr).map_err(|e| fmt_err(e.to_string()))?;
            buf.items.push(tr);
        }
        if r.pos != bytes.len() {
            return Err(fmt_err(format!("{} trailing bytes", bytes.len() - r.pos)));
        }
        Ok(buf)
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.bytes.len()).ok_or("truncated file")?;
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().map_err(|_| "truncated file")?))
    }
    fn f32s(&mut self, n: usize) -> Result<Vec<f32>, String> {
        let b = self.take(n * 4)?;
        Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }
}

fn normalise(x: f32, lo: f32, hi: f32) -> f32 {
    (2.0 * (x - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0)
}

fn assemble(picks: &[&Transition], c: usize, d_a: usize, gamma: f32, low: &[f32], high: &[f32]) -> Batch {
    let mut b = Batch { size: picks.len(), ..Batch::default() };
    for tr in picks {
        b.state.extend_from_slice(&tr.state);
        b.next_state.extend_from_slice(&tr.next_state);
        for (i, &x) in tr.reference.iter().enumerate() {
            b.reference.push(normalise(x, low[i % d_a], high[i % d_a]));
        }
        for (i, &x) in tr.next_reference.iter().enumerate() {
            b.next_reference.push(normalise(x, low[i % d_a], high[i % d_a]));
        }
        let l = tr.len();
        for row in 0..c {
            // Rows past L were never executed; repeating the last executed action keeps the critic input a
            // C-step chunk, and with done windows the bootstrap is zero anyway.
            let src = row.min(l - 1);
            for j in 0..d_a {
                b.action.push(normalise(tr.actions[src * d_a + j], low[j], high[j]));
            }
        }
        let (sum, boot) = chunk_return(&tr.rewards, gamma, tr.done);
        b.reward_sum.push(sum);
        b.bootstrap.push(boot);
        b.offline.push(tr.source == Source::Offline);
    }
    b
}

/// A batch of `n` with `round(n · offline_fraction)` transitions drawn from `offline` and the rest from
/// `online` (an empty side gives its share to the other), as RLPD / HIL-SERL mix demos and online data.
#[allow(clippy::too_many_arguments)]
pub fn sample_mixed(
    offline: &ReplayBuffer,
    online: &ReplayBuffer,
    offline_fraction: f32,
    n: usize,
    rng: &mut ChaCha8Rng,
    gamma: f32,
    low: &[f32],
    high: &[f32],
) -> Batch {
    let n_off = if online.is_empty() {
        n
    } else if offline.is_empty() {
        0
    } else {
        ((n as f32) * offline_fraction.clamp(0.0, 1.0)).round() as usize
    };
    let mut picks: Vec<&Transition> = Vec::with_capacity(n);
    for i in 0..n {
        let src = if i < n_off { offline } else { online };
        if src.is_empty() {
            break;
        }
        picks.push(&src.items[rng.random_range(0..src.items.len())]);
    }
    assemble(&picks, online.chunk_len, online.action_dim, gamma, low, high)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn tr(t: u64, l: usize, done: bool) -> Transition {
        Transition {
            t,
            state: vec![t as f32, 1.0],
            reference: vec![0.5; 3 * 2],
            actions: (0..l * 2).map(|i| i as f32 * 0.1).collect(),
            controllers: vec![ControllerId(1); l],
            rewards: vec![1.0; l],
            done,
            next_state: vec![t as f32 + 1.0, 0.0],
            next_reference: vec![-0.5; 6],
            source: Source::Online,
        }
    }

    #[test]
    fn chunk_return_hand_computed() {
        // 1 + 0.9·2 + 0.81·3 = 5.23, bootstrap 0.9³ = 0.729.
        let (s, b) = chunk_return(&[1.0, 2.0, 3.0], 0.9, false);
        assert!((s - 5.23).abs() < 1e-6, "{s}");
        assert!((b - 0.729).abs() < 1e-6, "{b}");
        let (s, b) = chunk_return(&[0.0, 1.0], 0.5, true);
        assert!((s - 0.5).abs() < 1e-7);
        assert_eq!(b, 0.0);
    }

    #[test]
    fn ring_overwrites_oldest_and_rejects_bad_shapes_and_non_finite_values() {
        let mut b = ReplayBuffer::new(2, 3, 2, 2);
        for t in 0..3 {
            b.push(tr(t, 3, false)).unwrap();
        }
        assert_eq!(b.len(), 2);
        assert_eq!(b.pushed(), 3);
        assert_eq!(b.items()[0].t, 2);
        let mut bad = tr(9, 2, false);
        bad.actions.pop();
        let e = b.push(bad).unwrap_err().to_string();
        assert!(e.contains("actions"), "{e}");
        assert!(b.push(tr(9, 4, false)).is_err());
        let mut nan = tr(9, 3, false);
        nan.actions[4] = f32::NAN;
        let e = b.push(nan).unwrap_err().to_string();
        assert!(e.contains("t=9: actions[4] = NaN"), "{e}");
        let mut inf = tr(9, 3, false);
        inf.rewards[1] = f32::INFINITY;
        assert!(b.push(inf).unwrap_err().to_string().contains("rewards[1]"));
        assert_eq!((b.len(), b.pushed()), (2, 3), "refused transitions are not stored");
    }

    #[test]
    fn short_window_is_padded_with_last_executed_action() {
        let b = ReplayBuffer::new(2, 3, 2, 8);
        let t = tr(0, 2, true);
        let batch = b.batch_of(&[&t], 0.9, &[-1.0, -1.0], &[1.0, 1.0]);
        // actions rows: [0, .1], [.2, .3], then row 1 repeated.
        let want = [0.0, 0.1, 0.2, 0.3, 0.2, 0.3];
        for (a, w) in batch.action.iter().zip(want) {
            assert!((a - w).abs() < 1e-6);
        }
        assert_eq!(batch.bootstrap, vec![0.0]);
        assert!((batch.reward_sum[0] - 1.9).abs() < 1e-6);
    }

    #[test]
    fn save_load_round_trip_and_shape_check() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("replay.bin");
        let mut b = ReplayBuffer::new(2, 3, 2, 4);
        for t in 0..6 {
            b.push(tr(t, 1 + (t as usize % 3), t % 2 == 0)).unwrap();
        }
        b.save(&p).unwrap();
        let back = ReplayBuffer::load(&p, 2, 3, 2).unwrap();
        assert_eq!(back, b);
        let e = ReplayBuffer::load(&p, 2, 5, 2).unwrap_err().to_string();
        assert!(e.contains("replay.bin") && e.contains("C 5"), "{e}");
        std::fs::write(&p, b"RLTRPLY1\x01").unwrap();
        assert!(ReplayBuffer::load(&p, 2, 3, 2).unwrap_err().to_string().contains("truncated"));
    }

    #[test]
    fn mixed_sampling_respects_the_ratio() {
        let mut off = ReplayBuffer::new(2, 3, 2, 8);
        let mut on = ReplayBuffer::new(2, 3, 2, 8);
        off.push(Transition { source: Source::Offline, ..tr(100, 3, false) }).unwrap();
        on.push(tr(200, 3, false)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let b = sample_mixed(&off, &on, 0.25, 8, &mut rng, 0.99, &[-1.0; 2], &[1.0; 2]);
        let from_off = b.state.chunks(2).filter(|s| s[0] == 100.0).count();
        assert_eq!(from_off, 2);
        let b = sample_mixed(&off, &ReplayBuffer::new(2, 3, 2, 8), 0.25, 8, &mut rng, 0.99, &[-1.0; 2], &[1.0; 2]);
        assert_eq!(b.size, 8);
    }
}
