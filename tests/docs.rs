//! The documents stay true to the program: every relative link of the README
//! and of `docs/` points at a file that exists, and the metric definitions in
//! `docs/filters.md` are the ones `evaluate --help` prints; the configuration
//! files the docs show are ones the server takes.

use std::path::Path;
use std::process::Command;

use crate::util::{bin, root};

/// The targets of `[text](target)` and `![alt](target)` links that are not
/// URLs: (file, anchor), the file empty for a link within the page.
fn relative_links(markdown: &str) -> Vec<(String, Option<String>)> {
    let mut out = Vec::new();
    let mut rest = markdown;
    while let Some(i) = rest.find("](") {
        rest = &rest[i + 2..];
        let Some(end) = rest.find(')') else { break };
        let target = &rest[..end];
        if !target.contains("://") && !target.is_empty() {
            let (file, anchor) = match target.split_once('#') {
                Some((f, a)) => (f, Some(a.to_owned())),
                None => (target, None),
            };
            out.push((file.to_owned(), anchor));
        }
        rest = &rest[end..];
    }
    out
}

/// The anchors of a Markdown page as GitHub makes them: each heading's slug
/// (lower case; letters, digits, `-` and `_` kept, a space made `-`, the rest
/// dropped; a repeated slug gets `-1`, `-2`, …) and every `<a id="…">`.
fn anchors(markdown: &str) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    let mut fenced = false;
    for line in markdown.lines() {
        if line.starts_with("```") {
            fenced = !fenced;
        }
        if !fenced && line.starts_with('#') {
            let title = line.trim_start_matches('#').trim();
            let slug: String = title
                .to_lowercase()
                .chars()
                .filter_map(|c| match c {
                    ' ' => Some('-'),
                    c if c.is_alphanumeric() || c == '-' || c == '_' => Some(c),
                    _ => None,
                })
                .collect();
            let n = out.iter().filter(|a| **a == slug).count();
            out.push(if n == 0 {
                slug.clone()
            } else {
                format!("{slug}-{n}")
            });
        }
        let mut rest = line;
        while let Some(i) = rest.find("<a id=\"") {
            rest = &rest[i + 7..];
            if let Some(end) = rest.find('"') {
                out.push(rest[..end].to_owned());
            }
        }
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
        for (link, anchor) in relative_links(&text) {
            let target = if link.is_empty() {
                file.clone()
            } else {
                dir.join(&link)
            };
            assert!(
                target.exists(),
                "{}: link `{link}` points at nothing",
                file.display()
            );
            if let Some(anchor) = anchor.filter(|_| target.extension().is_some_and(|x| x == "md")) {
                let page = std::fs::read_to_string(&target).unwrap();
                assert!(
                    anchors(&page).contains(&anchor),
                    "{}: link `{link}#{anchor}`: no such heading or anchor in {}",
                    file.display(),
                    target.display()
                );
            }
            checked += 1;
        }
    }
    assert!(
        checked >= 10,
        "only {checked} links found: is the parser broken?"
    );
}

#[test]
fn anchors_are_githubs_slugs_works() {
    let page = "# Observability: metrics, record & replay, check\n## `encoder-estimator check`\n\
                ```sh\n# not a heading\n```\n## Gain design\n## Gain design\n| <a id=\"two\"></a>x |\n";
    assert_eq!(
        anchors(page),
        [
            "observability-metrics-record--replay-check",
            "encoder-estimator-check",
            "gain-design",
            "gain-design-1",
            "two"
        ]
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

/// The bodies of the shell heredocs `cat > PATH <<'TAG'` … `TAG` in `markdown`.
fn heredocs(markdown: &str) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut lines = markdown.lines();
    while let Some(line) = lines.next() {
        let Some(rest) = line.trim().strip_prefix("cat > ") else {
            continue;
        };
        let Some((path, tag)) = rest.split_once(" <<'") else {
            continue;
        };
        let tag = tag.trim_end_matches('\'');
        let body: Vec<&str> = lines.by_ref().take_while(|l| l.trim() != tag).collect();
        out.push((path.to_owned(), body.join("\n")));
    }
    out
}

#[test]
fn deploy_recipe_writes_the_config_it_names_and_the_docs_configs_parse_works() {
    let deploy = std::fs::read_to_string(root().join("docs/deploy.md")).unwrap();
    let files = heredocs(&deploy);
    let env = files
        .iter()
        .find(|(p, _)| p.ends_with(".env"))
        .expect("the recipe writes the unit's .env file");
    // EE_ARGS=--config PATH …
    let words: Vec<&str> = env.1.split([' ', '=', '\n']).collect();
    let configs: Vec<&str> = words
        .windows(2)
        .filter(|w| w[0] == "--config")
        .map(|w| w[1])
        .collect();
    assert_eq!(configs.len(), 1, "EE_ARGS gives one --config: {}", env.1);
    let (_, text) = files
        .iter()
        .find(|(p, _)| p == configs[0])
        .unwrap_or_else(|| {
            panic!(
                "EE_ARGS names --config {}, which the recipe never writes",
                configs[0]
            )
        });
    let cfg = encoder_estimator::config::ServerConfig::from_toml(text, configs[0])
        .unwrap_or_else(|e| panic!("{}: {e}", configs[0]));
    assert!(!cfg.axes.is_empty());
    // server.md's example configuration is one the server takes.
    let server = std::fs::read_to_string(root().join("docs/server.md")).unwrap();
    let block = server
        .split("```toml\n")
        .nth(1)
        .and_then(|b| b.split("```").next())
        .expect("server.md's toml example");
    let cfg = encoder_estimator::config::ServerConfig::from_toml(block, "server.md")
        .unwrap_or_else(|e| panic!("server.md's example: {e}"));
    let names: Vec<&str> = cfg.axes.iter().map(|a| a.name.as_str()).collect();
    assert_eq!(names, ["spindle", "table"]);
}
