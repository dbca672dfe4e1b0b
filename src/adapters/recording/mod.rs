//! Recording: every session written to MCAP, and read back for replay.
//!
//! One file per session. Messages are JSON with JSON schemas (`jsonschema` encoding), so Foxglove
//! shows every topic; three use Foxglove's own message names so its panels understand them:
//! `/scene` (`foxglove.SceneUpdate`: furniture, drawers, objects and the robot's links, one frame
//! per trajectory waypoint), `/conversation` (`foxglove.Log`: what the person and the robot said)
//! and `/robot/joints` (joint positions along each trajectory, for plots). The inteliplan topics
//! carry what replay needs: `/session` (scene text, robot, model and its sha256, seed),
//! `/turn` (one message per line the person typed: prompt, grammar, detections, feasibility,
//! answer with per-piece timings, reply, validation, steps with their trajectories, world diff),
//! `/fault`, `/reset` and `/world` (snapshots). Must not print.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Weak};
use std::time::{SystemTime, UNIX_EPOCH};

use nalgebra::Isometry3;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::Value;

mod messages;
pub use messages::{
    Cylinder, DrawerState, JointPositions, Log, ObjectState, Pose, Primitive, Quaternion, Reset,
    RobotState, SceneEntity, SceneUpdate, SessionStart, Time, WorldSnapshot, schema,
};

use crate::adapters::vision::Detection;
use crate::domain::world::World;
use crate::motion::kin::Chain;
use crate::motion::robot::{Geometry, Robot};

/// Format version of the inteliplan topics.
pub const VERSION: u32 = 1;

/// What a session was started with: everything replay needs to start the same one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SessionInfo {
    pub version: u32,
    pub program: String,
    pub scene_path: String,
    /// The scene file's text as it was loaded.
    pub scene_toml: String,
    /// `robots/<name>` or the folder given.
    pub robot: String,
    pub model: String,
    pub model_path: Option<String>,
    pub model_sha256: Option<String>,
    /// The LoRA adapter files applied (`PATH:SCALE`), and the prompt set (a file in prompts/)
    /// the turns were rendered with; absent in recordings made before adapters existed.
    #[serde(default)]
    pub lora: Vec<String>,
    #[serde(default = "default_prompt_set")]
    pub prompt_set: String,
    pub seed: u64,
    pub max_guidance_rounds: usize,
    pub autonomous_retries: bool,
}

fn default_prompt_set() -> String {
    crate::domain::prompt::DEFAULT_SET.to_string()
}

/// The model's answer, with when each piece arrived.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct AnswerRecord {
    pub text: String,
    /// (seconds since generation started, text piece) as streamed.
    pub pieces: Vec<(f64, String)>,
    pub prompt_tokens: usize,
    pub reused_tokens: usize,
    pub generated_tokens: usize,
    pub forced_tokens: usize,
    pub prefill_s: f64,
    pub decode_s: f64,
    pub cancelled: bool,
}

/// F for one object as the planner answered it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FeasibilityRecord {
    pub object: String,
    pub feasible: bool,
    pub cost: f64,
    pub reason: Option<String>,
}

/// One step that ran (or was refused), with the motion it made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StepRecord {
    pub step: String,
    /// `None` when it succeeded, else why it failed.
    pub error: Option<String>,
    /// Configurations of the motion chain (`SessionWriter`'s joint names), in order.
    pub trajectory: Vec<Vec<f64>>,
}

/// Where the time of a turn went, in seconds (the Table IV view).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Timings {
    pub vision_s: f64,
    pub feasibility_s: f64,
    pub planner_s: f64,
    pub validation_s: f64,
    pub execution_s: f64,
}

/// The validator's verdict on a plan, before anything moved.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Validation {
    Passed,
    Rejected { reason: String },
}

