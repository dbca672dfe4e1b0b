//! Modules use only their own layer or lower ones. The layers and their folders are the table in
//! ARCHITECTURE.md, read here; every `crate::` and `super::` path in the code is checked against
//! it: `use` lines, grouped `use crate::{…}`, `pub use` and paths written inline.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Names at the crate root that any layer may use: the unit tests' fixtures, the logger set-up.
const ROOT_ITEMS: [&str; 2] = ["testing", "init_logging"];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// ARCHITECTURE.md's layer table: top-level name under `src/` → rank (higher uses lower).
fn layer_table(text: &str) -> BTreeMap<String, usize> {
    let mut out = BTreeMap::new();
    let mut rows = text
        .lines()
        .skip_while(|l| !l.starts_with("| rank | layer | folder |"))
        .skip(2);
    for row in rows.by_ref().take_while(|l| l.starts_with('|')) {
        let cells: Vec<&str> = row.split('|').map(str::trim).collect();
        let rank: usize = cells[1]
            .parse()
            .unwrap_or_else(|_| panic!("bad rank in {row}"));
        let folder = cells[3].trim_matches('`');
        let name = folder
            .strip_prefix("src/")
            .unwrap_or_else(|| panic!("folder {folder} is not under src/"))
            .trim_end_matches('/')
            .trim_end_matches(".rs");
        out.insert(name.to_string(), rank);
    }
    assert!(out.len() >= 3, "ARCHITECTURE.md has no layer table");
    out
}

/// The module path of a file under `src/` (`front/bench/motion.rs` → front, bench, motion).
fn module_path(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_str().unwrap().to_string())
        .collect();
    let last = parts.pop().unwrap();
    if last != "mod.rs" {
        parts.push(last.trim_end_matches(".rs").to_string());
    }
    parts
}

fn ident(s: &str) -> &str {
    let end = s
        .find(|c: char| !(c.is_alphanumeric() || c == '_'))
        .unwrap_or(s.len());
    &s[..end]
}

/// The top-level names a path starting at `rest` (just after `crate::`) reaches: one, or each
/// item of a group `{a::x, b::{y, z}}`.
fn targets(rest: &str) -> Vec<String> {
    let Some(group) = rest.strip_prefix('{') else {
        return vec![ident(rest).to_string()];
    };
    let mut out = Vec::new();
    let (mut depth, mut start) = (0usize, 0usize);
    for (i, c) in group.char_indices() {
        match c {
            '{' => depth += 1,
            '}' if depth == 0 => {
                out.push(ident(group[start..].trim_start()).to_string());
                break;
            }
            '}' => depth -= 1,
            ',' if depth == 0 => {
                out.push(ident(group[start..].trim_start()).to_string());
                start = i + 1;
            }
            _ => {}
        }
    }
    out.retain(|t| !t.is_empty());
    out
}

/// Every top-level name the code of a file at module path `own` reaches through `crate::`, or
/// through enough `super::` to leave its layer, with its line. Comments are not code.
fn crate_paths(own: &[String], text: &str) -> Vec<(usize, String)> {
    // A file's text with comments cut and lines joined, so a group may span lines.
    let mut code = String::new();
    let mut line_starts = Vec::new();
    for line in text.lines() {
        line_starts.push(code.len());
        code.push_str(line.split("//").next().unwrap());
        code.push('\n');
    }
    let line_at = |offset: usize| line_starts.partition_point(|&s| s <= offset);
    let boundary = |i: usize| {
        i == 0
            || !code[..i]
                .chars()
                .next_back()
                .is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':')
    };
    let mut out = Vec::new();
    for (i, _) in code.match_indices("crate::") {
        if boundary(i) {
            for t in targets(&code[i + "crate::".len()..]) {
                out.push((line_at(i), t));
            }
        }
    }
    let inline = inline_modules(&code);
    for (i, _) in code.match_indices("super::") {
        if !boundary(i) {
            continue;
        }
        let mut at = i;
        let mut module = own.to_vec();
        // Inside `mod tests { … }` the first `super` only leaves that module.
        module.extend((0..inline(i)).map(|_| String::new()));
        while code[at..].starts_with("super::") {
            at += "super::".len();
            module.pop();
        }
        if module.is_empty() {
            for t in targets(&code[at..]) {
                out.push((line_at(i), t));
            }
        }
    }
    out
}

