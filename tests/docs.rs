//! The documents stay true to the program: every relative link of the README
//! and of `docs/` points at a file that exists, and the metric definitions in
//! `docs/filters.md` are the ones `evaluate --help` prints.

use std::path::Path;
use std::process::Command;

use crate::util::{bin, root};

/// The targets of `[text](target)` and `![alt](target)` links that are not URLs or anchors.
fn relative_links(markdown: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = markdown;
    while let Some(i) = rest.find("](") {
        rest = &rest[i + 2..];
        let Some(end) = rest.find(')') else { break };
        let target = &rest[..end];
        if !target.contains("://") && !target.starts_with('#') && !target.is_empty() {
            out.push(target.split('#').next().unwrap_or(target).to_owned());
        }
        rest = &rest[end..];
    }
    out
}

#[test]
fn docs_relative_links_resolve_works() {
    let mut files = vec![root().join("README.md")];
    for e in std::fs::read_dir(root().join("docs")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "md") {
            files.push(p);
        }
    }
    let mut checked = 0;
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        let dir = file.parent().unwrap_or(Path::new("."));
        for link in relative_links(&text) {
            assert!(
                dir.join(&link).exists(),
                "{}: link `{link}` points at nothing",
                file.display()
            );
            checked += 1;
        }
    }
    assert!(
        checked >= 10,
        "only {checked} links found: is the parser broken?"
    );
}

#[test]
fn docs_metrics_are_the_evaluate_help_text_works() {
    let help = Command::new(bin())
        .args(["evaluate", "--help"])
        .output()
        .unwrap();
    let help = String::from_utf8(help.stdout).unwrap();
    let doc = std::fs::read_to_string(root().join("docs/filters.md")).unwrap();
    let section = doc
        .split("## `evaluate` metrics")
        .nth(1)
        .expect("docs/filters.md has an `evaluate` metrics section");
    let block = section
        .split("```")
        .nth(1)
        .expect("a code block with the metric definitions");
    let lines: Vec<&str> = block
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    assert!(lines.len() >= 5, "{lines:?}");
    let help_lines: Vec<&str> = help.lines().map(str::trim).collect();
    for line in lines {
        assert!(
            help_lines.contains(&line),
            "docs/filters.md says `{line}`, which `evaluate --help` does not"
        );
    }
}