/// Everything about one line the person typed.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct TurnRecord {
    pub line: String,
    /// The line answered the robot's question (guidance).
    pub guidance: bool,
    pub prompt: Option<String>,
    /// The turn's grammar (GBNF) the answer was held to.
    pub grammar: Option<String>,
    pub detections: Vec<Detection>,
    pub feasibility: Vec<FeasibilityRecord>,
    pub answer: Option<AnswerRecord>,
    /// The parsed reply, as it enters the history.
    pub reply: Option<String>,
    /// What validation said of the plan; `None` when the reply was not a plan.
    pub validation: Option<Validation>,
    pub steps: Vec<StepRecord>,
    /// What the robot said in plain words.
    pub said: Vec<String>,
    /// The world diff after the plan.
    pub changes: Vec<String>,
    /// How the line ended (`done`, `needs guidance`, …) or the error.
    pub outcome: String,
    pub timings: Timings,
    /// How much the model decided: at each byte of its answer, log2 of the bytes the grammar
    /// allowed there, summed (0 for a forced answer).
    #[serde(default)]
    pub bits: f64,
}

/// A fault command given during the session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FaultRecord {
    pub command: String,
    /// What it did, or why it was refused.
    pub result: Result<String, String>,
}

/// What replay re-runs, in the order it happened.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Turn(Box<TurnRecord>),
    Fault(FaultRecord),
    Reset,
}

/// A recording read back.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    pub info: SessionInfo,
    pub joint_names: Vec<String>,
    pub events: Vec<Event>,
    /// The file ended without its summary (the session was killed); what came before is here.
    pub truncated: bool,
}

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error(
        "{path} already exists; I record only to a new file (name another, or --force / /record! to replace it)"
    )]
    Exists { path: PathBuf },
    #[error("{path} is being recorded to by another session")]
    InUse { path: PathBuf },
    #[error("this session is already recording to {path}")]
    Already { path: PathBuf },
    #[error("cannot write recording {path}: {message}")]
    Write { path: PathBuf, message: String },
    #[error("cannot read recording {path}: {message}")]
    Read { path: PathBuf, message: String },
    #[error("{path} is not an inteliplan recording: {message}")]
    Format { path: PathBuf, message: String },
}

/// The default folder for recordings: `$INTELIPLAN_SESSIONS`, else `$XDG_STATE_HOME/inteliplan/
/// sessions`, else `~/.local/state/inteliplan/sessions`.
pub fn sessions_dir() -> Option<PathBuf> {
    crate::common::paths::user_path(
        "INTELIPLAN_SESSIONS",
        crate::common::paths::Kind::State,
        "inteliplan/sessions",
    )
}

/// A new file name in `dir` for a session starting now: `session-<unix seconds>[-n].mcap`.
pub fn new_session_path(dir: &Path) -> PathBuf {
    let secs = now_ns() / 1_000_000_000;
    let mut p = dir.join(format!("session-{secs}.mcap"));
    let mut n = 1;
    while p.exists() {
        n += 1;
        p = dir.join(format!("session-{secs}-{n}.mcap"));
    }
    p
}

pub(crate) fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Simulated time between two trajectory waypoints in the recording.
const WAYPOINT_NS: u64 = 100_000_000;

struct Channels {
    session: u16,
    turn: u16,
    fault: u16,
    reset: u16,
    world: u16,
    scene: u16,
    log: u16,
    joints: u16,
}

/// A ROS 2 message as it went over the wire, for the recording: its topic, its type
/// (`pkg/msg/Type`, a definition `ros2::schemas` knows), its CDR bytes with the encapsulation
/// header, and when it was sent or taken (ns since the epoch).
#[derive(Debug, Clone)]
pub struct WireMessage {
    pub topic: String,
    pub type_name: &'static str,
    pub cdr: Vec<u8>,
    pub at_ns: u64,
}

/// Where a ROS 2 link leaves what it sends and receives until the recording takes it (after
/// each turn).
pub type WireTap = Arc<Mutex<Vec<WireMessage>>>;

/// Writes one session.
///
/// The file is always a complete MCAP as of the last finished turn: the writer appends to a
/// hidden `.NAME.partial` beside it (locked while the session writes), and after each turn a copy
/// of what it holds, closed with a data end and a footer, replaces the file by a rename. So a
/// session killed at any moment (even `kill -9`) leaves a file that any MCAP reader opens, with
/// every finished turn; `finish` (also on SIGINT, SIGTERM and SIGHUP, through
/// [`finish_live_recordings`]) writes the summary and index and moves the partial into place.
pub struct SessionWriter {
    path: PathBuf,
    open: Arc<Mutex<Option<Writer>>>,
    /// The ROS 2 messages to record with each turn.
    tap: Option<WireTap>,
}

