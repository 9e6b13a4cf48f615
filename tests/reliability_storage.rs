//! Storage faults against the real server: its data folder on a small tmpfs that fills up.
//! (A read-only remount is refused by the kernel while the server holds the database open
//! for writing, so "read-only" is not tried here.) New runs get 503 problem+json naming the storage, what is
//! stored stays intact (`PRAGMA integrity_check`, the earlier run and its picture), and the
//! service takes runs again once space returns.
//!
//! Mounting needs root (CAP_SYS_ADMIN); where the test may not mount, it says so and stops.

mod service_support;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use serde_json::json;
use service_support::*;
use sqlx::Row;

/// A tmpfs mounted on a temporary folder, unmounted when dropped.
struct Tmpfs {
    dir: tempfile::TempDir,
}

impl Tmpfs {
    fn mount(size: &str) -> Option<Tmpfs> {
        let dir = tempfile::tempdir().unwrap();
        let status = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir.path())
            .stderr(std::process::Stdio::null())
            .status()
            .ok()?;
        status.success().then_some(Tmpfs { dir })
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(self.dir.path()).status();
    }
}

/// Fills the file system holding `dir` with one file; answers its path.
fn fill(dir: &Path) -> PathBuf {
    use std::io::Write;
    let path = dir.join("filler");
    let mut file = std::fs::File::create(&path).unwrap();
    let block = vec![0xA5u8; 64 * 1024];
    loop {
        match file.write(&block) {
            Ok(0) => break,
            Ok(_) => {}
            Err(e) if e.raw_os_error() == Some(28) => break,
            Err(e) => panic!("filling: {e}"),
        }
    }
    // Smaller writes take the last pages.
    while file.write(&[0xA5; 512]).map(|n| n > 0).unwrap_or(false) {}
    let _ = file.sync_all();
    path
}

async fn integrity_check(data_dir: &Path) -> String {
    let options = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(data_dir.join("seesay.db"))
        .read_only(true);
    let db = sqlx::SqlitePool::connect_with(options).await.unwrap();
    let row = sqlx::query("PRAGMA integrity_check").fetch_one(&db).await.unwrap();
    let verdict: String = row.try_get(0).unwrap();
    db.close().await;
    verdict
}

/// A post that storage cannot take: 503 problem+json whose detail names the storage.
async fn assert_refused_for_storage(server: &Server, why: &str) {
    let options = json!({"method": "gradient", "radius_px": 6});
    let (status, headers, body) = post_batch(server, "", &batch_parts(4, 320, 240, &options), None).await;
    assert_problem(status, &headers, &body, 503);
    let detail = body["detail"].as_str().unwrap();
    assert!(detail.contains("storage"), "{why}: {detail}");
    assert!(
        !detail.contains(&server.data_dir.to_string_lossy().to_string()),
        "no paths: {detail}"
    );
}

#[tokio::test]
async fn a_full_data_folder_answers_503_and_recovers() {
    let Some(tmpfs) = Tmpfs::mount("24m") else {
        println!("skipped: this process may not mount a tmpfs (needs root)");
        return;
    };
    let data_dir = tmpfs.path().join("data");
    std::fs::create_dir(&data_dir).unwrap();
    let server = Server::start_in(&data_dir, &["--workers", "1"], &[]);
    let options = json!({"method": "gradient", "radius_px": 6, "labels": {"drone_id": "before"}});
    let (status, _, good) = post_batch(&server, "?wait=60", &batch_parts(2, 64, 48, &options), None).await;
    assert_eq!((status, good["status"].as_str()), (200, Some("succeeded")), "{good}");
    let id = good["id"].as_str().unwrap().to_string();
    let artifact = server.url(&format!("/v1/runs/{id}/artifacts/safety_map"));
    let picture = client().get(&artifact).send().await.unwrap().bytes().await.unwrap();

    // Disk full.
    let filler = fill(tmpfs.path());
    let mut tried = 0;
    for _ in 0..3 {
        assert_refused_for_storage(&server, "disk full").await;
        tried += 1;
    }
    let (status, again) = get_json(&server, &format!("/v1/runs/{id}")).await;
    assert_eq!((status, &again), (200, &good), "the stored run reads as before");
    let (status, list) = get_json(&server, "/v1/runs").await;
    assert_eq!(status, 200);
    assert_eq!(list["runs"].as_array().unwrap().len(), 1, "no half-stored run: {list}");
    let (_, ready) = get_json(&server, "/readyz").await;
    assert_eq!(ready["queue"]["in_flight"], 0, "refused runs free their place: {ready}");

    // Space returns.
    std::fs::remove_file(&filler).unwrap();
    let (status, _, after) = post_batch(&server, "?wait=60", &batch_parts(4, 320, 240, &options), None).await;
    assert_eq!((status, after["status"].as_str()), (200, Some("succeeded")), "{after}");

    let fetched = client().get(&artifact).send().await.unwrap();
    assert_eq!(fetched.status(), 200);
    assert_eq!(fetched.bytes().await.unwrap(), picture, "the picture reads as before");
    let (status, _, last) = post_batch(&server, "?wait=60", &batch_parts(1, 64, 48, &options), None).await;
    assert_eq!((status, last["status"].as_str()), (200, Some("succeeded")), "{last}");
    wait_until_final(&server, last["id"].as_str().unwrap(), Duration::from_secs(5)).await;

    drop(server);
    assert_eq!(integrity_check(&data_dir).await, "ok");
    println!("storage: {tried} posts refused with 503 while the disk was full, then 2 accepted and succeeded; integrity_check ok");
}

#[tokio::test]
async fn a_run_that_ends_while_the_disk_is_full_is_stored_once_space_returns() {
    let Some(tmpfs) = Tmpfs::mount("24m") else {
        println!("skipped: this process may not mount a tmpfs (needs root)");
        return;
    };
    let data_dir = tmpfs.path().join("data");
    std::fs::create_dir(&data_dir).unwrap();
    let server = Server::start_in(&data_dir, &["--workers", "1"], &[]);
    let options = json!({"method": "gradient", "radius_px": 6});
    let (status, _, run) = post_batch(&server, "", &batch_parts(4, 640, 480, &options), None).await;
    assert_eq!(status, 202, "{run}");
    let id = run["id"].as_str().unwrap().to_string();
    let filler = fill(tmpfs.path());
    let (_, now) = get_json(&server, &format!("/v1/runs/{id}")).await;
    assert!(
        matches!(now["status"].as_str(), Some("queued" | "running")),
        "the run is still under way when the disk fills: {now}"
    );
    // Long enough for the run to reach its end and fail to store its pictures.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let (status, during) = get_json(&server, &format!("/v1/runs/{id}")).await;
    assert_eq!(status, 200, "{during}");
    assert_ne!(
        during["status"], "succeeded",
        "nothing can be stored while the disk is full: {during}"
    );
    std::fs::remove_file(&filler).unwrap();
    let run = wait_until_final(&server, &id, Duration::from_secs(30)).await;
    assert_eq!(run["status"], "succeeded", "{run}");
    let picture = client()
        .get(server.url(&format!("/v1/runs/{id}/artifacts/safety_map")))
        .send()
        .await
        .unwrap();
    assert_eq!(picture.status(), 200);
    let (_, ready) = get_json(&server, "/readyz").await;
    assert_eq!(ready["queue"]["in_flight"], 0, "{ready}");
    drop(server);
    assert_eq!(integrity_check(&data_dir).await, "ok");
    println!("storage: a run ending while the disk was full succeeded once space returned");
}
