//! A property-based OpenAPI fuzzer (schemathesis, from PyPI: `tests/fetch-schemathesis`)
//! runs against a real server from the server's own document with every check on:
//! no 5xx, no answer outside its schema, no schema-invalid request taken, no
//! schema-valid one refused. `schemathesis.toml` (read from the repository's root) tells
//! it what the document cannot: the WebSocket routes answer a plain request 426.
//! `tests/fuzz-baseline.json` lists the failures still known (frames that are not
//! images, 400; a batch's camera that is not whole once merged over its session's, 422);
//! any other fails the test. Skipped without `SEESAY_SCHEMATHESIS` unless
//! `SEESAY_REQUIRE_SCHEMATHESIS=1`.

mod service_support;

use std::process::Command;

use service_support::*;

/// Examples per operation and phase: about a minute on two cores, and the same cases
/// every run (a fixed seed, no example database).
const MAX_EXAMPLES: &str = "30";
const SEED: &str = "20261219";

#[tokio::test]
async fn the_fuzzer_finds_no_failure_from_the_servers_own_document() {
    let Ok(schemathesis) = std::env::var("SEESAY_SCHEMATHESIS") else {
        assert!(
            std::env::var("SEESAY_REQUIRE_SCHEMATHESIS").is_err(),
            "SEESAY_REQUIRE_SCHEMATHESIS is set but SEESAY_SCHEMATHESIS is not (bash tests/fetch-schemathesis)"
        );
        eprintln!("skipped: no fuzzer (SEESAY_SCHEMATHESIS; bash tests/fetch-schemathesis)");
        return;
    };
    let server = Server::start(&[], &[]);
    let root = env!("CARGO_MANIFEST_DIR");
    let document = server.url("/openapi.json");
    let base = server.base.clone();
    let fuzzed = tokio::task::spawn_blocking(move || {
        Command::new(schemathesis)
            .current_dir(root)
            .args(["run", &document, "--url", &base, "--checks", "all", "--workers", "1"])
            .args([
                "--max-examples",
                MAX_EXAMPLES,
                "--seed",
                SEED,
                "--generation-database",
                "none",
            ])
            .args([
                "--request-timeout",
                "30",
                "--no-color",
                "--baseline",
                "tests/fuzz-baseline.json",
            ])
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    let report = format!(
        "{}{}",
        String::from_utf8_lossy(&fuzzed.stdout),
        String::from_utf8_lossy(&fuzzed.stderr)
    );
    assert!(fuzzed.status.success(), "the fuzzer found failures:\n{report}");
    eprintln!("{}", report.lines().rev().take(4).collect::<Vec<_>>().join("\n"));
}