/// Recordings being written, for the signal handlers to finish before the process exits.
static LIVE: Mutex<Vec<Weak<Mutex<Option<Writer>>>>> = Mutex::new(Vec::new());

/// Finishes every recording this process is still writing (each with its summary), as a signal
/// handler does before it exits. Turns after this are not recorded.
pub fn finish_live_recordings() -> Vec<Result<PathBuf, RecordingError>> {
    let live: Vec<_> = LIVE
        .lock()
        .map(|mut l| std::mem::take(&mut *l))
        .unwrap_or_default();
    live.iter()
        .filter_map(Weak::upgrade)
        .filter_map(|w| w.lock().ok()?.take().map(Writer::finish))
        .collect()
}

/// The hidden file a recording to `path` is written in while its session runs.
pub fn partial_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.partial"))
}

/// What closes a data section so that readers accept the file: a data end (no checksum), a
/// footer with no summary, the magic.
const TRAILER: [u8; 13 + 29 + 8] = {
    let mut t = [0u8; 50];
    t[0] = 0x0f; // DataEnd
    t[1] = 4; // record length, u64 LE; the CRC (0: not computed) follows
    t[13] = 0x02; // Footer
    t[14] = 20; // record length: summary start, summary offset start, summary CRC, all 0
    let magic = *b"\x89MCAP0\r\n";
    let mut i = 0;
    while i < 8 {
        t[42 + i] = magic[i];
        i += 1;
    }
    t
};

