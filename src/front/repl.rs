//! REPL: the chat front end. Reads lines (rustyline on a terminal with a persistent history,
//! plain lines when piped), hands requests to the agent, and renders what it reports: the answer
//! as it streams, each step, the world diff, the robot's questions. Slash commands: /help /scene
//! /robot /history /reset /fault /record /stats /quit.
//!
//! The only module that prints during a chat. Never panics on input; Ctrl-C stops generation,
//! Ctrl-D (or end of piped input) exits.

use std::io::{BufRead, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::adapters::bridge::ExecError;
use crate::adapters::llm::{Generation, LanguageModel};
use crate::agent::{Agent, Events, Outcome};
use crate::domain::skills::{SKILLS, Step};
use crate::domain::world::{Change, Location, World};

/// Where lines come from.
pub trait LineSource {
    /// `Ok(None)` at end of input; `Err(Interrupted)` for Ctrl-C at the prompt.
    fn read_line(&mut self, prompt: &str) -> Result<Option<String>, ReadError>;
    /// Whether the lines are typed by a person (so input is not echoed back).
    fn interactive(&self) -> bool;
}

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("interrupted")]
    Interrupted,
    #[error("cannot read input: {0}")]
    Io(String),
}

/// Where the line history is kept between sessions: `$INTELIPLAN_HISTORY`, else
/// `$XDG_STATE_HOME/inteliplan/history`, else `~/.local/state/inteliplan/history`.
pub fn history_path() -> Option<PathBuf> {
    crate::common::paths::user_path(
        "INTELIPLAN_HISTORY",
        crate::common::paths::Kind::State,
        "inteliplan/history",
    )
}

/// Line editing with history on a terminal.
pub struct Editor {
    editor: rustyline::DefaultEditor,
    history: Option<PathBuf>,
}

impl Editor {
    /// An editor whose history is read from and saved to `history` (if given and readable).
    pub fn new(history: Option<&Path>) -> Result<Self, ReadError> {
        let mut editor =
            rustyline::DefaultEditor::new().map_err(|e| ReadError::Io(e.to_string()))?;
        if let Some(p) = history {
            let _ = editor.load_history(p);
        }
        Ok(Self {
            editor,
            history: history.map(Path::to_path_buf),
        })
    }
}

impl Editor {
    /// Adds a line to the history and appends it to the history file: only this session's new
    /// lines are written, under the file's lock, so chats sharing the file lose none of each
    /// other's lines.
    pub fn remember(&mut self, line: &str) {
        if line.trim().is_empty() {
            return;
        }
        let _ = self.editor.add_history_entry(line);
        if let Some(p) = &self.history {
            if let Some(dir) = p.parent() {
                let _ = std::fs::create_dir_all(dir);
            }
            // A history that cannot be saved is not worth stopping the chat for.
            let _ = self.editor.append_history(p);
        }
    }

    /// The lines in the history, oldest first.
    pub fn lines(&self) -> Vec<String> {
        use rustyline::history::History as _;
        let h = self.editor.history();
        (0..h.len())
            .filter_map(|i| {
                h.get(i, rustyline::history::SearchDirection::Forward)
                    .ok()
                    .flatten()
                    .map(|r| r.entry.into_owned())
            })
            .collect()
    }
}

impl LineSource for Editor {
    fn read_line(&mut self, prompt: &str) -> Result<Option<String>, ReadError> {
        match self.editor.readline(prompt) {
            Ok(line) => {
                self.remember(&line);
                Ok(Some(line))
            }
            Err(rustyline::error::ReadlineError::Interrupted) => Err(ReadError::Interrupted),
            Err(rustyline::error::ReadlineError::Eof) => Ok(None),
            Err(e) => Err(ReadError::Io(e.to_string())),
        }
    }

    fn interactive(&self) -> bool {
        true
    }
}

/// Lines from any reader (a pipe, a file, a test).
pub struct PlainLines<R: BufRead> {
    reader: R,
}

impl<R: BufRead> PlainLines<R> {
    pub fn new(reader: R) -> Self {
        Self { reader }
    }
}

