//! The store: runs, their events and their stored pictures, and the drop sessions
//! whose batches are runs (their decision is written in each batch's commit). The rows are in
//! SQLite or Postgres (`database/`), the bytes behind a small blob interface (`blobs.rs`:
//! the data folder; `objects.rs`: an object store), and the types both speak are plain
//! data (`model.rs`); [`Store`] puts them together for the rest of the service.
//!
//! Layout of `--data-dir`:
//! - `seesay.db` (WAL mode, `synchronous = FULL`: a run answered 202 survives
//!   a power cut, not only a crash of the process), holding the runs, their
//!   labels and their events, and the sessions with their labels; with
//!   `--database-url` these rows are in Postgres instead (committed there before 202).
//! - `runs/<id>/inputs/{frame,depth}-<position>` and `mask-0`: the posted images
//!   a run of the batch's method may read (every frame for a VLM, the few motion
//!   compares, else the decision frame; their depth maps; the hazard mask), byte
//!   for byte, written and synced before the run's row is inserted, so a stored
//!   run always has its batch. Files, not BLOBs: a 10 MiB batch through SQLite was
//!   copied four times and written twice (WAL, then checkpoint), and the
//!   checkpoint landed on an unlucky request's commit (`seesay-load`: 202 p99
//!   112 ms before, see docs/performance.md). The `run_inputs` table of migration 0001 held
//!   them before; [`Store::open`] moves whatever an older folder left there.
//! - `runs/<id>/<artifact>.png`: the pictures of a finished run, each written
//!   to a temporary file, synced and renamed into place: those drawn at the
//!   run's end (the masks, and any the service draws eagerly) before the run's
//!   row says it succeeded, the others when they are first fetched.
//! - `runs/<id>/pictures.json` (and `initial_unsafe.png` when the initial
//!   hazards differ from the final ones): what those others are drawn from,
//!   with the decision frame and its depth map as posted.
//!
//! After a run ends its context frames are dropped; the decision frame (and
//! its depth map) and every picture stay until the run is deleted. A folder
//! left without a row (the service stopped between writing a batch and
//! storing its run) is removed at the next start.

mod blobs;
mod database;
mod model;
mod objects;

use std::collections::BTreeMap;
use std::future::Future;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use bytes::Bytes;
use uuid::Uuid;

use crate::domain::SentEvent;
use crate::pipeline::decode::EncodedBatch;
use crate::pipeline::decode::{decode_mask, DecodeLimits};
use crate::pipeline::result::ArtifactRef;
use crate::runner::pool::{Claim, Job, JournalError, RunJournal, RunOutcome, SessionJob, SharedQueue, Stored};
use crate::runner::sessions::{RecentBatch, SessionJournal, SessionWrite, StoredSession};
use crate::runner::stages::pictures::{PictureRecipe, INITIAL_MASK_FILE, RECIPE_FILE};
use blobs::{BlobStore, LocalBlobs};
use database::{Database, Ending, Finished};
pub use database::{ReplicaMessages, DEFAULT_LEASE, MAX_REPLICA_MESSAGE};
use model::artifact_url;
pub use model::{
    artifact_name, DecidedBatch, FrameInfo, NewRun, NewSession, QueuedRun, Recovery, RunFilter, RunPage, RunRecord,
    SessionFilter, SessionPage, SessionRecord, StoreError, ARTIFACT_NAMES,
};
use objects::ObjectBlobs;

/// The blob prefix of every run's files, and the folder of them in `--data-dir`.
const RUNS: &str = "runs";

/// The prefix of run `id`'s blobs. The id is a parsed UUID: nothing from the client reaches a key.
fn run_prefix(id: Uuid) -> String {
    format!("{RUNS}/{id}")
}

/// The prefix of run `id`'s posted images.
fn inputs_prefix(id: Uuid) -> String {
    format!("{RUNS}/{id}/inputs")
}

/// The name of the input image of `kind` ("frame" or "depth") at `position` (from 0).
fn input_name(kind: &str, position: usize) -> String {
    format!("{kind}-{position}")
}