impl SessionWriter {
    /// Creates `path` (and its folder) and writes the session's start: its info and the scene.
    /// `chain` is the motion chain whose configurations the steps' trajectories hold. An existing
    /// file is refused unless `replace`; a file another session is recording to (it holds an
    /// exclusive lock on its partial while it writes) is refused always.
    pub fn create(
        path: &Path,
        info: &SessionInfo,
        robot: &Robot,
        chain: &Chain,
        world: &World,
        replace: bool,
    ) -> Result<SessionWriter, RecordingError> {
        let err = |e: &dyn std::fmt::Display| RecordingError::Write {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| err(&e))?;
        }
        if !replace && path.exists() {
            return Err(RecordingError::Exists {
                path: path.to_path_buf(),
            });
        }
        let partial = partial_path(path);
        // A partial left by a killed session is not locked: it is taken over.
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&partial)
            .map_err(|e| err(&e))?;
        file.try_lock().map_err(|e| match e {
            std::fs::TryLockError::WouldBlock => RecordingError::InUse {
                path: path.to_path_buf(),
            },
            std::fs::TryLockError::Error(e) => err(&e),
        })?;
        // The name is claimed (or, told to replace, kept) before anything is emptied.
        if !replace {
            std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(path)
                .map_err(|e| match e.kind() {
                    std::io::ErrorKind::AlreadyExists => RecordingError::Exists {
                        path: path.to_path_buf(),
                    },
                    _ => err(&e),
                })?;
        }
        file.set_len(0).map_err(|e| err(&e))?;
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("")
            .library(format!("inteliplan {}", env!("CARGO_PKG_VERSION")));
        let mut mcap = options.create(BufWriter::new(file)).map_err(|e| err(&e))?;
        let mut channel = |topic: &str, schema: &str, body: Value| -> Result<u16, RecordingError> {
            let text = serde_json::to_vec(&body).expect("a schema serialises");
            let id = mcap
                .add_schema(schema, "jsonschema", &text)
                .map_err(|e| err(&e))?;
            mcap.add_channel(id, topic, "json", &BTreeMap::new())
                .map_err(|e| err(&e))
        };
        let channels = Channels {
            session: channel("/session", "inteliplan.Session", schema::<SessionStart>())?,
            turn: channel("/turn", "inteliplan.Turn", schema::<TurnRecord>())?,
            fault: channel("/fault", "inteliplan.Fault", schema::<FaultRecord>())?,
            reset: channel("/reset", "inteliplan.Reset", schema::<Reset>())?,
            world: channel("/world", "inteliplan.World", schema::<WorldSnapshot>())?,
            scene: channel("/scene", "foxglove.SceneUpdate", schema::<SceneUpdate>())?,
            log: channel("/conversation", "foxglove.Log", schema::<Log>())?,
            joints: channel(
                "/robot/joints",
                "inteliplan.JointPositions",
                schema::<JointPositions>(),
            )?,
        };
        let mut joint_names = vec![String::new(); chain.dof()];
        for (k, &v) in chain.vars.iter().enumerate() {
            joint_names[k] = robot.active_names[v].clone();
        }
        let mut w = Writer {
            path: path.to_path_buf(),
            partial,
            mcap,
            channels,
            sequence: 0,
            clock_ns: 0,
            robot: robot.clone(),
            chain: chain.clone(),
            joint_names,
            wire_channels: BTreeMap::new(),
        };
        let start = SessionStart {
            info: info.clone(),
            joint_names: w.joint_names.clone(),
        };
        w.write(w.channels.session, &start, None)?;
        w.world(world, None)?;
        w.flush()?;
        let open = Arc::new(Mutex::new(Some(w)));
        if let Ok(mut live) = LIVE.lock() {
            live.retain(|w| w.strong_count() > 0);
            live.push(Arc::downgrade(&open));
        }
        Ok(SessionWriter {
            path: path.to_path_buf(),
            open,
            tap: None,
        })
    }

    /// Records, with each turn, the ROS 2 messages left in `tap` (as `ros2msg` / `cdr`
    /// channels, one per topic).
    pub fn set_wire_tap(&mut self, tap: Option<WireTap>) {
        self.tap = tap;
    }

    /// The ROS 2 messages the tap holds, taken.
    fn take_wire(&self) -> Vec<WireMessage> {
        self.tap
            .as_ref()
            .map(|t| std::mem::take(&mut *t.lock().unwrap_or_else(|p| p.into_inner())))
            .unwrap_or_default()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn with(
        &mut self,
        f: impl FnOnce(&mut Writer) -> Result<(), RecordingError>,
    ) -> Result<(), RecordingError> {
        let mut open = self.open.lock().unwrap_or_else(|p| p.into_inner());
        match open.as_mut() {
            Some(w) => f(w),
            None => Err(RecordingError::Write {
                path: self.path.clone(),
                message: "the recording was already finished (the session is ending)".into(),
            }),
        }
    }

    /// One turn: the record, the conversation lines, every trajectory frame by frame, and the
    /// world after it.
    pub fn turn(&mut self, record: &TurnRecord, world: &World) -> Result<(), RecordingError> {
        let wire = self.take_wire();
        self.with(|w| {
            w.wire(&wire)?;
            w.turn(record, world)
        })
    }

    pub fn fault(&mut self, record: &FaultRecord) -> Result<(), RecordingError> {
        self.with(|w| w.fault(record))
    }

    pub fn reset(&mut self, world: &World) -> Result<(), RecordingError> {
        self.with(|w| w.reset(world))
    }

    /// Writes the summary and closes the file.
    pub fn finish(self) -> Result<PathBuf, RecordingError> {
        let taken = self.open.lock().unwrap_or_else(|p| p.into_inner()).take();
        match taken {
            Some(w) => w.finish(),
            // Finished already, by a signal handler.
            None => Ok(self.path.clone()),
        }
    }
}

impl Drop for SessionWriter {
    /// A writer dropped unfinished (an error path) still leaves a finished file.
    fn drop(&mut self) {
        if let Some(w) = self.open.lock().ok().and_then(|mut o| o.take()) {
            let _ = w.finish();
        }
    }
}

