//! Answer: what the model says the person wants, in a closed language over the turn's grounded
//! names, its grammar and its parser. The model decides the meaning (which object, where it goes,
//! whether a line asks for nothing, is a question, or cannot be done); the planner (`plan`) turns
//! a goal into the shortest valid plan. Must not execute anything.
//!
//! ```text
//! answer  := " " (goals "." | final)
//! goals   := aim ("; " aim)*                       at most MAX_GOALS
//! aim     := O " to user" | O " on " F | O " in " (D | C) | "hold " O | "go to " (S | R)
//!          | "look at " O | "turn " (around|left|right) | "open " D | "close " D
//! final   := "cannot see " X "." | "cannot reach " O "." | "cannot move " F "."
//!          | "cannot do: " REASON "." | "which " C "?" | "list what I see." | "say where " O " is."
//!          | "nothing."
//! ```
//! O are the objects the robot perceives (and those the person named that it does not see), F
//! furniture with a top, D drawers, C open-top containers (trash can, basket), S any site, R a room, C a category with several perceived members, X an object
//! the person named or a phrase of the person's lines, never what vision sees this turn.

use rustc_hash::FxHashMap as HashMap;
use std::fmt;

use crate::domain::world::{Direction, DrawerId, Location, ObjectId, SiteId};

/// Most goals one answer may list.
pub const MAX_GOALS: usize = 4;

/// The trie node aims after "; " start from.
const AIM_ROOT: usize = 1;

/// One thing the person wants done.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Aim {
    /// `O to user`: handed over to the person.
    Bring(ObjectId),
    /// `O on F`.
    PutOn(ObjectId, SiteId),
    /// `O in D` (closed again if it was closed).
    PutIn(ObjectId, DrawerId),
    /// `O in C`: into an open-top container.
    PutInto(ObjectId, SiteId),
    /// `hold O`: picked up and kept in the hand.
    Hold(ObjectId),
    /// `go to S`.
    GoTo(SiteId),
    /// `go to R`: into a room (to the site standing nearest its middle, unless already in it).
    GoToRoom(String),
    /// `look at O`.
    LookAt(ObjectId),
    /// `turn around|left|right`.
    Turn(Direction),
    /// `open D`.
    Open(DrawerId),
    /// `close D`.
    Close(DrawerId),
    /// `O is on F`, `O is in D`, `O is in C`: where the person said an unseen object is (the
    /// robot believes it until it looks there).
    Told(ObjectId, Location),
}

impl Aim {
    /// The object the aim moves (brought, held, put somewhere), if any.
    pub fn moved(&self) -> Option<&ObjectId> {
        match self {
            Self::Bring(o) | Self::Hold(o) | Self::PutOn(o, _) | Self::PutIn(o, _) => Some(o),
            Self::PutInto(o, _) => Some(o),
            _ => None,
        }
    }
}

impl fmt::Display for Aim {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Bring(o) => write!(f, "{o} to user"),
            Self::PutOn(o, s) => write!(f, "{o} on {s}"),
            Self::PutIn(o, d) => write!(f, "{o} in {d}"),
            Self::PutInto(o, c) => write!(f, "{o} in {c}"),
            Self::Hold(o) => write!(f, "hold {o}"),
            Self::GoTo(s) => write!(f, "go to {s}"),
            Self::GoToRoom(r) => write!(f, "go to {r}"),
            Self::LookAt(o) => write!(f, "look at {o}"),
            Self::Turn(d) => write!(f, "turn {d}"),
            Self::Open(d) => write!(f, "open {d}"),
            Self::Close(d) => write!(f, "close {d}"),
            Self::Told(o, Location::On(s)) => write!(f, "{o} is on {s}"),
            Self::Told(o, Location::In(d)) => write!(f, "{o} is in {d}"),
            Self::Told(o, Location::Inside(c)) => write!(f, "{o} is in {c}"),
            Self::Told(o, l) => write!(f, "{o} is {l}"),
        }
    }
}

/// Why the robot declines a request it understood (a closed set).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Reason {
    /// No skill of the robot does that (cooking, cleaning the floor, calling someone).
    NoSkill,
}

impl Reason {
    pub const ALL: [Reason; 1] = [Reason::NoSkill];

    pub fn text(self) -> &'static str {
        match self {
            Self::NoSkill => "no skill for that",
        }
    }
}

/// A parsed answer of the model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Answer {
    /// What to achieve, in order.
    Goals(Vec<Aim>),
    /// Vision did not find it (an object, or a phrase that names nothing here).
    CannotSee(String),
    /// Feasibility says the arm cannot reach it.
    CannotReach(ObjectId),
    /// Furniture stays where it is.
    CannotMove(SiteId),
    CannotDo(Reason),
    /// The request is ambiguous: which of this category?
    Which(String),
    /// "what can you see?": answered from vision.
    ListSeen,
    /// "where is the apple?": answered from vision.
    WhereIs(ObjectId),
    /// The line asks for nothing (thanks, never mind).
    Nothing,
}

