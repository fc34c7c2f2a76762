//! The one way the bindings release the GIL, which also builds rayon's global pool on first use.

use pyo3::prelude::*;
use std::sync::Once;

/// `py.detach(work)` (the GIL released while `work` runs), the first call building rayon's global pool
/// with [`build_rayon_pool`]: every call of the module that releases the GIL goes through here, so the
/// pool is built when the first one runs, as rayon would build it itself (reading `RAYON_NUM_THREADS`
/// then).
pub(crate) fn detach<T: Send>(py: Python<'_>, work: impl Send + FnOnce() -> T) -> T {
    static POOL: Once = Once::new();
    let from_main_thread = !POOL.is_completed() && is_main_thread(py);
    py.detach(|| {
        POOL.call_once(|| build_rayon_pool(from_main_thread));
        work()
    })
}

/// Whether the calling thread is the interpreter's main thread (`False` if that cannot be told).
fn is_main_thread(py: Python<'_>) -> bool {
    let main_and_current = py.import("threading").and_then(|threading| {
        Ok((threading.call_method0("main_thread")?, threading.call_method0("current_thread")?))
    });
    main_and_current.is_ok_and(|(main, current)| main.is(&current))
}

/// Builds rayon's global pool with the calling thread as its first worker, when the call comes from the
/// interpreter's main thread and the pool is to have two or more threads: a parallel call from that
/// thread then starts working at once, where it used to hand its work to a pool thread and sleep until
/// that thread had woken up (40–160 µs a call on the VMs measured, whenever the pool had gone idle).
/// Otherwise rayon builds its pool itself on its first use, as before. Calls from other threads are
/// served by the pool's own threads (one fewer than the pool counts). The main thread only, because the
/// slot is its for good: a short-lived thread would leave the pool a worker short. Not with one thread:
/// its only worker would be a thread that runs Python between calls, and a call from another thread
/// would wait for it. A process forked after the pool is built still runs calls from this thread
/// (alone), and, as before, a call from another thread there would wait for workers the fork left
/// behind.
fn build_rayon_pool(from_main_thread: bool) {
    // The variables rayon reads, in its order, else the CPU count.
    let configured = ["RAYON_NUM_THREADS", "RAYON_RS_NUM_CPUS"]
        .into_iter()
        .find_map(|name| std::env::var(name).ok()?.parse::<usize>().ok().filter(|&n| n > 0));
    let threads = configured.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from));
    if from_main_thread && threads >= 2 {
        // An error means that the pool exists already (another extension built it): it stays as it is.
        let _ = rayon::ThreadPoolBuilder::new().num_threads(threads).use_current_thread().build_global();
    }
}