/// The open recording behind a `SessionWriter`.
struct Writer {
    path: PathBuf,
    partial: PathBuf,
    mcap: mcap::Writer<BufWriter<File>>,
    channels: Channels,
    sequence: u32,
    /// Log time of the last message: strictly increasing, ahead of the wall clock while a
    /// trajectory is laid out.
    clock_ns: u64,
    robot: Robot,
    chain: Chain,
    joint_names: Vec<String>,
    /// The ROS 2 channels made so far, by topic and type.
    wire_channels: BTreeMap<(String, &'static str), u16>,
}

impl Writer {
    fn err(&self, e: &dyn std::fmt::Display) -> RecordingError {
        RecordingError::Write {
            path: self.path.clone(),
            message: e.to_string(),
        }
    }

    fn tick(&mut self, at: Option<u64>) -> u64 {
        let t = at.unwrap_or_else(now_ns).max(self.clock_ns + 1);
        self.clock_ns = t;
        t
    }

    fn write(
        &mut self,
        channel: u16,
        body: &impl Serialize,
        at: Option<u64>,
    ) -> Result<(), RecordingError> {
        let t = self.tick(at);
        let data = serde_json::to_vec(body).expect("a message serialises");
        self.write_bytes(channel, &data, t, t)
    }

    /// One message's bytes on `channel`, logged at `log_time` (from `tick`).
    fn write_bytes(
        &mut self,
        channel: u16,
        data: &[u8],
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), RecordingError> {
        self.sequence += 1;
        self.mcap
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: self.sequence,
                    log_time,
                    publish_time,
                },
                data,
            )
            .map_err(|e| self.err(&e))
    }

    /// Ends the current chunk and replaces the file with what the partial holds, closed: a
    /// session that is killed keeps what it wrote so far, readable.
    fn flush(&mut self) -> Result<(), RecordingError> {
        self.mcap.flush().map_err(|e| self.err(&e))?;
        let dir = match self.path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        let publish = || -> std::io::Result<()> {
            let mut from = File::open(&self.partial)?;
            // Readable as any new file is (the umask applies), not only by its owner.
            let mut copy = tempfile::Builder::new()
                .prefix(".inteliplan-recording")
                .permissions(std::os::unix::fs::PermissionsExt::from_mode(0o666))
                .tempfile_in(dir)?;
            std::io::copy(&mut from, copy.as_file_mut())?;
            copy.as_file_mut().write_all(&TRAILER)?;
            copy.persist(&self.path).map_err(|e| e.error)?;
            Ok(())
        };
        publish().map_err(|e| self.err(&e))
    }

    fn say(&mut self, name: &str, text: &str) -> Result<(), RecordingError> {
        let t = self.tick(None);
        let body = Log {
            timestamp: Time::from_ns(t),
            level: 2,
            message: text.to_string(),
            name: name.to_string(),
            file: String::new(),
            line: 0,
        };
        self.write(self.channels.log, &body, Some(t))
    }

    /// A world snapshot and its 3D scene, with the robot at configuration `x` of the motion
    /// chain (the nominal pose at the current base when `None`).
    fn world(&mut self, world: &World, x: Option<&[f64]>) -> Result<(), RecordingError> {
        let t = self.tick(None);
        self.write(self.channels.world, &snapshot(world), Some(t))?;
        let scene = self.scene(world, x, t);
        self.write(self.channels.scene, &scene, Some(t))
    }

    /// ROS 2 messages, each on its topic's channel (`ros2msg` schema, `cdr` encoding, as ROS 2
    /// bags keep them), published when they were sent or taken.
    fn wire(&mut self, messages: &[WireMessage]) -> Result<(), RecordingError> {
        for m in messages {
            let key = (m.topic.clone(), m.type_name);
            let channel = match self.wire_channels.get(&key) {
                Some(c) => *c,
                None => {
                    let Some(text) = crate::adapters::ros2::schemas::definition(m.type_name) else {
                        continue;
                    };
                    let schema = self
                        .mcap
                        .add_schema(m.type_name, "ros2msg", text.as_bytes())
                        .map_err(|e| self.err(&e))?;
                    let c = self
                        .mcap
                        .add_channel(schema, &m.topic, "cdr", &BTreeMap::new())
                        .map_err(|e| self.err(&e))?;
                    self.wire_channels.insert(key, c);
                    c
                }
            };
            let t = self.tick(Some(m.at_ns));
            self.write_bytes(channel, &m.cdr, t, m.at_ns)?;
        }
        Ok(())
    }

    fn turn(&mut self, record: &TurnRecord, world: &World) -> Result<(), RecordingError> {
        self.say("user", &record.line)?;
        if let Some(a) = &record.answer {
            self.say("robot", &format!("<robot>:{}", a.text))?;
        }
        self.write(self.channels.turn, record, None)?;
        for step in &record.steps {
            let text = match &step.error {
                None => format!("{} … done", step.step),
                Some(e) => format!("{} … failed: {e}", step.step),
            };
            self.say("robot", &text)?;
            for x in &step.trajectory {
                let t = self.clock_ns + WAYPOINT_NS;
                let body = JointPositions {
                    timestamp: Time::from_ns(t),
                    step: step.step.clone(),
                    names: self.joint_names.clone(),
                    positions: x.clone(),
                };
                self.write(self.channels.joints, &body, Some(t))?;
                let scene = self.scene(world, Some(x), t);
                self.write(self.channels.scene, &scene, Some(t))?;
            }
        }
        for s in &record.said {
            self.say("robot", s)?;
        }
        self.world(world, None)?;
        self.flush()
    }

    fn fault(&mut self, record: &FaultRecord) -> Result<(), RecordingError> {
        self.write(self.channels.fault, record, None)?;
        self.say("fault", &record.command)?;
        self.flush()
    }

    fn reset(&mut self, world: &World) -> Result<(), RecordingError> {
        self.write(self.channels.reset, &Reset {}, None)?;
        self.world(world, None)?;
        self.flush()
    }

    /// Writes the summary into the partial and moves it into place.
    fn finish(mut self) -> Result<PathBuf, RecordingError> {
        self.mcap.finish().map_err(|e| self.err(&e))?;
        std::fs::rename(&self.partial, &self.path).map_err(|e| self.err(&e))?;
        Ok(self.path)
    }

    /// `foxglove.SceneUpdate` of the world with the robot at `x`.
    fn scene(&self, world: &World, x: Option<&[f64]>, t: u64) -> SceneUpdate {
        let mut q = self.robot.nominal();
        if let Some(x) = x {
            self.chain.set_vars(x, &mut q);
        } else {
            let b = world.robot.base;
            let mut vars = vec![0.0; self.chain.dof()];
            self.chain.vars_of(&q, &mut vars);
            vars[0] = b.x_m;
            vars[1] = b.y_m;
            vars[2] = b.yaw_rad;
            self.chain.set_vars(&vars, &mut q);
        }
        let poses = self.robot.forward_kinematics(&q);
        let entity = |id: String, cubes, spheres, cylinders| {
            SceneEntity::new(t, id, cubes, spheres, cylinders)
        };
        let mut entities = Vec::new();
        let wood = [0.55, 0.4, 0.25, 1.0];
        for f in &world.furniture {
            // A container as its floor and walls, so what is in it shows.
            let cubes = f
                .solid_boxes()
                .iter()
                .map(|b| cube(b.min, b.max, wood))
                .collect();
            entities.push(entity(format!("furniture/{}", f.id), cubes, vec![], vec![]));
        }
        for d in &world.drawers {
            let b = world.drawer_box(d);
            entities.push(entity(
                format!("drawer/{}", d.id),
                vec![cube(b.min, b.max, [0.7, 0.55, 0.35, 1.0])],
                vec![],
                vec![],
            ));
        }
        let hand = self
            .robot
            .link_index(&self.robot.config.end_effector)
            .map(|i| poses[i].translation.vector);
        for o in &world.objects {
            let held = world.robot.holding.as_ref() == Some(&o.id);
            let (mut lo, mut hi) = (o.position, o.position);
            if let (true, Some(h)) = (held, hand) {
                lo = [h.x, h.y, h.z - o.size_m[2]];
                hi = lo;
            }
            for i in 0..2 {
                lo[i] -= o.size_m[i] / 2.0;
                hi[i] += o.size_m[i] / 2.0;
            }
            hi[2] += o.size_m[2];
            entities.push(entity(
                format!("object/{}", o.id),
                vec![cube(lo, hi, [0.9, 0.3, 0.2, 1.0])],
                vec![],
                vec![],
            ));
        }
        let (mut cubes, mut spheres, mut cylinders) = (Vec::new(), Vec::new(), Vec::new());
        let grey = [0.75, 0.78, 0.82, 1.0];
        for s in &self.robot.shapes {
            let pose = poses[s.link] * s.origin;
            match s.geometry {
                Geometry::Sphere { radius } => spheres.push(sphere(&pose, radius, grey)),
                Geometry::Box { size } => cubes.push(Primitive {
                    pose: pose_of(&pose),
                    size: size.into(),
                    color: grey.into(),
                }),
                Geometry::Cylinder { radius, length } => {
                    cylinders.push(cylinder(&pose, radius, length, grey))
                }
                Geometry::Capsule { radius, length } => {
                    cylinders.push(cylinder(&pose, radius, length, grey));
                    for end in [-0.5, 0.5] {
                        let at = pose * nalgebra::Translation3::new(0.0, 0.0, end * length);
                        spheres.push(sphere(&at, radius, grey));
                    }
                }
            }
        }
        entities.push(entity("robot".into(), cubes, spheres, cylinders));
        SceneUpdate {
            deletions: Vec::new(),
            entities,
        }
    }
}

