//! The store's tests, once per engine (see [`test_databases`]).

use super::*;
use crate::session::{Decision, SessionSettings, SessionStatus};
use crate::store::model::{NewSession, SessionFilter};
use std::collections::BTreeMap;

async fn insert(database: &Database, options: &RunOptions) -> Uuid {
    insert_batch(database, options, None).await.unwrap().id
}

async fn insert_batch(
    database: &Database,
    options: &RunOptions,
    session: Option<Uuid>,
) -> Result<RunRecord, StoreError> {
    database
        .insert_run(NewRun {
            id: Uuid::now_v7(),
            options,
            frames: FrameInfo {
                count: 1,
                width: 8,
                height: 6,
            },
            session,
        })
        .await
}

fn decision(batch: Uuid, reason: &str) -> Decision {
    serde_json::from_value(serde_json::json!({
        "aim": "none", "zone": null, "pad": {"safe": null, "source": "unknown"},
        "held_batches": 1, "changed_at": "2026-12-19T00:00:00Z", "reason": reason,
        "batch": batch, "vlm_at": null
    }))
    .unwrap()
}

fn stored(finished: Finished) -> RunRecord {
    match finished {
        Finished::Stored(run) => *run,
        Finished::Gone => panic!("the run is gone"),
        Finished::NotHeld => panic!("the run's lease is not held"),
    }
}

/// The same database as another replica sees it.
fn another_replica(database: &Database) -> Database {
    Database {
        owner: Uuid::new_v4().to_string().into(),
        ..database.clone()
    }
}

#[tokio::test]
async fn replicas_claim_each_queued_run_once_and_take_back_the_runs_of_one_that_died() {
    for (engine, _dir, database) in test_databases().await {
        if !database.is_shared() {
            assert!(database.claim_next(i64::MAX, &[]).await.unwrap().is_none(), "{engine}");
            continue;
        }
        let short = database.clone().with_lease(Duration::from_millis(50));
        let other = another_replica(&database);
        let mut queued = Vec::new();
        for _ in 0..3 {
            queued.push(insert(&database, &RunOptions::default()).await);
        }
        // Oldest first, never one a replica has here, never one claimed already.
        let first = short.claim_next(i64::MAX, &[queued[0]]).await.unwrap().unwrap();
        assert_eq!(first.id, queued[1], "{engine}");
        let second = other.claim_next(i64::MAX, &[]).await.unwrap().unwrap();
        assert_eq!(second.id, queued[0], "{engine}");
        assert_eq!(
            other.mark_running(queued[1]).await.unwrap(),
            Claim::Elsewhere,
            "{engine}"
        );
        assert!(
            other.claim_next(0, &[]).await.unwrap().is_none(),
            "{engine}: none accepted that early"
        );
        // The first claimant stops renewing (it died): its run is queued again and
        // claimed by the other, whose ending alone is written.
        tokio::time::sleep(Duration::from_millis(80)).await;
        assert_eq!(other.renew_leases().await.unwrap(), 1, "{engine}");
        let taken_back = other.expire_leases().await.unwrap();
        assert_eq!(
            taken_back.queued.iter().map(|r| r.id).collect::<Vec<_>>(),
            [first.id],
            "{engine}"
        );
        let again = other.claim_next(i64::MAX, &[queued[0]]).await.unwrap().unwrap();
        assert_eq!(again.id, first.id, "{engine}");
        let failure = RunFailure::new("internal", "late");
        let late = short
            .finish(first.id, Ending::Failed(&failure), &[], None)
            .await
            .unwrap();
        assert!(
            matches!(late, Finished::NotHeld),
            "{engine}: the old holder's ending is refused"
        );
        let result = gradient_result();
        let ending = Ending::Succeeded {
            result: &result,
            pictures: &[],
        };
        let run = stored(other.finish(first.id, ending, &[], None).await.unwrap());
        assert_eq!((run.status, run.attempts), (RunStatus::Succeeded, 2), "{engine}");
        assert_eq!(database.unfinished_runs().await.unwrap(), 2, "{engine}");
    }
}

#[tokio::test]
async fn a_job_lock_is_held_by_one_replica_at_a_time() {
    for (engine, _dir, database) in test_databases().await {
        let held = database.job_lock("retention").await.unwrap().expect("free");
        let other = another_replica(&database);
        if database.is_shared() {
            assert!(other.job_lock("retention").await.unwrap().is_none(), "{engine}");
            assert!(other.job_lock("orphans").await.unwrap().is_some(), "{engine}: by name");
        }
        held.release().await;
        assert!(
            other.job_lock("retention").await.unwrap().is_some(),
            "{engine}: free again"
        );
    }
}

