//! `inteliplan eval` on the shipped suite (`datasets/tasks/home.toml`), answered by a test double
//! that writes each task's goal (read from the task file) when vision and feasibility allow it,
//! else the honest failure: every task must be solvable with its guidance (the suite is consistent
//! with the scene), the failure-recovery tasks must not be solved by their first reply, and a
//! wrong goal is scored as a failure.

use crate::common::root;
use inteliplan::adapters::llm::{Generation, LanguageModel, LlmError};
use inteliplan::domain::answer::AnswerGrammar;
use inteliplan::domain::world::ObjectId;
use inteliplan::front::eval::{Task, load_tasks, render, run};

/// Test double: answers each task's first line with its goal (the task file's predicates in the
/// answer language) or the honest failure for what vision or feasibility rule out, and a
/// guidance line with the goal (after where the object is, `O is on F;`, when the line says so
/// and the camera does not see it).
struct GoalOracle {
    /// (instruction, goal answer, the objects it moves, categories it asks for).
    tasks: Vec<(String, String, Vec<String>, Option<String>)>,
    categories: std::collections::BTreeMap<String, Vec<String>>,
    current: Option<usize>,
}

impl GoalOracle {
    fn new(tasks: &[Task], scene: &str) -> Self {
        let world = inteliplan::domain::world::World::load(&root().join(scene), 0.215).unwrap();
        let mut categories = std::collections::BTreeMap::new();
        for o in &world.objects {
            for c in &o.categories {
                categories
                    .entry(c.clone())
                    .or_insert_with(Vec::new)
                    .push(o.id.to_string());
            }
        }
        let tasks = tasks
            .iter()
            .map(|t| {
                let mut aims = Vec::new();
                let mut objects = Vec::new();
                let mut category = None;
                for g in &t.goal {
                    let w: Vec<&str> = g.split(' ').collect();
                    if let Some(o) = g.strip_suffix(" at user") {
                        if let Some(c) = o.strip_prefix("some ") {
                            category = Some(c.to_string());
                            continue;
                        }
                        aims.push(format!("{o} to user"));
                        objects.push(o.to_string());
                    } else if let Some(o) = g.strip_suffix(" held") {
                        aims.push(format!("hold {o}"));
                        objects.push(o.to_string());
                    } else if let Some(s) = g.strip_prefix("robot at ") {
                        aims.push(format!("go to {s}"));
                    } else if let Some((o, f)) = g.split_once(" on ") {
                        aims.push(format!("{o} on {f}"));
                        objects.push(o.to_string());
                    } else if let Some((o, d)) = g.split_once(" in ") {
                        aims.push(format!("{o} in {d}"));
                        objects.push(o.to_string());
                    } else {
                        assert!(
                            w.last().is_some_and(|x| *x == "closed" || *x == "open"),
                            "{g}"
                        );
                    }
                }
                // The first line asks for the task's object (the guidance may change it: "take
                // the cookies instead").
                if let Some(o) = &t.object
                    && !objects.contains(o)
                {
                    objects.insert(0, o.clone());
                }
                (t.instruction.clone(), aims.join("; "), objects, category)
            })
            .collect();
        GoalOracle {
            tasks,
            categories,
            current: None,
        }
    }
}