fn pose_of(p: &Isometry3<f64>) -> Pose {
    let t = p.translation.vector;
    let r = p.rotation.coords;
    Pose {
        position: [t.x, t.y, t.z].into(),
        orientation: Quaternion {
            x: r.x,
            y: r.y,
            z: r.z,
            w: r.w,
        },
    }
}

fn cube(lo: [f64; 3], hi: [f64; 3], c: [f64; 4]) -> Primitive {
    let centre = Isometry3::translation(
        (lo[0] + hi[0]) / 2.0,
        (lo[1] + hi[1]) / 2.0,
        (lo[2] + hi[2]) / 2.0,
    );
    Primitive {
        pose: pose_of(&centre),
        size: [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]].into(),
        color: c.into(),
    }
}

fn sphere(p: &Isometry3<f64>, r: f64, c: [f64; 4]) -> Primitive {
    Primitive {
        pose: pose_of(p),
        size: [2.0 * r; 3].into(),
        color: c.into(),
    }
}

fn cylinder(p: &Isometry3<f64>, r: f64, length: f64, c: [f64; 4]) -> Cylinder {
    Cylinder {
        pose: pose_of(p),
        size: [2.0 * r, 2.0 * r, length].into(),
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: c.into(),
    }
}

/// The world's state: robot, objects (position and symbolic location), drawers.
pub fn snapshot(world: &World) -> WorldSnapshot {
    let b = world.robot.base;
    WorldSnapshot {
        scene: world.name.clone(),
        robot: RobotState {
            at: world.robot.at.clone(),
            base: [b.x_m, b.y_m, b.yaw_rad],
            holding: world.robot.holding.clone(),
        },
        objects: world
            .objects
            .iter()
            .map(|o| ObjectState {
                name: o.id.clone(),
                position: o.position,
                location: world.location_of(o).to_string(),
            })
            .collect(),
        drawers: world
            .drawers
            .iter()
            .map(|d| DrawerState {
                name: d.id.clone(),
                opening_m: d.opening_m,
                open: d.is_open(),
            })
            .collect(),
    }
}

