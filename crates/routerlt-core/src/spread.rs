//! Episodes spread over env endpoints, one worker thread per endpoint, with an episode whose endpoint fails
//! restarted from its reset on another endpoint.
//!
//! Every command that drives several remote envs (evaluation, demonstrations, routing collection) shares this
//! queue, so they agree on what a lost endpoint is, how a retry is counted and when a run gives up. The caller
//! keeps determinism: an episode is reseeded at its reset, so it replays the same on whichever endpoint runs it,
//! and the caller puts the results back in episode order (its `sink` sees each with its index).

use std::collections::VecDeque;
use std::fmt;
use std::sync::{Condvar, Mutex};

/// What a spread run lost on the way.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SpreadStats {
    /// Episodes restarted from their reset on another endpoint because theirs failed mid-episode.
    pub retries: u64,
    /// The endpoints lost, each with the error that ended it (`endpoint <i>: …`, the error in `{:#}` form, which
    /// shows an `anyhow` error's whole chain).
    pub lost_endpoints: Vec<String>,
}

/// Why a spread run did not complete.
#[derive(Debug)]
pub enum SpreadError<E> {
    /// An episode (or a worker's setup) failed with an error that is not its endpoint's: it would fail the same
    /// way on every endpoint, so the run stops. `episode` is `None` for a setup failure.
    Failed {
        /// The episode's index, if an episode failed.
        episode: Option<usize>,
        /// Its error.
        error: E,
    },
    /// Every endpoint failed before the episodes were done.
    AllLost {
        /// Episodes not run.
        left: usize,
        /// Episodes in all.
        total: usize,
        /// Each endpoint's error.
        lost: Vec<String>,
    },
}

impl<E: fmt::Display> fmt::Display for SpreadError<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Failed { episode: Some(i), error } => write!(f, "episode {i}: {error:#}"),
            Self::Failed { episode: None, error } => write!(f, "{error:#}"),
            Self::AllLost { left, total, lost } => {
                write!(f, "every env endpoint failed with {left} of {total} episodes left: {}", lost.join("; "))
            }
        }
    }
}

impl<E: fmt::Debug + fmt::Display> std::error::Error for SpreadError<E> {}

struct Queue<'s, T, E> {
    pending: VecDeque<usize>,
    in_flight: usize,
    stats: SpreadStats,
    failed: Option<SpreadError<E>>,
    sink: &'s mut (dyn FnMut(usize, T) -> Result<(), E> + Send),
}

