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
    let (report, _) = run(&root, "planner.toml", &tasks, PlannerOracle, &mut |_| {}).unwrap();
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
    let (report, _) = run(&root, "planner.toml", &[task], PlannerOracle, &mut |_| {}).unwrap();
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
    let calls = judge(&root, 0, 6, &mut PlannerOracle, &book, &mut |_, _| {}).unwrap();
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