/// Reads back a name of [`input_name`].
fn parse_input_name(name: &str) -> Option<(&str, usize)> {
    let (kind, position) = name.split_once('-')?;
    matches!(kind, "frame" | "depth" | "mask").then_some(())?;
    Some((kind, position.parse().ok()?))
}

/// The name of a run's picture `artifact`.
fn picture_name(artifact: &str) -> String {
    format!("{artifact}.png")
}

/// Where a store keeps what is not in its data folder (the rows in Postgres,
/// `postgres://...`; the files in an object store, `s3://bucket/prefix`), and how long a
/// claim on a running run holds unless renewed.
#[derive(Debug, Clone, Copy)]
pub struct StoreConfig<'a> {
    pub database: Option<&'a str>,
    pub blobs: Option<&'a str>,
    pub lease: Duration,
}

impl Default for StoreConfig<'_> {
    fn default() -> Self {
        StoreConfig {
            database: None,
            blobs: None,
            lease: DEFAULT_LEASE,
        }
    }
}

/// How old a batch's folder without a run must be before a replica sharing the rows
/// removes it: another replica may be between writing a batch and storing its run.
const SHARED_ORPHAN_AGE: Duration = Duration::from_secs(600);

/// The runs' rows and their files, as the rest of the service uses them.
#[derive(Clone)]
pub struct Store {
    database: Database,
    blobs: Arc<dyn BlobStore>,
}

impl Store {
    /// Opens (creating if needed) the database in `data_dir` and applies the migrations;
    /// the files live in the same folder.
    pub async fn open(data_dir: &Path) -> Result<Store, StoreError> {
        Store::open_with(data_dir, StoreConfig::default()).await
    }

    /// [`Store::open`] with the rows in the Postgres database and the blobs in the object
    /// store that `config` names, each instead of the data folder.
    pub async fn open_with(data_dir: &Path, config: StoreConfig<'_>) -> Result<Store, StoreError> {
        // `runs/` exists from the first start on, empty or not (the layout above).
        tokio::fs::create_dir_all(data_dir.join(RUNS)).await?;
        let blobs: Arc<dyn BlobStore> = match config.blobs {
            None => Arc::new(LocalBlobs::new(data_dir)),
            Some(url) => Arc::new(ObjectBlobs::open(url).map_err(StoreError::BlobStore)?),
        };
        let database = match config.database {
            None => Database::open_sqlite(&data_dir.join("seesay.db")).await?,
            Some(url) => Database::connect_postgres(url).await?,
        }
        .with_lease(config.lease);
        let store = Store { database, blobs };
        store.move_inputs_out_of_the_database().await?;
        Ok(store)
    }

    /// Data folders written before the inputs became files hold them in `run_inputs`:
    /// moves them out, a run at a time, so an upgrade loses no batch.
    async fn move_inputs_out_of_the_database(&self) -> Result<(), StoreError> {
        for id in self.database.runs_with_inputs_inside().await? {
            let files = self
                .database
                .inputs_inside(id)
                .await?
                .into_iter()
                .map(|(kind, position, bytes)| (input_name(&kind, position), bytes))
                .collect();
            self.blobs.put_all(&inputs_prefix(id), files).await?;
            self.database.drop_inputs_inside(id).await?;
        }
        Ok(())
    }

    /// Checks the database answers.
    pub async fn ping(&self) -> Result<(), StoreError> {
        self.database.ping().await
    }

    /// True when other replicas share the rows (Postgres).
    pub fn is_shared(&self) -> bool {
        self.database.is_shared()
    }

    /// Runs accepted and not finished, by every replica.
    pub async fn unfinished_runs(&self) -> Result<u64, StoreError> {
        self.database.unfinished_runs().await
    }

    /// This service's name among the replicas (new at every start).
    pub fn replica(&self) -> &str {
        self.database.owner()
    }

    /// Sends `messages` (each at most [`MAX_REPLICA_MESSAGE`] bytes), in order, to every replica.
    pub async fn notify_replicas(&self, messages: &[String]) -> Result<(), StoreError> {
        self.database.notify_replicas(messages).await
    }

