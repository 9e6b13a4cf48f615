//! The composition root: one [`App`] built from the configuration (store,
//! backends, runner, queue, recovery, routes), served on a listener it is
//! given until a shutdown future it is given resolves. `seesay serve` binds
//! `--bind` and waits for a signal; a test binds `127.0.0.1:0` and says when.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use axum::Router;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;

use super::{auth, listen, prometheus, retention, router, AppState, Shared};
use crate::config::{EagerArtifacts, ServeArgs};
use crate::pipeline::decode::DecodeLimits;
use crate::runner::budget::{self, MemoryBudget};
use crate::runner::coverage::ConfiguredCoverage;
use crate::runner::pool::{Job, Pool, PoolConfig, SessionJob};
use crate::runner::{CpuPool, Runner};
use crate::secret::Secret;
use crate::store::{Store, StoreConfig};

/// The service, ready to serve.
pub struct App {
    router: Router,
    stop: watch::Sender<bool>,
    dispatcher: JoinHandle<()>,
    header_read_timeout: Duration,
    max_connections: usize,
    shutdown_grace: Duration,
}

impl App {
    /// Opens the store, sets up the backends, recovers the runs a previous service left
    /// and starts the run pool. Nothing listens yet.
    pub async fn build(args: &ServeArgs) -> anyhow::Result<App> {
        let metrics = prometheus()?;
        let config = StoreConfig {
            database: args.database_url.as_ref().map(Secret::expose),
            blobs: args.blob_store.as_deref(),
            lease: args.run_lease,
        };
        let store = Store::open_with(&args.data_dir, config)
            .await
            .with_context(|| match config.database {
                None => format!("opening the data folder {}", args.data_dir.display()),
                Some(_) => "connecting to the database --database-url names".to_string(),
            })?;
        let cpu = match args.workers {
            Some(workers) => CpuPool::new(workers),
            None => CpuPool::per_core(),
        };
        let backends = crate::backends::build(&args.backends, &cpu).context("setting up the backends")?;
        let workers = cpu.workers();
        let runner = Runner::new(backends, cpu, args.backends.pad_prompt.clone());
        let runner = Arc::new(match &args.eager_artifacts {
            EagerArtifacts::All => runner,
            EagerArtifacts::Only(names) => runner.with_eager_pictures(names.clone()),
        });
        let limits = DecodeLimits {
            max_pixels: args.max_frame_pixels,
            max_batch_pixels: args.max_batch_pixels,
        };
        let budget = MemoryBudget::new(match args.memory_budget {
            Some(bytes) => bytes as u64,
            None => budget::default_total().unwrap_or(budget::MIN_DEFAULT_BYTES),
        });
        let (stop, shutdown) = watch::channel(false);
        let recovery = store.recover().await.context("recovering runs from the database")?;
        for id in &recovery.failed {
            tracing::warn!(run_id = %id, "failed: interrupted too often");
        }
        if recovery.orphans_removed > 0 {
            tracing::info!(
                folders = recovery.orphans_removed,
                "removed the batches of runs the last service stopped before storing"
            );
        }
        // Runs wait for upstreams without holding a CPU worker, so more runs than workers
        // may be under way; the queue capacity bounds them all.
        let run_slots = (workers * 4).max(4).min(args.queue_capacity.max(1));
        let (pool, dispatcher) = Pool::start(
            runner.clone(),
            // The store as the pool's journal, with the API's view of a run for the `result` event.
            Arc::new(store.journal(Arc::new(super::run_view::json))),
            PoolConfig {
                queue_capacity: args.queue_capacity,
                run_slots,
                limits,
                shutdown_grace: args.shutdown_grace,
                budget: Some(budget.clone()),
                sessions: Some(Arc::new(store.journal(Arc::new(super::run_view::json)))),
            },
            shutdown.clone(),
        );
        if !recovery.queued.is_empty() {
            tracing::info!(runs = recovery.queued.len(), "queued again after restart");
        }
        for queued in recovery.queued {
            let permit = pool.admission().reserve_recovered();
            pool.enqueue(
                permit,
                Job {
                    id: queued.id,
                    options: queued.options,
                    decoded: None,
                    session: queued.session.map(|batch| SessionJob {
                        batch,
                        at_ms: queued.created_at_ms,
                        received: None,
                    }),
                    claimed: false,
                },
            );
        }
        if store.is_shared() {
            if args.blob_store.is_none() {
                tracing::warn!(
                    data_dir = %args.data_dir.display(),
                    "the rows are shared (--database-url) and the batches are in --data-dir: every \
                     replica must use this same folder (a shared file system), or --blob-store"
                );
            }
            // Replicas on one database: runs any of them accepted run wherever a slot is free.
            let queue = Arc::new(store.journal(Arc::new(super::run_view::json)));
            pool.share(queue, args.run_lease, shutdown.clone());
        }
        if let Some(age) = args.retention {
            tokio::spawn(retention(store.clone(), age, shutdown.clone()));
        }
        let state = AppState(Arc::new(Shared {
            store,
            pool,
            runner,
            limits,
            body_read_timeout: args.body_read_timeout,
            max_body: args.max_body,
            decoding: tokio::sync::Semaphore::new(1),
            budget: budget.clone(),
            subscribers: Arc::new(tokio::sync::Semaphore::new(args.max_subscribers.max(1))),
            max_subscribers: args.max_subscribers.max(1),
            keys: auth::ApiKeys::parse(args.api_keys.as_ref().map(Secret::expose)),
            metrics,
            shutdown,
        }));
        tokio::spawn(super::sessions::close_idle(state.clone(), args.session_idle));
        super::relay::start(&state, state.shutdown.clone())
            .await
            .context("listening to the other replicas' events")?;
        let router = router(state.clone(), args.max_body, args.cors_origins.as_deref())?;
        tracing::info!(
            workers,
            run_slots,
            memory_budget_mib = budget.total() >> 20,
            queue_capacity = args.queue_capacity,
            api_keys = state.keys.count(),
            "seesay is set up"
        );
        for unseen in ConfiguredCoverage::of(&state.runner.backends).unseen {
            tracing::warn!("runs cannot see {unseen}");
        }
        Ok(App {
            router,
            stop,
            dispatcher,
            header_read_timeout: args.header_read_timeout,
            max_connections: args.max_connections,
            shutdown_grace: args.shutdown_grace,
        })
    }

    /// Serves on `listener` until `shutdown` resolves; then takes no new requests, lets
    /// running runs finish within `--shutdown-grace` and leaves the rest queued.
    pub async fn serve(self, listener: TcpListener, shutdown: impl Future<Output = ()>) -> anyhow::Result<()> {
        let address = listener.local_addr()?;
        tracing::info!(%address, "seesay is serving");
        let stop = self.stop;
        let signal = async move {
            shutdown.await;
            tracing::info!("shutting down: no new requests; running runs may finish");
            let _ = stop.send(true);
        };
        listen::serve(
            listener,
            self.router,
            listen::ConnectionLimits {
                header_read_timeout: self.header_read_timeout,
                max_connections: self.max_connections,
            },
            self.shutdown_grace,
            signal,
        )
        .await;
        // The dispatcher lets running runs finish within the grace and queues the rest again.
        match tokio::time::timeout(self.shutdown_grace + Duration::from_secs(5), self.dispatcher).await {
            Ok(_) => tracing::info!("stopped"),
            Err(_) => tracing::warn!("stopped before every run was put back; they are re-run at the next start"),
        }
        Ok(())
    }
}
