//! Independent work items (training runs, evaluation jobs) spread over worker threads, each
//! worker with its own rayon pool.
//!
//! The pipeline's units are independent and their bits do not depend on the thread count
//! (`agent_core::numerics` for training, `eval::run_grid_lockstep` for evaluation), so the only
//! question is how to use the cores. One shared pool serves them badly: a planner's networks
//! are small, and nested in one pool the items wait on each other's work (measured: BC beside
//! CQL made 120 updates/s, a quarter of its rate alone), and an evaluation job does not scale
//! with threads: its 24 episodes step in lockstep, and the last long ones run at a batch of one
//! or two (measured on 2 cores: BC's downtown job took 23.6 s on one thread and 14.0 s on two,
//! 1.68×). Here each worker owns a pool of `threads_per_worker` threads and takes the next item
//! from the list until none is left, so items run side by side without sharing a pool.

use anyhow::Result;

/// How many workers, and how many threads each, for `items` items on `threads` threads: one
/// worker per thread while there are enough items, else one worker per item with the threads
/// shared out (an evaluation job alone keeps every thread).
pub fn split(threads: usize, items: usize) -> (usize, usize) {
    let threads = threads.max(1);
    let workers = threads.min(items.max(1));
    (workers, (threads / workers).max(1))
}

/// Runs `work(i)` for every `i < count` on `workers` threads, each inside its own rayon pool of
/// `threads_per_worker` threads; returns the results in item order. After an item fails no
/// worker takes a new one (those running finish), and the error of the first failed item in
/// item order is returned; a panic in an item is an error.
pub fn run<T: Send>(
    count: usize,
    workers: usize,
    threads_per_worker: usize,
    work: &(dyn Fn(usize) -> Result<T> + Sync),
) -> Result<Vec<T>> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Mutex;
    let next = AtomicUsize::new(0);
    let results: Vec<Mutex<Option<Result<T>>>> = (0..count).map(|_| Mutex::new(None)).collect();
    std::thread::scope(|scope| -> Result<()> {
        let mut handles = Vec::new();
        for _ in 0..workers.clamp(1, count.max(1)) {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads_per_worker.max(1))
                .build()?;
            let (next, results) = (&next, &results);
            handles.push(scope.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                if i >= count {
                    break;
                }
                let r = pool.install(|| work(i));
                let failed = r.is_err();
                *results[i].lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
                if failed {
                    next.store(count, Ordering::SeqCst);
                    break;
                }
            }));
        }
        for h in handles {
            h.join()
                .map_err(|_| anyhow::anyhow!("a worker thread panicked"))?;
        }
        Ok(())
    })?;
    let mut out = Vec::with_capacity(count);
    let mut missing = None;
    for (i, r) in results.into_iter().enumerate() {
        match r.into_inner().unwrap_or_else(|e| e.into_inner()) {
            Some(Ok(t)) => out.push(t),
            Some(Err(e)) => return Err(e),
            None => {
                missing.get_or_insert(i);
            }
        }
    }
    match missing {
        Some(i) => anyhow::bail!("work item {i} did not run"),
        None => Ok(out),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_gives_each_worker_a_thread_until_items_run_short() {
        assert_eq!(split(2, 22), (2, 1));
        assert_eq!(split(8, 3), (3, 2));
        assert_eq!(split(2, 1), (1, 2));
        assert_eq!(split(0, 5), (1, 1));
        assert_eq!(split(4, 0), (1, 4));
    }

    #[test]
    fn results_come_back_in_item_order_in_pools_of_the_given_size() {
        let out = run(7, 3, 2, &|i| Ok((i * i, rayon::current_num_threads()))).unwrap();
        assert_eq!(
            out.iter().map(|r| r.0).collect::<Vec<_>>(),
            vec![0, 1, 4, 9, 16, 25, 36]
        );
        assert!(out.iter().all(|r| r.1 == 2), "{out:?}");
    }

    #[test]
    fn the_first_failed_item_s_error_is_returned_and_no_new_item_starts() {
        let started = std::sync::atomic::AtomicUsize::new(0);
        let err = run(50, 1, 1, &|i| {
            started.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            anyhow::ensure!(i != 3, "item {i} failed");
            Ok(i)
        })
        .unwrap_err();
        assert_eq!(err.to_string(), "item 3 failed");
        assert_eq!(started.load(std::sync::atomic::Ordering::SeqCst), 4);
    }

    #[test]
    fn a_panicking_item_is_an_error() {
        let r = run(2, 2, 1, &|i| {
            if i == 1 {
                panic!("boom");
            }
            Ok(i)
        });
        assert!(r.unwrap_err().to_string().contains("panicked"));
    }
}
