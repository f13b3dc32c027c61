//! Every relative link in the README and the documentation resolves: the file (or folder)
//! exists, and a `#fragment` names a heading of the file it points into (GitHub's anchors).
//! The README is a guide that links to its detail; a moved or renamed section must not leave a
//! link that goes nowhere.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

/// The documents checked: the README, docs/, and the two guides beside them.
fn documents() -> Vec<PathBuf> {
    let root = repo();
    let mut v = vec![root.join("README.md"), root.join("ARCHITECTURE.md"), root.join("deploy/README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .expect("a docs/ folder")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    v.extend(docs);
    v
}

/// The lines of `text` outside fenced code blocks, with inline code spans blanked.
fn prose(text: &str) -> Vec<String> {
    let mut fence = false;
    let mut out = Vec::new();
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            fence = !fence;
            continue;
        }
        if fence {
            continue;
        }
        let mut kept = String::new();
        let mut code = false;
        for c in line.chars() {
            if c == '`' {
                code = !code;
            } else if !code {
                kept.push(c);
            }
        }
        out.push(kept);
    }
    out
}

/// Link targets: what stands between `](` and the closing `)` (a title after a space dropped).
fn links(text: &str) -> Vec<String> {
    let mut v = Vec::new();
    for line in prose(text) {
        let mut rest = line.as_str();
        while let Some(i) = rest.find("](") {
            let after = &rest[i + 2..];
            let Some(end) = after.find(')') else { break };
            let target = after[..end].split_whitespace().next().unwrap_or("").to_string();
            v.push(target);
            rest = &after[end..];
        }
    }
    v
}

/// GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens.
fn slug(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-' || *c == '_')
        .map(|c| if c == ' ' { '-' } else { c })
        .collect()
}

/// The anchors of a markdown file's headings (repeats get GitHub's `-1`, `-2`, ...).
fn anchors(text: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut fence = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            fence = !fence;
        }
        if fence || !line.starts_with('#') {
            continue;
        }
        let s = slug(line.trim_start_matches('#'));
        let mut a = s.clone();
        let mut k = 0;
        while seen.contains(&a) {
            k += 1;
            a = format!("{s}-{k}");
        }
        seen.insert(a);
    }
    seen
}

#[test]
fn every_relative_link_in_the_readme_and_docs_resolves() {
    let mut broken = Vec::new();
    let mut checked = 0;
    for doc in documents() {
        let text = std::fs::read_to_string(&doc).unwrap_or_else(|e| panic!("{}: {e}", doc.display()));
        for target in links(&text) {
            if target.is_empty() || target.contains("://") || target.starts_with("mailto:") {
                continue;
            }
            checked += 1;
            let (path, fragment) = match target.split_once('#') {
                Some((p, f)) => (p, Some(f)),
                None => (target.as_str(), None),
            };
            let file = if path.is_empty() { doc.clone() } else { doc.parent().unwrap().join(path) };
            if !file.exists() {
                broken.push(format!("{}: {target} (no {})", doc.display(), file.display()));
                continue;
            }
            if let Some(f) = fragment {
                let into = std::fs::read_to_string(&file).unwrap_or_default();
                if !anchors(&into).contains(f) {
                    broken.push(format!("{}: {target} (no heading with the anchor #{f})", doc.display()));
                }
            }
        }
    }
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
    assert!(checked > 20, "the links were read ({checked})");
}

#[test]
fn the_checker_finds_links_and_anchors_as_github_does() {
    let text = "# Mining throughput\n## One build for both\n## A, b (c)\n## A, b (c)\n```\n[no](x.md)\n```\n\
                see [a](docs/a.md#one-build-for-both) and ![img](p.png \"t\") and `[code](y.md)`\n";
    assert_eq!(links(text), ["docs/a.md#one-build-for-both", "p.png"]);
    let a = anchors(text);
    for want in ["mining-throughput", "one-build-for-both", "a-b-c", "a-b-c-1"] {
        assert!(a.contains(want), "{want} in {a:?}");
    }
}
