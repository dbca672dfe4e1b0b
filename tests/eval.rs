//! `inteliplan eval` on the shipped suite (`datasets/tasks/home.toml`), answered by the planner's
//! own symbolic executor: every task must be solvable with its guidance (the suite is consistent
//! with the scene), the failure-recovery tasks must not be solved by their first reply, and a
//! wrong goal is scored as a failure.

mod common;

use common::root;
use inteliplan::dataset::PlannerOracle;
use inteliplan::eval::{Task, load_tasks, render, run};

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
        PlannerOracle,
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
        if t.family.ends_with("recovery") {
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
    let (report, _) = run(
        &root,
        "hsr",
        "planner.toml",
        &[task],
        PlannerOracle,
        &mut |_| {},
    )
    .unwrap();
    let t = &report.tasks[0];
    assert_eq!(
        t.replies,
        ["go to kitchen table, pick apple, go back, hand over apple."]
    );
    assert!(!t.plan_first && !t.execute_first && !t.execute_recovered);
}

/// `eval --dataset`: the dataset's own targets, asked of the model that made them, are all
/// correct; only held-out cells are asked; a model that always gives up scores below.
#[test]
fn dataset_turns_are_judged_against_their_targets() {
    use inteliplan::dataset::judge;
    use inteliplan::eval::DatasetReport;
    use inteliplan::prompt::PromptBook;
    let root = root();
    let book = PromptBook::load_set(&root.join("prompts"), "finetuned.toml").unwrap();
    let calls = judge(
        &root,
        "hsr",
        0,
        6,
        &mut PlannerOracle,
        &book,
        &mut |_, _| {},
    )
    .unwrap();
    assert!(calls.len() >= 6, "{}", calls.len());
    assert!(calls.iter().all(|c| c.correct()), "{calls:?}");
    assert!(
        calls
            .iter()
            .all(|c| c.split != "seen command / seen object"),
        "training cells were judged"
    );
    let report = DatasetReport::new("oracle", "finetuned.toml", &calls);
    assert_eq!(report.correct, report.calls);
    assert!(report.render().contains("100.0 %"));
    // A wrong answer counts as wrong.
    let mut wrong = calls.clone();
    wrong[0].answer = " cannot see apple.".into();
    assert!(DatasetReport::new("x", "p", &wrong).correct < calls.len());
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
        // A second cola on the coffee table: the nearer one is fetched.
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
            PlannerOracle,
            &mut |_| {},
        )
        .unwrap();
        let replies: Vec<&str> = report.tasks.iter().map(|t| t.replies[0].as_str()).collect();
        assert_eq!(
            replies,
            [
                "pick apple, go back, hand over apple.",
                "go to coffee table, place banana.",
                "go to coffee table, pick cola 2, go back, hand over cola 2.",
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
        &[good.clone(), empty, copy_goal, bad_setup],
        PlannerOracle,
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
            inteliplan::eval::check(&root, robot, &tasks)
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
