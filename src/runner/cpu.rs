use std::sync::Arc;

use tokio::sync::Semaphore;

/// The CPU workers: at most `workers` CPU stages run at once, each on a
/// blocking thread, so a run waiting on an upstream holds no worker. (The
/// PNG coding of a batch's many images spreads one stage over the cores.)
#[derive(Clone, Debug)]
pub struct CpuPool {
    permits: Arc<Semaphore>,
    workers: usize,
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
    /// A panic inside `work` comes back as `Err` with its message.
    pub async fn run<F, R>(&self, work: F) -> Result<R, String>
    where
        F: FnOnce() -> R + Send + 'static,
        R: Send + 'static,
    {
        let _permit = self
            .permits
            .acquire()
            .await
            .map_err(|_| "the CPU pool is closed".to_string())?;
        tokio::task::spawn_blocking(work).await.map_err(|e| {
            if e.is_panic() {
                format!("a CPU stage panicked: {}", panic_message(e.into_panic()))
            } else {
                "a CPU stage was cancelled".to_string()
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