/// Run episodes `0..episodes` on `endpoints` workers. Worker `w` builds its state with `make(w)` on its own
/// thread (so the state need not be `Send`), then takes the next episode from a shared queue and runs it with
/// `run(state, episode)`; each result goes to `sink(episode, result)`, in completion order, one at a time.
///
/// An error for which `is_endpoint_failure` holds (the server died, the connection dropped) ends that worker: a
/// running episode goes back to the front of the queue, counted in [`SpreadStats::retries`], and another worker
/// restarts it. The run completes while one endpoint lives and fails with [`SpreadError::AllLost`] when none
/// does. Any other error, from `make`, `run` or `sink`, stops every worker and is returned.
pub fn spread_over_endpoints<W, T, E: Send + fmt::Display>(
    endpoints: usize,
    episodes: usize,
    make: &(dyn Fn(usize) -> Result<W, E> + Sync),
    run: &(dyn Fn(&mut W, usize) -> Result<T, E> + Sync),
    is_endpoint_failure: &(dyn Fn(&E) -> bool + Sync),
    sink: &mut (dyn FnMut(usize, T) -> Result<(), E> + Send),
) -> Result<SpreadStats, SpreadError<E>> {
    let q = Mutex::new(Queue {
        pending: (0..episodes).collect(),
        in_flight: 0,
        stats: SpreadStats::default(),
        failed: None,
        sink,
    });
    let wake = Condvar::new();
    let work = |w: usize| {
        let fail = |q: &mut Queue<'_, T, E>, episode: Option<usize>, error: E| {
            q.failed.get_or_insert(SpreadError::Failed { episode, error });
            wake.notify_all();
        };
        let lose = |q: &mut Queue<'_, T, E>, what: String| {
            q.stats.lost_endpoints.push(format!("endpoint {w}: {what}"));
            wake.notify_all();
        };
        let mut state = match make(w) {
            Ok(s) => s,
            Err(e) if is_endpoint_failure(&e) => return lose(&mut q.lock().unwrap(), format!("{e:#}")),
            Err(e) => return fail(&mut q.lock().unwrap(), None, e),
        };
        loop {
            let i = {
                let mut g = q.lock().unwrap();
                loop {
                    if g.failed.is_some() {
                        return;
                    }
                    if let Some(i) = g.pending.pop_front() {
                        g.in_flight += 1;
                        break i;
                    }
                    if g.in_flight == 0 {
                        return;
                    }
                    g = wake.wait(g).unwrap();
                }
            };
            let r = run(&mut state, i);
            let mut g = q.lock().unwrap();
            g.in_flight -= 1;
            match r {
                Ok(t) => {
                    if let Err(e) = (g.sink)(i, t) {
                        return fail(&mut g, Some(i), e);
                    }
                    wake.notify_all();
                }
                Err(e) if is_endpoint_failure(&e) => {
                    g.pending.push_front(i);
                    g.stats.retries += 1;
                    return lose(&mut g, format!("episode {i} lost: {e:#}"));
                }
                Err(e) => return fail(&mut g, Some(i), e),
            }
        }
    };
    std::thread::scope(|s| {
        let work = &work;
        let handles: Vec<_> = (0..endpoints).map(|w| s.spawn(move || work(w))).collect();
        for h in handles {
            // A panicking worker re-raises here, after the others stopped taking episodes.
            if let Err(p) = h.join() {
                std::panic::resume_unwind(p);
            }
        }
    });
    let q = q.into_inner().unwrap_or_else(|p| p.into_inner());
    if let Some(e) = q.failed {
        return Err(e);
    }
    if !q.pending.is_empty() {
        return Err(SpreadError::AllLost { left: q.pending.len(), total: episodes, lost: q.stats.lost_endpoints });
    }
    Ok(q.stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failing_endpoint_hands_its_episode_to_another_and_results_come_with_their_index() {
        let mut got = Vec::new();
        let mut sink = |i: usize, v: usize| -> Result<(), String> {
            got.push((i, v));
            Ok(())
        };
        // Endpoint 0 fails on the first episode it takes (if endpoint 1 left it one); endpoint 1 runs the rest.
        let stats = spread_over_endpoints(
            2,
            5,
            &|w| Ok::<usize, String>(w),
            &|w, i| if *w == 0 { Err("down".to_string()) } else { Ok(i * 10) },
            &|e| e == "down",
            &mut sink,
        )
        .unwrap();
        got.sort_unstable();
        assert_eq!(got, [(0, 0), (1, 10), (2, 20), (3, 30), (4, 40)]);
        assert!(stats.retries <= 1 && stats.lost_endpoints.len() == stats.retries as usize, "{stats:?}");
        assert!(stats.lost_endpoints.iter().all(|l| l.starts_with("endpoint 0: episode ")), "{stats:?}");
    }

    #[test]
    fn the_run_fails_when_every_endpoint_is_lost_and_at_once_on_another_error() {
        let mut sink = |_: usize, _: ()| -> Result<(), String> { Ok(()) };
        let e =
            spread_over_endpoints(2, 3, &|_| Ok(()), &|_, _| Err("down".to_string()), &|e| e == "down", &mut sink)
                .unwrap_err();
        assert!(matches!(e, SpreadError::AllLost { left: 3, total: 3, ref lost } if lost.len() == 2), "{e}");
        let e =
            spread_over_endpoints(2, 3, &|_| Ok(()), &|_, _| Err("bad".to_string()), &|e| e == "down", &mut sink)
                .unwrap_err();
        assert!(matches!(e, SpreadError::Failed { episode: Some(_), .. }), "{e}");
    }
}