impl<R: BufRead> LineSource for PlainLines<R> {
    fn read_line(&mut self, _prompt: &str) -> Result<Option<String>, ReadError> {
        let mut buf = Vec::new();
        match self.reader.read_until(b'\n', &mut buf) {
            Ok(0) => Ok(None),
            // Invalid UTF-8 is not fatal: replace it and carry on.
            Ok(_) => Ok(Some(
                String::from_utf8_lossy(&buf)
                    .trim_end_matches(['\n', '\r'])
                    .to_string(),
            )),
            Err(e) => Err(ReadError::Io(e.to_string())),
        }
    }

    fn interactive(&self) -> bool {
        false
    }
}

/// How output looks: colours on a terminal, plain text otherwise.
#[derive(Debug, Clone, Copy)]
pub struct Style {
    pub colour: bool,
}

impl Style {
    pub fn detect() -> Self {
        let colour = std::io::stdout().is_terminal() && std::env::var_os("NO_COLOR").is_none();
        Self { colour }
    }

    fn paint(&self, code: &str, text: &str) -> String {
        if self.colour {
            format!("\x1b[{code}m{text}\x1b[0m")
        } else {
            text.to_string()
        }
    }
}

/// Renders agent events to a writer.
struct Printer<'a> {
    out: &'a mut dyn Write,
    style: Style,
    started: bool,
}

impl Printer<'_> {
    fn line(&mut self, text: &str) {
        let _ = writeln!(self.out, "{text}");
        let _ = self.out.flush();
    }
}

impl Events for Printer<'_> {
    fn robot_text(&mut self, text: &str) {
        if !self.started {
            let _ = write!(self.out, "{}", self.style.paint("1;36", "<robot>:"));
            self.started = true;
        }
        let _ = write!(self.out, "{text}");
        let _ = self.out.flush();
    }

    fn robot_done(&mut self, generation: &Generation) {
        if !self.started {
            let _ = write!(self.out, "{}", self.style.paint("1;36", "<robot>:"));
        }
        self.started = false;
        if generation.cancelled {
            let _ = write!(self.out, " {}", self.style.paint("33", "[stopped]"));
        }
        self.line("");
    }

    fn step(&mut self, index: usize, total: usize, step: &Step, result: &Result<(), ExecError>) {
        let status = match result {
            Ok(()) => self.style.paint("32", "done"),
            Err(e) => self.style.paint("31", &format!("failed: {e}")),
        };
        self.line(&format!("  [{index}/{total}] {step} … {status}"));
    }

    fn world_changed(&mut self, changes: &[Change]) {
        let objects: Vec<String> = changes
            .iter()
            .filter(|c| !matches!(c, Change::Robot { .. }))
            .map(|c| c.to_string())
            .collect();
        if objects.is_empty() {
            self.line(&format!(
                "  {}",
                self.style.paint("2", "world: nothing moved")
            ));
        } else {
            for c in objects {
                self.line(&format!("  {} {c}", self.style.paint("2", "world:")));
            }
        }
    }

    fn say(&mut self, text: &str) {
        let robot = self.style.paint("1;33", "robot:");
        self.line(&format!("{robot} {text}"));
    }
}

/// How far a motion on a ROS 2 robot has got, as its feedback comes: one line on a terminal's
/// stderr, rewritten in place and cleared when the motion ends (nothing when stderr is not a
/// terminal).
pub fn progress_line() -> crate::adapters::ros2::Progress {
    use std::io::IsTerminal;
    let tty = std::io::stderr().is_terminal();
    Box::new(move |done, of| {
        if !tty {
            return;
        }
        let mut e = std::io::stderr();
        let _ = if done >= of {
            write!(e, "\r\x1b[K")
        } else {
            write!(e, "\r  moving: waypoint {done} of {of} (Ctrl-C stops)")
        };
        let _ = e.flush();
    })
}

/// Set while the model generates or the robot runs a plan, so Ctrl-C cancels it (the active
/// goal of a ROS 2 robot too) instead of ending the program.
static GENERATING: AtomicBool = AtomicBool::new(false);