impl Answer {
    /// The answer is a refusal or question, not something done.
    pub fn is_failure(&self) -> bool {
        matches!(
            self,
            Self::CannotSee(_) | Self::CannotReach(_) | Self::CannotMove(_) | Self::CannotDo(_)
        )
    }
}

impl fmt::Display for Answer {
    /// The answer as the model writes it (without the leading space).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Goals(aims) => {
                let texts: Vec<String> = aims.iter().map(Aim::to_string).collect();
                write!(f, "{}.", texts.join("; "))
            }
            Self::CannotSee(x) => write!(f, "cannot see {x}."),
            Self::CannotReach(o) => write!(f, "cannot reach {o}."),
            Self::CannotMove(s) => write!(f, "cannot move {s}."),
            Self::CannotDo(r) => write!(f, "cannot do: {}.", r.text()),
            Self::Which(c) => write!(f, "which {c}?"),
            Self::ListSeen => f.write_str("list what I see."),
            Self::WhereIs(o) => write!(f, "say where {o} is."),
            Self::Nothing => f.write_str("nothing."),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    #[error("the answer is empty")]
    Empty,
    #[error("the answer does not end with '.' or '?': \"{0}\"")]
    Unterminated(String),
    #[error("\"{0}\" is not something I can answer this turn")]
    Unknown(String),
    #[error("the answer lists {0} goals; at most {MAX_GOALS} are allowed")]
    TooMany(usize),
    #[error("the answer lists \"{0}\" twice")]
    Repeated(String),
}

/// What the turn's answers may name: the scene as the robot perceives it and what the person
/// said. The agent fills it; the grammar offers every combination it allows.
#[derive(Debug, Clone, Default)]
pub struct Offer {
    /// Objects a goal may name: the perceived ones and the unseen ones the person named.
    pub objects: Vec<ObjectId>,
    /// Objects seen this turn (`look at`, `say where`).
    pub seen: Vec<ObjectId>,
    /// The object in the robot's hand (never `O is on F`).
    pub held: Option<ObjectId>,
    /// Objects feasibility says cannot be reached.
    pub unreachable: Vec<ObjectId>,
    /// Furniture (destinations of `O on F`, subjects of `cannot move`).
    pub furniture: Vec<SiteId>,
    /// The furniture among them that is an open-top container (`O in C`, not `O on C`).
    pub containers: Vec<SiteId>,
    /// Every site (`go to S`).
    pub sites: Vec<SiteId>,
    /// The rooms (`go to R`).
    pub rooms: Vec<String>,
    pub drawers: Vec<DrawerId>,
    /// Categories with more than one perceived member (`which C?`).
    pub ambiguous: Vec<String>,
    /// Subjects of `cannot see X` besides the objects.
    pub unseen_phrases: Vec<String>,
}

impl Offer {
    /// The scene's part of an offer: its furniture (and which of it are containers), sites,
    /// rooms and drawers; the objects, what is seen and what the person said are the turn's.
    pub fn scene(world: &crate::domain::world::World) -> Offer {
        Offer {
            furniture: world.furniture.iter().map(|f| f.id.clone()).collect(),
            containers: world
                .furniture
                .iter()
                .filter(|f| f.container)
                .map(|f| f.id.clone())
                .collect(),
            sites: world.sites(),
            rooms: world.rooms.iter().map(|r| r.name.clone()).collect(),
            drawers: world.drawers.iter().map(|d| d.id.clone()).collect(),
            ..Offer::default()
        }
    }
}

/// What completes at a trie node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum End {
    No,
    /// An aim: `;` or `.` may follow.
    Aim,
    /// A final answer, ended by this byte.
    Final(u8),
}

#[derive(Debug, Clone)]
struct Node {
    children: Vec<(u8, u32)>,
    end: End,
    /// The aim completed here (an index into `texts`), for the no-repeat rule.
    item: u32,
    /// Pre-order number and subtree size (itself included), and the aims completing in the
    /// subtree: an aim already written is not offered again, and no path leads only to those.
    pre: u32,
    size: u32,
    aims: u32,
    /// Which kinds of answer complete at or below this node (`GOALS`, `FINAL` bits).
    kinds: u8,
}

const GOALS: u8 = 1;
const FINAL: u8 = 2;

const NO_ITEM: u32 = u32::MAX;

impl Node {
    fn new() -> Self {
        Node {
            children: Vec::new(),
            end: End::No,
            item: NO_ITEM,
            pre: 0,
            size: 1,
            aims: 0,
            kinds: 0,
        }
    }
}

