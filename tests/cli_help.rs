//! The docs and `--help` agree: every flag a command takes is documented in the
//! README or docs/, and every flag of the `seesay serve` table (docs/operations.md) exists.

use std::collections::BTreeSet;
use std::process::Command;

fn flags_in(text: &str) -> BTreeSet<String> {
    let mut flags = BTreeSet::new();
    let bytes = text.as_bytes();
    let mut i = 0;
    while let Some(at) = text[i..].find("--") {
        let start = i + at;
        let mut end = start + 2;
        while end < bytes.len()
            && (bytes[end].is_ascii_lowercase() || bytes[end].is_ascii_digit() || bytes[end] == b'-')
        {
            end += 1;
        }
        let before_ok = start == 0 || !(bytes[start - 1].is_ascii_alphanumeric() || bytes[start - 1] == b'-');
        if end > start + 2 && bytes[start + 2].is_ascii_lowercase() && before_ok {
            flags.insert(text[start..end].trim_end_matches('-').to_string());
        }
        i = end.max(start + 2);
    }
    flags
}

fn help(command: &str) -> String {
    let output = Command::new(env!("CARGO_BIN_EXE_seesay"))
        .args([command, "--help"])
        .output()
        .expect("the binary runs");
    assert!(output.status.success());
    String::from_utf8(output.stdout).unwrap()
}

/// The README and every page of docs/, one after the other.
fn readme() -> String {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut text = std::fs::read_to_string(root.join("README.md")).unwrap();
    let mut pages: Vec<_> = std::fs::read_dir(root.join("docs"))
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.extension().is_some_and(|e| e == "md"))
        .collect();
    pages.sort();
    for page in pages {
        text.push_str(&std::fs::read_to_string(page).unwrap());
    }
    text
}

#[test]
fn every_flag_of_every_command_is_in_the_readme() {
    let readme = readme();
    let documented = flags_in(&readme);
    for command in ["serve", "run", "eval", "synth", "demo"] {
        let missing: Vec<String> = flags_in(&help(command))
            .into_iter()
            .filter(|f| f != "--help" && f != "--version" && !documented.contains(f))
            .collect();
        assert!(
            missing.is_empty(),
            "seesay {command}: {missing:?} are not in README.md or docs/"
        );
    }
}

#[test]
fn every_flag_of_the_readmes_serve_table_exists() {
    let readme = readme();
    let table = readme
        .split("`seesay serve` flags")
        .nth(1)
        .and_then(|rest| rest.split("How it keeps its promises").next())
        .expect("README has the serve flag table");
    let serve = flags_in(&help("serve"));
    let unknown: Vec<String> = flags_in(table).into_iter().filter(|f| !serve.contains(f)).collect();
    assert!(
        unknown.is_empty(),
        "the README's serve table names {unknown:?}, which serve does not take"
    );
}

#[test]
fn flags_are_found_in_text() {
    let found = flags_in("use `--max-body` or --data-dir, not a--b or ---x; --log-format.");
    assert_eq!(
        found.into_iter().collect::<Vec<_>>(),
        ["--data-dir", "--log-format", "--max-body"]
    );
}