/// Installs the signal handlers. Ctrl-C (SIGINT) cancels generation when the model generates
/// and otherwise ends the program; SIGTERM and SIGHUP end it. Either way the recording is
/// finished first (with its summary), and the exit status is 128 + the signal.
pub fn install_interrupt(cancel: Arc<AtomicBool>) {
    let _ = ctrlc::set_handler(move || {
        if GENERATING.load(Ordering::SeqCst) {
            cancel.store(true, Ordering::SeqCst);
        } else {
            end_on_signal(signal_hook::consts::SIGINT);
        }
    });
    use signal_hook::consts::{SIGHUP, SIGTERM};
    if let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGTERM, SIGHUP]) {
        let _ = std::thread::Builder::new()
            .name("signals".into())
            .spawn(move || {
                if let Some(signal) = signals.forever().next() {
                    end_on_signal(signal);
                }
            });
    }
}

/// Finishes the recordings and exits as a process killed by `signal` would.
fn end_on_signal(signal: i32) -> ! {
    for finished in crate::adapters::recording::finish_live_recordings() {
        match finished {
            Ok(path) => eprintln!("session recorded to {}", path.display()),
            Err(e) => eprintln!("{e}"),
        }
    }
    std::process::exit(128 + signal);
}

/// Runs the chat until end of input or `/quit`.
pub fn run<M: LanguageModel>(
    agent: &mut Agent<M>,
    input: &mut dyn LineSource,
    out: &mut dyn Write,
    style: Style,
) -> std::io::Result<()> {
    writeln!(
        out,
        "inteliplan — talking to the robot in \"{}\". /help lists commands, Ctrl-D quits.",
        agent.world().name
    )?;
    loop {
        let prompt = if agent.awaiting_guidance() {
            "guide> "
        } else {
            "you> "
        };
        let line = match input.read_line(prompt) {
            Ok(Some(line)) => line,
            Ok(None) => break,
            Err(ReadError::Interrupted) => {
                writeln!(out, "^C (Ctrl-D or /quit to leave)")?;
                continue;
            }
            Err(e) => {
                writeln!(out, "{e}")?;
                break;
            }
        };
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if !input.interactive() {
            writeln!(out, "{prompt}{line}")?;
        }
        if let Some(command) = line.strip_prefix('/') {
            if !slash_command(agent, command, out, style)? {
                break;
            }
            continue;
        }
        GENERATING.store(true, Ordering::SeqCst);
        let mut printer = Printer {
            out: &mut *out,
            style,
            started: false,
        };
        let result = agent.handle(line, &mut printer);
        GENERATING.store(false, Ordering::SeqCst);
        if let Some(problem) = agent.take_recording_problem() {
            writeln!(out, "{} {problem}", style.paint("31", "recording:"))?;
        }
        match result {
            Ok(
                Outcome::Done { .. }
                | Outcome::NeedsGuidance
                | Outcome::GaveUp
                | Outcome::NotUnderstood
                | Outcome::Declined
                | Outcome::Dropped,
            ) => {}
            Ok(Outcome::Cancelled) => writeln!(
                out,
                "Stopped. What ran is done, nothing else moved; type the request again or something else."
            )?,
            Err(e) => writeln!(out, "{} {e:#}", style.paint("31", "error:"))?,
        }
    }
    if let Some(result) = agent.stop_recording() {
        match result {
            Ok(path) => writeln!(out, "session recorded to {}", path.display())?,
            Err(e) => writeln!(out, "{} {e}", style.paint("31", "recording:"))?,
        }
    }
    writeln!(out, "bye")?;
    Ok(())
}

/// Runs one slash command; `false` means quit.
fn slash_command<M: LanguageModel>(
    agent: &mut Agent<M>,
    command: &str,
    out: &mut dyn Write,
    style: Style,
) -> std::io::Result<bool> {
    let (name, rest) = match command.trim().split_once(char::is_whitespace) {
        Some((n, r)) => (n, r.trim()),
        None => (command.trim(), ""),
    };
    match name {
        "quit" | "exit" | "q" => return Ok(false),
        "help" | "h" | "?" => help(agent, out)?,
        "scene" => scene(agent.world(), out)?,
        "robot" => robot(agent, out)?,
        "history" => history(agent, out)?,
        "stats" => stats(agent, out)?,
        "reset" => {
            agent.reset();
            writeln!(
                out,
                "The scene is as loaded again and the conversation is cleared (faults stay; /fault clear removes them)."
            )?;
        }
        "fault" | "faults" => {
            if rest.is_empty() {
                match agent.faults() {
                    Some(f) => writeln!(out, "camera faults: {f}")?,
                    None => writeln!(out, "this camera is not simulated; it has no faults to set")?,
                }
                if let Some(f) = agent.gripper_faults() {
                    writeln!(out, "gripper faults: {f}")?;
                }
                writeln!(
                    out,
                    "usage: /fault hide OBJECT | show OBJECT | lighting [on|off] | slip OBJECT [N] | clear"
                )?;
            } else {
                match agent.fault(rest) {
                    Ok(done) => writeln!(out, "fault: {done}")?,
                    Err(why) => writeln!(out, "{} {why}", style.paint("31", "fault:"))?,
                }
            }
        }
        "record" => record(agent, rest, false, out)?,
        "record!" => record(agent, rest, true, out)?,
        other => writeln!(out, "unknown command /{other}; /help lists the commands")?,
    }
    Ok(true)
}