/// Where a partial answer stands in the grammar.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AnswerState {
    /// Before the leading space after `<robot>:`.
    Start,
    /// Inside an item, at a trie node, with `goals` aims written before it (`used`: their
    /// indices, `NO_ITEM` past `goals`).
    Item {
        node: u32,
        goals: u8,
        used: [u32; MAX_GOALS - 1],
    },
    /// After `;`: a space, then the next aim.
    Sep {
        goals: u8,
        used: [u32; MAX_GOALS - 1],
    },
    Done,
}

/// The two kinds of answer: goals for the robot, or a final answer (a question, a refusal,
/// "nothing"). A prefix such as " co" may still lead to either.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kind {
    Goals,
    Final,
    Either,
}

impl Kind {
    /// From a node's `kinds` bits.
    fn of_bits(bits: u8) -> Kind {
        match bits {
            GOALS => Kind::Goals,
            FINAL => Kind::Final,
            _ => Kind::Either,
        }
    }

    /// Greedy decoding's first decision, made on the kind rather than the single best token:
    /// given the allowed candidates (logit, kind after the token), the kind whose tokens hold
    /// the most probability, so that one likely final answer does not win over goals whose
    /// mass is spread over many object names. Tokens that leave the kind open count for
    /// neither; `Either` when no token decides it.
    pub fn likeliest(candidates: &[(f32, Kind)]) -> Kind {
        let top = candidates
            .iter()
            .map(|&(l, _)| l)
            .fold(f32::NEG_INFINITY, f32::max);
        let mass = |kind: Kind| -> f64 {
            candidates
                .iter()
                .filter(|&&(_, k)| k == kind)
                .map(|&(l, _)| f64::from(l - top).exp())
                .sum()
        };
        let (goals, finals) = (mass(Kind::Goals), mass(Kind::Final));
        if goals == 0.0 && finals == 0.0 {
            Kind::Either
        } else if goals >= finals {
            Kind::Goals
        } else {
            Kind::Final
        }
    }
}

/// The answers the model may give this turn: a trie over every item the offer allows (aims
/// and final answers), aims joined by `; `. Every answer it accepts parses; it has no dead ends.
#[derive(Debug, Clone)]
pub struct AnswerGrammar {
    offer: Offer,
    nodes: Vec<Node>,
    items: HashMap<String, Item>,
    texts: Vec<(String, End)>,
    /// Where each aim ends under `AIM_ROOT` (by index into `texts`), `NO_ITEM` for finals.
    aim_end: Vec<u32>,
}

#[derive(Debug, Clone)]
enum Item {
    Aim(Aim),
    Final(Answer),
}

/// Names must not contain the answer language's punctuation.
fn is_plain(s: &str) -> bool {
    !s.is_empty() && !s.contains([',', '.', ';', '?', ':', '\n'])
}

/// A byte automaton's state after `bytes` from `state`, one `step` per byte; `None` once a byte
/// leaves the language (the answer grammar and the plan grammar both walk this way).
pub(crate) fn feed<S>(mut state: S, bytes: &[u8], step: impl Fn(S, u8) -> Option<S>) -> Option<S> {
    for &b in bytes {
        state = step(state, b)?;
    }
    Some(state)
}

