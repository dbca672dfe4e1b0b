//! Structure-aware fuzzing of every loader: scene, robot (its TOML and its URDF), eval task
//! file, dialogue script, recording, LoRA adapter (GGUF) and reachability-graph cache. Each valid
//! seed file is mutated field by field (`common::mutate`: NaN, infinities, huge, negative and
//! zero numbers, empty, long and odd strings, a sibling's value, the wrong type, removed; arrays
//! emptied, cut, given a duplicate; lines and attributes removed, repeated, replaced) and every
//! variant goes through its loader; a sample of those that load (all of them with
//! `INTELIPLAN_FUZZ=full`) then runs one turn on the agent, against a test double that answers
//! with a random walk through the turn's grammar. A variant is refused with a message that names
//! the file, or it loads and its turn ends; nothing panics (a panic is caught and reported with
//! the variant), nothing aborts (an abort fails the whole test binary).

use crate::common;

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::common::mutate::{self, Variant};
use crate::common::root;
use crate::common::walker::GrammarWalker;
use inteliplan::agent::{Agent, AgentConfig, Silent};
use inteliplan::domain::feasibility::MotionPlanner;
use inteliplan::domain::prompt::PromptBook;
use inteliplan::domain::world::World;
use inteliplan::motion::robot::Robot;

/// Accepted variants that also run a turn, per loader, in `make test`.
const TURNS: usize = 24;

/// What one fuzzer found.
#[derive(Default)]
struct Tally {
    loader: &'static str,
    variants: usize,
    refused: usize,
    loaded: usize,
    turns: usize,
    failures: Vec<String>,
    started: Option<Instant>,
}

impl Tally {
    fn new(loader: &'static str) -> Tally {
        Tally {
            loader,
            started: Some(Instant::now()),
            ..Tally::default()
        }
    }

    /// Runs `f`; a panic is a failure naming `what`.
    fn guard<T>(&mut self, what: &str, f: impl FnOnce() -> T) -> Option<T> {
        if std::env::var_os("INTELIPLAN_FUZZ_SHOW").is_some() {
            eprintln!("{}: {what}", self.loader);
        }
        match catch_unwind(AssertUnwindSafe(f)) {
            Ok(v) => Some(v),
            Err(p) => {
                let message = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                self.failures
                    .push(format!("{}: {what}: panicked: {message}", self.loader));
                None
            }
        }
    }

    /// A refusal must name the file it refuses.
    fn refused(&mut self, what: &str, error: &str, file: &str) {
        self.refused += 1;
        if !error.contains(file) {
            self.failures.push(format!(
                "{}: {what}: the error does not name {file}: {error}",
                self.loader
            ));
        }
    }

    fn finish(self) {
        let secs = self.started.map_or(0.0, |s| s.elapsed().as_secs_f64());
        eprintln!(
            "{}: {} variants, {} refused, {} loaded, {} turns run, {} failures, {secs:.1} s",
            self.loader,
            self.variants,
            self.refused,
            self.loaded,
            self.turns,
            self.failures.len()
        );
        assert!(
            self.failures.is_empty(),
            "{} of {} {} variants failed:\n{}",
            self.failures.len(),
            self.variants,
            self.loader,
            self.failures.join("\n")
        );
        assert!(
            self.refused > 0 && self.loaded > 0,
            "{}: a fuzzer that never refuses or never loads tests nothing",
            self.loader
        );
    }
}

fn hsr() -> Robot {
    Robot::load(&root().join("robots/hsr")).unwrap()
}

fn home() -> PathBuf {
    root().join("datasets/scenes/home.toml")
}

/// The graphs the fuzzers' agents build (and the damaged graph files `graph_caches` writes) stay
/// in a folder of their own, apart from the other tests' cache.
fn fuzz_cache() -> PathBuf {
    root().join("target/loader-fuzz-cache")
}