// --- reading ------------------------------------------------------------------------------------

/// Reads a recording: its session info and the events replay re-runs. A file cut off by a
/// killed session is read up to where it ends (`truncated`).
/// The most a chunk of `compressed` bytes may decompress to: far above what zstd does to our
/// JSON (about 20×), far below what a damaged size field asks for.
fn max_uncompressed(compressed: u64) -> u64 {
    compressed
        .saturating_mul(1000)
        .saturating_add(1 << 20)
        .min(1 << 30)
}

/// A chunk the reader can be given: a sane size, its content decompressing to that size with
/// its checksum, and records inside that stay inside it. The reader reserves what a record's
/// length field asks for before it checks it (a flipped compressed byte asked for 8 EB).
fn check_chunk(header: &mcap::records::ChunkHeader, data: &[u8]) -> Result<(), String> {
    let size = header.uncompressed_size;
    if size > max_uncompressed(data.len() as u64) {
        return Err(format!(
            "it says it holds {size} bytes from {} compressed",
            data.len()
        ));
    }
    let content: Cow<'_, [u8]> = match header.compression.as_str() {
        "" => Cow::Borrowed(data),
        "zstd" => Cow::Owned(
            zstd::bulk::decompress(data, size as usize).map_err(|e| format!("zstd: {e}"))?,
        ),
        other => {
            return Err(format!(
                "compression \"{other}\" is not one this build reads"
            ));
        }
    };
    if content.len() as u64 != size {
        return Err(format!(
            "it holds {} bytes, not the {size} it says",
            content.len()
        ));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&content) != header.uncompressed_crc {
        return Err("its checksum does not match".into());
    }
    let mut at = 0usize;
    while at < content.len() {
        let len = content
            .get(at + 1..at + 9)
            .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
        match len {
            Some(len) if len <= (content.len() - at - 9) as u64 => at += 9 + len as usize,
            _ => return Err(format!("a record at byte {at} runs past its end")),
        }
    }
    Ok(())
}