fn robot<M: LanguageModel>(agent: &Agent<M>, out: &mut dyn Write) -> std::io::Result<()> {
    let world = agent.world();
    let planner = agent.planner();
    let graph = planner.graph();
    let b = world.robot.base;
    writeln!(
        out,
        "Robot: {} ({} joints planned: {}), at the {} (x {:.2} m, y {:.2} m, heading {:.0}°), {}",
        graph.robot().config.name,
        graph.chain().dof(),
        graph.robot().config.arm_joints.join(", "),
        world.robot.at,
        b.x_m,
        b.y_m,
        b.yaw_rad.to_degrees(),
        match &world.robot.holding {
            Some(o) => format!("holding the {o}"),
            None => "hand empty".to_string(),
        }
    )?;
    writeln!(
        out,
        "Reachability graph: {} nodes ({} built), {} edges",
        graph.nodes.len(),
        graph.built_nodes,
        graph.edge_count()
    )?;
    writeln!(out, "Model: {}", agent.model().describe())?;
    writeln!(out, "CPU: {}", crate::adapters::llm::cpu::report())
}

fn history<M: LanguageModel>(agent: &Agent<M>, out: &mut dyn Write) -> std::io::Result<()> {
    let h = agent.history();
    if h.is_empty() {
        return writeln!(out, "Nothing said yet, so the history H is empty.");
    }
    writeln!(out, "History H (what the model sees):")?;
    for e in h {
        writeln!(out, "  {e}")?;
    }
    Ok(())
}

