//! The real embedded model (Gemma 3 270M through llama.cpp), greedy: every answer must parse and
//! its plan must execute. This checks structure, not that a 270M base model picks the ideal plan;
//! the answers are printed so a run shows what the model said. Needs `make model` (run by
//! `make test`).

use crate::common;

use crate::common::{Recorder, agent, root};
use inteliplan::adapters::llm::{LanguageModel, LlamaRuntime, Manifest, Mode, RuntimeOptions};
use inteliplan::agent::Outcome;
use inteliplan::domain::world::{Location, ObjectId, SiteId};

/// The embedded model on the real runtime.
fn embedded() -> LlamaRuntime {
    common::embedded_runtime()
}

/// The shipped adapter, as `make run` starts it: what the person means, decided by the model.
#[test]
fn a_short_dialogue_on_the_embedded_model() {
    let (runtime, book) = common::shipped_model();
    let mut a =
        common::agent_with_prompts(runtime, book, &root().join("datasets/scenes/home.toml"));

    let mut turn = |line: &str| {
        let mut rec = Recorder::default();
        let out = a
            .handle(line, &mut rec)
            .unwrap_or_else(|e| panic!("{line}: {e:#}"));
        println!("you> {line}");
        for l in &rec.lines {
            println!("{l}");
        }
        // Whatever ran, ran to the end: no step failed.
        assert!(
            !rec.lines.iter().any(|l| l.contains("failed:")),
            "{line}: {:?}",
            rec.lines
        );
        assert!(
            rec.lines[0].starts_with("<robot>: ") && rec.lines[0].ends_with('.'),
            "{:?}",
            rec.lines
        );
        out
    };

    // A request whose goal is clear.
    assert!(matches!(turn("bring me the apple"), Outcome::Done { .. }));
    // Something not in the home: the robot says it cannot see it, and asks.
    assert_eq!(turn("bring me the pineapple"), Outcome::NeedsGuidance);
    // Guidance naming something else is planned with the history.
    assert!(matches!(
        turn("take the orange instead"),
        Outcome::Done { .. }
    ));
    assert!(matches!(
        turn("put the banana in the drawer"),
        Outcome::Done { .. }
    ));

    let w = a.world();
    let at = |o: &str| w.location_of(w.object(&ObjectId::new(o)).unwrap());
    assert_eq!(at("apple"), Location::At(SiteId::new("user")));
    assert_eq!(at("orange"), Location::At(SiteId::new("user")));
    assert_eq!(
        at("banana"),
        Location::In(inteliplan::domain::world::DrawerId::new("drawer"))
    );
    assert!(!w.drawers[0].is_open());
}

/// No word list stands between a line and its goal: in the held-out loft (a scene no training
/// conversation is in, with objects of its own), requests that name no object — only a need, a
/// use or a description — reach the shipped model, and its goal brings a fitting object.
#[test]
fn requests_that_name_no_object_plan_the_intended_goal() {
    let (runtime, book) = common::shipped_model();
    let mut a =
        common::agent_with_prompts(runtime, book, &root().join("datasets/scenes/loft.toml"));
    let cases: [(&str, &[&str]); 6] = [
        (
            "i'm so thirsty",
            &["cola can", "lemon soda", "water bottle", "green tea"],
        ),
        (
            "something to wipe up this spill please",
            &["sponge", "paper towels", "dish soap"],
        ),
        (
            "i could go for something salty",
            &["rice crackers", "chips"],
        ),
        ("i want to listen to some music", &["headphones"]),
        ("i need to staple these pages together", &["stapler"]),
        (
            "i'm hungry, something sweet would be nice",
            &[
                "chocolate",
                "cookie jar",
                "energy bar",
                "apple",
                "orange",
                "banana",
            ],
        ),
    ];
    let mut met = 0;
    for (line, fitting) in cases {
        a.reset();
        let out = a.handle(line, &mut Recorder::default()).unwrap();
        let reply = a.last_turn().reply.clone().unwrap_or_default();
        let goal = reply.split(". ").next().unwrap_or("");
        let ok = matches!(out, Outcome::Done { .. })
            && fitting
                .iter()
                .any(|o| goal == format!("{o} to user") || goal == format!("{o} to user."));
        println!("{line:50} → {reply} ({})", if ok { "ok" } else { "no" });
        met += ok as usize;
    }
    // Measured with the adapter shipped with this test: 3 of 6 (the thirst, the spill and the
    // salty craving; music gets the tv remote, stapling the notebook, hunger the sweet cola can).
    // The adapter before it met 4 (the stapling too); this one was shipped for rooms and the
    // project's own suite (README). A regression guard at that level; the goal is all of them.
    assert!(met >= 3, "{met} of 6 requests by need or use met");
}