fn agent(world: World, robot: &Robot, seed: u64) -> Agent<GrammarWalker> {
    let prompts = PromptBook::load(&root().join("prompts")).unwrap();
    let planner = MotionPlanner::new(robot, &world, Some(&fuzz_cache()));
    Agent::with_planner(
        world,
        robot,
        GrammarWalker::new(seed),
        prompts,
        AgentConfig::default(),
        planner,
    )
}

/// One turn about the world's first object (or a drive, in a world without objects).
fn one_turn(world: World, robot: &Robot, seed: u64) {
    let line = match world.objects.first() {
        Some(o) => format!("bring me the {}", o.id),
        None => "go to the sofa".to_string(),
    };
    let mut a = agent(world, robot, seed);
    let _ = a.handle(&line, &mut Silent);
}

#[test]
fn scene_files() {
    let mut t = Tally::new("scene");
    let path = home();
    let text = std::fs::read_to_string(&path).unwrap();
    let robot = hsr();
    let radius = robot.config.base_radius_m;
    let mut loaded = Vec::new();
    for v in mutate::toml_variants(&text) {
        t.variants += 1;
        match t.guard(&v.what, || World::from_toml(&v.value, &path, radius)) {
            Some(Err(e)) => t.refused(&v.what, &e.to_string(), "home.toml"),
            Some(Ok(w)) => loaded.push((v.what, w)),
            None => {}
        }
    }
    t.loaded = loaded.len();
    for (i, (what, w)) in mutate::sample(loaded, TURNS).into_iter().enumerate() {
        t.turns += 1;
        t.guard(&format!("{what}, one turn"), || {
            one_turn(w, &robot, i as u64)
        });
    }
    t.finish();
}

