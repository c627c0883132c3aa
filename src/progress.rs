//! Plumbing shared by the long-running stages: the rayon pool sized by `--jobs` and the
//! indicatif progress bar on stderr.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use crate::error::{Error, Result};

/// A worker pool of `jobs` threads (all cores when None).
pub fn worker_pool(jobs: Option<usize>) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(jobs.unwrap_or(0))
        .build()
        .map_err(|e| Error::Invalid(format!("cannot start {jobs:?} worker threads: {e}")))
}

/// A progress bar over `len` items named `unit` for `stage`; hidden when not `enabled`.
pub fn progress_bar(stage: &str, unit: &str, len: u64, enabled: bool) -> indicatif::ProgressBar {
    let bar = if enabled {
        indicatif::ProgressBar::new(len)
    } else {
        indicatif::ProgressBar::hidden()
    };
    let template = format!("{{spinner}} {stage} [{{bar:30}}] {{pos}}/{{len}} {unit} {{msg}} ({{eta}})");
    bar.set_style(
        indicatif::ProgressStyle::with_template(&template)
            .expect("the template is fixed and valid")
            .progress_chars("=> "),
    );
    bar
}

/// Runs `work` on `pool` with the pool's other workers kept awake: each polls for rayon jobs in
/// a loop instead of sleeping between them, so a kernel's parallel half starts without a
/// wake-up through the OS (a futex, and on a virtual machine an exit to the hypervisor) after
/// each serial stretch of the thread that runs `work`. For work made of many short parallel
/// operations with serial code between them (a training step of a small network); the workers
/// hold their cores for the whole of `work`, so it suits a pool that has the cores to itself.
/// Which thread runs which part changes nothing in the results: the kernels' bits do not depend
/// on it.
pub fn install_with_awake_workers<R: Send>(pool: &rayon::ThreadPool, work: impl FnOnce() -> R + Send) -> R {
    if pool.current_num_threads() < 2 {
        return pool.install(work);
    }
    pool.install(|| {
        let pollers = Arc::new(Pollers {
            stop: AtomicBool::new(false),
            pending: AtomicUsize::new(pool.current_num_threads() - 1),
            main: rayon::current_thread_index(),
        });
        for _ in 1..pool.current_num_threads() {
            let pollers = pollers.clone();
            rayon::spawn(move || poll_for_jobs(pollers));
        }
        // Stop the pollers and wait for them however `work` ends (a panic included), so that
        // no core is held once this returns.
        struct Finish(Arc<Pollers>);
        impl Drop for Finish {
            fn drop(&mut self) {
                self.0.stop.store(true, Ordering::Release);
                while self.0.pending.load(Ordering::Acquire) > 0 {
                    // A poller not yet started may sit in this thread's queue: run it (it ends at once).
                    if rayon::yield_now() != Some(rayon::Yield::Executed) {
                        std::thread::yield_now();
                    }
                }
            }
        }
        let _finish = Finish(pollers);
        work()
    })
}

/// The pollers of one [`install_with_awake_workers`] call.
struct Pollers {
    stop: AtomicBool,
    /// Pollers not yet ended.
    pending: AtomicUsize,
    /// The worker that runs the work.
    main: Option<usize>,
}

fn poll_for_jobs(pollers: Arc<Pollers>) {
    if rayon::current_thread_index() == pollers.main {
        // Never hold the thread that runs the work (it picks spawned jobs up while it waits):
        // hand the poller on to another worker.
        if !pollers.stop.load(Ordering::Acquire) {
            rayon::spawn(move || poll_for_jobs(pollers));
            return;
        }
    } else {
        while !pollers.stop.load(Ordering::Acquire) {
            if rayon::yield_now() != Some(rayon::Yield::Executed) {
                std::hint::spin_loop();
            }
        }
    }
    pollers.pending.fetch_sub(1, Ordering::AcqRel);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    #[test]
    fn awake_workers_run_nested_parallel_work_and_let_go_at_the_end() {
        for threads in [1, 2, 3] {
            let pool = worker_pool(Some(threads)).unwrap();
            for _ in 0..3 {
                let sum: u64 = install_with_awake_workers(&pool, || {
                    (0..200u64)
                        .map(|i| (0..1000u64).into_par_iter().map(|j| (i * j) % 7).sum::<u64>())
                        .sum()
                });
                let expected: u64 = (0..200u64).map(|i| (0..1000u64).map(|j| (i * j) % 7).sum::<u64>()).sum();
                assert_eq!(sum, expected, "{threads} threads");
            }
            // It returns only when its pollers have ended: each worker is free for plain work.
            let seen = std::sync::Mutex::new(std::collections::BTreeSet::new());
            pool.broadcast(|context| seen.lock().unwrap().insert(context.index()));
            assert_eq!(seen.into_inner().unwrap().len(), threads);
        }
    }
}