/// Greedy decoding gives the same bytes whether the prompt's prefix came from the cache or was
/// evaluated from scratch, with forced tokens and with every token sampled. (Forced and sampled
/// answers may differ from each other: a batch of tokens is not evaluated bit-for-bit like the
/// same tokens one by one, and near-ties can flip; `bench llm` reports how often they agree.)
#[test]
fn cached_and_uncached_answers_are_identical() {
    let runtime = embedded();
    let mut a = agent(inteliplan::front::bench::Recording::new(runtime));
    for line in [
        "bring me the apple",
        "put the banana in the drawer",
        "bring me something salty",
    ] {
        a.reset();
        a.handle(line, &mut Recorder::default()).unwrap();
    }
    let turns = a.model_mut().take_turns();
    let runtime = &mut a.model_mut().inner;
    for (prompt, grammar) in &turns {
        let mut answers = Vec::new();
        for (clear, mode) in [
            (false, Mode::Constrained { force: true }),
            (true, Mode::Constrained { force: true }),
            (true, Mode::Constrained { force: false }),
            (false, Mode::Constrained { force: false }),
        ] {
            if clear {
                runtime.clear_cache();
            }
            runtime.mode = mode;
            answers.push(runtime.generate(prompt, grammar, &mut |_| {}).unwrap().text);
        }
        assert_eq!(answers[0], answers[1], "forced: cached vs uncached");
        assert_eq!(answers[2], answers[3], "sampled: uncached vs cached");
    }
}

/// Same prompt, same answer: a turn answered cold (nothing cached but the preamble) and the same
/// turn answered after unrelated turns (with their prompts, histories and answers in the cache)
/// give the same tokens.
#[test]
fn an_answer_does_not_depend_on_the_turns_before_it() {
    let mut a = agent(embedded());
    // Before the cache was limited to the preamble, 8 of the suite's 105 instructions answered
    // `go to user` cold and `go back` after other turns (a near-tie); these among them.
    let lines = [
        "can you bring me the bowl",
        "i would like the cola",
        "could you bring the remote control to me",
        "pass me the kettle",
        "bring me the milk",
        "bring me the apple",
        "put the banana in the drawer",
    ];
    let answer = |a: &mut inteliplan::agent::Agent<LlamaRuntime>, line: &str| {
        let mut rec = Recorder::default();
        a.handle(line, &mut rec).unwrap();
        let g = rec.generations.last().cloned();
        (
            g.as_ref().map(|g| g.text.clone()),
            g.map(|g| g.prompt_tokens),
        )
    };
    let mut cold = Vec::new();
    for line in lines {
        a.reset();
        a.model_mut().clear_cache();
        cold.push(answer(&mut a, line));
    }
    for (k, line) in lines.iter().enumerate() {
        // Unrelated turns first: a request, guidance with its history, another request.
        a.reset();
        answer(&mut a, "bring me the pineapple");
        answer(&mut a, "it is on the sofa, next to the remote");
        a.reset();
        answer(&mut a, lines[(k + 1) % lines.len()]);
        a.reset();
        let warm = answer(&mut a, line);
        assert_eq!(warm.0, cold[k].0, "{line}: after other turns vs cold");
        assert_eq!(warm.1, cold[k].1, "{line}: the same prompt");
    }
}