    /// The messages replicas send from now on; None when there are none (SQLite).
    pub async fn replica_messages(&self) -> Result<Option<ReplicaMessages>, StoreError> {
        self.database.replica_messages().await
    }

    /// Runs `job` unless another replica is running the job of that name; answers its
    /// answer, or None when it was another's turn.
    pub async fn exclusively<T>(&self, name: &str, job: impl Future<Output = T>) -> Result<Option<T>, StoreError> {
        let Some(lock) = self.database.job_lock(name).await? else {
            return Ok(None);
        };
        let answer = job.await;
        lock.release().await;
        Ok(Some(answer))
    }

    /// Writes the images of a batch its run may read exactly as posted, each synced, into
    /// the folder of run `id`: the last `kept_frames` frames with their depth maps, and
    /// the hazard mask. The frames before them no run of its method reads (see
    /// `Plan::stored_frames`); a re-run reads the kept ones as its batch. Its run is
    /// stored after this ([`Store::insert_run`]); until then nothing lists it.
    pub async fn write_inputs(&self, id: Uuid, batch: &EncodedBatch, kept_frames: usize) -> Result<(), StoreError> {
        let first = batch.frames.len().saturating_sub(kept_frames);
        let mask = batch
            .hazard_mask
            .iter()
            .map(|bytes| (input_name("mask", 0), bytes.clone()));
        let files = [("frame", &batch.frames), ("depth", &batch.depth)]
            .into_iter()
            .flat_map(|(kind, images)| {
                images
                    .iter()
                    .enumerate()
                    .skip(first)
                    .map(move |(position, bytes)| (input_name(kind, position), bytes.clone()))
            })
            .chain(mask)
            .collect();
        Ok(self.blobs.put_all(&inputs_prefix(id), files).await?)
    }

    /// Removes what [`Store::write_inputs`] wrote for a batch that was then refused.
    pub async fn discard_inputs(&self, id: Uuid) -> Result<(), StoreError> {
        Ok(self.blobs.remove_prefix(&run_prefix(id)).await?)
    }

    /// Stores a new queued run whose batch [`Store::write_inputs`] wrote.
    pub async fn insert_run(&self, new: NewRun<'_>) -> Result<RunRecord, StoreError> {
        self.database.insert_run(new).await
    }

    /// The run with this id.
    pub async fn get_run(&self, id: Uuid) -> Result<Option<RunRecord>, StoreError> {
        self.database.get_run(id).await
    }

    /// A page of runs, newest first.
    pub async fn list_runs(&self, filter: &RunFilter) -> Result<RunPage, StoreError> {
        self.database.list_runs(filter).await
    }

    /// Deletes a run and everything stored for it; false when there was none.
    pub async fn delete_run(&self, id: Uuid) -> Result<bool, StoreError> {
        // The row first: once it is gone the run can neither be read nor recovered, and
        // files left by a failure below are removed as an orphan folder at the next start.
        let deleted = self.database.delete_run(id).await?;
        if let Err(error) = self.blobs.remove_prefix(&run_prefix(id)).await {
            tracing::warn!(run_id = %id, %error, "could not remove a deleted run's files; removed at the next start");
        }
        Ok(deleted)
    }

    /// The stored events of a run's last attempt (without the final one), in order.
    pub async fn events(&self, id: Uuid) -> Result<Vec<SentEvent>, StoreError> {
        self.database.events(id).await
    }

    /// The bytes of a stored picture, when it was drawn.
    pub async fn artifact(&self, id: Uuid, name: &'static str) -> Result<Option<Bytes>, StoreError> {
        let key = format!("{}/{}", run_prefix(id), picture_name(name));
        Ok(self.blobs.get(&key).await?)
    }

    /// Keeps a picture drawn after the run ended, for the next fetch.
    pub async fn put_artifact(&self, id: Uuid, name: &'static str, png: Bytes) -> Result<(), StoreError> {
        Ok(self
            .blobs
            .put_all(&run_prefix(id), vec![(picture_name(name), png)])
            .await?)
    }

