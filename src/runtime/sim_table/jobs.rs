//! The work queue of `--jobs N`: up to N stage chains at once, each on a scoped thread, in a
//! fixed order of preference, a chain after the one it needs, and no new chain after a failure.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};

use anyhow::{anyhow, Error, Result};

/// The error of a chain that did not start its next stage because another chain had failed.
#[derive(Debug)]
pub(super) struct Stopped;

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("stopped after its current stage: another stage chain failed")
    }
}

impl std::error::Error for Stopped {}

pub(super) fn is_stopped(e: &Error) -> bool {
    e.downcast_ref::<Stopped>().is_some()
}

fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic".into())
}

/// Runs the jobs `0..after.len()`, at most `slots` at once, each on its own scoped thread.
/// Job `i` may start once the earlier job `after[i]` (if any) succeeded, and `work` gets that
/// job's result; of the jobs that may start, the lowest index starts first, so with one slot
/// they run one after the other in index order. When a job fails (any error but [`Stopped`];
/// a panic counts as an error), `stop` is set at once, for the running jobs to see between
/// their steps, and no further job starts; the queue returns when the running ones have ended.
/// `report` sees every job's result on the calling thread as it comes, with the number of jobs
/// still running. Returns the jobs that failed, in job order (not those that only
/// [`Stopped`]).
pub(super) fn run_queue<R, W, F>(
    slots: usize,
    after: &[Option<usize>],
    stop: &AtomicBool,
    work: W,
    mut report: F,
) -> Vec<(usize, Error)>
where
    R: Send + Sync,
    W: Fn(usize, Option<&R>) -> Result<R> + Sync,
    F: FnMut(usize, Result<&R, &Error>, usize),
{
    let n = after.len();
    assert!(
        after
            .iter()
            .enumerate()
            .all(|(i, a)| a.is_none_or(|a| a < i)),
        "a job may only wait for an earlier one"
    );
    let slots = slots.max(1);
    let mut results: Vec<Option<Arc<R>>> = (0..n).map(|_| None).collect();
    let mut failures = Vec::new();
    let mut started = vec![false; n];
    // only this thread decides what starts, so what starts does not depend on the timing of
    // the workers' failures (each job runs its first step once started)
    let mut stopping = false;
    let mut running = 0usize;
    let (tx, rx) = mpsc::channel::<(usize, Result<R>)>();
    let work = &work;
    std::thread::scope(|s| loop {
        if !stopping {
            for i in 0..n {
                if running == slots {
                    break;
                }
                if started[i] {
                    continue;
                }
                let dep = match after[i] {
                    None => None,
                    Some(d) => match &results[d] {
                        Some(r) => Some(Arc::clone(r)),
                        None => continue,
                    },
                };
                started[i] = true;
                running += 1;
                let tx = tx.clone();
                s.spawn(move || {
                    let res = catch_unwind(AssertUnwindSafe(|| work(i, dep.as_deref())))
                        .unwrap_or_else(|p| Err(anyhow!("the job panicked: {}", panic_text(&*p))));
                    if res.as_ref().is_err_and(|e| !is_stopped(e)) {
                        stop.store(true, Ordering::SeqCst);
                    }
                    // the receiver lives until every job has reported
                    let _ = tx.send((i, res));
                });
            }
        }
        if running == 0 {
            break;
        }
        let (i, res) = rx.recv().expect("a running job reports before it ends");
        running -= 1;
        match res {
            Ok(r) => {
                let r = Arc::new(r);
                report(i, Ok(&r), running);
                results[i] = Some(r);
            }
            Err(e) => {
                stopping = true;
                report(i, Err(&e), running);
                if !is_stopped(&e) {
                    failures.push((i, e));
                }
            }
        }
    });
    debug_assert!(stopping || started.iter().all(|s| *s));
    failures.sort_by_key(|f| f.0);
    failures
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;
    use std::sync::Mutex;
    use std::time::Duration;

    /// Two "tasks" (0 and 3) with two "cells" each, as the table orders them.
    const AFTER: [Option<usize>; 6] = [None, Some(0), Some(0), None, Some(3), Some(3)];

    #[test]
    fn one_slot_runs_the_jobs_in_order() {
        let stop = AtomicBool::new(false);
        let log = Mutex::new(Vec::new());
        let mut reported = Vec::new();
        let q = run_queue(
            1,
            &AFTER,
            &stop,
            |i, dep: Option<&usize>| {
                log.lock().unwrap().push(i);
                Ok(10 * i + dep.copied().unwrap_or(0))
            },
            |i, r, running| {
                assert_eq!(running, 0);
                reported.push((i, *r.unwrap()));
            },
        );
        assert_eq!(*log.lock().unwrap(), [0, 1, 2, 3, 4, 5]);
        assert_eq!(
            reported,
            [(0, 0), (1, 10), (2, 20), (3, 30), (4, 70), (5, 80)]
        );
        assert!(q.is_empty());
    }

    #[test]
    fn two_slots_overlap_and_keep_the_dependencies() {
        let stop = AtomicBool::new(false);
        let (now, most) = (AtomicUsize::new(0), AtomicUsize::new(0));
        let finished = Mutex::new(Vec::new());
        let q = run_queue(
            2,
            &AFTER,
            &stop,
            |i, dep: Option<&usize>| {
                if let Some(d) = AFTER[i] {
                    assert!(finished.lock().unwrap().contains(&d), "{i} before {d}");
                    assert_eq!(dep, Some(&d));
                }
                let k = now.fetch_add(1, Ordering::SeqCst) + 1;
                most.fetch_max(k, Ordering::SeqCst);
                std::thread::sleep(Duration::from_millis(60));
                now.fetch_sub(1, Ordering::SeqCst);
                finished.lock().unwrap().push(i);
                Ok(i)
            },
            |_, r, _| assert!(r.is_ok()),
        );
        assert_eq!(most.load(Ordering::SeqCst), 2);
        assert_eq!(finished.lock().unwrap().len(), 6);
        assert!(q.is_empty());
    }

    #[test]
    fn a_failure_starts_nothing_new_and_lets_the_running_end() {
        let stop = AtomicBool::new(false);
        let ran = Mutex::new(Vec::new());
        let mut reports = Vec::new();
        // 1 and 2 run together; 1 fails at once, 2 sees `stop` after its step and stops
        let q = run_queue(
            2,
            &AFTER[..3],
            &stop,
            |i, _: Option<&()>| {
                ran.lock().unwrap().push(i);
                match i {
                    1 => anyhow::bail!("job 1 broke"),
                    2 => {
                        while !stop.load(Ordering::SeqCst) {
                            std::thread::sleep(Duration::from_millis(5));
                        }
                        // (job 1 sets `stop` just before it reports)
                        std::thread::sleep(Duration::from_millis(100));
                        Err(Stopped.into())
                    }
                    _ => Ok(()),
                }
            },
            |i, r, running| reports.push((i, r.is_ok(), running)),
        );
        let mut ran = ran.into_inner().unwrap();
        ran.sort();
        assert_eq!(ran, [0, 1, 2]);
        assert_eq!(reports, [(0, true, 0), (1, false, 1), (2, false, 0)]);
        assert_eq!(q.len(), 1);
        assert_eq!(q[0].0, 1);
        assert_eq!(q[0].1.to_string(), "job 1 broke");
        assert!(stop.load(Ordering::SeqCst));

        // with one slot nothing after the failure starts; a panic is a failure
        let stop = AtomicBool::new(false);
        let ran = Mutex::new(Vec::new());
        let q = run_queue(
            1,
            &AFTER,
            &stop,
            |i, _: Option<&()>| {
                ran.lock().unwrap().push(i);
                if i == 2 {
                    panic!("cell 2 panicked");
                }
                Ok(())
            },
            |_, _, _| {},
        );
        assert_eq!(*ran.lock().unwrap(), [0, 1, 2]);
        assert_eq!(q.len(), 1);
        assert!(q[0].1.to_string().contains("cell 2 panicked"), "{}", q[0].1);
    }
}