fn stats<M: LanguageModel>(agent: &Agent<M>, out: &mut dyn Write) -> std::io::Result<()> {
    let t = agent.timings();
    if t.is_empty() {
        return writeln!(out, "No turns yet.");
    }
    let median = |f: &dyn Fn(&crate::adapters::recording::Timings) -> f64| {
        let mut v: Vec<f64> = t.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    writeln!(out, "{} turns; median per turn:", t.len())?;
    let ms = |s: f64| format!("{:>9.3} ms", s * 1e3);
    writeln!(out, "  vision      {}", ms(median(&|x| x.vision_s)))?;
    writeln!(out, "  feasibility {}", ms(median(&|x| x.feasibility_s)))?;
    writeln!(out, "  planner     {}", ms(median(&|x| x.planner_s)))?;
    writeln!(out, "  validation  {}", ms(median(&|x| x.validation_s)))?;
    writeln!(out, "  execution   {}", ms(median(&|x| x.execution_s)))?;
    if let Some(a) = &agent.last_turn().answer {
        writeln!(
            out,
            "Last answer: {} prompt tokens ({} reused), {} generated ({} forced), prefill {:.3} s, decode {:.3} s",
            a.prompt_tokens,
            a.reused_tokens,
            a.generated_tokens,
            a.forced_tokens,
            a.prefill_s,
            a.decode_s
        )?;
    }
    Ok(())
}

/// `/record FILE` starts a new file (an existing one is refused); `/record! FILE` replaces it.
fn record<M: LanguageModel>(
    agent: &mut Agent<M>,
    rest: &str,
    replace: bool,
    out: &mut dyn Write,
) -> std::io::Result<()> {
    match rest {
        "" => match agent.recording_path() {
            Some(p) => writeln!(out, "recording to {}", p.display()),
            None => writeln!(out, "not recording; /record FILE.mcap starts"),
        },
        "off" | "stop" => match agent.stop_recording() {
            Some(Ok(p)) => writeln!(out, "recording closed: {}", p.display()),
            Some(Err(e)) => writeln!(out, "{e}"),
            None => writeln!(out, "not recording"),
        },
        file => {
            let Some(info) = agent.session_info().cloned() else {
                return writeln!(
                    out,
                    "this session was started without recording details; start it with --record FILE"
                );
            };
            match agent.record_to(Path::new(file), &info, replace) {
                Ok(()) => writeln!(out, "recording to {file} (from the world as it is now)"),
                Err(e) => writeln!(out, "{e}"),
            }
        }
    }
}

fn help<M: LanguageModel>(agent: &Agent<M>, out: &mut dyn Write) -> std::io::Result<()> {
    writeln!(
        out,
        "Type a request in plain words, e.g. \"bring me the apple\" or \"put the banana in the drawer\"."
    )?;
    writeln!(
        out,
        "When the robot asks a question, your next line is taken as guidance."
    )?;
    writeln!(
        out,
        "Commands: /help  /scene (what is where)  /robot  /history (what the model is told)  /stats (timings)"
    )?;
    writeln!(
        out,
        "          /fault hide OBJECT | lighting | slip OBJECT | clear  /record [FILE|off]  /record! FILE (replace)  /reset  /quit"
    )?;
    writeln!(out, "Skills the robot plans with:")?;
    for s in SKILLS {
        let args: Vec<&str> = s
            .args
            .iter()
            .map(|a| match a {
                crate::domain::skills::ArgKind::Site => "<place>",
                crate::domain::skills::ArgKind::Object => "<object>",
                crate::domain::skills::ArgKind::Drawer => "<drawer>",
                crate::domain::skills::ArgKind::Container => "<container>",
                crate::domain::skills::ArgKind::Direction => "left|right|around",
            })
            .collect();
        let usage = match args.as_slice() {
            [a, b] => format!("{} {a} {} {b}", s.verb, s.joiner),
            [a] => format!("{} {a}", s.verb),
            _ => s.verb.to_string(),
        };
        writeln!(out, "  {usage:<30} {}", s.summary)?;
    }
    writeln!(out, "Model: {}", agent.model().describe())
}

fn scene(world: &World, out: &mut dyn Write) -> std::io::Result<()> {
    writeln!(out, "Scene \"{}\" ({})", world.name, world.path.display())?;
    let holding = world
        .robot
        .holding
        .as_ref()
        .map(|o| format!(", holding the {o}"))
        .unwrap_or_default();
    writeln!(out, "Robot: at {}{holding}", world.robot.at)?;
    for f in &world.furniture {
        let room = world
            .room_of(f.center_xy)
            .map(|r| format!(" ({})", r.name))
            .unwrap_or_default();
        let (on, kind, empty) = if f.container {
            let inside = world.objects_at(&Location::Inside(f.id.clone()));
            (inside, "high container", "empty")
        } else {
            let on = world.objects_at(&Location::On(f.id.clone()));
            (on, "high", "nothing on it")
        };
        writeln!(
            out,
            "  {}{room}, {:.2} m {kind}: {}",
            f.id,
            f.top_m(),
            if on.is_empty() {
                empty.into()
            } else {
                on.join(", ")
            }
        )?;
        for d in world.drawers.iter().filter(|d| d.cabinet == f.id) {
            let inside = world.objects_at(&Location::In(d.id.clone()));
            writeln!(
                out,
                "    {} ({}): {}",
                d.id,
                if d.is_open() { "open" } else { "closed" },
                if inside.is_empty() {
                    "empty".into()
                } else {
                    inside.join(", ")
                }
            )?;
        }
    }
    for p in &world.places {
        let at = world.objects_at(&Location::At(p.id.clone()));
        let extra = if at.is_empty() {
            String::new()
        } else {
            format!(": {}", at.join(", "))
        };
        writeln!(out, "  {} — {}{extra}", p.id, p.description)?;
    }
    let floor = world.objects_at(&Location::Floor);
    if !floor.is_empty() {
        writeln!(out, "  on the floor: {}", floor.join(", "))?;
    }
    Ok(())
}
