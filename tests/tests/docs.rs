//! The README and the pages under docs/ as a user reads them: every command their shell blocks
//! name (`scripts/…`, `target/release/…`) exists and answers `--help`, and every relative link
//! leads to a file that exists.

use e2e_tests::{bin_dir, build_binaries, workspace};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

/// README.md and every docs/*.md, with their text.
fn pages() -> Vec<(PathBuf, String)> {
    let root = workspace();
    let mut paths = vec![root.join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .expect("docs/")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    paths.extend(docs);
    paths
        .into_iter()
        .map(|p| {
            let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{p:?}: {e}"));
            (p, text)
        })
        .collect()
}

/// The lines of the shell blocks (```sh, ```bash) of a Markdown text.
fn shell_lines(text: &str) -> Vec<&str> {
    let mut lines = Vec::new();
    let mut shell = None;
    for line in text.lines() {
        let trimmed = line.trim_start();
        if let Some(lang) = trimmed.strip_prefix("```") {
            shell = match shell {
                None => Some(matches!(lang.trim(), "sh" | "bash" | "shell")),
                Some(_) => None,
            };
        } else if shell == Some(true) {
            lines.push(line);
        }
    }
    lines
}

/// The commands a line names: `scripts/NAME` and `target/release/NAME`.
fn commands(line: &str) -> Vec<String> {
    let mut found = Vec::new();
    for prefix in ["scripts/", "target/release/"] {
        let mut rest = line;
        while let Some(at) = rest.find(prefix) {
            let before = rest[..at].chars().last();
            let tail = &rest[at + prefix.len()..];
            let name: String = tail
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '-' || *c == '_')
                .collect();
            // `scripts/` inside another path (`../old/target/release`) is not a command.
            if !name.is_empty()
                && !matches!(before, Some(c) if c.is_ascii_alphanumeric() || c == '/' || c == '.' || c == '-')
            {
                found.push(format!("{prefix}{name}"));
            }
            rest = tail;
        }
    }
    found
}

#[test]
fn the_command_finder_reads_shell_blocks_only() {
    let text = "text scripts/not-this\n```sh\nscripts/launch configs/a.toml   # then scripts/plot\n\
                target/release/coordinator ctl --instance X top\n\
                scripts/bench-throughput target/release ../old/target/release\n```\n\
                ```text\nscripts/nor-this\n```\n";
    let named: BTreeSet<String> = shell_lines(text).into_iter().flat_map(commands).collect();
    let expected: BTreeSet<String> = [
        "scripts/launch",
        "scripts/plot",
        "target/release/coordinator",
        "scripts/bench-throughput",
    ]
    .map(String::from)
    .into();
    assert_eq!(named, expected);
}

#[test]
fn every_command_in_the_docs_exists_and_answers_help() {
    build_binaries();
    let root = workspace();
    let mut named = BTreeSet::new();
    for (path, text) in pages() {
        for line in shell_lines(&text) {
            for command in commands(line) {
                named.insert((command, path.clone()));
            }
        }
    }
    let scripts = named
        .iter()
        .filter(|(c, _)| c.starts_with("scripts/"))
        .count();
    assert!(
        scripts >= 5,
        "the docs name only {scripts} scripts: {named:?}"
    );
    let mut failures = Vec::new();
    let mut seen = BTreeSet::new();
    for (command, page) in &named {
        if !seen.insert(command.clone()) {
            continue;
        }
        let program = match command.strip_prefix("target/release/") {
            Some(binary) => bin_dir().join(binary),
            None => root.join(command),
        };
        if !program.is_file() {
            failures.push(format!("{command} (in {}): no such file", page.display()));
            continue;
        }
        let out = Command::new(&program)
            .arg("--help")
            .current_dir(&root)
            // The binaries are built (above): the scripts need not run cargo.
            .env("HEXAPOD_PREBUILT", "1")
            .output()
            .unwrap_or_else(|e| panic!("{command}: {e}"));
        if !out.status.success() || out.stdout.is_empty() {
            failures.push(format!(
                "{command} --help (in {}): {}, stdout {} bytes, stderr: {}",
                page.display(),
                out.status,
                out.stdout.len(),
                String::from_utf8_lossy(&out.stderr)
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// The relative targets of the Markdown links and images of a text: `[x](path)`,
/// `![x](path)`, without any `#anchor`.
fn links(text: &str) -> Vec<String> {
    let mut found = Vec::new();
    let mut rest = text;
    while let Some(at) = rest.find("](") {
        let tail = &rest[at + 2..];
        let end = tail.find(')').unwrap_or(tail.len());
        let target = &tail[..end];
        let path = target.split('#').next().unwrap_or("");
        if !path.is_empty() && !path.contains("://") && !path.contains(' ') {
            found.push(path.to_string());
        }
        rest = tail;
    }
    found
}

#[test]
fn every_relative_link_in_the_docs_leads_to_a_file() {
    let mut broken = Vec::new();
    let mut count = 0;
    for (page, text) in pages() {
        let dir = page.parent().unwrap_or(Path::new("."));
        for target in links(&text) {
            count += 1;
            if !dir.join(&target).exists() {
                broken.push(format!("{}: {target}", page.display()));
            }
        }
    }
    assert!(count > 20, "only {count} links found");
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
}
