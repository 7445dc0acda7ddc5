//! Work independent per item (a frame, a pair, a view) on a few threads:
//! a few scoped threads take the next item from a shared counter, each with
//! its own state (a SIFT detector, a back-projector, a partial map).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// How a post-session step runs: on how many threads, showing what progress.
#[derive(Debug, Clone, Copy)]
pub struct Workers {
    pub threads: usize,
    pub progress: crate::progress::ProgressMode,
}

/// Threads to use: `configured`, or the machine's cores when 0.
pub fn threads(configured: usize) -> usize {
    if configured > 0 {
        configured
    } else {
        std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
    }
}

/// `work(state, i)` for every `i` in `0..n` on `threads` threads, each with
/// the state `init()` made for it; the results in index order, and the
/// states at the end.
pub fn map_indexed<S: Send, R: Send>(
    n: usize,
    threads: usize,
    init: impl Fn() -> S + Sync,
    work: impl Fn(&mut S, usize) -> R + Sync,
) -> (Vec<R>, Vec<S>) {
    let threads = threads.clamp(1, n.max(1));
    let next = AtomicUsize::new(0);
    let slots: Mutex<Vec<Option<R>>> = Mutex::new((0..n).map(|_| None).collect());
    let states: Vec<S> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| {
                    let mut state = init();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        if i >= n {
                            break;
                        }
                        let r = work(&mut state, i);
                        // A poisoned lock means another worker panicked; that
                        // panic resurfaces at join below.
                        if let Ok(mut slots) = slots.lock() {
                            slots[i] = Some(r);
                        }
                    }
                    state
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    });
    let results = slots
        .into_inner()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .into_iter()
        .map(|r| r.expect("every index is taken by exactly one worker"))
        .collect();
    (results, states)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_index_once_in_order() {
        let (r, states) = map_indexed(
            1000,
            3,
            || 0usize,
            |count, i| {
                *count += 1;
                i * 2
            },
        );
        assert_eq!(r, (0..1000).map(|i| i * 2).collect::<Vec<_>>());
        assert_eq!(states.iter().sum::<usize>(), 1000);
        let (empty, _) = map_indexed(0, 2, || (), |_, i| i);
        assert!(empty.is_empty());
    }
}