/// For a file's code, how many inline modules (`mod tests { … }`) enclose each offset.
fn inline_modules(code: &str) -> impl Fn(usize) -> usize {
    // (offset, depth of inline modules from there on), in order.
    let mut changes = vec![(0usize, 0usize)];
    let mut stack: Vec<bool> = Vec::new();
    let mut mod_pending = false;
    let bytes = code.as_bytes();
    for (i, c) in code.char_indices() {
        if code[i..].starts_with("mod ") && (i == 0 || !bytes[i - 1].is_ascii_alphanumeric()) {
            let rest = code[i + 4..].trim_start();
            let name = ident(rest);
            mod_pending = !name.is_empty() && rest[name.len()..].trim_start().starts_with('{');
        }
        match c {
            '{' => {
                stack.push(std::mem::take(&mut mod_pending));
                changes.push((i + 1, stack.iter().filter(|&&m| m).count()));
            }
            '}' => {
                stack.pop();
                changes.push((i + 1, stack.iter().filter(|&&m| m).count()));
            }
            ';' => mod_pending = false,
            _ => {}
        }
    }
    move |offset| changes[changes.partition_point(|&(at, _)| at <= offset) - 1].1
}

/// What breaks the layering in one file: `rel` under `src/`, its text, the layer table.
fn violations(rel: &Path, text: &str, layers: &BTreeMap<String, usize>) -> (usize, Vec<String>) {
    let own = module_path(rel);
    let own_layer = &own[0];
    let Some(&own_rank) = layers.get(own_layer) else {
        return (0, vec![format!("src/{}: in no layer", rel.display())]);
    };
    let mut bad = Vec::new();
    let paths = crate_paths(&own, text);
    for (line, target) in &paths {
        if ROOT_ITEMS.contains(&target.as_str()) || target == "self" {
            continue;
        }
        match layers.get(target) {
            None => bad.push(format!(
                "src/{}:{line}: crate::{target} is in no layer",
                rel.display()
            )),
            Some(&rank) if rank > own_rank => bad.push(format!(
                "src/{}:{line}: {own_layer} (layer {own_rank}) uses {target} (layer {rank})",
                rel.display()
            )),
            Some(_) => {}
        }
    }
    (paths.len(), bad)
}

fn source_files(dir: &Path) -> Vec<PathBuf> {
    let mut files = Vec::new();
    let mut dirs = vec![dir.to_path_buf()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                dirs.push(p)
            } else if p.extension().is_some_and(|x| x == "rs") {
                files.push(p)
            }
        }
    }
    files.sort();
    files
}

#[test]
fn every_crate_path_points_downwards() {
    let text = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let layers = layer_table(&text);
    let src = root().join("src");
    let (mut checked, mut bad) = (0, Vec::new());
    for f in source_files(&src) {
        let rel = f.strip_prefix(&src).unwrap();
        if rel == Path::new("lib.rs") || rel == Path::new("main.rs") {
            continue;
        }
        let text = std::fs::read_to_string(&f).unwrap();
        assert!(
            text.trim_start().starts_with("//!"),
            "{} has no //! module doc",
            f.display()
        );
        let (n, v) = violations(rel, &text, &layers);
        checked += n;
        bad.extend(v);
    }
    assert!(bad.is_empty(), "layering broken:\n{}", bad.join("\n"));
    assert!(checked > 200, "only {checked} crate paths found");
}