/// An instruct model's GGUF carries its chat template; with no `--format` the runtime then wraps
/// each prompt as a user message in it. The embedded base model has none, so this writes a copy
/// (a test fixture) with Gemma's turn markers as its template and plans through it.
#[test]
fn a_model_with_a_chat_template_is_prompted_through_it() {
    use inteliplan::adapters::llm::gguf::{Gguf, Value};
    let manifest = Manifest::load(&root().join("models")).unwrap();
    let mut model = Gguf::read(&manifest.path_of(manifest.default_entry())).unwrap();
    assert!(model.get("tokenizer.chat_template").is_none());
    model.metadata.push((
        "tokenizer.chat_template".into(),
        Value::Str(
            "{% for m in messages %}<start_of_turn>{{ m.role }}\n{{ m.content }}<end_of_turn>\n{% endfor %}<start_of_turn>model\n".into(),
        ),
    ));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("gemma-with-template.gguf");
    std::fs::write(&path, model.to_bytes()).unwrap();
    drop(model);

    let runtime = LlamaRuntime::start(&path, RuntimeOptions::default()).unwrap();
    assert!(
        runtime.describe().contains("chat format"),
        "{}",
        runtime.describe()
    );
    let mut a = agent(inteliplan::front::bench::Recording::new(runtime));
    let mut rec = Recorder::default();
    let out = a.handle("bring me the apple", &mut rec).unwrap();
    println!("chat format: {:?}", rec.lines);
    // The prompted base model decides what it decides; what matters here is that the answer
    // came through the template, in the grammar.
    assert!(
        out != Outcome::NotUnderstood && rec.lines[0].starts_with("<robot>: "),
        "{:?}",
        rec.lines
    );
    // The warmed instructions and examples were reused under the template too.
    let g = &rec.generations[0];
    assert!(
        g.reused_tokens > 800,
        "{} of {}",
        g.reused_tokens,
        g.prompt_tokens
    );
    let (prompt, grammar) = a.model_mut().take_turns().remove(0);
    // What the model saw: the raw prompt plus the template's markers as single special tokens
    // (`<start_of_turn>` `user` `\n` … `<end_of_turn>` `\n` `<start_of_turn>` `model` `\n`), not
    // spelled out as text.
    let count = |runtime: &mut LlamaRuntime| {
        runtime.mode = Mode::Free { tokens: 1 };
        runtime.clear_cache();
        runtime
            .generate(&prompt, &grammar, &mut |_| {})
            .unwrap()
            .prompt_tokens
    };
    let chat = count(&mut a.model_mut().inner);
    let raw = count(&mut embedded());
    assert!(
        (raw + 4..=raw + 10).contains(&chat),
        "raw {raw}, chat {chat}"
    );
}