/// Every answer the turn's offer allows, with its text: the aims over what is offered, then the
/// final answers (what it sees, refusals, not seen / not reachable, which one, where).
fn offered_items(offer: &Offer) -> Vec<(String, Item)> {
    let mut items: Vec<(String, Item)> = Vec::new();
    let aim = |a: Aim, items: &mut Vec<(String, Item)>| {
        items.push((a.to_string(), Item::Aim(a)));
    };
    for o in offer.objects.iter().filter(|o| is_plain(o.as_str())) {
        aim(Aim::Bring(o.clone()), &mut items);
        aim(Aim::Hold(o.clone()), &mut items);
        for f in offer.furniture.iter().filter(|f| is_plain(f.as_str())) {
            if offer.containers.contains(f) {
                aim(Aim::PutInto(o.clone(), f.clone()), &mut items);
            } else {
                aim(Aim::PutOn(o.clone(), f.clone()), &mut items);
            }
        }
        for d in offer.drawers.iter().filter(|d| is_plain(d.as_str())) {
            aim(Aim::PutIn(o.clone(), d.clone()), &mut items);
        }
        // Where an object the camera does not see may be, as the person says.
        if offer.seen.contains(o) || offer.held.as_ref() == Some(o) {
            continue;
        }
        for f in offer.furniture.iter().filter(|f| is_plain(f.as_str())) {
            let at = if offer.containers.contains(f) {
                Location::Inside(f.clone())
            } else {
                Location::On(f.clone())
            };
            aim(Aim::Told(o.clone(), at), &mut items);
        }
        for d in offer.drawers.iter().filter(|d| is_plain(d.as_str())) {
            aim(Aim::Told(o.clone(), Location::In(d.clone())), &mut items);
        }
    }
    for s in offer.sites.iter().filter(|s| is_plain(s.as_str())) {
        aim(Aim::GoTo(s.clone()), &mut items);
    }
    for r in offer.rooms.iter().filter(|r| is_plain(r)) {
        aim(Aim::GoToRoom(r.clone()), &mut items);
    }
    for o in offer.seen.iter().filter(|o| is_plain(o.as_str())) {
        aim(Aim::LookAt(o.clone()), &mut items);
    }
    for d in Direction::ALL {
        aim(Aim::Turn(d), &mut items);
    }
    for d in offer.drawers.iter().filter(|d| is_plain(d.as_str())) {
        aim(Aim::Open(d.clone()), &mut items);
        aim(Aim::Close(d.clone()), &mut items);
    }
    let mut finals: Vec<Answer> = vec![Answer::ListSeen, Answer::Nothing];
    finals.extend(Reason::ALL.map(Answer::CannotDo));
    // What vision reports is never "not seen", nor a phrase of the person's that holds its
    // name ("red apple please" when it sees the apple).
    let mut subjects: Vec<String> = offer
        .objects
        .iter()
        .map(|o| o.to_string())
        .chain(offer.unseen_phrases.iter().cloned())
        .filter(|x| !offer.seen.iter().any(|o| contains_words(x, o.as_str())))
        .collect();
    subjects.sort();
    subjects.dedup();
    finals.extend(subjects.into_iter().map(Answer::CannotSee));
    finals.extend(offer.unreachable.iter().cloned().map(Answer::CannotReach));
    finals.extend(offer.furniture.iter().cloned().map(Answer::CannotMove));
    finals.extend(offer.ambiguous.iter().cloned().map(Answer::Which));
    finals.extend(offer.seen.iter().cloned().map(Answer::WhereIs));
    for a in finals {
        let text = a.to_string();
        let body = &text[..text.len() - 1];
        let subject_ok = match &a {
            Answer::CannotSee(x) | Answer::Which(x) => is_plain(x),
            Answer::CannotReach(o) | Answer::WhereIs(o) => is_plain(o.as_str()),
            Answer::CannotMove(s) => is_plain(s.as_str()),
            _ => true,
        };
        if subject_ok {
            items.push((body.to_string(), Item::Final(a)));
        }
    }
    items
}

impl AnswerGrammar {
    pub fn new(offer: &Offer) -> Self {
        // Two roots over one node array: node 0 starts any answer, node 1 an aim after "; "
        // (a final answer cannot follow a goal, so it is not reachable from there).
        let mut g = AnswerGrammar {
            offer: offer.clone(),
            nodes: vec![Node::new(); 2],
            items: HashMap::default(),
            texts: Vec::new(),
            aim_end: Vec::new(),
        };
        for (text, item) in offered_items(offer) {
            g.insert(text, item);
        }
        g.number(AIM_ROOT as u32, 0);
        g.mark_kinds();
        g
    }

    /// Adds one answer's text to the trie (from both roots for an aim), once.
    fn insert(&mut self, text: String, item: Item) {
        if self.items.contains_key(&text) {
            return;
        }
        let end = match &item {
            Item::Aim(_) => End::Aim,
            Item::Final(Answer::Which(_)) => End::Final(b'?'),
            Item::Final(_) => End::Final(b'.'),
        };
        let roots: &[usize] = if end == End::Aim {
            &[0, AIM_ROOT]
        } else {
            &[0]
        };
        for &root in roots {
            let mut n = root;
            for &b in text.as_bytes() {
                n = match self.child(n as u32, b) {
                    Some(next) => next as usize,
                    None => {
                        self.nodes.push(Node::new());
                        let next = self.nodes.len() - 1;
                        self.nodes[n].children.push((b, next as u32));
                        next
                    }
                };
            }
            self.nodes[n].end = end;
            self.nodes[n].item = self.texts.len() as u32;
            if root == AIM_ROOT {
                self.aim_end.push(n as u32);
            }
        }
        if end != End::Aim {
            self.aim_end.push(NO_ITEM);
        }
        self.texts.push((text.clone(), end));
        self.items.insert(text, item);
    }

    /// Each node's kinds: the kinds of answer that end at it or below it.
    fn mark_kinds(&mut self) {
        // A child is always pushed after its parent, so one reverse pass sees children first.
        for n in (0..self.nodes.len()).rev() {
            let own = match self.nodes[n].end {
                End::No => 0,
                End::Aim => GOALS,
                End::Final(_) => FINAL,
            };
            let below = self.nodes[n]
                .children
                .iter()
                .fold(own, |k, &(_, c)| k | self.nodes[c as usize].kinds);
            self.nodes[n].kinds = below;
        }
    }