    /// What picture `name` of the finished run `id` with `frame_count` frames is drawn
    /// from: its recipe, the final (and initial) hazards, and its decision frame (and,
    /// for the depth pictures, depth map) as posted. None when the run stored no recipe
    /// (it drew every picture at its end).
    pub async fn picture_ingredients(
        &self,
        id: Uuid,
        frame_count: usize,
        name: &str,
    ) -> Result<Option<Ingredients>, StoreError> {
        let prefix = run_prefix(id);
        let Some(recipe) = self.blobs.get(&format!("{prefix}/{RECIPE_FILE}")).await? else {
            return Ok(None);
        };
        let recipe: PictureRecipe = serde_json::from_slice(&recipe)?;
        let mut masks = BTreeMap::new();
        for file in [picture_name("safety_map"), INITIAL_MASK_FILE.to_string()] {
            if let Some(png) = self.blobs.get(&format!("{prefix}/{file}")).await? {
                masks.insert(file, png.to_vec());
            }
        }
        let decision = frame_count.saturating_sub(1);
        let input = |kind: &str| format!("{}/{}", inputs_prefix(id), input_name(kind, decision));
        let Some(frame) = self.blobs.get(&input("frame")).await? else {
            return Ok(None);
        };
        let depth = match name {
            "depth" | "height_map" => self.blobs.get(&input("depth")).await?,
            _ => None,
        };
        Ok(Some(Ingredients {
            recipe,
            frame,
            depth,
            masks,
        }))
    }

    /// At start: queued runs stay queued, interrupted runs are queued again, a run
    /// interrupted for the third time fails, and batches without a run go (shared: the
    /// runs whose lease expired, and batches without a run older than ten minutes, by
    /// one replica at a time).
    pub async fn recover(&self) -> Result<Recovery, StoreError> {
        let mut recovery = self.database.recover().await?;
        let removed = self
            .exclusively("remove orphan folders", self.remove_orphan_folders())
            .await?;
        recovery.orphans_removed = removed.transpose()?.unwrap_or(0);
        Ok(recovery)
    }

    /// Removes the folders of runs that have no row: batches written by a service that
    /// stopped before it stored their run (or refused and not yet cleaned).
    async fn remove_orphan_folders(&self) -> Result<usize, StoreError> {
        let stored = self.database.run_ids().await?;
        let old_enough = |id: Uuid| {
            if !self.is_shared() {
                return true;
            }
            // Run ids are UUIDv7: they tell when the batch came.
            let Some(made) = id.get_timestamp().map(|t| t.to_unix()) else {
                return true;
            };
            let made = std::time::UNIX_EPOCH + Duration::new(made.0, made.1);
            made.elapsed().is_ok_and(|age| age >= SHARED_ORPHAN_AGE)
        };
        let mut removed = 0;
        for name in self.blobs.list(RUNS).await? {
            // Only folders named by a run id are ours to judge.
            if Uuid::parse_str(&name).is_ok_and(old_enough) && !stored.contains(&name) {
                self.blobs.remove_prefix(&format!("{RUNS}/{name}")).await?;
                removed += 1;
            }
        }
        Ok(removed)
    }

    /// Stores a new active session.
    pub async fn insert_session(&self, new: NewSession<'_>) -> Result<SessionRecord, StoreError> {
        self.database.insert_session(new).await
    }

    /// The session with this id.
    pub async fn get_session(&self, id: Uuid) -> Result<Option<SessionRecord>, StoreError> {
        self.database.get_session(id).await
    }

    /// A page of sessions, newest first.
    pub async fn list_sessions(&self, filter: &SessionFilter) -> Result<SessionPage, StoreError> {
        self.database.list_sessions(filter).await
    }

    /// Closes an active session (it takes no more batches); false when it was not active.
    pub async fn close_session(&self, id: Uuid, reason: &str) -> Result<bool, StoreError> {
        self.database.close_session(id, reason).await
    }

    /// The active sessions without a batch for `idle`.
    pub async fn idle_sessions(&self, idle: Duration) -> Result<Vec<Uuid>, StoreError> {
        self.database.idle_sessions(idle).await
    }