impl LanguageModel for GoalOracle {
    fn generate(
        &mut self,
        prompt: &str,
        grammar: &AnswerGrammar,
        on_text: &mut dyn FnMut(&str),
    ) -> Result<Generation, LlmError> {
        let user = prompt
            .rsplit("<user> ")
            .next()
            .unwrap()
            .lines()
            .next()
            .unwrap();
        let offer = grammar.offer();
        // Tasks run in the file's order; two may share an instruction.
        let from = self.current.map_or(0, |c| c + 1);
        let first = match self.tasks[from..].iter().position(|t| t.0 == user) {
            Some(i) => {
                self.current = Some(from + i);
                true
            }
            None => false,
        };
        let (_, goal, objects, category) = &self.tasks[self.current.expect("a task first")];
        let mut text = format!(" {goal}.");
        if let Some(c) = category {
            let pick = offer.seen.iter().find(|o| {
                self.categories[c].contains(&o.to_string()) && !offer.unreachable.contains(o)
            });
            text = match pick {
                Some(o) => format!(" {o} to user."),
                None => format!(" cannot see {c}."),
            };
        }
        if first {
            for o in objects {
                let id = ObjectId::new(o.as_str());
                if !offer.seen.contains(&id) {
                    text = format!(" cannot see {o}.");
                    break;
                }
                if offer.unreachable.contains(&id) {
                    text = format!(" cannot reach {o}.");
                    break;
                }
            }
        }
        // A guidance line that says where an unseen object is ("it is in the drawer"): the goal
        // after where it is, as a model that understood it writes it.
        let said_where = ["on", "in"].iter().find_map(|prep| {
            let at = user.find(&format!(" {prep} the "))?;
            Some((*prep, &user[at + prep.len() + 6..]))
        });
        if !first
            && let Some((prep, place)) = said_where
            && let Some(o) = objects
                .iter()
                .find(|o| !offer.seen.contains(&ObjectId::new(o.as_str())))
        {
            let told = format!(" {o} is {prep} {place};{}", &text);
            if grammar.accepts(&told) {
                text = told;
            }
        }
        if !grammar.accepts(&text) {
            return Err(LlmError::ScriptOffGrammar(text));
        }
        on_text(&text);
        Ok(Generation::untimed(text, 0))
    }

    fn describe(&self) -> String {
        "test double: each task's goal".into()
    }
}

fn oracle(tasks: &[Task]) -> GoalOracle {
    GoalOracle::new(tasks, "datasets/scenes/home.toml")
}

#[test]
fn the_shipped_suite_is_solvable_and_scored() {
    let root = root();
    let tasks = load_tasks(&root.join("datasets/tasks/home.toml")).unwrap();
    assert!(tasks.len() >= 100, "{}", tasks.len());
    let (report, _) = run(
        &root,
        "hsr",
        "planner.toml",
        &tasks,
        oracle(&tasks),
        &mut |_| {},
    )
    .unwrap();
    let text = render(&report);
    println!("{text}");
    for t in &report.tasks {
        assert!(t.error.is_none(), "{}: {:?}", t.id, t.error);
        assert!(
            t.execute_recovered && t.plan_recovered,
            "{}: {:?}",
            t.id,
            t.replies
        );
        // A blocked object is planned at once (the planner moves what is in the way).
        if t.family.ends_with("recovery") && !t.id.starts_with("blocked") {
            assert!(
                !t.execute_first,
                "{}: solved without the person's help",
                t.id
            );
        } else {
            assert!(t.plan_first && t.execute_first, "{}: {:?}", t.id, t.replies);
        }
    }
    // Every cell of the Table I view has tasks.
    for (c, o) in [(true, true), (true, false), (false, true), (false, false)] {
        assert!(
            report
                .tasks
                .iter()
                .any(|t| t.seen_command == Some(c) && t.seen_object == Some(o)),
            "no task with command seen {c}, object seen {o}"
        );
    }
    assert!(text.contains("| **all** | "));
    assert!(report.times.turns >= tasks.len());
}

#[test]
fn a_goal_the_plan_does_not_reach_is_a_failure() {
    let root = root();
    let task: Task = toml::from_str(
        "id = \"t\"\nfamily = \"fetch me\"\ninstruction = \"bring me the apple\"\ngoal = [\"apple on sofa\"]\n",
    )
    .unwrap();
    let mut answers = oracle(std::slice::from_ref(&task));
    // The model's goal is the apple to the person; the task wants it on the sofa.
    answers.tasks[0].1 = "apple to user".into();
    let (report, _) = run(&root, "hsr", "planner.toml", &[task], answers, &mut |_| {}).unwrap();
    let t = &report.tasks[0];
    assert_eq!(
        t.replies,
        ["apple to user. go to kitchen table, pick apple, go back, hand over apple."]
    );
    assert!(!t.plan_first && !t.execute_first && !t.execute_recovered);
}

/// Test double: says nothing to everything (" nothing." is always in the grammar).
struct Shrug;

impl LanguageModel for Shrug {
    fn generate(
        &mut self,
        _prompt: &str,
        _grammar: &AnswerGrammar,
        on_text: &mut dyn FnMut(&str),
    ) -> Result<Generation, LlmError> {
        on_text(" nothing.");
        Ok(Generation::untimed(" nothing.".into(), 0))
    }

    fn describe(&self) -> String {
        "test double: nothing".into()
    }
}

