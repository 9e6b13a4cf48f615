//! The README and `docs/` stand on their own: every link points into the repository (to
//! a file that exists, and to a heading that exists when it names one) or to a public
//! upstream project.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// Where a link may leave the repository: the public projects the docs name.
const UPSTREAM_HOSTS: &[&str] = &["https://github.com/"];

fn documents() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = vec![root.join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    files.extend(docs);
    files
}

/// The targets of the Markdown links and images of `text`: `[..](target)`, `<scheme:..>`.
fn links(text: &str) -> Vec<String> {
    let mut found = Vec::new();
    let mut rest = text;
    while let Some(at) = rest.find("](") {
        rest = &rest[at + 2..];
        if let Some(end) = rest.find(')') {
            found.push(rest[..end].trim().to_string());
        }
    }
    let mut rest = text;
    while let Some(at) = rest.find("<http") {
        rest = &rest[at + 1..];
        if let Some(end) = rest.find('>') {
            found.push(rest[..end].to_string());
        }
    }
    found
}

/// GitHub's anchors of a document's headings: lower case, spaces to `-`, punctuation dropped.
fn anchors(text: &str) -> BTreeSet<String> {
    let mut in_code = false;
    let mut anchors = BTreeSet::new();
    for line in text.lines() {
        if line.starts_with("```") {
            in_code = !in_code;
        }
        if in_code || !line.starts_with('#') {
            continue;
        }
        let heading = line.trim_start_matches('#').trim().to_lowercase();
        let anchor: String = heading
            .chars()
            .filter_map(|c| match c {
                ' ' => Some('-'),
                c if c.is_alphanumeric() || c == '-' || c == '_' => Some(c),
                _ => None,
            })
            .collect();
        anchors.insert(anchor);
    }
    anchors
}

#[test]
fn every_link_stays_in_the_repository_or_goes_to_a_public_upstream() {
    let mut checked = 0;
    for document in documents() {
        let text = std::fs::read_to_string(&document).unwrap();
        for link in links(&text) {
            checked += 1;
            if link.contains("://") {
                assert!(
                    UPSTREAM_HOSTS.iter().any(|host| link.starts_with(host)),
                    "{}: {link} leaves the repository for a place that is not a public upstream",
                    document.display()
                );
                continue;
            }
            let (file, anchor) = link.split_once('#').unwrap_or((&link, ""));
            let target = if file.is_empty() {
                document.clone()
            } else {
                document.parent().unwrap().join(file)
            };
            assert!(target.exists(), "{}: {link} names no file", document.display());
            if !anchor.is_empty() {
                let headings = anchors(&std::fs::read_to_string(&target).unwrap());
                assert!(
                    headings.contains(anchor),
                    "{}: {link} names no heading of {}",
                    document.display(),
                    target.display()
                );
            }
        }
    }
    assert!(checked > 40, "only {checked} links were found");
}

#[test]
fn anchors_are_made_as_github_makes_them() {
    let found = anchors("# Look at it: `/ui`\n## Scaling out: Postgres and replicas\n```\n# not a heading\n```");
    assert_eq!(
        found,
        BTreeSet::from([
            "look-at-it-ui".to_string(),
            "scaling-out-postgres-and-replicas".to_string()
        ])
    );
    assert_eq!(
        links("see [a](docs/a.md#b) and ![p](x.jpg) <https://github.com/x>"),
        ["docs/a.md#b", "x.jpg", "https://github.com/x"]
    );
}
