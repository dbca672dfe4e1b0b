//! `inteliplan dataset generate` and `lint`: the generated conversations are the runtime's own
//! prompts (byte for byte), deterministic per seed, split seen/unseen disjointly (objects,
//! templates and a whole scene), lint clean, and every target is an answer of its turn's grammar.

use crate::common::{Recorder, read_raw, root};
use inteliplan::adapters::llm::ScriptedModel;
use inteliplan::agent::{Agent, AgentConfig};
use inteliplan::domain::prompt::PromptBook;
use inteliplan::front::dataset::{
    ChatRecord, DataSeed, GenerateArgs, HELD_OUT_SCENE, generate, is_held_out, lint, load_scene,
    scene_names,
};
use inteliplan::motion::robot::Robot;

#[test]
fn a_generated_dataset_is_the_runtime_s_own_text_deterministic_and_lint_clean() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let root = root();
    let args = |out| GenerateArgs {
        root: &root,
        out,
        seed: 7,
        size: 150,
        robot: "hsr",
        training_homes: inteliplan::front::dataset::TRAINING_HOMES,
    };
    let summary = generate(&args(&a)).unwrap();
    assert_eq!(summary.conversations, 150);
    assert!(summary.examples > 150, "failures add guidance turns");
    for s in ["no failure", "vision failure", "execution failure"] {
        assert!(
            summary.per_situation.get(s).copied().unwrap_or(0) > 0,
            "{s}: {summary:?}"
        );
    }
    assert!(summary.per_family.len() >= 15, "{:?}", summary.per_family);
    // Every scene file and every held-out generated home has conversations.
    assert_eq!(
        summary.per_scene.len(),
        scene_names(DataSeed::new(7)).len(),
        "{:?}",
        summary.per_scene
    );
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
    // Train holds only seen scene × seen command × seen object; the held-out scene is only in
    // test; the loft (the natural-language suite's) is nowhere.
    let train = read_raw(&a, "train");
    let test = read_raw(&a, "test");
    assert!(!train.is_empty() && !test.is_empty());
    for r in &train {
        assert!(r.seen_scene && r.seen_command && r.seen_object, "{}", r.id);
        assert!(!is_held_out(&r.scene), "{}", r.id);
    }
    assert!(test.iter().any(|r| r.scene == HELD_OUT_SCENE));
    assert!(
        test.iter()
            .any(|r| is_held_out(&r.scene) && r.scene.starts_with("generated-")),
        "generated homes are held out too"
    );
    assert!(
        train.iter().any(|r| r.scene.starts_with("generated-")),
        "and others are trained in"
    );
    // An object's name is seen or unseen in every scene alike.
    let mut seen_as: std::collections::BTreeMap<&str, bool> = Default::default();
    for r in train.iter().chain(&test).filter(|r| !r.object.is_empty()) {
        assert_eq!(
            *seen_as.entry(r.object.as_str()).or_insert(r.seen_object),
            r.seen_object,
            "{}: {}",
            r.id,
            r.object
        );
    }
    assert!(train.iter().chain(&test).all(|r| r.scene != "loft"));
    // Lint clean.
    for f in ["raw/train.jsonl", "raw/test.jsonl"] {
        let (n, problems) = lint(&a.join(f), &root).unwrap();
        assert!(n > 0);
        assert!(problems.is_empty(), "{f}: {problems:?}");
    }
    // The targets are goals and honest failures in several forms, not one answer.
    let kinds: std::collections::BTreeSet<&str> = train
        .iter()
        .chain(&test)
        .map(|r| {
            let c = r.completion.trim();
            match c.split(' ').next().unwrap() {
                "cannot" => c.split(':').next().unwrap().rsplit(' ').nth(1).unwrap_or(c),
                w => w,
            }
        })
        .collect();
    assert!(kinds.len() >= 10, "{kinds:?}");
    assert!(
        train
            .iter()
            .chain(&test)
            .any(|r| r.completion.contains("; ")),
        "several goals"
    );
    // The chat view is the raw prompt without the few-shot preamble.
    let chat = std::fs::read_to_string(a.join("messages/train.jsonl")).unwrap();
    let first: ChatRecord = serde_json::from_str(chat.lines().next().unwrap()).unwrap();
    let roles: Vec<&str> = first.messages.iter().map(|m| m.role.as_str()).collect();
    assert_eq!(roles, ["system", "user", "assistant"]);
    assert!(train[0].prompt.ends_with(&first.messages[1].content));
    assert_eq!(first.messages[2].content, train[0].completion);
    // Byte for byte what a live session prompts: the same first line, in a fresh agent on the
    // same scene (the scripted test double answering the dataset's target), gives the same
    // prompt, and the target is in that turn's grammar.
    let mut checked = 0;
    for r in train
        .iter()
        .chain(&test)
        .filter(|r| r.turn == 0 && r.situation == "no failure" && !r.staged)
    {
        let user = r
            .prompt
            .rsplit("<user> ")
            .next()
            .unwrap()
            .lines()
            .next()
            .unwrap();
        // As the generator runs it: the dataset's seed, asking at once (the thesis's protocol).
        let robot = Robot::load(&root.join("robots/hsr")).unwrap();
        let mut live = Agent::new(
            load_scene(&root, &r.scene, robot.config.base_radius_m).unwrap(),
            &robot,
            ScriptedModel::new([r.completion.clone()]),
            PromptBook::load(&root.join("prompts")).unwrap(),
            AgentConfig {
                seed: 7,
                autonomous_retries: false,
                ..AgentConfig::default()
            },
        );
        live.handle(user, &mut Recorder::default()).unwrap();
        assert_eq!(live.last_turn().prompt.as_deref(), Some(r.prompt.as_str()));
        assert_eq!(
            live.last_turn().answer.as_ref().map(|a| a.text.as_str()),
            Some(r.completion.as_str())
        );
        checked += 1;
        if checked == 30 {
            break;
        }
    }
    assert!(checked >= 10, "{checked}");
    // Most conversations run in a relabelled or restaged copy of their scene.
    let staged = train.iter().chain(&test).filter(|r| r.staged).count();
    assert!(staged * 2 > train.len() + test.len(), "{staged} staged");
}
