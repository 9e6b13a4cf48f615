//! `seesay-soak` run briefly against the real server: a mix of good, bad and hostile
//! posts with WebSocket subscribers, under a small memory budget. The soak checks the
//! service itself (no 5xx, every accepted run finished, healthy afterwards) and exits 1
//! otherwise; this test runs it for a few seconds and reads its report.

mod service_support;

use std::process::Command;

use service_support::Server;

#[test]
fn a_short_soak_of_good_bad_and_hostile_posts_passes_and_reports_its_figures() {
    let server = Server::start(&["--memory-budget", "64MiB", "--workers", "2"], &[]);
    let output = Command::new(env!("CARGO_BIN_EXE_seesay-soak"))
        .args([
            "--url",
            &server.base,
            "--duration",
            "3s",
            "--clients",
            "6",
            "--subscribers",
            "2",
        ])
        .args([
            "--size",
            "160x120",
            "--bomb-size",
            "1500x1500",
            "--finish-timeout",
            "60s",
        ])
        .args(["--server-pid", &server.pid().to_string()])
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&output.stdout);
    println!("{report}\n{}", String::from_utf8_lossy(&output.stderr));
    assert!(output.status.success(), "the soak found a fault");
    for line in [
        "accepted (",
        "| Good | 202 |",
        "| HeaderBomb | 400 ",
        "not finished within",
        "peak",
        "healthy afterwards: true",
        "5xx (its /metrics): 0",
    ] {
        assert!(report.contains(line), "the report has {line:?}");
    }
    // 16 one-colour 1500×1500 frames need more than the whole 64 MiB budget.
    assert!(report.contains("| SolidBomb | 413 payload-too-large |"), "{report}");
}