#[test]
fn robot_folders() {
    let mut t = Tally::new("robot");
    let seed = root().join("robots/hsr");
    let toml_text = std::fs::read_to_string(seed.join("robot.toml")).unwrap();
    let urdf_text = std::fs::read_to_string(seed.join("hsr.urdf")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let folder = dir.path().join("hsr");
    std::fs::create_dir_all(&folder).unwrap();
    let mut variants: Vec<(Variant<String>, &str)> = Vec::new();
    variants.extend(
        mutate::toml_variants(&toml_text)
            .into_iter()
            .map(|v| (v, "robot.toml")),
    );
    variants.extend(
        mutate::xml_variants(&urdf_text)
            .into_iter()
            .map(|v| (v, "hsr.urdf")),
    );
    let mut loaded = Vec::new();
    for (v, file) in variants {
        t.variants += 1;
        let (toml_now, urdf_now) = match file {
            "robot.toml" => (v.value.as_str(), urdf_text.as_str()),
            _ => (toml_text.as_str(), v.value.as_str()),
        };
        std::fs::write(folder.join("robot.toml"), toml_now).unwrap();
        std::fs::write(folder.join("hsr.urdf"), urdf_now).unwrap();
        let what = format!("{file}: {}", v.what);
        match t.guard(&what, || Robot::load(&folder)) {
            // An error names the folder's file it is about (robot.toml or the URDF it names).
            Some(Err(e)) => t.refused(&what, &e.to_string(), folder.to_str().unwrap()),
            Some(Ok(r)) => loaded.push((what, r)),
            None => {}
        }
    }
    t.loaded = loaded.len();
    // Each of these builds its own reachability graph (about 0.1 s).
    for (i, (what, r)) in mutate::sample(loaded, TURNS).into_iter().enumerate() {
        t.turns += 1;
        let w = World::load(&home(), r.config.base_radius_m);
        // (A base radius the home has no room for is the scene's refusal.)
        t.guard(&format!("{what}, one turn"), || {
            if let Ok(w) = w {
                one_turn(w, &r, i as u64)
            }
        });
    }
    t.finish();
}

/// Tasks that use every kind of setup line and goal predicate.
const TASKS: &str = r#"
[[tasks]]
id = "fetch"
family = "fetch me"
instruction = "bring me the apple"
object = "apple"
goal = ["apple at user"]

[[tasks]]
id = "staged"
family = "embodiment"
instruction = "put it on the tv stand"
setup = ["robot at kitchen table", "holding banana", "without orange", "green apple like apple on kitchen table", "cola on top of coffee table"]
goal = ["banana on tv stand", "holding nothing", "robot at tv stand"]

[[tasks]]
id = "drawer"
family = "put in drawer"
instruction = "store the apple in the drawer"
goal = ["apple in drawer", "drawer closed", "no fruit at sofa", "some drink on coffee table"]
"#;

#[test]
fn eval_task_files() {
    let mut t = Tally::new("tasks");
    let root = root();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("tasks.toml");
    let mut loaded = Vec::new();
    for v in mutate::toml_variants(TASKS) {
        t.variants += 1;
        std::fs::write(&file, &v.value).unwrap();
        let checked = t.guard(&v.what, || {
            inteliplan::front::eval::load_checked(&root, "hsr", &file)
        });
        match checked {
            Some(Err(e)) => t.refused(&v.what, &format!("{e:#}"), "tasks.toml"),
            Some(Ok(tasks)) => loaded.push((v.what, tasks)),
            None => {}
        }
    }
    t.loaded = loaded.len();
    for (i, (what, tasks)) in mutate::sample(loaded, TURNS).into_iter().enumerate() {
        t.turns += 1;
        let first = &tasks[..tasks.len().min(1)];
        t.guard(&format!("{what}, its first task"), || {
            let _ = inteliplan::front::eval::run(
                &root,
                "hsr",
                inteliplan::domain::prompt::DEFAULT_SET,
                first,
                GrammarWalker::new(i as u64),
                &mut |_| {},
            );
        });
    }
    t.finish();
}

#[test]
fn dialogue_scripts() {
    use inteliplan::front::script::{Script, Setup, run_scripted};
    let mut t = Tally::new("dialogue");
    let root = root();
    let setup = Setup::new(&root);
    let mut loaded = Vec::new();
    for seed in [
        "tests/dialogues/pr2.dialogue",
        "tests/dialogues/turn_and_look.dialogue",
    ] {
        let path = root.join(seed);
        let text = std::fs::read_to_string(&path).unwrap();
        let name = path.file_name().unwrap().to_str().unwrap().to_string();
        for v in mutate::line_variants(&text) {
            t.variants += 1;
            let what = format!("{name} {}", v.what);
            let parsed = t.guard(&what, || {
                Script::parse(&v.value, &path).and_then(|s| setup.check(&s).map(|()| s))
            });
            match parsed {
                Some(Err(e)) => t.refused(&what, &e.to_string(), &name),
                Some(Ok(s)) => loaded.push((what, s)),
                None => {}
            }
        }
    }
    t.loaded = loaded.len();
    for (what, script) in mutate::sample(loaded, TURNS) {
        t.turns += 1;
        t.guard(&format!("{what}, run"), || {
            let _ = run_scripted(&script, &setup);
        });
    }
    t.finish();
}

/// A short session on the scripted test double: a fetch and a failure with guidance.
fn recorded_session(path: &Path) {
    use inteliplan::adapters::llm::ScriptedModel;
    let answers = [" apple to user.", " cannot see pineapple."];
    let robot = hsr();
    let world = World::load(&home(), robot.config.base_radius_m).unwrap();
    let prompts = PromptBook::load(&root().join("prompts")).unwrap();
    let planner = MotionPlanner::new(&robot, &world, Some(&fuzz_cache()));
    let mut a = Agent::with_planner(
        world,
        &robot,
        ScriptedModel::new(answers),
        prompts,
        AgentConfig::default(),
        planner,
    );
    let info = common::session_info(0);
    a.record_to(path, &info, false).unwrap();
    a.handle("bring me the apple", &mut Silent).unwrap();
    a.handle("bring me the pineapple", &mut Silent).unwrap();
    a.stop_recording().unwrap().unwrap();
}

/// The recording's messages, each body replaced in turn by `variant` of one of them.
fn rewrite_recording(
    messages: &[(String, String, String, Vec<u8>)],
    which: usize,
    body: &[u8],
    to: &Path,
) {
    let file = std::fs::File::create(to).unwrap();
    let mut w = mcap::WriteOptions::new()
        .profile("")
        .create(std::io::BufWriter::new(file))
        .unwrap();
    let mut channels = std::collections::BTreeMap::new();
    for (i, (topic, schema, schema_text, data)) in messages.iter().enumerate() {
        let id = match channels.get(topic) {
            Some(&id) => id,
            None => {
                let s = w
                    .add_schema(schema, "jsonschema", schema_text.as_bytes())
                    .unwrap();
                let id = w
                    .add_channel(s, topic, "json", &Default::default())
                    .unwrap();
                channels.insert(topic.clone(), id);
                id
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: i as u32,
            log_time: i as u64 + 1,
            publish_time: i as u64 + 1,
        };
        let data = if i == which { body } else { data.as_slice() };
        w.write_to_known_channel(&header, data).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn recordings() {
    let mut t = Tally::new("recording");
    let dir = tempfile::tempdir().unwrap();
    let seed = dir.path().join("seed.mcap");
    recorded_session(&seed);
    let bytes = std::fs::read(&seed).unwrap();
    let messages: Vec<(String, String, String, Vec<u8>)> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            let schema = m.channel.schema.as_ref().unwrap();
            (
                m.channel.topic.clone(),
                schema.name.clone(),
                String::from_utf8_lossy(&schema.data).into_owned(),
                m.data.into_owned(),
            )
        })
        .collect();
    let file = dir.path().join("fuzzed.mcap");
    let mut loaded = Vec::new();
    let mut check = |t: &mut Tally, what: String, file: &Path| match t
        .guard(&what, || inteliplan::adapters::recording::read(file))
    {
        Some(Err(e)) => t.refused(&what, &e.to_string(), "fuzzed.mcap"),
        Some(Ok(r)) => loaded.push((what, r)),
        None => {}
    };
    // Field by field in the session's info and in each turn (the big arrays of a turn, its
    // trajectories, sampled).
    for (i, (topic, _, _, data)) in messages.iter().enumerate() {
        if topic != "/session" && topic != "/turn" {
            continue;
        }
        let value: serde_json::Value = serde_json::from_slice(data).unwrap();
        let variants = mutate::json_variants(&value);
        let variants = match topic.as_str() {
            "/session" => variants,
            // A turn has thousands of numbers (its trajectories): a spread of its fields.
            _ => mutate::spread(variants, if mutate::full() { 600 } else { 200 }),
        };
        for v in variants {
            t.variants += 1;
            rewrite_recording(&messages, i, &serde_json::to_vec(&v.value).unwrap(), &file);
            check(&mut t, format!("{topic} message {i}: {}", v.what), &file);
        }
    }
    // Byte by byte: cut off, and single bytes changed, across the whole file.
    for k in 0..64 {
        let at = bytes.len() * k / 64;
        t.variants += 1;
        std::fs::write(&file, &bytes[..at]).unwrap();
        check(&mut t, format!("cut at byte {at}"), &file);
        let mut flipped = bytes.clone();
        flipped[at] ^= 0xff;
        t.variants += 1;
        std::fs::write(&file, &flipped).unwrap();
        check(&mut t, format!("byte {at} flipped"), &file);
    }
    t.loaded = loaded.len();
    let robot = hsr();
    for (i, (what, rec)) in mutate::sample(loaded, TURNS).into_iter().enumerate() {
        t.turns += 1;
        t.guard(&format!("{what}, replayed"), || {
            let Ok(world) = World::from_toml(
                &rec.info.scene_toml,
                Path::new(&rec.info.scene_path),
                robot.config.base_radius_m,
            ) else {
                return;
            };
            let mut a = agent(world, &robot, i as u64);
            let _ = inteliplan::front::replay::replay(&rec, &mut a, &mut |_, _, _| {});
        });
    }
    t.finish();
}

#[test]
fn lora_adapters() {
    use inteliplan::adapters::llm::gguf::{Gguf, Value};
    use inteliplan::adapters::llm::lora::{self, LoraSpec};
    let mut t = Tally::new("lora");
    let seed = root().join("models/planner-lora.gguf");
    let bytes = std::fs::read(&seed).unwrap();
    let parsed = Gguf::parse(&bytes, "planner-lora.gguf").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("fuzzed.gguf");
    let mut variants: Vec<(String, Vec<u8>)> = Vec::new();
    // Structure: each metadata value of the wrong type or removed, each tensor's shape, type,
    // name changed, a tensor removed or named twice.
    for k in 0..parsed.metadata.len() {
        let key = parsed.metadata[k].0.clone();
        for (what, value) in [
            ("a string", Some(Value::Str("x".into()))),
            ("NaN", Some(Value::F32(f32::NAN))),
            ("-1", Some(Value::I32(-1))),
            ("u64::MAX", Some(Value::U64(u64::MAX))),
            ("an empty array", Some(Value::Array(4, Vec::new()))),
            ("removed", None),
        ] {
            let mut g = parsed.clone();
            match value {
                Some(v) => g.metadata[k].1 = v,
                None => {
                    g.metadata.remove(k);
                }
            }
            variants.push((format!("{key} = {what}"), g.to_bytes()));
        }
    }
    for k in (0..parsed.tensors.len()).step_by(17) {
        let name = parsed.tensors[k].name.clone();
        let mut edits: Vec<(String, Gguf)> = Vec::new();
        let mut g = parsed.clone();
        g.tensors[k].dims.reverse();
        edits.push(("dims reversed".into(), g));
        let mut g = parsed.clone();
        g.tensors[k].dims[0] *= 2;
        edits.push(("twice as wide".into(), g));
        let mut g = parsed.clone();
        g.tensors.remove(k);
        edits.push(("removed".into(), g));
        let mut g = parsed.clone();
        let dup = g.tensors[k].clone();
        g.tensors.push(dup);
        edits.push(("named twice".into(), g));
        let mut g = parsed.clone();
        g.tensors[k].name = "blk.99.attn_q.weight.lora_a".into();
        edits.push(("on a block the model lacks".into(), g));
        for (what, g) in edits {
            variants.push((format!("tensor {name} {what}"), g.to_bytes()));
        }
    }
    // Bytes: the header's counts and lengths, then single bytes across the metadata.
    for (at, what) in [
        (4, "version"),
        (8, "tensor count"),
        (16, "key/value count"),
        (24, "first key's length"),
    ] {
        for fill in [0x00u8, 0xff, 0x7f] {
            let mut b = bytes.clone();
            b[at..at + 4].fill(fill);
            variants.push((format!("{what} bytes = {fill:#x}"), b));
        }
    }
    for at in (0..bytes.len().min(8192)).step_by(61) {
        let mut b = bytes.clone();
        b[at] ^= 0xff;
        variants.push((format!("byte {at} flipped"), b));
    }
    for at in [0, 3, 23, 100, 4000, bytes.len() / 2, bytes.len() - 1] {
        variants.push((format!("cut at byte {at}"), bytes[..at].to_vec()));
    }
    let mut loaded = Vec::new();
    for (what, b) in variants {
        t.variants += 1;
        std::fs::write(&file, &b).unwrap();
        let spec = LoraSpec {
            path: file.clone(),
            scale: 1.0,
        };
        match t.guard(&what, || {
            lora::prepare(std::slice::from_ref(&spec), "gemma3")
        }) {
            Some(Err(e)) => t.refused(&what, &e.to_string(), "fuzzed.gguf"),
            Some(Ok(_)) => loaded.push((what, b)),
            None => {}
        }
    }
    t.loaded = loaded.len();
    // What our checks let through, llama.cpp loads (or refuses) without crashing.
    let (model, entry) = common::embedded_model();
    for (what, b) in mutate::sample(loaded, 3) {
        t.turns += 1;
        std::fs::write(&file, &b).unwrap();
        let options = inteliplan::adapters::llm::RuntimeOptions {
            format: Some(entry.prompt_format),
            lora: vec![LoraSpec {
                path: file.clone(),
                scale: 1.0,
            }],
            ..Default::default()
        };
        t.guard(&format!("{what}, llama.cpp"), || {
            let _ = inteliplan::adapters::llm::LlamaRuntime::start(&model, options);
        });
    }
    t.finish();
}

#[test]
fn graph_caches() {
    let mut t = Tally::new("graph cache");
    let robot = hsr();
    let world = World::load(&home(), robot.config.base_radius_m).unwrap();
    // The cache the home's graph is in (built by the first agent if it is not there yet).
    drop(agent(world.clone(), &robot, 0));
    let cache = fuzz_cache();
    let statics = world.static_obstacles();
    let key = inteliplan::motion::graph::Graph::content_key(
        &robot,
        &statics,
        &inteliplan::domain::feasibility::workspace(&world),
        &inteliplan::motion::graph::GraphConfig::default(),
    );
    let file = cache.join(format!("graph-{key}.json"));
    let good = std::fs::read(&file).unwrap();
    let saved: serde_json::Value = serde_json::from_slice(&good).unwrap();
    // The structure of the file on a small copy (its first nodes and edges): the variants of
    // its fields, with the rest of the graph kept as it was.
    let mut small = saved.clone();
    for list in ["nodes", "edges"] {
        if let Some(a) = small[list].as_array_mut() {
            a.truncate(2);
        }
    }
    let mut variants = Vec::new();
    for v in mutate::json_variants(&small) {
        let mut whole = saved.clone();
        for list in ["nodes", "edges"] {
            match (v.value.get(list), whole[list].as_array_mut()) {
                (Some(serde_json::Value::Array(head)), Some(all)) if head.len() <= 2 => {
                    let keep = all.len().min(2);
                    all.splice(..keep, head.iter().cloned());
                }
                (Some(other), _) => whole[list] = other.clone(),
                (None, _) => {
                    whole.as_object_mut().unwrap().remove(list);
                }
            }
        }
        if let Some(k) = v.value.get("key") {
            whole["key"] = k.clone();
        } else {
            whole.as_object_mut().unwrap().remove("key");
        }
        variants.push((v.what, serde_json::to_vec(&whole).unwrap()));
    }
    for at in [0, 1, good.len() / 3, good.len() - 2] {
        variants.push((format!("cut at byte {at}"), good[..at].to_vec()));
    }
    // The planner reads the cache as an agent starts: a bad one is discarded and the graph built
    // again (a refusal: the file no longer holds the variant), a good one is used. Each costs a
    // start and a turn, so `make test` tries a sample.
    for (i, (what, bytes)) in mutate::sample(variants, 2 * TURNS).into_iter().enumerate() {
        std::fs::write(&file, &bytes).unwrap();
        t.variants += 1;
        t.turns += 1;
        t.guard(&format!("{what}, one turn"), || {
            one_turn(world.clone(), &robot, i as u64)
        });
        match std::fs::read(&file) {
            Ok(now) if now == bytes => t.loaded += 1,
            _ => t.refused += 1,
        }
    }
    std::fs::write(&file, &good).unwrap();
    t.finish();
}
