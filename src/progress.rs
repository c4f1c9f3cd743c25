//! Progress of a long command: a bar with an ETA on a terminal, a line every 5 % in a log.

use std::sync::OnceLock;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

pub struct Progress {
    bar: ProgressBar,
    what: String,
    start: Instant,
    /// Jobs done before this process started (a resumed command): the estimate counts
    /// only the rest.
    before: OnceLock<usize>,
}

impl Progress {
    /// A bar for jobs of `what` ("scenes", "scene × robot jobs"); its length comes with
    /// the first job done.
    pub fn new(what: &str) -> Progress {
        let bar = ProgressBar::new(0).with_style(
            ProgressStyle::with_template(
                "{bar:30} {pos}/{len} {msg}  [{elapsed_precise} < {eta_precise}]",
            )
            .expect("the template is valid"),
        );
        bar.set_message(what.to_string());
        Progress {
            bar,
            what: what.to_string(),
            start: Instant::now(),
            before: OnceLock::new(),
        }
    }

    /// `done` of `total` jobs finished; each `done` comes once (from any thread).
    pub fn tell(&self, done: usize, total: usize) {
        let before = *self.before.get_or_init(|| done.saturating_sub(1));
        self.bar.set_length(total as u64);
        self.bar.set_position(done as u64);
        if self.bar.is_hidden()
            && (done * 20 / total.max(1) > done.saturating_sub(1) * 20 / total.max(1))
        {
            let elapsed = self.start.elapsed().as_secs_f64();
            let ran = done.saturating_sub(before).max(1) as f64;
            let left = elapsed / ran * total.saturating_sub(done) as f64;
            eprintln!(
                "  {done}/{total} {} ({:.0} %), {elapsed:.0} s, about {left:.0} s left",
                self.what,
                100.0 * done as f64 / total.max(1) as f64
            );
        }
        if done == total {
            self.bar.finish_and_clear();
        }
    }
}
