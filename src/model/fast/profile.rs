//! Wall time of the fast operations, by kind and shape, while a profile is on (`bench net
//! --op-times`): where a training step's time goes, and, run at one and at two threads, which
//! operations the second thread speeds up and which it does not.
//!
//! Off (always, outside that benchmark), an operation pays one relaxed load of a flag. On, each
//! timed operation takes a clock reading before and after and adds the difference to a shared
//! table; the operations run one after another on the thread that runs the step (their own
//! parallel loops inside them), so the times add up to the step's time spent in them.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use serde::Serialize;

static ON: AtomicBool = AtomicBool::new(false);
static TOTALS: Mutex<BTreeMap<String, OpTime>> = Mutex::new(BTreeMap::new());

/// The summed wall time of one kind of operation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct OpTime {
    pub seconds: f64,
    pub calls: u64,
}

/// Starts (or stops) recording; starting clears what was recorded before.
pub fn record(on: bool) {
    if on {
        totals().clear();
    }
    ON.store(on, Ordering::Relaxed);
}

/// What was recorded since [`record`] started it, by operation name.
pub fn recorded() -> BTreeMap<String, OpTime> {
    totals().clone()
}

/// `run()`, its wall time added to `name()`'s while recording.
#[inline]
pub fn timed<R>(name: impl FnOnce() -> String, run: impl FnOnce() -> R) -> R {
    if !ON.load(Ordering::Relaxed) {
        return run();
    }
    let started = Instant::now();
    let result = run();
    let seconds = started.elapsed().as_secs_f64();
    let mut totals = totals();
    let entry = totals.entry(name()).or_default();
    entry.seconds += seconds;
    entry.calls += 1;
    result
}

/// The table, whose totals stay valid even if a thread panicked while holding it.
fn totals() -> std::sync::MutexGuard<'static, BTreeMap<String, OpTime>> {
    TOTALS.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A shape as "b x c x h x w".
pub(crate) fn shape(dims: &[usize]) -> String {
    dims.iter().map(usize::to_string).collect::<Vec<_>>().join("x")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Off, nothing is recorded; on, each name gets its calls and a time.
    #[test]
    fn records_only_while_on() {
        // One test owns the global table (no other test turns it on).
        record(false);
        timed(|| "before".to_string(), || ());
        record(true);
        for _ in 0..3 {
            timed(|| "conv".to_string(), || std::hint::black_box(1 + 1));
        }
        timed(|| "add".to_string(), || ());
        record(false);
        timed(|| "after".to_string(), || ());
        let table = recorded();
        assert_eq!(table.keys().collect::<Vec<_>>(), ["add", "conv"]);
        assert_eq!((table["conv"].calls, table["add"].calls), (3, 1));
        assert!(table["conv"].seconds >= 0.0);
    }
}