    /// Which kind of answer a partial answer can still become: goals, a final answer, or
    /// either (the first words leave it open); `None` once complete.
    pub fn kind(&self, state: AnswerState) -> Option<Kind> {
        match state {
            AnswerState::Start => Some(Kind::of_bits(self.nodes[0].kinds)),
            AnswerState::Item { node, goals: 0, .. } => {
                Some(Kind::of_bits(self.nodes[node as usize].kinds))
            }
            AnswerState::Item { .. } | AnswerState::Sep { .. } => Some(Kind::Goals),
            AnswerState::Done => None,
        }
    }

    /// Pre-order numbers, subtree sizes and aim counts under `n` (iteratively: names are long).
    fn number(&mut self, n: u32, first: u32) {
        let mut next = first;
        let mut stack = vec![(n, false)];
        while let Some((n, done)) = stack.pop() {
            if done {
                let node = &self.nodes[n as usize];
                let (size, aims) = node.children.iter().fold(
                    (1, u32::from(node.end == End::Aim)),
                    |(s, a), &(_, c)| {
                        (
                            s + self.nodes[c as usize].size,
                            a + self.nodes[c as usize].aims,
                        )
                    },
                );
                let node = &mut self.nodes[n as usize];
                node.size = size;
                node.aims = aims;
                continue;
            }
            self.nodes[n as usize].pre = next;
            next += 1;
            stack.push((n, true));
            for &(_, c) in self.nodes[n as usize].children.iter().rev() {
                stack.push((c, false));
            }
        }
    }

    /// Whether some aim not in `used` completes at or below `n` (a node under `AIM_ROOT`).
    fn open_below(&self, n: u32, used: &[u32; MAX_GOALS - 1]) -> bool {
        let node = &self.nodes[n as usize];
        let inside = used
            .iter()
            .filter(|&&u| u != NO_ITEM)
            .filter(|&&u| {
                let e = &self.nodes[self.aim_end[u as usize] as usize];
                e.pre >= node.pre && e.pre < node.pre + node.size
            })
            .count() as u32;
        node.aims > inside
    }

    /// What the turn offered (the scene as perceived, what the person said).
    pub fn offer(&self) -> &Offer {
        &self.offer
    }

    fn child(&self, n: u32, b: u8) -> Option<u32> {
        self.nodes[n as usize]
            .children
            .iter()
            .find(|(c, _)| *c == b)
            .map(|&(_, next)| next)
    }

    pub fn start(&self) -> AnswerState {
        AnswerState::Start
    }

    /// Feeds bytes; `None` when they leave the language.
    pub fn advance(&self, state: AnswerState, bytes: &[u8]) -> Option<AnswerState> {
        feed(state, bytes, |s, b| self.step(s, b))
    }

    fn step(&self, state: AnswerState, b: u8) -> Option<AnswerState> {
        use AnswerState::*;
        match state {
            Start => (b == b' ').then_some(Item {
                node: 0,
                goals: 0,
                used: [NO_ITEM; MAX_GOALS - 1],
            }),
            Item { node, goals, used } => {
                if let Some(next) = self.child(node, b) {
                    // After "; " only paths to aims not yet written.
                    return (goals == 0 || self.open_below(next, &used)).then_some(Item {
                        node: next,
                        goals,
                        used,
                    });
                }
                let n = &self.nodes[node as usize];
                let fresh = goals == 0 || !used.contains(&n.item);
                match (n.end, b) {
                    (End::Aim, b'.') if fresh => Some(Done),
                    (End::Aim, b';') if fresh && (goals as usize) + 1 < MAX_GOALS => {
                        let mut used = used;
                        used[goals as usize] = n.item;
                        self.open_below(AIM_ROOT as u32, &used).then_some(Sep {
                            goals: goals + 1,
                            used,
                        })
                    }
                    (End::Final(t), _) if t == b && goals == 0 => Some(Done),
                    _ => None,
                }
            }
            Sep { goals, used } => (b == b' ').then_some(Item {
                node: AIM_ROOT as u32,
                goals,
                used,
            }),
            Done => None,
        }
    }

    /// The bytes the grammar allows exactly one way to continue from `state`, and the state
    /// after them.
    pub fn forced(&self, state: AnswerState) -> (Vec<u8>, AnswerState) {
        forced_bytes(state, |s, b| self.step(s, b), |s| self.is_complete(s))
    }

    pub fn is_complete(&self, state: AnswerState) -> bool {
        state == AnswerState::Done
    }

    /// Whether a whole text is in the language.
    pub fn accepts(&self, text: &str) -> bool {
        self.advance(self.start(), text.as_bytes())
            .is_some_and(|s| self.is_complete(s))
    }

    /// No answer is possible at all (never the case: `nothing.` is always offered).
    pub fn is_empty(&self) -> bool {
        self.nodes[0].children.is_empty()
    }