/// What a gradient run that found nothing answers.
fn gradient_result() -> RunResult {
    serde_json::from_value(serde_json::json!({
        "method": "gradient",
        "pad": {"safe": null, "source": "unknown", "bbox": null},
        "scene_description": null, "future_prediction": null, "reasoning": null,
        "prompts": {"initial": [], "refined": null},
        "unsafe_fraction": 0.0, "radius_px": 4.0, "candidates": [], "zones": [], "artifacts": [],
        "timings_ms": {"total": 1.0},
        "coverage": {
            "geometry": {"checked": true, "elevation": false, "depth": "client"},
            "semantic": {"checked": false, "source": null, "vocabulary": null},
            "vlm": false, "unseen": ["objects on the ground"]
        },
        "warnings": []
    }))
    .unwrap()
}

#[tokio::test]
async fn a_run_interrupted_three_times_fails_at_the_next_start() {
    for (engine, _dir, database) in test_databases().await {
        // Shared, a run counts as interrupted once its lease has expired.
        let database = database.with_lease(Duration::from_millis(1));
        let id = insert(&database, &RunOptions::default()).await;
        for attempt in 1..=MAX_ATTEMPTS {
            assert_eq!(database.mark_running(id).await.unwrap(), Claim::Claimed);
            tokio::time::sleep(Duration::from_millis(5)).await;
            let recovery = database.recover().await.unwrap();
            if attempt < MAX_ATTEMPTS {
                assert_eq!(recovery.queued.len(), 1, "{engine}: attempt {attempt}");
            } else {
                assert_eq!(recovery.failed, vec![id], "{engine}");
            }
        }
        let run = database.get_run(id).await.unwrap().unwrap();
        assert_eq!(run.status, RunStatus::Failed, "{engine}");
        assert_eq!(run.error.unwrap().code, "interrupted", "{engine}");
    }
}

#[tokio::test]
async fn listing_filters_by_status_and_label_and_pages_newest_first() {
    for (engine, _dir, database) in test_databases().await {
        let mut labelled = RunOptions::default();
        labelled.labels.insert("drone_id".into(), "d1".into());
        labelled.labels.insert("site".into(), "north".into());
        let mut ids = vec![insert(&database, &labelled).await];
        for _ in 0..2 {
            ids.push(insert(&database, &RunOptions::default()).await);
        }
        let page = |limit, before, labels: Vec<(&'static str, &'static str)>, status| {
            let database = database.clone();
            async move {
                let filter = RunFilter {
                    limit,
                    before,
                    status,
                    labels: labels.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
                    session: None,
                };
                database.list_runs(&filter).await.unwrap()
            }
        };
        let first = page(2, None, vec![], None).await;
        assert_eq!(
            first.runs.iter().map(|r| r.id).collect::<Vec<_>>(),
            [ids[2], ids[1]],
            "{engine}"
        );
        let rest = page(2, first.next, vec![], None).await;
        assert_eq!(rest.runs.iter().map(|r| r.id).collect::<Vec<_>>(), [ids[0]], "{engine}");
        assert!(rest.next.is_none(), "{engine}");
        let both = page(10, None, vec![("drone_id", "d1"), ("site", "north")], None).await;
        assert_eq!(both.runs.iter().map(|r| r.id).collect::<Vec<_>>(), [ids[0]], "{engine}");
        assert_eq!(both.runs[0].options.labels, labelled.labels, "{engine}");
        assert!(
            page(10, None, vec![("drone_id", "d2")], None).await.runs.is_empty(),
            "{engine}"
        );
        database.mark_running(ids[1]).await.unwrap();
        let running = page(10, None, vec![], Some(RunStatus::Running)).await;
        assert_eq!(
            running.runs.iter().map(|r| r.id).collect::<Vec<_>>(),
            [ids[1]],
            "{engine}"
        );
    }
}