#[test]
fn the_code_map_matches_the_folders() {
    let text = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let layers = layer_table(&text);
    let src = root().join("src");
    for entry in std::fs::read_dir(&src).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        let module = name.trim_end_matches(".rs");
        if name == "lib.rs" || name == "main.rs" {
            continue;
        }
        assert!(
            layers.contains_key(module),
            "src/{name} is in no layer of ARCHITECTURE.md"
        );
    }
    for layer in layers.keys() {
        let dir = src.join(layer);
        if !dir.is_dir() {
            assert!(
                src.join(format!("{layer}.rs")).is_file(),
                "ARCHITECTURE.md names src/{layer}, which does not exist"
            );
            continue;
        }
        for entry in std::fs::read_dir(&dir).unwrap() {
            let name = entry.unwrap().file_name().into_string().unwrap();
            if name == "mod.rs" {
                continue;
            }
            let module = format!("`{layer}::{}`", name.trim_end_matches(".rs"));
            assert!(
                text.contains(&module),
                "ARCHITECTURE.md's code map does not name {module} (src/{layer}/{name})"
            );
        }
    }
    // Every module the code map names is a file or folder.
    for row in text.lines().filter(|l| l.starts_with('|')) {
        let Some(cell) = row.split('|').nth(2).map(str::trim) else {
            continue;
        };
        let Some(path) = cell.strip_prefix('`').and_then(|c| c.strip_suffix('`')) else {
            continue;
        };
        let Some((layer, module)) = path.split_once("::") else {
            continue;
        };
        let base = src.join(layer).join(module.replace("::", "/"));
        assert!(
            base.with_extension("rs").is_file() || base.is_dir(),
            "ARCHITECTURE.md names {path}, which is no module under src/"
        );
    }
}

fn planted(rel: &str, text: &str) -> Vec<String> {
    let layers: BTreeMap<String, usize> =
        [("front", 3), ("adapters", 2), ("domain", 1), ("common", 0)]
            .map(|(n, r)| (n.to_string(), r))
            .into();
    violations(Path::new(rel), text, &layers).1
}

#[test]
fn a_planted_violation_is_found_wherever_the_path_is_written() {
    // An inline path, a grouped use, a pub use, a path leaving the layer by super.
    let inline = planted(
        "domain/world/mod.rs",
        "//! doc\nfn f() {\n    crate::front::cli::run();\n}\n",
    );
    assert_eq!(
        inline,
        ["src/domain/world/mod.rs:3: domain (layer 1) uses front (layer 3)"]
    );
    let grouped = planted(
        "domain/plan.rs",
        "use crate::{common::geometry::Pose2,\n    adapters::{llm::Llm, vision}};\n",
    );
    assert_eq!(
        grouped,
        ["src/domain/plan.rs:1: domain (layer 1) uses adapters (layer 2)"]
    );
    assert_eq!(
        planted("common/geometry.rs", "pub use crate::domain::world::World;").len(),
        1
    );
    assert_eq!(
        planted(
            "domain/world/condition.rs",
            "use super::super::super::front::cli;"
        )
        .len(),
        1
    );
    assert_eq!(
        planted("domain/world/condition.rs", "use super::super::plan;"),
        Vec::<String>::new()
    );
    assert_eq!(
        planted("adapters/llm/mod.rs", "use crate::nowhere::X;").len(),
        1
    );
    // In a test module `super` is the file's own module; one more leaves it.
    let tests = "fn f() {}\n#[cfg(test)]\nmod tests {\n    use super::f;\n    use super::super::super::front::cli;\n}\n";
    assert_eq!(
        planted("common/geometry.rs", tests),
        ["src/common/geometry.rs:5: common (layer 0) uses front (layer 3)"]
    );
    // Downward paths and paths in comments are fine.
    assert!(planted(
        "front/cli.rs",
        "use crate::domain::world; // crate::front\n/// [`crate::front::repl`]\nfn f() { crate::common::geometry::wrap_angle(0.0); }"
    )
    .is_empty());
    assert!(
        planted(
            "domain/world/mod.rs",
            "/// see crate::front::cli\nfn f() {}"
        )
        .is_empty()
    );
}