    /// How much the answer `text` was decided rather than forced: at each byte, log2 of the
    /// number of bytes the grammar allowed there, summed (0 where only one was allowed).
    pub fn bits(&self, text: &str) -> f64 {
        let mut state = self.start();
        let mut bits = 0.0;
        for &b in text.as_bytes() {
            let allowed = (0u8..128)
                .filter(|&c| self.step(state, c).is_some())
                .count();
            if allowed > 1 {
                bits += (allowed as f64).log2();
            }
            match self.step(state, b) {
                Some(next) => state = next,
                None => break,
            }
        }
        bits
    }

    /// Parses what the model wrote after `<robot>:`.
    pub fn parse(&self, text: &str) -> Result<Answer, ParseError> {
        let t = text.trim();
        if t.is_empty() {
            return Err(ParseError::Empty);
        }
        let (body, question) = match (t.strip_suffix('.'), t.strip_suffix('?')) {
            (Some(b), _) => (b.trim(), false),
            (_, Some(b)) => (b.trim(), true),
            _ => return Err(ParseError::Unterminated(t.to_string())),
        };
        let parts: Vec<&str> = body.split(';').map(str::trim).collect();
        if parts.len() > MAX_GOALS {
            return Err(ParseError::TooMany(parts.len()));
        }
        let unknown = |p: &str| ParseError::Unknown(p.to_string());
        if let [one] = parts.as_slice()
            && let Some(Item::Final(a)) = self.items.get(*one)
        {
            return if matches!(a, Answer::Which(_)) == question {
                Ok(a.clone())
            } else {
                Err(unknown(one))
            };
        }
        if question {
            return Err(unknown(body));
        }
        if let Some(i) = (1..parts.len()).find(|&i| parts[..i].contains(&parts[i])) {
            return Err(ParseError::Repeated(parts[i].to_string()));
        }
        parts
            .iter()
            .map(|p| match self.items.get(*p) {
                Some(Item::Aim(a)) => Ok(a.clone()),
                _ => Err(unknown(p)),
            })
            .collect::<Result<Vec<_>, _>>()
            .map(Answer::Goals)
    }

    /// The turn's answer language as a llama.cpp GBNF grammar (for the benchmark's peer, and
    /// recorded with each turn). GBNF cannot say "not an aim already written", so it also
    /// admits repeated aims, which this grammar refuses.
    pub fn gbnf(&self) -> String {
        let quote = |t: &str| format!("\"{t}\"");
        let aims: Vec<String> = self
            .texts
            .iter()
            .filter(|(_, e)| *e == End::Aim)
            .map(|(t, _)| quote(t))
            .collect();
        let finals: Vec<String> = self
            .texts
            .iter()
            .filter_map(|(t, e)| match e {
                End::Final(b) => Some(quote(&format!("{t}{}", *b as char))),
                _ => None,
            })
            .collect();
        let mut g = String::from("root ::= \" \" (goals \".\" | final)\n");
        g.push_str(&format!(
            "goals ::= aim (\"; \" aim){{0,{}}}\n",
            MAX_GOALS - 1
        ));
        g.push_str(&format!("aim ::= {}\n", aims.join(" | ")));
        g.push_str(&format!("final ::= {}\n", finals.join(" | ")));
        g
    }
}

/// The bytes a byte grammar (`step`, `done`) allows exactly one way to continue from `state`, and
/// the state after them: shared by the answer and plan grammars.
pub(crate) fn forced_bytes<S: Copy>(
    mut state: S,
    step: impl Fn(S, u8) -> Option<S>,
    done: impl Fn(S) -> bool,
) -> (Vec<u8>, S) {
    let mut out = Vec::new();
    while !done(state) {
        let mut only = None;
        for b in 0u8..128 {
            if let Some(next) = step(state, b) {
                if only.is_some() {
                    return (out, state);
                }
                only = Some((b, next));
            }
        }
        let Some((b, next)) = only else { break };
        out.push(b);
        state = next;
    }
    (out, state)
}

/// Words a name of a thing neither starts nor ends with ("the", "up", "me"): the phrase
/// "pick up the" names nothing. This only shapes the subjects `cannot see` may take; which one
/// the person meant is the model's decision.
const FUNCTION_WORDS: &[&str] = &[
    "a", "an", "the", "this", "that", "these", "those", "my", "your", "our", "his", "her", "their",
    "its", "some", "any", "of", "to", "in", "on", "at", "from", "for", "with", "by", "into",
    "onto", "up", "down", "out", "off", "over", "and", "or", "but", "not", "no", "me", "you", "it",
    "him", "them", "us", "i", "we", "they", "he", "she", "is", "are", "was", "be", "do", "does",
    "did", "could", "would", "will", "should", "please", "there", "here", "where", "what", "which",
    "just", "so", "too", "very", "i'd", "i'm", "it's", "let's",
];

/// Whether a word is one a name neither starts nor ends with (`FUNCTION_WORDS`).
pub fn is_function_word(word: &str) -> bool {
    FUNCTION_WORDS.contains(&word)
}