    /// The ids of a session's runs, oldest first.
    pub async fn session_runs(&self, id: Uuid) -> Result<Vec<Uuid>, StoreError> {
        self.database.session_runs(id).await
    }

    /// Deletes a session and its runs with their files; false when there was none.
    pub async fn delete_session(&self, id: Uuid) -> Result<bool, StoreError> {
        let runs = self.database.session_runs(id).await?;
        let deleted = self.database.delete_session(id).await?;
        for run in runs {
            if let Err(error) = self.blobs.remove_prefix(&run_prefix(run)).await {
                tracing::warn!(run_id = %run, %error, "could not remove a deleted run's files; removed at the next start");
            }
        }
        Ok(deleted)
    }

    /// Deletes finished runs created before `age` ago (one replica at a time); answers how many.
    pub async fn delete_older_than(&self, age: Duration) -> Result<usize, StoreError> {
        let sweep = async {
            let mut deleted = 0;
            for id in self.database.finished_before(age).await? {
                if self.delete_run(id).await? {
                    deleted += 1;
                }
            }
            Ok::<_, StoreError>(deleted)
        };
        Ok(self.exclusively("retention", sweep).await?.transpose()?.unwrap_or(0))
    }

    /// The store as the worker pool's journal; `view` makes the JSON of a finished run
    /// for its `result` event (see [`Journal`]).
    pub fn journal(&self, view: RunView) -> Journal {
        Journal {
            store: self.clone(),
            view,
        }
    }

    /// Stores a run's outcome: its pictures first, then its row and events in one
    /// commit, while this service holds the run's lease.
    async fn finish(
        &self,
        id: Uuid,
        outcome: &RunOutcome,
        events: &[SentEvent],
        session: Option<&SessionWrite>,
    ) -> Result<Finished, StoreError> {
        let finished = match outcome {
            RunOutcome::Succeeded(output) => {
                // Every picture the run has, drawn now or when first fetched.
                let names: Vec<&'static str> = output
                    .result
                    .artifacts
                    .iter()
                    .filter_map(|a| artifact_name(&a.name))
                    .collect();
                let drawn = output
                    .artifacts
                    .iter()
                    .filter_map(|a| artifact_name(a.name).map(|name| (picture_name(name), Bytes::from(a.png.clone()))));
                let recipe = output
                    .recipe
                    .iter()
                    .map(|(file, bytes)| (file.to_string(), Bytes::from(bytes.clone())));
                self.blobs
                    .put_all(&run_prefix(id), drawn.chain(recipe).collect())
                    .await?;
                let mut result = output.result.clone();
                result.artifacts = names
                    .iter()
                    .map(|name| ArtifactRef {
                        name: name.to_string(),
                        url: artifact_url(id, name),
                    })
                    .collect();
                let ending = Ending::Succeeded {
                    result: &result,
                    pictures: &names,
                };
                self.database.finish(id, ending, events, session).await?
            }
            RunOutcome::Failed(failure) => self.database.finish(id, Ending::Failed(failure), events, None).await?,
        };
        let run = match finished {
            Finished::Stored(run) => run,
            Finished::Gone => {
                // Deleted while it ran: drop what was just written.
                self.blobs.remove_prefix(&run_prefix(id)).await?;
                return Ok(Finished::Gone);
            }
            // Another replica runs it now, from the batch as stored: leave its files.
            Finished::NotHeld => return Ok(Finished::NotHeld),
        };
        // Context frames are no longer needed; the decision frame and its depth stay.
        // After the commit: a run that could still be retried keeps its whole batch.
        if let Err(error) = self.drop_context_frames(id, run.frames.count as usize).await {
            tracing::warn!(run_id = %id, %error, "could not drop the context frames of a finished run");
        }
        Ok(Finished::Stored(run))
    }

