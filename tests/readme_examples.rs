//! The curl examples of the README and the API guide run against a real server, so they
//! never rot.
//!
//! The examples live between `<!-- readme-examples:start -->` and `<!-- readme-examples:end -->`
//! in README.md and between `<!-- api-examples:start -->` and `<!-- api-examples:end -->` in
//! docs/api.md.
//! Each ```sh block whose first line is `# example: NAME` runs with bash in a folder
//! holding a small batch, with `SEESAY` (the base URL), `RUN` (a fresh finished run) and
//! `SEESAY_KEY` set. Blocks that use `$SEESAY_KEY` run against a server that requires it.

mod service_support;

use std::path::Path;
use std::process::Command;

use service_support::*;

/// Each file with examples, and the name of its markers.
const EXAMPLES: [(&str, &str); 2] = [("README.md", "readme-examples"), ("docs/api.md", "api-examples")];

struct Example {
    name: String,
    script: String,
}

fn examples_text() -> String {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut all = String::new();
    for (file, marker) in EXAMPLES {
        let text = std::fs::read_to_string(root.join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        let start = text
            .find(&format!("<!-- {marker}:start -->"))
            .unwrap_or_else(|| panic!("{file}'s examples start with their marker"));
        let end = text
            .find(&format!("<!-- {marker}:end -->"))
            .unwrap_or_else(|| panic!("{file}'s examples end with their marker"));
        all.push_str(&text[start..end]);
    }
    all
}

fn parse_examples(text: &str) -> Vec<Example> {
    let mut examples = Vec::new();
    let mut lines = text.lines();
    while let Some(line) = lines.next() {
        if line.trim() != "```sh" {
            continue;
        }
        let block: Vec<&str> = lines.by_ref().take_while(|l| l.trim() != "```").collect();
        if let Some(name) = block.first().and_then(|l| l.trim().strip_prefix("# example: ")) {
            examples.push(Example {
                name: name.trim().to_string(),
                script: block.join("\n"),
            });
        }
    }
    examples
}

fn write_batch(dir: &Path) {
    for i in 0..3 {
        std::fs::write(dir.join(format!("frame_{i}.png")), frame_png(160, 120, i)).unwrap();
        std::fs::write(dir.join(format!("depth_{i}.png")), depth_png(160, 120)).unwrap();
    }
}

#[test]
fn every_route_has_a_tagged_example() {
    let names: Vec<String> = parse_examples(&examples_text()).into_iter().map(|e| e.name).collect();
    for expected in [
        "first-run",
        "create-run",
        "create-run-json",
        "get-run",
        "list-runs",
        "get-artifact",
        "delete-run",
        "health",
        "metrics",
        "openapi",
        "api-key",
        "open-session",
        "session-batch",
        "list-sessions",
        "close-session",
    ] {
        assert!(
            names.iter().any(|n| n == expected),
            "no `# example: {expected}` in {names:?}"
        );
    }
}

#[tokio::test]
async fn the_curl_examples_work_against_a_real_server() {
    for tool in ["curl", "base64", "bash"] {
        let found = Command::new("sh")
            .args(["-c", &format!("command -v {tool}")])
            .output()
            .unwrap();
        assert!(found.status.success(), "the README examples need {tool} installed");
    }
    let key = "readme-example-key";
    let open = Server::start(&[], &[]);
    let keyed = Server::start(&[], &[("SEESAY_API_KEYS", key)]);
    let folder = tempfile::tempdir().unwrap();
    write_batch(folder.path());
    let examples = parse_examples(&examples_text());
    assert!(!examples.is_empty());
    for example in examples {
        let needs_key = example.script.contains("$SEESAY_KEY");
        let server = if needs_key { &keyed } else { &open };
        let (status, _, run) = post_batch(
            server,
            "?wait=60",
            &batch_parts(
                3,
                160,
                120,
                &serde_json::json!({"method": "gradient", "labels": {"drone_id": "d7"}}),
            ),
            needs_key.then_some(key),
        )
        .await;
        assert_eq!(status, 200, "{run}");
        let output = tokio::process::Command::new("bash")
            .args(["-euo", "pipefail", "-c", &example.script])
            .current_dir(folder.path())
            .env("SEESAY", &server.base)
            .env("RUN", run["id"].as_str().unwrap())
            .env("SEESAY_KEY", key)
            .output()
            .await
            .unwrap();
        assert!(
            output.status.success(),
            "example {} failed ({}):\n{}\nstdout:\n{}\nstderr:\n{}",
            example.name,
            output.status,
            example.script,
            String::from_utf8_lossy(&output.stdout),
            String::from_utf8_lossy(&output.stderr)
        );
    }
}