/// A reply without a plan is the empty plan: it succeeds where the goal already holds (a request
/// to refuse, which must leave things as they are) and fails where something had to be done.
#[test]
fn a_reply_without_a_plan_is_judged_as_the_empty_plan() {
    let root = root();
    let refuse = task(
        "id = \"r\"\nfamily = \"refusal\"\ninstruction = \"pick up the sofa\"\ngoal = [\"holding nothing\", \"book on coffee table\"]\n",
    );
    let fetch = task(
        "id = \"f\"\nfamily = \"fetch me\"\ninstruction = \"bring me the apple\"\ngoal = [\"apple at user\"]\n",
    );
    let (report, _) = run(
        &root,
        "hsr",
        "planner.toml",
        &[refuse, fetch],
        Shrug,
        &mut |_| {},
    )
    .unwrap();
    let (r, f) = (&report.tasks[0], &report.tasks[1]);
    assert_eq!(r.replies, ["nothing."]);
    assert!(r.plan_first && r.execute_first, "{r:?}");
    assert!(
        !f.plan_first && !f.plan_recovered && !f.execute_first,
        "{f:?}"
    );
}

/// `eval --dataset`: only held-out conversations are asked, every call is judged against the
/// dataset's target (teacher forcing), and a model that says "nothing" to everything is right
/// exactly where the target is "nothing".
#[test]
fn dataset_turns_are_judged_against_their_targets() {
    use inteliplan::domain::prompt::PromptBook;
    use inteliplan::front::dataset::{DataSeed, judge};
    use inteliplan::front::eval::DatasetReport;
    let root = root();
    let book = PromptBook::load_set(&root.join("prompts"), "finetuned.toml").unwrap();
    let calls = judge(
        &root,
        "hsr",
        DataSeed::new(0),
        12,
        &mut Shrug,
        &book,
        &mut |_, _| {},
    )
    .unwrap();
    assert!(calls.len() >= 12, "{}", calls.len());
    assert!(
        calls
            .iter()
            .all(|c| c.split != "seen scene / seen command / seen object"),
        "training cells were judged"
    );
    let nothing = calls.iter().filter(|c| c.target == " nothing.").count();
    let report = DatasetReport::new("shrug", "finetuned.toml", &calls);
    assert_eq!(report.correct, nothing, "{calls:#?}");
    assert!(report.correct < report.calls);
    // A right answer counts as right.
    let mut right = calls.clone();
    right[0].answer = right[0].target.clone();
    assert!(DatasetReport::new("x", "p", &right).correct >= nothing.min(calls.len() - 1));
    // The judged conversations are the first held-out ones `dataset generate` makes with the same
    // seed (one that a scene cannot stage is tried in the next scene in both).
    let tmp = tempfile::tempdir().unwrap();
    inteliplan::front::dataset::generate(&inteliplan::front::dataset::GenerateArgs {
        root: &root,
        out: tmp.path(),
        seed: 0,
        size: 60,
        robot: "hsr",
        training_homes: inteliplan::front::dataset::TRAINING_HOMES,
    })
    .unwrap();
    let test = crate::common::read_raw(tmp.path(), "test");
    let mut conversations: Vec<usize> = test.iter().map(|r| r.conversation).collect();
    conversations.dedup();
    assert!(conversations.len() >= 12, "{}", conversations.len());
    let made: Vec<_> = test
        .iter()
        .filter(|r| conversations[..12].contains(&r.conversation))
        .map(|r| (r.family.as_str(), r.turn, r.completion.trim()))
        .collect();
    let judged: Vec<_> = calls
        .iter()
        .map(|c| (c.family.as_str(), c.turn, c.target.trim()))
        .collect();
    assert_eq!(judged, made);
}

fn task(text: &str) -> Task {
    toml::from_str(text).unwrap_or_else(|e| panic!("{text}: {e}"))
}