    /// The context frames (and their depth maps) of a run with `count` frames: all but the last.
    async fn drop_context_frames(&self, id: Uuid, count: usize) -> std::io::Result<()> {
        let prefix = inputs_prefix(id);
        for position in 0..count.saturating_sub(1) {
            for kind in ["frame", "depth"] {
                self.blobs
                    .remove(&format!("{prefix}/{}", input_name(kind, position)))
                    .await?;
            }
        }
        Ok(())
    }
}

/// What a run's later pictures are drawn from (see [`Store::picture_ingredients`]).
pub struct Ingredients {
    pub recipe: PictureRecipe,
    pub frame: Bytes,
    pub depth: Option<Bytes>,
    /// The stored masks by file name.
    pub masks: BTreeMap<String, Vec<u8>>,
}

/// How a finished run reads in its `result` event: the run as `GET /v1/runs/{id}` answers it.
pub type RunView = Arc<dyn Fn(RunRecord) -> serde_json::Result<serde_json::Value> + Send + Sync>;

/// The store as the worker pool's [`RunJournal`].
///
/// Why a view is handed in: the pool's `result` event carries the run as the API shows
/// it, and that view is `http`'s, the layer above the store, while the pool is below it
/// and may name neither the store's record nor the API's run. So the pool sees JSON
/// only, the store gives records, and `http`, which sees both, hands its view to the
/// journal at start: every dependency points down (domain, pipeline < backends < runner
/// < store < http).
pub struct Journal {
    store: Store,
    view: RunView,
}

#[async_trait]
impl RunJournal for Journal {
    async fn mark_running(&self, id: Uuid) -> Result<Claim, JournalError> {
        Ok(self.store.database.mark_running(id).await?)
    }

    async fn load_batch(&self, id: Uuid) -> Result<EncodedBatch, JournalError> {
        let unreadable = |e: std::io::Error| {
            let message = format!("the stored batch of run {id} cannot be read: {e}");
            if StoreError::Io(e).is_transient() {
                JournalError::Unavailable(message)
            } else {
                JournalError::Permanent(message)
            }
        };
        let prefix = inputs_prefix(id);
        let mut found: Vec<(String, usize, String)> = Vec::new();
        for name in self.store.blobs.list(&prefix).await.map_err(unreadable)? {
            if let Some((kind, position)) = parse_input_name(&name).map(|(k, p)| (k.to_string(), p)) {
                found.push((kind, position, name));
            }
        }
        found.sort();
        let mut batch = EncodedBatch::default();
        for (kind, _, name) in found {
            let bytes = self
                .store
                .blobs
                .get(&format!("{prefix}/{name}"))
                .await
                .map_err(unreadable)?
                // Listed a moment ago: gone since, as if it could not be read.
                .ok_or_else(|| unreadable(std::io::ErrorKind::NotFound.into()))?;
            match kind.as_str() {
                "frame" => batch.frames.push(bytes),
                "mask" => batch.hazard_mask = Some(bytes),
                _ => batch.depth.push(bytes),
            }
        }
        if batch.frames.is_empty() {
            // Replicas sharing the rows must share the bytes too: say so where it shows.
            let hint = if self.store.is_shared() {
                " here (replicas sharing a database must share --data-dir or --blob-store)"
            } else {
                ""
            };
            return Err(JournalError::Permanent(format!(
                "the stored batch of run {id} has no frames{hint}"
            )));
        }
        Ok(batch)
    }

    async fn finish(
        &self,
        id: Uuid,
        outcome: &RunOutcome,
        events: &[SentEvent],
        session: Option<&SessionWrite>,
    ) -> Result<Stored, JournalError> {
        Ok(match self.store.finish(id, outcome, events, session).await? {
            Finished::Stored(run) => Stored::Run((self.view)(*run).map_err(StoreError::from)?),
            Finished::Gone => Stored::Gone,
            Finished::NotHeld => Stored::NotHeld,
        })
    }

    async fn requeue(&self, id: Uuid) -> Result<(), JournalError> {
        Ok(self.store.database.requeue(id).await?)
    }
}