/// Whether `phrase` holds `name` as whole words ("the red apple" holds "apple", "pineapple"
/// does not).
fn contains_words(phrase: &str, name: &str) -> bool {
    let words: Vec<&str> = phrase.split(' ').collect();
    let name: Vec<&str> = name.split(' ').collect();
    words.windows(name.len()).any(|w| w == name.as_slice())
}

/// Every run of one to three words of `text` (lowercase letters, digits, apostrophes, hyphens),
/// as subjects of `cannot see X`: what a person named that is not here.
pub fn phrases(text: &str) -> Vec<String> {
    let words: Vec<String> = text
        .to_lowercase()
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '\'' || c == '-'))
        .filter(|w| !w.is_empty())
        .map(str::to_string)
        .collect();
    let mut out = Vec::new();
    for n in 1..=3 {
        for w in words.windows(n) {
            if !is_function_word(&w[0]) && !is_function_word(&w[n - 1]) {
                out.push(w.join(" "));
            }
        }
    }
    out.sort();
    out.dedup();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn offer() -> Offer {
        Offer {
            objects: ["apple", "cola", "cereal"].map(ObjectId::new).to_vec(),
            seen: ["apple", "cereal"].map(ObjectId::new).to_vec(),
            held: None,
            unreachable: vec![ObjectId::new("cereal")],
            furniture: ["sofa", "kitchen table", "trash can"]
                .map(SiteId::new)
                .to_vec(),
            containers: vec![SiteId::new("trash can")],
            sites: ["sofa", "kitchen table", "trash can", "user"]
                .map(SiteId::new)
                .to_vec(),
            rooms: vec!["kitchen".into()],
            drawers: vec![DrawerId::new("drawer")],
            ambiguous: vec!["fruit".into()],
            unseen_phrases: phrases("bring me the unicorn"),
        }
    }

    #[test]
    fn answers_parse_to_what_they_say() {
        let g = AnswerGrammar::new(&offer());
        let cases = [
            (
                " apple to user.",
                Answer::Goals(vec![Aim::Bring(ObjectId::new("apple"))]),
            ),
            (
                " apple on sofa; cola to user.",
                Answer::Goals(vec![
                    Aim::PutOn(ObjectId::new("apple"), SiteId::new("sofa")),
                    Aim::Bring(ObjectId::new("cola")),
                ]),
            ),
            (
                " cola in drawer; close drawer.",
                Answer::Goals(vec![
                    Aim::PutIn(ObjectId::new("cola"), DrawerId::new("drawer")),
                    Aim::Close(DrawerId::new("drawer")),
                ]),
            ),
            (
                " cola in trash can.",
                Answer::Goals(vec![Aim::PutInto(
                    ObjectId::new("cola"),
                    SiteId::new("trash can"),
                )]),
            ),
            (
                " turn around; look at apple.",
                Answer::Goals(vec![
                    Aim::Turn(Direction::Around),
                    Aim::LookAt(ObjectId::new("apple")),
                ]),
            ),
            (
                " go to kitchen.",
                Answer::Goals(vec![Aim::GoToRoom("kitchen".into())]),
            ),
            (" cannot see unicorn.", Answer::CannotSee("unicorn".into())),
            (
                " cannot reach cereal.",
                Answer::CannotReach(ObjectId::new("cereal")),
            ),
            (
                " cannot move sofa.",
                Answer::CannotMove(SiteId::new("sofa")),
            ),
            (
                " cannot do: no skill for that.",
                Answer::CannotDo(Reason::NoSkill),
            ),
            (" which fruit?", Answer::Which("fruit".into())),
            (" list what I see.", Answer::ListSeen),
            (
                " say where apple is.",
                Answer::WhereIs(ObjectId::new("apple")),
            ),
            (" nothing.", Answer::Nothing),
        ];
        for (text, want) in cases {
            assert!(g.accepts(text), "{text}");
            assert_eq!(g.parse(text), Ok(want.clone()), "{text}");
            assert_eq!(format!(" {want}"), text);
        }
    }

    #[test]
    fn the_grammar_refuses_what_the_turn_does_not_offer() {
        let g = AnswerGrammar::new(&offer());
        for text in [
            " banana to user.",
            " cannot reach apple.",
            " cannot see apple.",
            " look at cola.",
            " which drink?",
            " apple to user?",
            " nothing; apple to user.",
            " apple to user; nothing.",
            " apple to user; cola to user; apple on sofa; cola on sofa; apple to user.",
            " apple to user",
            "apple to user.",
            // A container is not a surface, nor a drawer to open.
            " apple on trash can.",
            " open trash can.",
        ] {
            assert!(!g.accepts(text), "{text}");
        }
    }

    #[test]
    fn no_prefix_is_a_dead_end_and_forcing_finishes_names() {
        let g = AnswerGrammar::new(&offer());
        // Every prefix of an accepted answer can still be completed.
        for text in [
            " apple to user; cola on kitchen table.",
            " which fruit?",
            " apple to user; c",
        ] {
            let mut s = g.start();
            for &b in text.as_bytes() {
                s = g.advance(s, &[b]).unwrap();
                assert!(g.is_complete(s) || (0u8..128).any(|c| g.advance(s, &[c]).is_some()));
            }
        }
        let s = g.advance(g.start(), b" list").unwrap();
        let (forced, end) = g.forced(s);
        assert_eq!(forced, b" what I see.");
        assert!(g.is_complete(end));
        // The forced part decides nothing; the first letters do.
        assert!(g.bits(" list what I see.") > 0.0);
        assert_eq!(
            g.bits(" list what I see."),
            g.bits(" li"),
            "after 'li' all is forced"
        );
    }

    /// Every state the grammar can reach has a way on (the decoder never dead-ends), also after
    /// "; ", where only aims may follow.
    #[test]
    fn no_reachable_state_is_a_dead_end() {
        let g = AnswerGrammar::new(&offer());
        let mut seen = std::collections::HashSet::new();
        let mut stack = vec![g.start()];
        while let Some(s) = stack.pop() {
            if !seen.insert(s) {
                continue;
            }
            let next: Vec<AnswerState> = (0u8..128).filter_map(|b| g.advance(s, &[b])).collect();
            assert!(g.is_complete(s) || !next.is_empty(), "dead end at {s:?}");
            stack.extend(next);
        }
        assert!(seen.len() > 100);
        assert!(!g.accepts(" apple to user; cannot see unicorn."));
    }

    /// An aim is not written twice: the grammar never offers it again after "; " (nor a path
    /// that only leads to it), and the parser refuses it.
    #[test]
    fn an_aim_is_not_repeated() {
        let g = AnswerGrammar::new(&offer());
        assert!(!g.accepts(" apple to user; apple to user."));
        assert!(!g.accepts(" turn around; look at apple; turn around."));
        assert!(g.accepts(" apple to user; apple on sofa."));
        assert_eq!(
            g.parse(" cola to user; cola to user."),
            Err(ParseError::Repeated("cola to user".into()))
        );
        // "cola t" after "cola to user; " leads only to the aim written: not offered.
        let s = g.advance(g.start(), b" cola to user; cola ").unwrap();
        assert!(g.advance(s, b"t").is_none());
        assert!(g.advance(s, b"o").is_some());
    }

    #[test]
    fn phrases_are_runs_of_words() {
        let p = phrases("Bring me the Pink unicorn!");
        assert!(p.contains(&"pink unicorn".to_string()));
        assert!(p.contains(&"unicorn".to_string()));
        assert!(!p.iter().any(|x| x.contains('!')));
        // No subject starts or ends with a word that names nothing.
        for bad in ["the pink unicorn", "me the", "the", "bring me", "me"] {
            assert!(!p.contains(&bad.to_string()), "{bad}");
        }
    }

    #[test]
    fn cannot_see_never_names_what_vision_sees() {
        let mut o = offer();
        o.unseen_phrases = phrases("pick up the red apple now and the pineapple");
        let g = AnswerGrammar::new(&o);
        assert!(!g.accepts(" cannot see apple."));
        assert!(!g.accepts(" cannot see red apple."));
        assert!(!g.accepts(" cannot see apple now."));
        assert!(g.accepts(" cannot see pineapple."));
        assert!(g.accepts(" cannot see cola."));
    }

    #[test]
    fn the_kind_of_answer_is_known_as_soon_as_the_words_decide_it() {
        let g = AnswerGrammar::new(&offer());
        let at = |text: &str| g.kind(g.advance(g.start(), text.as_bytes()).unwrap());
        assert_eq!(at(""), Some(Kind::Either));
        assert_eq!(at(" c"), Some(Kind::Either), "cola… or cannot…");
        assert_eq!(at(" co"), Some(Kind::Goals));
        assert_eq!(at(" ca"), Some(Kind::Final));
        assert_eq!(at(" apple to user; "), Some(Kind::Goals));
        assert_eq!(at(" nothing."), None);
    }

    #[test]
    fn the_likeliest_kind_sums_its_tokens() {
        use Kind::*;
        // One final token is the single best, but the goals together outweigh it.
        let spread = [
            (2.0, Final),
            (1.5, Goals),
            (1.5, Goals),
            (1.5, Goals),
            (0.0, Either),
        ];
        assert_eq!(Kind::likeliest(&spread), Goals);
        let peaked = [(4.0, Final), (1.5, Goals), (1.5, Goals)];
        assert_eq!(Kind::likeliest(&peaked), Final);
        assert_eq!(Kind::likeliest(&[(1.0, Either)]), Either);
        assert_eq!(Kind::likeliest(&[]), Either);
    }
}