#[tokio::test]
async fn a_finished_run_keeps_its_result_and_events_and_a_late_finish_is_refused() {
    for (engine, _dir, database) in test_databases().await {
        let id = insert(&database, &RunOptions::default()).await;
        assert_eq!(database.mark_running(id).await.unwrap(), Claim::Claimed, "{engine}");
        let again = database.mark_running(id).await.unwrap();
        assert_eq!(again, Claim::Elsewhere, "{engine}: runs once at a time");
        let event = |seq, terminal| SentEvent {
            run_id: id,
            seq,
            json: format!("{{\"seq\":{seq}}}").into(),
            terminal,
        };
        let failure = RunFailure::new("internal", "boom");
        let events = [event(0, false), event(1, false), event(2, true)];
        let run = stored(
            database
                .finish(id, Ending::Failed(&failure), &events, None)
                .await
                .unwrap(),
        );
        assert_eq!((run.status, run.attempts), (RunStatus::Failed, 1), "{engine}");
        assert_eq!(run.error.unwrap().message, "boom", "{engine}");
        let stored = database.events(id).await.unwrap();
        let stored: Vec<_> = stored.iter().map(|e| (e.seq, e.json.to_string())).collect();
        assert_eq!(
            stored,
            [(0, "{\"seq\":0}".into()), (1, "{\"seq\":1}".into())],
            "{engine}"
        );
        assert!(
            matches!(
                database.finish(id, Ending::Failed(&failure), &[], None).await.unwrap(),
                Finished::NotHeld
            ),
            "{engine}: only a running run is finished"
        );
        let old = Duration::from_secs(0);
        tokio::time::sleep(Duration::from_millis(2)).await;
        assert_eq!(database.finished_before(old).await.unwrap(), [id], "{engine}");
        assert!(database.delete_run(id).await.unwrap(), "{engine}");
        assert!(
            database.events(id).await.unwrap().is_empty(),
            "{engine}: events go with it"
        );
        assert!(!database.delete_run(id).await.unwrap(), "{engine}");
        assert!(database.run_ids().await.unwrap().is_empty(), "{engine}");
    }
}

#[tokio::test]
async fn a_requeued_run_is_not_counted_as_an_attempt() {
    for (engine, _dir, database) in test_databases().await {
        let id = insert(&database, &RunOptions::default()).await;
        database.mark_running(id).await.unwrap();
        database.requeue(id).await.unwrap();
        let run = database.get_run(id).await.unwrap().unwrap();
        assert_eq!((run.status, run.attempts), (RunStatus::Queued, 0), "{engine}");
        assert_eq!(run.started_at_ms, None, "{engine}");
    }
}

#[tokio::test]
async fn a_session_numbers_its_batches_keeps_its_latest_decision_and_takes_none_once_closed() {
    for (engine, _dir, database) in test_databases().await {
        let id = Uuid::now_v7();
        let labels = BTreeMap::from([("drone_id".to_string(), "d7".to_string())]);
        let session = database
            .insert_session(NewSession {
                id,
                options: &serde_json::json!({"method": "gradient"}),
                settings: &SessionSettings::default(),
                labels: &labels,
            })
            .await
            .unwrap();
        assert_eq!(
            (session.status, session.batches),
            (SessionStatus::Active, 0),
            "{engine}"
        );
        let mut batches = Vec::new();
        for _ in 0..3 {
            batches.push(insert_batch(&database, &RunOptions::default(), Some(id)).await.unwrap());
        }
        let numbers: Vec<_> = batches.iter().map(|b| b.session.unwrap().number).collect();
        assert_eq!(numbers, [1, 2, 3], "{engine}");
        // Batch 3 decides before batch 2: the session keeps batch 3's decision.
        for (batch, reason) in [(&batches[2], "third"), (&batches[1], "second")] {
            database.mark_running(batch.id).await.unwrap();
            let write = SessionWrite {
                batch: batch.session.unwrap(),
                decision: decision(batch.id, reason),
                alerts: Vec::new(),
                prompts: Some(vec!["person".into()]),
                vlm_at_ms: Some(5),
                origin: None,
                pose: Default::default(),
            };
            let result = gradient_result();
            let ending = Ending::Succeeded {
                result: &result,
                pictures: &["overlay"],
            };
            let run = stored(database.finish(batch.id, ending, &[], Some(&write)).await.unwrap());
            assert_eq!(run.decision.unwrap().reason, reason, "{engine}: the run keeps its own");
        }
        let session = database.get_session(id).await.unwrap().unwrap();
        assert_eq!(session.decision.unwrap().reason, "third", "{engine}");
        assert_eq!((session.decided_batch, session.batches), (3, 3), "{engine}");
        assert_eq!(session.prompts, Some(vec!["person".to_string()]), "{engine}");
        assert_eq!(session.labels, labels, "{engine}");
        let decided = database.decided_batches(id, 1).await.unwrap();
        assert_eq!(decided.iter().map(|b| b.number).collect::<Vec<_>>(), [3], "{engine}");
        let decided = database.decided_batches(id, 12).await.unwrap();
        assert_eq!(decided.iter().map(|b| b.number).collect::<Vec<_>>(), [2, 3], "{engine}");
        // Its history: its batches only, newest first, each with the decision after it.
        insert(&database, &RunOptions::default()).await;
        let history = database
            .list_runs(&RunFilter {
                limit: 10,
                session: Some(id),
                status: None,
                labels: Vec::new(),
                before: None,
            })
            .await
            .unwrap();
        assert_eq!(
            history.runs.iter().map(|r| r.id).collect::<Vec<_>>(),
            [batches[2].id, batches[1].id, batches[0].id],
            "{engine}"
        );
        let reasons: Vec<_> = history
            .runs
            .iter()
            .map(|r| r.decision.as_ref().map(|d| d.reason.clone()))
            .collect();
        assert_eq!(reasons, [Some("third".into()), Some("second".into()), None], "{engine}");
        let listed = database
            .list_sessions(&SessionFilter {
                limit: 10,
                labels: vec![("drone_id".into(), "d7".into())],
                ..Default::default()
            })
            .await
            .unwrap();
        assert_eq!(
            listed.sessions.iter().map(|s| s.id).collect::<Vec<_>>(),
            [id],
            "{engine}"
        );
        tokio::time::sleep(Duration::from_millis(2)).await;
        assert_eq!(database.idle_sessions(Duration::ZERO).await.unwrap(), [id], "{engine}");
        assert!(database.close_session(id, "idle").await.unwrap(), "{engine}");
        assert!(!database.close_session(id, "idle").await.unwrap(), "{engine}: once");
        assert!(
            database.idle_sessions(Duration::ZERO).await.unwrap().is_empty(),
            "{engine}"
        );
        let refused = insert_batch(&database, &RunOptions::default(), Some(id)).await;
        assert!(
            matches!(refused, Err(StoreError::SessionClosed(s)) if s == id),
            "{engine}"
        );
        let runs = database.session_runs(id).await.unwrap();
        assert_eq!(runs, batches.iter().map(|b| b.id).collect::<Vec<_>>(), "{engine}");
        assert!(database.delete_session(id).await.unwrap(), "{engine}");
        assert!(
            database.get_run(runs[0]).await.unwrap().is_none(),
            "{engine}: its runs go"
        );
        assert!(database.get_session(id).await.unwrap().is_none(), "{engine}");
    }
}

