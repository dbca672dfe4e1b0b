//! A chat that is killed keeps a recording the official Python `mcap` reader opens with its
//! default `iter_messages`, holding every finished turn: after `kill -9` (also in the middle of a
//! turn), and finished with its summary after SIGTERM or Ctrl-C with piped input. Runs
//! `inteliplan chat` on the embedded model (needs `make model`, which `make test` runs) and
//! installs the reader (PyPI `mcap`, wheels only) into a venv under `target/` once.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::Duration;

use crate::common::root;

const READER: &str = "mcap==1.6.0";

/// The venv's python with the `mcap` reader, made once for all tests of this binary.
fn python() -> PathBuf {
    crate::common::venv_python("mcap-reader-venv", &[READER], "import mcap.reader")
}

/// What the Python reader makes of a file: messages per topic, and whether it has a summary.
fn read_with_python(path: &Path) -> (std::collections::BTreeMap<String, usize>, bool) {
    let script = r#"
import json, sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    topics = {}
    for schema, channel, message in reader.iter_messages():
        topics[channel.topic] = topics.get(channel.topic, 0) + 1
    summary = reader.get_summary()
print(json.dumps({"topics": topics, "summary": summary is not None and len(summary.chunk_indexes) > 0}))
"#;
    let out = Command::new(python())
        .arg("-c")
        .arg(script)
        .arg(path)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "the mcap reader failed on {}: {}",
        path.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    (
        serde_json::from_value(v["topics"].clone()).unwrap(),
        v["summary"].as_bool().unwrap(),
    )
}

struct Chat {
    child: Child,
    stdin: ChildStdin,
    lines: Receiver<String>,
}

impl Chat {
    fn start(dir: &Path, record: &Path) -> Chat {
        let mut child = Command::new(env!("CARGO_BIN_EXE_inteliplan"))
            .arg("chat")
            .arg("--record")
            .arg(record)
            .current_dir(root())
            .env("XDG_STATE_HOME", dir.join("state"))
            .env("RUST_LOG", "off")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("inteliplan starts");
        let stdin = child.stdin.take().unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Chat {
            child,
            stdin,
            lines,
        }
    }

    fn say(&mut self, line: &str) {
        writeln!(self.stdin, "{line}").unwrap();
        self.stdin.flush().unwrap();
    }

    /// Waits for a line of output that `done` accepts.
    fn wait_for(&mut self, done: impl Fn(&str) -> bool) {
        loop {
            match self.lines.recv_timeout(Duration::from_secs(300)) {
                Ok(l) if done(&l) => return,
                Ok(_) => {}
                Err(e) => panic!("the chat ended or stalled: {e}"),
            }
        }
    }

    /// Says `line`, waits for the turn to move something and for the chat to be back at its
    /// prompt, idle (the turn recorded).
    fn finished_turn(&mut self, line: &str) {
        self.say(line);
        self.wait_for(|l| l.trim_start().starts_with("world:"));
        self.say("/ping");
        self.wait_for(|l| l.contains("unknown command /ping"));
    }

    fn signal(&mut self, name: &str) -> std::process::ExitStatus {
        let sent = Command::new("kill")
            .arg(format!("-{name}"))
            .arg(self.child.id().to_string())
            .status()
            .unwrap();
        assert!(sent.success());
        self.child.wait().unwrap()
    }
}

#[test]
fn kill_9_keeps_every_finished_turn_readable() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("killed.mcap");
    let mut chat = Chat::start(dir.path(), &path);
    chat.finished_turn("bring me the apple");
    chat.child.kill().unwrap();
    chat.child.wait().unwrap();
    let (topics, summary) = read_with_python(&path);
    assert_eq!(topics.get("/session"), Some(&1), "{topics:?}");
    assert_eq!(topics.get("/turn"), Some(&1), "{topics:?}");
    assert!(topics.get("/scene").is_some_and(|&n| n > 10), "{topics:?}");
    assert!(!summary, "a killed session has no summary");
    // Our own reader agrees, and replay has the turn.
    let ours = inteliplan::adapters::recording::read(&path).unwrap();
    assert_eq!(ours.events.len(), 1);
    assert!(!ours.truncated);
    // What the writer held is left beside it (hidden), not lost.
    assert!(inteliplan::adapters::recording::partial_path(&path).exists());
}

#[test]
fn kill_9_in_the_middle_of_a_turn_keeps_the_turns_before_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mid-turn.mcap");
    let mut chat = Chat::start(dir.path(), &path);
    chat.finished_turn("bring me the apple");
    chat.say("bring me the banana");
    for wait_ms in [0u64, 150, 400] {
        std::thread::sleep(Duration::from_millis(wait_ms));
        // Every moment of the second turn leaves a readable file with the first.
        let (topics, _) = read_with_python(&path);
        assert!(topics.get("/turn").is_some_and(|&n| n >= 1), "{topics:?}");
    }
    chat.child.kill().unwrap();
    chat.child.wait().unwrap();
    let (topics, _) = read_with_python(&path);
    assert!(matches!(topics.get("/turn"), Some(1 | 2)), "{topics:?}");
}

#[test]
fn sigterm_and_ctrl_c_finish_the_file_with_its_summary() {
    let dir = tempfile::tempdir().unwrap();
    for (signal, status) in [("TERM", 143), ("INT", 130)] {
        let path = dir.path().join(format!("{signal}.mcap"));
        let mut chat = Chat::start(dir.path(), &path);
        chat.finished_turn("bring me the apple");
        // Waiting at the prompt, input still open (a pipe: no terminal to take Ctrl-C).
        let exit = chat.signal(signal);
        assert_eq!(exit.code(), Some(status), "SIG{signal}");
        let (topics, summary) = read_with_python(&path);
        assert_eq!(topics.get("/turn"), Some(&1), "SIG{signal}: {topics:?}");
        assert!(summary, "SIG{signal}: the file has its summary and index");
        assert!(
            !inteliplan::adapters::recording::partial_path(&path).exists(),
            "SIG{signal}: the partial moved into place"
        );
    }
}
