use std::sync::Arc;

use thiserror::Error;
use tokio::sync::Semaphore;

/// The CPU workers: at most `workers` CPU stages run at once, each on a
/// blocking thread, so a run waiting on an upstream holds no worker. (The
/// PNG coding of a batch's many images spreads one stage over the cores.)
#[derive(Clone, Debug)]
pub struct CpuPool {
    permits: Arc<Semaphore>,
    workers: usize,
}

/// Why CPU work gave no answer.
#[derive(Debug, Error)]
pub enum CpuError {
    #[error("a CPU stage panicked: {0}")]
    Panicked(String),
    #[error("the CPU pool is closed")]
    Closed,
}

impl CpuPool {
    pub fn new(workers: usize) -> Self {
        let workers = workers.max(1);
        Self {
            permits: Arc::new(Semaphore::new(workers)),
            workers,
        }
    }

    /// One worker per core.
    pub fn per_core() -> Self {
        Self::new(std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
    }

    pub fn workers(&self) -> usize {
        self.workers
    }

    /// Runs `work` on a blocking thread once a worker is free.
    ///
    /// The worker is held by the work itself, not by the caller: a blocking
    /// thread cannot be stopped, so when the caller is dropped (a canceled
    /// run, a client gone) the worker stays taken until `work` has returned,
    /// and `--workers` bounds the CPU in use, not only the callers waiting.
    pub async fn run<F, R>(&self, work: F) -> Result<R, CpuError>
    where
        F: FnOnce() -> R + Send + 'static,
        R: Send + 'static,
    {
        let permit = self
            .permits
            .clone()
            .acquire_owned()
            .await
            .map_err(|_| CpuError::Closed)?;
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            work()
        })
        .await
        .map_err(|e| {
            if e.is_panic() {
                CpuError::Panicked(panic_message(e.into_panic()))
            } else {
                CpuError::Closed
            }
        })
    }
}

/// The text a panic carried (`panic!` with a message gives a `String` or a `&str`).
pub(crate) fn panic_message(panic: Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "unknown panic".into())
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::Duration;

    use super::*;

    #[tokio::test]
    async fn work_whose_caller_left_still_holds_its_worker() {
        let pool = CpuPool::new(1);
        let busy = Arc::new(AtomicBool::new(false));
        let (started_tx, started_rx) = tokio::sync::oneshot::channel();
        let first = {
            let (pool, busy) = (pool.clone(), busy.clone());
            tokio::spawn(async move {
                pool.run(move || {
                    busy.store(true, Ordering::SeqCst);
                    let _ = started_tx.send(());
                    std::thread::sleep(Duration::from_millis(300));
                    busy.store(false, Ordering::SeqCst);
                })
                .await
            })
        };
        started_rx.await.unwrap();
        first.abort();
        let overlapped = pool.run(move || busy.load(Ordering::SeqCst)).await.unwrap();
        assert!(
            !overlapped,
            "the second stage ran while the first still held the only worker"
        );
    }

    #[tokio::test]
    async fn a_panic_comes_back_as_an_error_with_its_message() {
        let error = CpuPool::new(1).run(|| panic!("broken maths")).await.unwrap_err();
        assert!(
            matches!(&error, CpuError::Panicked(text) if text == "broken maths"),
            "{error}"
        );
    }
}