/// The evaluated prompt prefix is saved in the cache folder and loaded by the next start, with
/// the first turn's scene; the answers are the same as evaluating it afresh, and a saved state
/// that fails its checksum is evaluated again, never loaded.
#[test]
fn the_saved_prompt_state_is_reused_only_when_it_checks_out() {
    use inteliplan::adapters::llm::{LoraSpec, Warmth};
    let dir = tempfile::tempdir().unwrap();
    let (path, entry) = common::embedded_model();
    let manifest = Manifest::load(&root().join("models")).unwrap();
    let adapter = manifest.default_adapter_for(&path).unwrap();
    let start = || {
        let options = RuntimeOptions {
            format: Some(entry.prompt_format),
            lora: vec![LoraSpec {
                path: manifest.adapter_path(adapter),
                scale: 1.0,
            }],
            prefix_cache: Some(dir.path().to_path_buf()),
            ..RuntimeOptions::default()
        };
        let runtime = LlamaRuntime::start(&path, options).unwrap();
        let book = inteliplan::domain::prompt::PromptBook::load_set(
            &root().join("prompts"),
            "finetuned.toml",
        )
        .unwrap();
        let mut a =
            common::agent_with_prompts(runtime, book, &root().join("datasets/scenes/home.toml"));
        let warmth: Warmth = a.model_mut().warmth().expect("the agent warms the prefix");
        let mut rec = Recorder::default();
        a.handle("bring me the apple", &mut rec).unwrap();
        (warmth, rec.lines[0].clone())
    };
    let (first, answer) = start();
    assert!(!first.from_cache, "{first:?}");
    let (second, again) = start();
    assert!(second.from_cache && second.with_scene, "{second:?}");
    assert!(second.tokens > first.tokens, "{first:?} {second:?}");
    assert_eq!(answer, again);
    // One byte of the saved keys and values changed: refused, evaluated again, same answer.
    let state = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "state"))
        .unwrap();
    let mut bytes = std::fs::read(&state).unwrap();
    let at = bytes.len() - 100;
    bytes[at] ^= 0x55;
    std::fs::write(&state, bytes).unwrap();
    let (third, once_more) = start();
    assert!(!third.from_cache, "{third:?}");
    assert_eq!(answer, once_more);
}

/// The same binary on the fallback CPU variant (`INTELIPLAN_CPU=avx2`, what a CPU without
/// AVX-512 runs) chats as on the best one this machine allows: each start says which variant
/// runs, and both plan the request. A variant the machine does not allow, or one that does not
/// exist, is refused with its reason before any model is loaded, never run.
#[cfg(target_arch = "x86_64")]
#[test]
fn the_fallback_cpu_variant_runs_the_same_binary() {
    use std::io::Write;
    use std::process::{Command, Stdio};
    let chat = |variant: Option<&str>| {
        let dir = tempfile::tempdir().unwrap();
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_inteliplan"));
        cmd.args(["chat", "--no-record"])
            .current_dir(root())
            .env("XDG_CACHE_HOME", dir.path())
            .env("RUST_LOG", "off")
            .env_remove(inteliplan::adapters::llm::cpu::FORCE_VAR)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if let Some(v) = variant {
            cmd.env(inteliplan::adapters::llm::cpu::FORCE_VAR, v);
        }
        let mut child = cmd.spawn().expect("inteliplan starts");
        child
            .stdin
            .take()
            .unwrap()
            .write_all(b"bring me the apple\n/robot\n")
            .unwrap();
        let out = child.wait_with_output().unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let answer = |stdout: &str| {
        stdout
            .lines()
            .find(|l| l.starts_with("<robot>:"))
            .map(str::to_string)
            .unwrap_or_else(|| panic!("no answer in:\n{stdout}"))
    };
    let (ok, best, err) = chat(None);
    assert!(ok, "{err}");
    let (ok, fallback, err) = chat(Some("avx2"));
    assert!(ok, "{err}");
    assert!(
        fallback.contains("CPU: llama.cpp CPU variant avx2 ("),
        "{fallback}"
    );
    assert!(answer(&best).contains("apple to user."), "{best}");
    assert!(answer(&fallback).contains("apple to user."), "{fallback}");
    println!("best: {}\nfallback: {}", answer(&best), answer(&fallback));

    let (ok, _, err) = chat(Some("sse9"));
    assert!(!ok);
    assert!(
        err.contains("INTELIPLAN_CPU=sse9 names no CPU variant"),
        "{err}"
    );
    let has_avx512 = std::arch::is_x86_feature_detected!("avx512f");
    let (ok, out, err) = chat(Some("avx512"));
    if has_avx512 {
        assert!(ok && out.contains("CPU variant avx512 ("), "{out}{err}");
    } else {
        assert!(!ok && err.contains("does not allow avx512f"), "{err}");
    }
}
