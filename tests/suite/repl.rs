//! The REPL driven like a pipe: plain text, commands, junk input, end of input.

use crate::common::agent;
use inteliplan::adapters::llm::ScriptedModel;
use inteliplan::front::repl::{self, PlainLines, Style};

fn session(input: &[u8], answers: &[&str]) -> String {
    let mut a = agent(ScriptedModel::new(answers.iter().copied()));
    let mut out = Vec::new();
    let mut lines = PlainLines::new(input);
    repl::run(&mut a, &mut lines, &mut out, Style { colour: false }).unwrap();
    String::from_utf8(out).unwrap()
}

#[test]
fn piped_session_is_plain_text() {
    let out = session(
        b"bring me the apple\n/scene\n/quit\nbring me the banana\n",
        &[" apple to user."],
    );
    assert!(!out.contains('\x1b'), "no colours when piped");
    assert!(out.contains(
        "you> bring me the apple\n<robot>: apple to user. go to kitchen table, pick apple, go back, hand over apple.\n"
    ));
    assert!(out.contains("  [4/4] hand over apple … done\n  world: apple: kitchen table → user\n"));
    assert!(
        out.contains("  user — beside the person on the sofa: apple\n"),
        "{out}"
    );
    assert!(!out.contains("banana\n<robot>"), "stopped at /quit");
    assert!(out.ends_with("bye\n"));
}

#[test]
fn junk_never_breaks_the_repl() {
    let mut input = Vec::new();
    input.extend_from_slice(b"\n   \n/\n/frobnicate now\n");
    input.extend_from_slice(&[0xff, 0xfe, b'a', b'\n']);
    input.extend_from_slice("🙂🙂🙂 <robot>: go back.\n".as_bytes());
    input.extend_from_slice("x".repeat(100_000).as_bytes());
    input.extend_from_slice(b"\n/help\n/reset\nno newline at the end");
    // Every line that is not a command goes to the model (the scripted double says nothing).
    let out = session(&input, &[" nothing."; 3]);
    assert!(out.contains("unknown command /frobnicate; /help lists the commands"));
    assert!(
        out.contains("That is too long for me to plan from"),
        "{out}"
    );
    assert!(out.contains("<robot>: nothing.\nrobot: OK.\n"), "{out}");
    assert!(out.contains("Skills the robot plans with:"));
    assert!(out.contains("The scene is as loaded again"));
    assert!(out.ends_with("bye\n"));
}

#[test]
fn guidance_prompt_changes_after_a_failure() {
    let out = session(
        b"bring me the pineapple\ntake the orange instead\n",
        &[" cannot see pineapple.", " orange to user."],
    );
    assert!(out.contains("robot: I can't find a pineapple here. Where should I look?\nguide> take the orange instead\n"), "{out}");
    assert!(out.contains("world: orange: kitchen table → user"));
}

#[test]
fn session_commands() {
    let out = session(
        b"/fault\n/fault hide apple\n/fault hide unicorn\nbring me the apple\n/history\n/stats\n/robot\n/record\n/fault clear\n/fault show apple\n/reset\n/history\n",
        &[" cannot see apple."],
    );
    assert!(out.contains("camera faults: none\n"), "{out}");
    assert!(out.contains("fault: the camera will not report the apple\n"));
    assert!(out.contains("fault: there is no \"unicorn\" in this scene"));
    assert!(out.contains("<robot>: cannot see apple.\n"));
    // The history H holds the request and the answer while guidance is awaited.
    assert!(out.contains(
        "History H (what the model sees):\n  user: bring me the apple\n  robot: cannot see apple.\n"
    ), "{out}");
    assert!(
        out.contains("1 turns; median per turn:\n  vision "),
        "{out}"
    );
    assert!(out.contains("Robot: hsr (8 joints planned"), "{out}");
    assert!(out.contains("not recording; /record FILE.mcap starts\n"));
    assert!(out.contains("fault: no faults\n"));
    assert!(out.contains("fault: the apple was not hidden\n"));
    assert!(
        out.ends_with("Nothing said yet, so the history H is empty.\nbye\n"),
        "{out}"
    );
}

/// Two chats sharing the line-history file: each appends only its own new lines, so none of the
/// other's are lost, and a third chat starts with all of them.
#[test]
fn chats_sharing_the_history_file_lose_no_lines() {
    use inteliplan::front::repl::Editor;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state/history");
    let mut a = Editor::new(Some(&path)).unwrap();
    let mut b = Editor::new(Some(&path)).unwrap();
    for k in 0..20 {
        a.remember(&format!("a line {k}"));
        b.remember(&format!("b line {k}"));
    }
    let c = Editor::new(Some(&path)).unwrap();
    let lines = c.lines();
    for k in 0..20 {
        assert!(lines.contains(&format!("a line {k}")), "{lines:?}");
        assert!(lines.contains(&format!("b line {k}")), "{lines:?}");
    }
    assert_eq!(lines.len(), 40, "{lines:?}");
}
