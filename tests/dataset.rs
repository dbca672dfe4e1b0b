//! `inteliplan dataset generate` and `lint`: the generated conversations are the runtime's own
//! prompts (byte for byte), deterministic per seed, split seen/unseen disjointly, and lint clean.

mod common;

use std::path::Path;

use common::{Recorder, agent_with, root};
use inteliplan::agent::AgentConfig;
use inteliplan::dataset::{ChatRecord, GenerateArgs, RawRecord, Situation, generate, lint};
use inteliplan::llm::ScriptedModel;
use inteliplan::world::World;

fn read_raw(dir: &Path) -> Vec<RawRecord> {
    ["train", "test"]
        .iter()
        .flat_map(|s| {
            std::fs::read_to_string(dir.join("raw").join(format!("{s}.jsonl")))
                .unwrap()
                .lines()
                .map(|l| serde_json::from_str(l).unwrap())
                .collect::<Vec<RawRecord>>()
        })
        .collect()
}

#[test]
fn a_generated_dataset_is_the_runtime_s_own_text_deterministic_and_lint_clean() {
    let tmp = std::env::temp_dir().join(format!("inteliplan-dataset-{}", std::process::id()));
    let (a, b) = (tmp.join("a"), tmp.join("b"));
    let root = root();
    let args = |out| GenerateArgs {
        root: &root,
        out,
        seed: 7,
        size: 60,
        robot: "hsr",
    };
    let summary = generate(&args(&a)).unwrap();
    assert_eq!(summary.conversations, 60);
    assert!(summary.examples > 60, "failures add guidance turns");
    for s in Situation::ALL {
        assert!(
            summary.per_situation.get(s.name()).copied().unwrap_or(0) > 0,
            "{summary:?}"
        );
    }
    // Deterministic per seed.
    generate(&args(&b)).unwrap();
    for f in [
        "raw/train.jsonl",
        "raw/test.jsonl",
        "messages/train.jsonl",
        "summary.json",
    ] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
    // Seen and unseen objects are disjoint, and train holds only seen × seen.
    let seen: std::collections::BTreeSet<_> = summary.seen_objects.iter().collect();
    assert!(summary.unseen_objects.iter().all(|o| !seen.contains(o)));
    let records = read_raw(&a);
    let train = std::fs::read_to_string(a.join("raw/train.jsonl")).unwrap();
    for line in train.lines() {
        let r: RawRecord = serde_json::from_str(line).unwrap();
        assert!(r.seen_command && r.seen_object);
        assert!(seen.contains(&r.object));
    }
    // Lint clean.
    let world = World::load(&root.join("datasets/scenes/home.toml"), 0.215).unwrap();
    for f in ["raw/train.jsonl", "raw/test.jsonl"] {
        let (n, problems) = lint(&a.join(f), &world).unwrap();
        assert!(n > 0);
        assert!(problems.is_empty(), "{f}: {problems:?}");
    }
    // The chat view is the raw prompt without the few-shot preamble.
    let chat = std::fs::read_to_string(a.join("messages/train.jsonl")).unwrap();
    let first: ChatRecord = serde_json::from_str(chat.lines().next().unwrap()).unwrap();
    let roles: Vec<&str> = first.messages.iter().map(|m| m.role.as_str()).collect();
    assert_eq!(roles, ["system", "user", "assistant"]);
    let r0: RawRecord = serde_json::from_str(train.lines().next().unwrap()).unwrap();
    assert!(r0.prompt.ends_with(&first.messages[1].content));
    assert_eq!(first.messages[2].content, r0.completion);
    // Byte for byte what a live session prompts: the same first line, in a fresh agent (the
    // scripted test double answering the dataset's target), gives the same prompt.
    let mut checked = 0;
    for r in records.iter().filter(|r| {
        r.turn == 0 && matches!(r.situation, Situation::NoFailure | Situation::VisionFailure)
    }) {
        let user = r
            .prompt
            .rsplit("<user> ")
            .next()
            .unwrap()
            .lines()
            .next()
            .unwrap();
        // As the generator runs it: the dataset's seed, asking at once (the thesis's protocol).
        let mut live = agent_with(
            ScriptedModel::new([r.completion.clone()]),
            AgentConfig {
                seed: 7,
                autonomous_retries: false,
                ..AgentConfig::default()
            },
            &root.join("datasets/scenes/home.toml"),
        );
        if r.situation == Situation::VisionFailure {
            live.fault(&format!("hide {}", r.object)).unwrap();
        }
        live.handle(user, &mut Recorder::default()).unwrap();
        assert_eq!(live.last_turn().prompt.as_deref(), Some(r.prompt.as_str()));
        assert_eq!(
            live.last_turn().answer.as_ref().map(|a| a.text.as_str()),
            Some(r.completion.as_str())
        );
        checked += 1;
    }
    assert!(checked >= 10, "{checked}");
    std::fs::remove_dir_all(&tmp).ok();
}
