//! Modules import only their own layer or lower ones (ARCHITECTURE.md).

use std::path::Path;

fn layer(module: &str) -> Option<usize> {
    Some(match module {
        "cli" | "repl" | "replay" | "script" | "dataset" | "eval" | "bench" | "picture"
        | "finetune" => 5,
        "agent" => 4,
        "llm" | "vision" | "bridge" | "recording" => 3,
        "skills" | "plan" | "answer" | "prompt" | "world" | "feasibility" => 2,
        "robot" | "motion" | "reach" => 1,
        "geometry" | "paths" => 0,
        _ => return None,
    })
}

#[test]
fn imports_point_downwards() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    let mut dirs = vec![src.clone()];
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
    let mut checked = 0;
    for f in files {
        let rel = f.strip_prefix(&src).unwrap();
        let own = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_str()
            .unwrap()
            .trim_end_matches(".rs")
            .to_string();
        let Some(own_layer) = layer(&own) else {
            continue;
        };
        let text = std::fs::read_to_string(&f).unwrap();
        for (n, line) in text.lines().enumerate() {
            let Some(rest) = line.trim().strip_prefix("use crate::") else {
                continue;
            };
            let target: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            let target_layer = layer(&target)
                .unwrap_or_else(|| panic!("{}:{}: unknown module {target}", f.display(), n + 1));
            assert!(
                target_layer <= own_layer,
                "{}:{}: {own} (layer {own_layer}) imports {target} (layer {target_layer})",
                f.display(),
                n + 1
            );
            checked += 1;
        }
        assert!(
            text.trim_start().starts_with("//!"),
            "{} has no //! module doc",
            f.display()
        );
    }
    assert!(checked > 20, "only {checked} imports found");
}
