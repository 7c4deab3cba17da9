//! Work split over the machine's cores, deterministically: every item is computed on its
//! own and the results come back in item order, so nothing depends on the number of
//! threads. Reductions that need an order (sums) are done by the caller, in that order.
//!
//! The items go out in blocks, and each thread takes the next block when it finishes one:
//! on a machine shared with other work a thread that is descheduled for a while holds up
//! only its own block, not a fixed half of the work.

use std::ops::Range;
use std::sync::Mutex;

/// Threads for a loop of about `work` multiply-adds: one below a few million (spawning a
/// thread costs tens of microseconds), else every core the machine offers, at most 8.
pub(crate) fn threads_for(work: usize) -> usize {
    if work < 4_000_000 {
        return 1;
    }
    cores().min(8)
}

/// The cores this process may use, asked once: the standard library reads the cgroup
/// files on every call, and a calibration asks a dozen times.
pub(crate) fn cores() -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *CORES.get_or_init(|| {
        std::thread::available_parallelism()
            .map(|c| c.get())
            .unwrap_or(1)
    })
}

/// The contiguous share of `count` items of thread `t` out of `threads`.
pub(crate) fn share(count: usize, t: usize, threads: usize) -> Range<usize> {
    (count * t / threads)..(count * (t + 1) / threads)
}

/// Blocks per thread: enough that a late thread's blocks are taken over by the others,
/// few enough that taking one costs nothing next to its work.
const BLOCKS_PER_THREAD: usize = 8;

/// `work(state, block)` for every block, on as many threads as there are `states` (each
/// thread works with its own), each thread taking the next block as it finishes one.
pub(crate) fn run_blocks<S: Send, B: Send>(
    states: &mut [S],
    blocks: Vec<B>,
    work: impl Fn(&mut S, B) + Sync,
) {
    let threads = states.len().min(blocks.len());
    if threads <= 1 {
        if let Some(state) = states.first_mut() {
            for b in blocks {
                work(state, b);
            }
        }
        return;
    }
    let queue = Mutex::new(blocks.into_iter());
    // A worker that panicked leaves the queue poisoned; the scope raises its panic anyway.
    let next = || queue.lock().unwrap_or_else(|p| p.into_inner()).next();
    let worker = |state: &mut S| {
        while let Some(b) = next() {
            work(state, b);
        }
    };
    std::thread::scope(|scope| {
        let (first, others) = states[..threads].split_first_mut().expect("two or more");
        for state in others {
            let worker = &worker;
            scope.spawn(move || worker(state));
        }
        worker(first);
    });
}

/// `count` items split into blocks for `threads` threads.
fn blocks(count: usize, threads: usize) -> Vec<Range<usize>> {
    let parts = if threads <= 1 {
        1
    } else {
        (threads * BLOCKS_PER_THREAD).min(count.max(1))
    };
    (0..parts).map(|b| share(count, b, parts)).collect()
}

/// `f(j)` for every `j < count`, in order; `work` is about the multiply-adds of one item.
pub(crate) fn map<T: Send>(count: usize, work: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let threads = threads_for(count.saturating_mul(work)).min(count.max(1));
    if threads <= 1 {
        return (0..count).map(f).collect();
    }
    let ranges = blocks(count, threads);
    let mut parts: Vec<Vec<T>> = ranges.iter().map(|_| Vec::new()).collect();
    let jobs: Vec<_> = ranges.into_iter().zip(parts.iter_mut()).collect();
    run_blocks(&mut vec![(); threads], jobs, |_, (range, out)| {
        *out = range.map(&f).collect();
    });
    parts.into_iter().flatten().collect()
}

/// Fill `out` in runs of `per_item` slots, run `j` by `f(j, run)`, for every item; the
/// error of the first item that fails, if any (the lowest `j`, whatever the threads).
pub(crate) fn fill<T: Send, E: Send>(
    out: &mut [T],
    per_item: usize,
    work: usize,
    f: impl Fn(usize, &mut [T]) -> Result<(), E> + Sync,
) -> Result<(), E> {
    let per_item = per_item.max(1);
    let count = out.len() / per_item;
    let threads = threads_for(count.saturating_mul(work)).min(count.max(1));
    let run = |range: Range<usize>, slots: &mut [T]| -> Result<(), E> {
        for (j, slot) in range.zip(slots.chunks_mut(per_item)) {
            f(j, slot)?;
        }
        Ok(())
    };
    if threads <= 1 {
        return run(0..count, out);
    }
    // Each block stops at its own first failure; the lowest failing block holds the
    // lowest failing item.
    let ranges = blocks(count, threads);
    let mut results: Vec<Result<(), E>> = ranges.iter().map(|_| Ok(())).collect();
    let mut rest = out;
    let mut jobs = Vec::with_capacity(ranges.len());
    for (range, result) in ranges.into_iter().zip(results.iter_mut()) {
        let (mine, tail) = rest.split_at_mut(range.len() * per_item);
        rest = tail;
        jobs.push((range, mine, result));
    }
    run_blocks(&mut vec![(); threads], jobs, |_, (range, slots, result)| {
        *result = run(range, slots);
    });
    results.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_block_runs_once_and_the_results_keep_their_order() {
        let order = map(10_000, 1_000, |j| j * 3);
        assert_eq!(order, (0..10_000).map(|j| j * 3).collect::<Vec<_>>());
        let mut slots = vec![0usize; 3 * 5_000];
        let done: Result<(), ()> = fill(&mut slots, 3, 1_000, |j, out| {
            out.fill(j);
            Ok(())
        });
        assert_eq!(done, Ok(()));
        for (j, run) in slots.chunks(3).enumerate() {
            assert_eq!(run, [j, j, j]);
        }
    }

    #[test]
    fn the_first_failing_item_is_reported_whatever_the_threads() {
        let mut slots = vec![0u8; 20_000];
        let failed = fill(&mut slots, 1, 1_000, |j, _| {
            if j % 7_000 == 6_999 { Err(j) } else { Ok(()) }
        });
        assert_eq!(failed, Err(6_999));
    }
}
