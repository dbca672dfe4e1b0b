//! The project's dialogue scripts (`tests/dialogues/*.dialogue`), as `inteliplan script run`
//! runs them: those that give the model's answers on the scripted test double, every expectation
//! must hold; those that do not on the real embedded model, scored (accuracy printed, not
//! asserted: a 270M base model), where no turn may err.

use crate::common;

use crate::common::root;
use inteliplan::front::script::{Script, Setup, run_on, run_scripted};

/// Every script of `tests/dialogues`.
pub(crate) fn scripts() -> Vec<Script> {
    let files = inteliplan::front::cli::script_files(&[root().join("tests/dialogues")]).unwrap();
    assert!(files.len() >= 8, "{files:?}");
    files
        .iter()
        .map(|f| Script::load(f).unwrap_or_else(|e| panic!("{e}")))
        .collect()
}

#[test]
fn the_pipeline_scripts_pass() {
    let root = root();
    let setup = Setup::new(&root);
    let mut ran = 0;
    for script in scripts().iter().filter(|s| s.has_answers()) {
        let report = run_scripted(script, &setup).unwrap();
        print!("{}", report.render());
        assert!(report.passed(), "{}", report.render());
        assert!(
            report.score().1 > 0,
            "{}: no expectations",
            script.path.display()
        );
        ran += 1;
    }
    assert!(ran >= 8);
}

#[test]
fn the_model_in_the_loop_scripts_run_and_are_scored() {
    let mut model = common::embedded_runtime();
    let root = root();
    let setup = Setup::new(&root);
    let mut ran = 0;
    for script in scripts().iter().filter(|s| !s.has_answers()) {
        assert!(
            script.scoring,
            "{}: a real-model script is scored",
            script.path.display()
        );
        let (report, m) = run_on(script, &setup, model).unwrap();
        model = m;
        print!("{}", report.render());
        assert_eq!(report.errors(), 0, "{}", report.render());
        let (met, all) = report.score();
        println!("{}: accuracy {met}/{all}", script.path.display());
        ran += 1;
    }
    assert!(ran >= 1);
}