/// Tasks stage where the robot starts, what it holds, an object taken away and another of the
/// same kind; on either robot.
#[test]
fn tasks_stage_the_robot_its_hand_and_the_objects() {
    let root = root();
    let tasks = [
        // Starting at the kitchen table, the apple is picked there: no drive first.
        task(
            "id = \"a\"\nfamily = \"fetch me\"\ninstruction = \"bring me the apple\"\nsetup = [\"robot at kitchen table\"]\ngoal = [\"apple at user\"]\n",
        ),
        // Holding the banana: no pick first.
        task(
            "id = \"b\"\nfamily = \"put away\"\ninstruction = \"put the banana on the coffee table\"\nsetup = [\"holding banana\"]\ngoal = [\"banana on coffee table\"]\n",
        ),
        // Another cola on the coffee table: the model picks one of the drinks (this double,
        // the first vision lists) and the planner fetches it.
        task(
            "id = \"c\"\nfamily = \"fetch me\"\ninstruction = \"bring me a drink\"\nsetup = [\"without milk\", \"without water bottle\", \"cola 2 like cola on coffee table\"]\ngoal = [\"some drink at user\"]\n",
        ),
    ];
    for robot in ["hsr", "pr2"] {
        let (report, _) = run(
            &root,
            robot,
            "planner.toml",
            &tasks,
            oracle(&tasks),
            &mut |_| {},
        )
        .unwrap();
        let replies: Vec<&str> = report.tasks.iter().map(|t| t.replies[0].as_str()).collect();
        assert_eq!(
            replies,
            [
                "apple to user. pick apple, go back, hand over apple.",
                "banana on coffee table. go to coffee table, place banana.",
                "cola to user. go to kitchen counter, pick cola, go back, hand over cola.",
            ],
            "{robot}"
        );
        for t in &report.tasks {
            assert!(t.plan_first && t.execute_first, "{robot} {}: {:?}", t.id, t);
        }
    }
}

/// Every task is checked before the first one runs: a bad setup or an empty goal anywhere stops
/// the run at once, naming each bad task.
#[test]
fn bad_tasks_stop_the_run_before_it_starts() {
    let root = root();
    let good = task(
        "id = \"ok\"\nfamily = \"fetch me\"\ninstruction = \"bring me the apple\"\ngoal = [\"apple at user\"]\n",
    );
    let empty = task(
        "id = \"empty\"\nfamily = \"fetch me\"\ninstruction = \"bring me the apple\"\ngoal = []\n",
    );
    let bad_setup = task(
        "id = \"setup\"\nfamily = \"fetch me\"\ninstruction = \"bring me the apple\"\nsetup = [\"robot at the moon\"]\ngoal = [\"apple at user\"]\n",
    );
    let copy_goal = task(
        "id = \"copy\"\nfamily = \"fetch me\"\ninstruction = \"bring me the cola\"\nsetup = [\"cola 2 like cola on sofa\"]\ngoal = [\"cola 2 on sofa\"]\n",
    );
    let mut ran = 0;
    let result = run(
        &root,
        "hsr",
        "planner.toml",
        &[
            good.clone(),
            empty.clone(),
            copy_goal.clone(),
            bad_setup.clone(),
        ],
        oracle(std::slice::from_ref(&good)),
        &mut |_| ran += 1,
    );
    let Err(err) = result else {
        panic!("bad tasks must stop the run")
    };
    let err = err.to_string();
    assert_eq!(ran, 0, "nothing runs before every task is checked");
    assert!(err.contains("task empty: the goal is empty"), "{err}");
    assert!(
        err.contains("task setup: setup \"robot at the moon\": no place \"moon\" in the scene"),
        "{err}"
    );
    // A goal may name an object the setup adds.
    assert!(!err.contains("task copy"), "{err}");
    assert!(!err.contains("task ok"), "{err}");
}

/// The shipped task files stage and parse on both robots (the natural-language suite is run with
/// the model by `eval`, not here: see the README).
#[test]
fn the_shipped_task_files_are_well_formed() {
    let root = root();
    for file in ["datasets/tasks/home.toml", "datasets/tasks/natural.toml"] {
        let tasks = load_tasks(&root.join(file)).unwrap();
        for robot in ["hsr", "pr2"] {
            inteliplan::front::eval::check(&root, robot, &tasks)
                .unwrap_or_else(|e| panic!("{file} on {robot}: {e:#}"));
        }
    }
    let natural = load_tasks(&root.join("datasets/tasks/natural.toml")).unwrap();
    assert!(natural.len() >= 300, "{}", natural.len());
    // All in a scene the training data does not contain.
    assert!(
        natural
            .iter()
            .all(|t| t.scene.as_deref() == Some("datasets/scenes/loft.toml"))
    );
}
