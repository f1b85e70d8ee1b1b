//! Index-ordered work on a few threads: `count` independent jobs, each worker taking the next
//! index when it is done with one, results filed by index so the output does not depend on the
//! thread count or on which job finished first. The recipes describe their sequences and
//! `odbot evaluate` runs its sequences through it. [`run_parts`] is the small-grained twin:
//! the few parts of one frame's descriptors at once.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

/// Runs `work(i)` for every `i` in `0..count` on `threads` threads (at least 1, at most
/// `count`) and returns the results in index order. `done(finished, index, &result)` is
/// called as each job ends (`finished` counts from 1). After the first `Err` no worker takes
/// a new job: those jobs' slots stay `None`. A worker that panicked is [`WorkerPanicked`],
/// not a panic of the caller.
pub fn map_indexed<T: Send, E: Send>(
    count: usize,
    threads: usize,
    work: impl Fn(usize) -> Result<T, E> + Sync,
    done: impl Fn(usize, usize, &Result<T, E>) + Sync,
) -> Result<Vec<Option<Result<T, E>>>, WorkerPanicked> {
    let next = AtomicUsize::new(0);
    let finished = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let slots: Mutex<Vec<Option<Result<T, E>>>> = Mutex::new((0..count).map(|_| None).collect());
    let joined: Vec<std::thread::Result<()>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads.clamp(1, count.max(1)))
            .map(|_| {
                scope.spawn(|| {
                    while !failed.load(Ordering::Relaxed) {
                        let index = next.fetch_add(1, Ordering::Relaxed);
                        if index >= count {
                            break;
                        }
                        let result = work(index);
                        if result.is_err() {
                            failed.store(true, Ordering::Relaxed);
                        }
                        done(finished.fetch_add(1, Ordering::Relaxed) + 1, index, &result);
                        // A poisoned lock means another worker panicked: reported below.
                        if let Ok(mut s) = slots.lock() {
                            s[index] = Some(result);
                        }
                    }
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join()).collect()
    });
    if joined.iter().any(|j| j.is_err()) {
        return Err(WorkerPanicked);
    }
    Ok(slots.into_inner().unwrap_or_else(|p| p.into_inner()))
}

/// One part of a piece of work for [`run_parts`].
pub type Part<'a> = Box<dyn FnOnce() + Send + 'a>;

/// Runs `first` on this thread and every part of `rest` on a scoped thread of its own, all at
/// once, and returns when all are done (the regions of one frame: milliseconds each, so a
/// thread per part and frame costs little next to them; tens of microseconds). A part whose
/// thread cannot be started runs on this thread after `first`, so the work is always done; a
/// part that panicked re-raises its panic here, as it would have run here.
pub fn run_parts<'a>(first: impl FnOnce(), rest: Vec<Part<'a>>) {
    // Each part waits in a cell its thread takes it from: a thread that fails to start
    // leaves it there for this thread.
    let cells: Vec<Mutex<Option<Part<'a>>>> =
        rest.into_iter().map(|p| Mutex::new(Some(p))).collect();
    std::thread::scope(|scope| {
        let handles: Vec<_> = cells
            .iter()
            .map(|cell| {
                std::thread::Builder::new()
                    .name("odbot-part".into())
                    .spawn_scoped(scope, move || {
                        let part = cell.lock().ok().and_then(|mut c| c.take());
                        if let Some(part) = part {
                            part();
                        }
                    })
                    .ok()
            })
            .collect();
        first();
        for (cell, handle) in cells.iter().zip(handles) {
            if let Some(Err(panic)) = handle.map(|h| h.join()) {
                std::panic::resume_unwind(panic);
            }
            let left = cell.lock().ok().and_then(|mut c| c.take());
            if let Some(part) = left {
                part();
            }
        }
    });
}

/// A worker thread of [`map_indexed`] panicked (a bug, not bad input).
#[derive(Debug, thiserror::Error)]
#[error("a worker thread panicked")]
pub struct WorkerPanicked;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_part_runs_once_and_on_another_thread_than_the_first() {
        let here = std::thread::current().id();
        let (mut a, mut b, mut c) = (None, None, None);
        run_parts(
            || a = Some(std::thread::current().id()),
            vec![
                Box::new(|| b = Some(std::thread::current().id())),
                Box::new(|| c = Some(std::thread::current().id())),
            ],
        );
        assert_eq!(a, Some(here));
        let (b, c) = (b.expect("part 1 ran"), c.expect("part 2 ran"));
        assert!(
            b != here && c != here && b != c,
            "each part has its own thread"
        );
    }

    #[test]
    #[should_panic(expected = "part failed")]
    fn a_panic_in_a_part_reaches_the_caller() {
        run_parts(|| {}, vec![Box::new(|| panic!("part failed"))]);
    }

    #[test]
    fn results_come_back_in_index_order_whatever_the_thread_count() {
        for threads in [1, 2, 5, 50] {
            let seen = AtomicUsize::new(0);
            let out = map_indexed(
                20,
                threads,
                |i| Ok::<_, ()>(i * i),
                |_, _, _| {
                    seen.fetch_add(1, Ordering::Relaxed);
                },
            );
            let values: Vec<usize> = out
                .expect("no panic")
                .into_iter()
                .map(|r| r.unwrap().unwrap())
                .collect();
            assert_eq!(values, (0..20).map(|i| i * i).collect::<Vec<_>>());
            assert_eq!(seen.load(Ordering::Relaxed), 20);
        }
    }

    #[test]
    fn an_error_stops_new_jobs_and_keeps_its_slot() {
        let out = map_indexed(
            100,
            1,
            |i| if i == 3 { Err(i) } else { Ok(i) },
            |_, _, _| {},
        )
        .expect("no panic");
        assert_eq!(out[3], Some(Err(3)));
        assert!(out[..3].iter().all(|r| matches!(r, Some(Ok(_)))));
        assert!(out[4..].iter().all(Option::is_none));
    }

    #[test]
    fn a_panicking_job_is_an_error_of_the_call() {
        let out = map_indexed(
            4,
            2,
            |i| {
                assert!(i != 2, "job {i} fails");
                Ok::<_, ()>(i)
            },
            |_, _, _| {},
        );
        assert!(out.is_err());
    }
}
