//! Progress of long parallel work (data generation, evaluation, probes), told to whoever
//! shows it: the library prints nothing itself.

use std::sync::atomic::{AtomicUsize, Ordering};

/// Told `(done, total)` each time one of a long command's jobs (a scene with one robot)
/// finishes, from whichever thread ran it; each `done` is told once.
pub type Progress<'a> = &'a (dyn Fn(usize, usize) + Sync);

/// Counts finished jobs for a [`Progress`].
pub struct JobCounter<'a> {
    done: AtomicUsize,
    total: usize,
    progress: Progress<'a>,
}

impl<'a> JobCounter<'a> {
    pub fn new(total: usize, progress: Progress<'a>) -> JobCounter<'a> {
        JobCounter {
            done: 0.into(),
            total,
            progress,
        }
    }

    /// Counting on from `done` jobs finished before (a resumed command).
    pub fn after(self, done: usize) -> JobCounter<'a> {
        self.done.store(done, Ordering::Relaxed);
        self
    }

    pub fn finished_one(&self) {
        let done = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        (self.progress)(done, self.total);
    }
}