#[async_trait]
impl SharedQueue for Journal {
    async fn claim_next(&self, accepted_before_ms: i64, here: &[Uuid]) -> Result<Option<Job>, JournalError> {
        let Some(run) = self.store.database.claim_next(accepted_before_ms, here).await? else {
            return Ok(None);
        };
        Ok(Some(Job {
            id: run.id,
            options: run.options,
            decoded: None,
            session: run.session.map(|batch| SessionJob {
                batch,
                at_ms: run.created_at_ms,
                received: None,
            }),
            claimed: true,
        }))
    }

    async fn renew_leases(&self) -> Result<(), JournalError> {
        self.store.database.renew_leases().await?;
        Ok(())
    }

    async fn release(&self, id: Uuid) -> Result<(), JournalError> {
        Ok(self.store.database.requeue(id).await?)
    }

    async fn expire_leases(&self) -> Result<usize, JournalError> {
        let recovery = self.store.database.expire_leases().await?;
        for id in &recovery.failed {
            tracing::warn!(run_id = %id, "failed: interrupted too often");
        }
        Ok(recovery.queued.len())
    }
}

#[async_trait]
impl SessionJournal for Journal {
    async fn load_session(&self, id: Uuid, recent: usize) -> Result<Option<StoredSession>, JournalError> {
        let Some(session) = self.store.database.get_session(id).await? else {
            return Ok(None);
        };
        let mut batches = Vec::new();
        for batch in self.store.database.decided_batches(id, recent).await? {
            let key = format!("{}/{}", run_prefix(batch.id), picture_name("safety_map"));
            // A batch whose map is gone (deleted since) is not remembered; the rest are.
            let Some(png) = self.store.blobs.get(&key).await.map_err(StoreError::from)? else {
                continue;
            };
            let limits = DecodeLimits::default();
            match decode_mask(&png, "a stored safety map", limits) {
                Ok(mask) => batches.push(RecentBatch {
                    at_ms: batch.created_at_ms,
                    options: batch.options,
                    unsafe_mask: mask,
                }),
                Err(error) => {
                    tracing::warn!(run_id = %batch.id, %error, "a stored safety map does not read; not remembered")
                }
            }
        }
        Ok(Some(StoredSession {
            settings: session.settings,
            decision: session.decision,
            decided_batch: session.decided_batch,
            alerts: session.alerts,
            prompts: session.prompts,
            vlm_at_ms: session.vlm_at_ms,
            origin: session.origin,
            pose: session.pose.unwrap_or_default(),
            recent: batches,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::RunFailure;
    use crate::pipeline::options::RunOptions;

    /// A journal whose view keeps what the tests look at.
    fn journal(store: &Store) -> Journal {
        store.journal(Arc::new(|run: RunRecord| {
            Ok(serde_json::json!({"status": run.status, "error": run.error}))
        }))
    }

    fn png(width: u32, height: u32) -> Bytes {
        shaded_png(width, height, 10)
    }

    fn shaded_png(width: u32, height: u32, shade: u8) -> Bytes {
        let image = image::RgbImage::from_pixel(width, height, image::Rgb([shade, 20, 30]));
        let mut out = std::io::Cursor::new(Vec::new());
        image.write_to(&mut out, image::ImageFormat::Png).unwrap();
        Bytes::from(out.into_inner())
    }

    async fn store_with_run(frames: usize) -> (tempfile::TempDir, Store, Uuid) {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        let batch = EncodedBatch {
            frames: (0..frames).map(|i| shaded_png(8, 6, i as u8)).collect(),
            depth: Vec::new(),
            hazard_mask: None,
        };
        let id = Uuid::now_v7();
        store.write_inputs(id, &batch, frames).await.unwrap();
        store
            .insert_run(NewRun {
                id,
                options: &RunOptions::default(),
                frames: FrameInfo {
                    count: frames as u32,
                    width: 8,
                    height: 6,
                },
                session: None,
            })
            .await
            .unwrap();
        (dir, store, id)
    }

    #[tokio::test]
    async fn a_stored_batch_reads_back_byte_for_byte_in_order() {
        // 12 frames: position 10 must come after 9, not after 1.
        let (_dir, store, id) = store_with_run(12).await;
        let batch = journal(&store).load_batch(id).await.unwrap();
        let expected: Vec<Bytes> = (0..12).map(|i| shaded_png(8, 6, i)).collect();
        assert_eq!(batch.frames, expected);
        assert!(batch.depth.is_empty());
    }

    #[tokio::test]
    async fn a_batch_keeps_the_frames_its_method_reads_with_their_depth_and_the_hazard_mask() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).await.unwrap();
        let batch = EncodedBatch {
            frames: (0..5).map(|i| shaded_png(8, 6, i)).collect(),
            depth: (0..5).map(|i| shaded_png(8, 6, 100 + i)).collect(),
            hazard_mask: Some(png(8, 6)),
        };
        let id = Uuid::now_v7();
        store.write_inputs(id, &batch, 2).await.unwrap();
        let mut stored: Vec<String> = std::fs::read_dir(dir.path().join(format!("runs/{id}/inputs")))
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        stored.sort();
        assert_eq!(stored, ["depth-3", "depth-4", "frame-3", "frame-4", "mask-0"]);
        let back = journal(&store).load_batch(id).await.unwrap();
        assert_eq!(back.frames, batch.frames[3..]);
        assert_eq!(back.depth, batch.depth[3..]);
        assert_eq!(
            back.hazard_mask, batch.hazard_mask,
            "a re-run keeps the client's hazards"
        );
    }

    #[tokio::test]
    async fn a_batch_whose_run_was_never_stored_is_removed_at_start() {
        let (dir, store, kept) = store_with_run(2).await;
        let orphan = Uuid::now_v7();
        store
            .write_inputs(orphan, &journal(&store).load_batch(kept).await.unwrap(), 2)
            .await
            .unwrap();
        std::fs::create_dir(dir.path().join("runs/not-a-run")).unwrap();
        let recovery = store.recover().await.unwrap();
        assert_eq!(recovery.orphans_removed, 1);
        assert!(!dir.path().join(format!("runs/{orphan}")).exists());
        assert!(
            dir.path().join("runs/not-a-run").exists(),
            "only folders named by a run id are judged"
        );
        assert_eq!(journal(&store).load_batch(kept).await.unwrap().frames.len(), 2);
    }

    #[tokio::test]
    async fn batches_of_an_older_data_folder_move_out_of_the_database() {
        let (dir, store, id) = store_with_run(1).await;
        let frames = journal(&store).load_batch(id).await.unwrap().frames;
        std::fs::remove_dir_all(dir.path().join(format!("runs/{id}"))).unwrap();
        for (kind, position, bytes) in [("frame", 0, &frames[0]), ("depth", 0, &png(8, 6))] {
            sqlx::query("INSERT INTO run_inputs (run_id, kind, position, bytes) VALUES (?, ?, ?, ?)")
                .bind(id.to_string())
                .bind(kind)
                .bind(position)
                .bind(bytes.as_ref())
                .execute(store.database.sqlite_pool())
                .await
                .unwrap();
        }
        drop(store);
        let store = Store::open(dir.path()).await.unwrap();
        let batch = journal(&store).load_batch(id).await.unwrap();
        assert_eq!((batch.frames, batch.depth), (frames, vec![png(8, 6)]));
        let left: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM run_inputs")
            .fetch_one(store.database.sqlite_pool())
            .await
            .unwrap();
        assert_eq!(left, 0);
    }

    #[tokio::test]
    async fn a_failed_run_keeps_only_its_decision_frame() {
        let (_dir, store, id) = store_with_run(3).await;
        store.database.mark_running(id).await.unwrap();
        let outcome = RunOutcome::Failed(RunFailure::new("internal", "boom"));
        let Stored::Run(run) = journal(&store).finish(id, &outcome, &[], None).await.unwrap() else {
            panic!("the outcome is stored")
        };
        assert_eq!(run["status"], "failed");
        assert_eq!(run["error"]["message"], "boom");
        let kept = journal(&store).load_batch(id).await.unwrap().frames;
        assert_eq!(kept, vec![shaded_png(8, 6, 2)], "the decision frame is the last");
    }
}