#[tokio::test]
async fn a_canceled_row_reads_as_damage() {
    for (engine, _dir, database) in test_databases().await {
        let id = insert(&database, &RunOptions::default()).await;
        // Only a hand-edited database holds one: the store never writes `canceled`.
        with_pool!(database, pool => {
            sqlx::query("UPDATE runs SET status = 'canceled' WHERE id = $1")
                .bind(id.to_string())
                .execute(pool)
                .await
                .unwrap();
        });
        assert!(
            matches!(database.get_run(id).await, Err(StoreError::Corrupt(_))),
            "{engine}"
        );
    }
}

#[tokio::test]
async fn a_database_url_that_is_not_postgres_is_refused_without_repeating_it() {
    let error = Database::connect_postgres("mysql://user:hunter2@host/db")
        .await
        .err()
        .unwrap();
    assert!(matches!(error, StoreError::DatabaseUrl(_)));
    assert!(!error.to_string().contains("hunter2"), "{error}");
}

/// Every engine the tests reach, each with an empty database of its own: SQLite in a
/// temporary folder, and Postgres on the server `SEESAY_TEST_POSTGRES` names
/// (`postgres://user@host:port`, as `tests/postgres start` prints it; required where
/// `SEESAY_REQUIRE_POSTGRES=1`, skipped with a note elsewhere).
async fn test_databases() -> Vec<(&'static str, tempfile::TempDir, Database)> {
    let dir = tempfile::tempdir().unwrap();
    let sqlite = Database::open_sqlite(&dir.path().join("seesay.db")).await.unwrap();
    let mut databases = vec![("sqlite", dir, sqlite)];
    match std::env::var("SEESAY_TEST_POSTGRES") {
        Ok(server) => {
            let name = format!("seesay_{}", Uuid::new_v4().simple());
            let mut admin = <sqlx::PgConnection as sqlx::Connection>::connect(&format!("{server}/postgres"))
                .await
                .unwrap();
            sqlx::raw_sql(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
                .execute(&mut admin)
                .await
                .unwrap();
            let postgres = Database::connect_postgres(&format!("{server}/{name}")).await.unwrap();
            databases.push(("postgres", tempfile::tempdir().unwrap(), postgres));
        }
        Err(_) if std::env::var("SEESAY_REQUIRE_POSTGRES").is_ok_and(|v| v == "1") => {
            panic!("SEESAY_REQUIRE_POSTGRES=1 but SEESAY_TEST_POSTGRES is not set (see tests/run)")
        }
        Err(_) => eprintln!("SEESAY_TEST_POSTGRES is not set: the Postgres store is not tested"),
    }
    databases
}