pub fn read(path: &Path) -> Result<Recording, RecordingError> {
    let bytes = std::fs::read(path).map_err(|e| RecordingError::Read {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let format = |message: String| RecordingError::Format {
        path: path.to_path_buf(),
        message,
    };
    // A chunk declares how large it becomes; the reader would reserve that much before it
    // decompresses a byte, so a damaged size must be refused here (a flipped byte asked for
    // 600 PB and aborted the process).
    if let Ok(records) = mcap::read::LinearReader::new_with_options(
        &bytes,
        mcap::read::Options::IgnoreEndMagic.into(),
    ) {
        for record in records.map_while(Result::ok) {
            if let mcap::records::Record::Chunk { header, data } = record {
                check_chunk(&header, &data).map_err(|e| format(format!("a damaged chunk: {e}")))?;
            }
        }
    }
    let stream = mcap::MessageStream::new(&bytes).map_err(|e| format(e.to_string()))?;
    let mut info: Option<SessionInfo> = None;
    let mut joint_names = Vec::new();
    let mut events = Vec::new();
    let mut truncated = false;
    for message in stream {
        let message = match message {
            Ok(m) => m,
            Err(_) if info.is_some() => {
                truncated = true;
                break;
            }
            Err(e) => return Err(format(e.to_string())),
        };
        // A ROS 2 robot's messages (`cdr`) are for ROS 2 tools; replay reads its own.
        if message.channel.message_encoding != "json" {
            continue;
        }
        let data: Cow<'_, [u8]> = message.data;
        let what = |e: serde_json::Error| {
            format(format!(
                "message {} on {}: {e}",
                message.sequence, message.channel.topic
            ))
        };
        match message.channel.topic.as_str() {
            "/session" => {
                let v: Value = serde_json::from_slice(&data).map_err(what)?;
                joint_names = serde_json::from_value(v["joint_names"].clone()).map_err(what)?;
                let i: SessionInfo = serde_json::from_value(v).map_err(what)?;
                if i.version > VERSION {
                    return Err(format(format!(
                        "it was written by a newer inteliplan (format {}, this build reads {VERSION})",
                        i.version
                    )));
                }
                info = Some(i);
            }
            "/turn" => events.push(Event::Turn(Box::new(
                serde_json::from_slice(&data).map_err(what)?,
            ))),
            "/fault" => events.push(Event::Fault(serde_json::from_slice(&data).map_err(what)?)),
            "/reset" => events.push(Event::Reset),
            _ => {}
        }
    }
    let info = info.ok_or_else(|| format("it has no /session message".into()))?;
    Ok(Recording {
        info,
        joint_names,
        events,
        truncated,
    })
}
