//! Plan: the language of the robot's answers, its grammar, its parser and the validator.
//!
//! A `Reply` can only come out of `parse`; a `ValidatedPlan` only out of `validate`. The grammar
//! is built from the skill registry and the live world each turn, so an answer generated under it
//! always parses. Must not execute anything.

use rustc_hash::FxHashMap as HashMap;
use std::cell::RefCell;
use std::fmt;
use std::sync::Arc;

use crate::domain::skills::{self, PlanState, ReachTable, Step, Violation};
use crate::domain::world::{DrawerId, Location, ObjectId, SiteId, Symbolic, World};

/// Most steps one plan may have.
pub const MAX_STEPS: usize = 16;

/// Why the robot says it cannot do something, as the model answers it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailureKind {
    /// `cannot see X`: vision did not find it.
    Vision,
    /// `cannot reach X`: feasibility says no.
    Feasibility,
}

impl FailureKind {
    pub const ALL: [FailureKind; 2] = [FailureKind::Vision, FailureKind::Feasibility];

    pub fn phrase(self) -> &'static str {
        match self {
            Self::Vision => "cannot see",
            Self::Feasibility => "cannot reach",
        }
    }
}

/// A parsed answer of the model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Reply {
    Plan(Plan),
    Failure { kind: FailureKind, subject: String },
}

/// Steps resolved against the world; only `parse` makes one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plan {
    steps: Vec<Step>,
}

impl Plan {
    pub fn steps(&self) -> &[Step] {
        &self.steps
    }
}

impl fmt::Display for Plan {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let texts: Vec<String> = self.steps.iter().map(|s| s.to_string()).collect();
        write!(f, "{}.", texts.join(", "))
    }
}

impl fmt::Display for Reply {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Plan(p) => write!(f, "{p}"),
            Self::Failure { kind, subject } => write!(f, "{} {subject}.", kind.phrase()),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    #[error("the answer is empty")]
    Empty,
    #[error("the answer does not end with '.': \"{0}\"")]
    Unterminated(String),
    #[error("\"{0}\" is not a step I know")]
    UnknownStep(String),
    #[error("the plan has {0} steps; at most {MAX_STEPS} are allowed")]
    TooLong(usize),
}

/// The step texts of a world, for parsing and for the grammar.
#[derive(Debug, Clone)]
pub struct Language {
    steps: HashMap<String, Step>,
}

impl Language {
    /// Every step of the world.
    pub fn new(world: &World) -> Self {
        Self::from_steps(skills::all_steps(world))
    }

    /// Only steps that move `objects` and go to `sites` (plus go back, open and close).
    pub fn restricted(
        world: &World,
        objects: &[crate::domain::world::ObjectId],
        sites: &[SiteId],
    ) -> Self {
        Self::from_steps(skills::steps_for(world, objects, sites))
    }

    /// This language and `extra` (what the person asked for besides moving things).
    pub fn with_steps(mut self, extra: impl IntoIterator<Item = Step>) -> Self {
        self.steps
            .extend(extra.into_iter().map(|s| (s.to_string(), s)));
        self
    }

    fn from_steps(steps: Vec<Step>) -> Self {
        Self {
            steps: steps.into_iter().map(|s| (s.to_string(), s)).collect(),
        }
    }

    pub fn step_texts(&self) -> impl Iterator<Item = &str> {
        self.steps.keys().map(String::as_str)
    }

    /// Parses what the model wrote after `<robot>:`.
    pub fn parse(&self, text: &str) -> Result<Reply, ParseError> {
        let t = text.trim();
        if t.is_empty() {
            return Err(ParseError::Empty);
        }
        let body = t
            .strip_suffix('.')
            .ok_or_else(|| ParseError::Unterminated(t.to_string()))?
            .trim();
        for kind in FailureKind::ALL {
            if let Some(subject) = body
                .strip_prefix(kind.phrase())
                .and_then(|r| r.strip_prefix(' '))
            {
                return Ok(Reply::Failure {
                    kind,
                    subject: subject.trim().to_string(),
                });
            }
        }
        let parts: Vec<&str> = body.split(',').map(str::trim).collect();
        if parts.len() > MAX_STEPS {
            return Err(ParseError::TooLong(parts.len()));
        }
        let steps = parts
            .iter()
            .map(|p| {
                self.steps
                    .get(*p)
                    .cloned()
                    .ok_or_else(|| ParseError::UnknownStep(p.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Reply::Plan(Plan { steps }))
    }
}

// ---- grammar -----------------------------------------------------------------------------------

/// What completes at a trie node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum End {
    No,
    /// Index into the grammar's step list.
    Step(u32),
    Failure,
}

#[derive(Debug, Clone)]
struct Node {
    children: Vec<(u8, u32)>,
    end: End,
}

#[derive(Debug, Clone)]
struct Trie {
    nodes: Vec<Node>,
}

impl Trie {
    fn new<'a>(items: impl IntoIterator<Item = (&'a str, End)>) -> Self {
        let mut t = Trie {
            nodes: vec![Node {
                children: Vec::new(),
                end: End::No,
            }],
        };
        for (item, end) in items {
            let mut n = 0usize;
            for &b in item.as_bytes() {
                n = match t.nodes[n].children.iter().find(|(c, _)| *c == b) {
                    Some(&(_, next)) => next as usize,
                    None => {
                        t.nodes.push(Node {
                            children: Vec::new(),
                            end: End::No,
                        });
                        let next = t.nodes.len() - 1;
                        t.nodes[n].children.push((b, next as u32));
                        next
                    }
                };
            }
            t.nodes[n].end = end;
        }
        t
    }

    fn child(&self, n: u32, b: u8) -> Option<u32> {
        self.nodes[n as usize]
            .children
            .iter()
            .find(|(c, _)| *c == b)
            .map(|&(_, next)| next)
    }
}

/// Where a partial answer stands in the grammar.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GrammarState {
    /// Before the leading space after `<robot>:`.
    Start,
    /// Inside an item, at a node of the trie of context `ctx`.
    Item { ctx: u32, node: u32 },
    /// After ','; a space must follow, then a step valid in context `ctx`.
    Comma { ctx: u32 },
    /// After the final '.'.
    Done,
}

/// What the grammar allows this turn, beyond the plan language itself: the turn's vision and
/// feasibility signals, so that answers are truthful as well as executable.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Allowed {
    /// When set, a plan must pick one of the language's objects before it ends (the request is
    /// about them). With no pickable object at all, only failures are left.
    pub require_pick: bool,
    /// When set, a plan may only end once the request is met, and only by a shortest plan.
    pub goal: Option<Goal>,
    /// Subjects of `cannot see X`.
    pub cannot_see: Vec<String>,
    /// Subjects of `cannot reach X`.
    pub cannot_reach: Vec<String>,
    /// Steps the plan must do, each once, besides meeting the goal (at most 8; those not in the
    /// language are ignored): "turn around", "look at the apple", "go to the sofa".
    pub actions: Vec<Step>,
}

/// What a request asks for: every want met at once, and these drawers closed (a drawer the
/// robot opened to put something in is closed again).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Goal {
    pub wants: Vec<Want>,
    pub closed: Vec<crate::domain::world::DrawerId>,
}

/// One of `any_of` at `place` ("a drink to the person": any of the drinks).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Want {
    pub any_of: Vec<ObjectId>,
    pub place: Location,
}

impl Want {
    pub fn met_in(&self, s: &Symbolic) -> bool {
        self.any_of
            .iter()
            .any(|o| s.locations.get(o) == Some(&self.place))
    }
}

impl Goal {
    /// One of `objects` at `place`.
    pub fn one_of(objects: Vec<ObjectId>, place: Location, closed: Vec<DrawerId>) -> Self {
        Self {
            wants: vec![Want {
                any_of: objects,
                place,
            }],
            closed,
        }
    }

    pub fn met_in(&self, s: &Symbolic) -> bool {
        self.wants.iter().all(|w| w.met_in(s))
            && self
                .closed
                .iter()
                .all(|d| s.drawers_open.get(d) != Some(&true))
    }
}

/// How the plan search behind a turn's grammar ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Search {
    /// The request has no end condition: any executable plan.
    Free,
    /// Shortest plans have `steps` steps; `states` plan states were generated to prove it.
    Found { steps: u32, states: usize },
    /// No plan of at most `MAX_STEPS` steps meets the request.
    NoPlan,
    /// The search stopped at `MAX_GRAPH_NODES` states before finding a plan.
    TooLarge { states: usize },
}

/// A node of the plan graph: a symbolic state, the step that led to it, whether an object was
/// picked on the way.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
struct Key {
    state: PlanState,
    last: Option<u32>,
    picked: bool,
    /// Which of the request's required steps were done (bit k: `Shared::required[k]`).
    done: u8,
}

#[derive(Debug, Clone)]
struct GraphNode {
    key: Key,
    /// (step, child node) for every step that may follow here; `None` until expanded.
    edges: Option<Vec<(u32, u32)>>,
}

/// The plan graph explored from the current state, and for each node the fewest steps to a node
/// where the plan may end (`u32::MAX`: not known to reach one within the search's bound).
#[derive(Debug, Clone)]
struct Graph {
    nodes: Vec<GraphNode>,
    index: HashMap<Key, u32>,
    to_end: Vec<u32>,
    /// A lower bound on `to_end` for each node (`Shared::estimate`).
    estimate: Vec<u32>,
    /// `to_end` is known (a search found the shortest plans).
    labelled: bool,
}

/// Most plan-graph states generated before the search gives up and says so (it never drops the
/// request's goal). A count, not a time: the same request always gets the same grammar.
pub const MAX_GRAPH_NODES: usize = 60_000;

#[derive(Debug)]
struct Shared {
    world: World,
    reach: ReachTable,
    steps: Vec<Step>,
    texts: Vec<String>,
    require_pick: bool,
    goal: Option<Goal>,
    /// Every failure answer allowed ("cannot see pineapple").
    failures: Vec<String>,
    /// Steps (indices into `steps`) the plan must do, each once: what the person asked for
    /// besides moving things ("turn around", "look at the apple").
    required: Vec<u32>,
    /// The steps a plan of this request may use (indices into `steps`): with a goal, only those
    /// that can be on a shortest plan to it (`relevant_steps`); otherwise all.
    usable: Vec<u32>,
}

/// `Shared::cheapest_candidate`'s answer for one want.
struct Candidate {
    cost: u32,
    here: bool,
    held: bool,
}

impl Shared {
    fn is_move(&self, i: u32) -> bool {
        matches!(self.steps[i as usize], Step::GoTo(_) | Step::GoBack)
    }

    /// Rules that keep plans free of no-ops: two moves in a row (the first is pointless),
    /// putting down what was just picked up (unless it is moved aside because it blocks
    /// another object), closing what was just opened (and back).
    fn follows(&self, last: Option<u32>, i: u32) -> bool {
        let Some(last) = last else { return true };
        if self.is_move(last) && self.is_move(i) {
            return false;
        }
        // Picking up what blocks another object and putting it down again moves it aside.
        !matches!(
            (&self.steps[last as usize], &self.steps[i as usize]),
            (Step::Pick(a), Step::Place(b)) if a == b && !self.reach.blocks(a)
        ) && !matches!(
            (&self.steps[last as usize], &self.steps[i as usize]),
            (Step::Open(a), Step::Close(b)) | (Step::Close(a), Step::Open(b)) if a == b
        )
    }

    /// The bit of `done` that step `i` sets when the request asks for it (0 otherwise).
    fn required_bit(&self, i: u32) -> u8 {
        self.required
            .iter()
            .position(|&r| r == i)
            .map_or(0, |k| 1 << k)
    }

    /// The request has an end condition, so plans are held to shortest ones reaching it.
    fn has_end(&self) -> bool {
        self.goal.is_some() || !self.required.is_empty() || self.require_pick
    }

    /// A pick-only request ("the apple") is met once something was picked; from there on any
    /// executable continuation may follow.
    fn free_after(&self, key: &Key) -> bool {
        self.goal.is_none() && self.required.is_empty() && self.require_pick && key.picked
    }

    fn may_end(&self, key: &Key) -> bool {
        if key.done.count_ones() as usize != self.required.len() {
            return false;
        }
        if let Some(g) = &self.goal {
            return g.met_in(&key.state.symbolic);
        }
        !self.require_pick || key.picked
    }

    /// The site a location is reached from (`None`: in the hand).
    fn site_of(&self, loc: &Location) -> Option<SiteId> {
        match loc {
            Location::On(s) | Location::At(s) | Location::Inside(s) => Some(s.clone()),
            Location::In(d) => self.world.drawer(d).map(|d| d.cabinet.clone()),
            Location::Held | Location::Floor => None,
        }
    }

    /// A lower bound on the steps from `key` to a node where the plan may end (admissible: the
    /// search that uses it finds shortest plans). It counts separately the steps that move
    /// things (picks, puts, opening and closing drawers) and the drives; each step is one kind.
    fn estimate(&self, key: &Key) -> u32 {
        let (required_drives, other) = self.required_left(key);
        let (handling, drives) = match &self.goal {
            Some(g) => match self.goal_bound(g, &key.state.symbolic) {
                Some(bound) => bound,
                // Nothing that could meet a want is in the plan's reach.
                None => return u32::MAX / 4,
            },
            None => (u32::from(self.require_pick && !key.picked), 0),
        };
        handling + drives.max(required_drives) + other
    }

    /// The required steps not done yet at `key`: (drives, other steps).
    fn required_left(&self, key: &Key) -> (u32, u32) {
        let left: Vec<&Step> = self
            .required
            .iter()
            .enumerate()
            .filter(|(k, _)| key.done & (1 << k) == 0)
            .map(|(_, &i)| &self.steps[i as usize])
            .collect();
        let drives = left
            .iter()
            .filter(|s| matches!(s, Step::GoTo(_) | Step::GoBack))
            .count() as u32;
        (drives, left.len() as u32 - drives)
    }

    /// The goal's part of `estimate` in state `s`: (steps that move things, drives), or `None`
    /// when some unmet want has no candidate the plan can reach.
    fn goal_bound(&self, g: &Goal, s: &Symbolic) -> Option<(u32, u32)> {
        let open = |d: &DrawerId| s.drawers_open.get(d).copied().unwrap_or(false);
        // Wants grouped by place: one object ends in one place, so the steps of different
        // groups are different steps; within a group one object may meet several wants.
        let mut groups: Vec<(&Location, u32)> = Vec::new();
        let mut far_sites: Vec<SiteId> = Vec::new();
        let mut pick_elsewhere = false;
        let mut pick_elsewhere_back = false;
        let mut needs_pick = false;
        let mut candidates_held = false;
        for w in g.wants.iter().filter(|w| !w.met_in(s)) {
            let c = self.cheapest_candidate(w, s)?;
            candidates_held |= c.held;
            let mut best = c.cost;
            if best > 1 {
                needs_pick = true;
            }
            if let Location::In(d) = &w.place
                && !open(d)
            {
                best += 1;
            }
            match groups.iter_mut().find(|(p, _)| *p == &w.place) {
                Some((_, c)) => *c = (*c).max(best),
                None => groups.push((&w.place, best)),
            }
            let site = self.site_of(&w.place);
            if let Some(site) = &site
                && site != &s.robot_at
                && !far_sites.contains(site)
            {
                far_sites.push(site.clone());
            }
            if !c.here {
                pick_elsewhere = true;
                if site.as_ref() == Some(&s.robot_at) {
                    pick_elsewhere_back = true;
                }
            }
        }
        let mut handling: u32 = groups.iter().map(|(_, c)| c).sum();
        handling += g
            .closed
            .iter()
            .filter(|d| s.drawers_open.get(*d) == Some(&true))
            .count() as u32;
        // Something else in the hand must be put down before the next pick.
        if needs_pick && !candidates_held && s.holding.is_some() {
            handling += 1;
        }
        let mut drives = far_sites.len() as u32;
        if pick_elsewhere {
            drives = drives.max(1);
        }
        if pick_elsewhere_back {
            drives = drives.max(2);
        }
        Some((handling, drives))
    }

    /// The fewest steps that make one of `w`'s candidates end at its place, ignoring drives (1
    /// for one in the hand, 2 to pick and put, 3 out of a closed drawer), whether a candidate is
    /// where the robot is (or held), and whether one is held; `None` when none can be reached.
    fn cheapest_candidate(&self, w: &Want, s: &Symbolic) -> Option<Candidate> {
        let open = |d: &DrawerId| s.drawers_open.get(d).copied().unwrap_or(false);
        let mut best: Option<u32> = None;
        let (mut here, mut held) = (false, false);
        for o in &w.any_of {
            let Some(loc) = s.locations.get(o) else {
                continue;
            };
            // An object out of reach where it stands can never be picked.
            if loc != &Location::Held
                && matches!(self.reach.get(o), Err(v) if !matches!(v, Violation::Blocked { .. }))
                && self
                    .world
                    .object(o)
                    .map(|obj| self.world.location_of(obj))
                    .as_ref()
                    == Some(loc)
            {
                continue;
            }
            let cost = match loc {
                Location::Held => {
                    held = true;
                    here = true;
                    1
                }
                Location::In(d) if !open(d) => 3,
                _ => 2,
            };
            if loc != &Location::Held && self.site_of(loc).as_ref() == Some(&s.robot_at) {
                here = true;
            }
            best = Some(best.map_or(cost, |b| b.min(cost)));
        }
        best.map(|cost| Candidate { cost, here, held })
    }

    fn successors(&self, key: &Key) -> Vec<(u32, Key)> {
        self.usable
            .iter()
            .copied()
            .filter(|&i| self.follows(key.last, i))
            // What the person asked for besides moving things is done once.
            .filter(|&i| key.done & self.required_bit(i) == 0)
            .filter(|&i| {
                skills::check(
                    &self.steps[i as usize],
                    &key.state,
                    &self.world,
                    &self.reach,
                )
                .is_ok()
            })
            .map(|i| {
                let mut state = key.state.clone();
                skills::apply(&self.steps[i as usize], &mut state, &self.reach);
                let picked = key.picked || matches!(self.steps[i as usize], Step::Pick(_));
                let done = key.done | self.required_bit(i);
                (
                    i,
                    Key {
                        state,
                        last: Some(i),
                        picked,
                        done,
                    },
                )
            })
            .collect()
    }
}

impl Graph {
    fn new(shared: &Shared, root: Key) -> Self {
        let mut g = Graph {
            nodes: Vec::new(),
            index: HashMap::default(),
            to_end: Vec::new(),
            estimate: Vec::new(),
            labelled: false,
        };
        g.node(shared, root);
        g
    }

    fn node(&mut self, shared: &Shared, key: Key) -> u32 {
        if let Some(&n) = self.index.get(&key) {
            return n;
        }
        self.estimate.push(shared.estimate(&key));
        self.nodes.push(GraphNode {
            key: key.clone(),
            edges: None,
        });
        self.to_end.push(u32::MAX);
        let n = (self.nodes.len() - 1) as u32;
        self.index.insert(key, n);
        n
    }

    fn expand(&mut self, shared: &Shared, n: u32) -> Vec<(u32, u32)> {
        if let Some(e) = &self.nodes[n as usize].edges {
            return e.clone();
        }
        let key = self.nodes[n as usize].key.clone();
        let edges: Vec<(u32, u32)> = shared
            .successors(&key)
            .into_iter()
            .map(|(i, k)| (i, self.node(shared, k)))
            .collect();
        self.nodes[n as usize].edges = Some(edges.clone());
        edges
    }

    /// Finds the shortest plans to an end: breadth-first passes that keep only nodes whose depth
    /// plus estimate is within a bound, the bound raised from the root's estimate one step at a
    /// time. The first pass that meets an end has found the shortest length, and it kept every
    /// node of every shortest plan (the estimate never overshoots), so labelling the kept nodes
    /// by their distance to an end gives the exact distances along those plans.
    fn explore(&mut self, shared: &Shared) -> Search {
        for bound in self.estimate[0]..=MAX_STEPS as u32 {
            let mut depth: Vec<u32> = vec![u32::MAX; self.nodes.len()];
            depth[0] = 0;
            let mut kept = vec![0u32];
            let mut found = shared.may_end(&self.nodes[0].key);
            let mut frontier = vec![0u32];
            for k in 0..bound {
                let mut next = Vec::new();
                for n in frontier {
                    for (_, c) in self.expand(shared, n) {
                        if self.nodes.len() > MAX_GRAPH_NODES {
                            return Search::TooLarge {
                                states: self.nodes.len(),
                            };
                        }
                        let c = c as usize;
                        if depth.len() < self.nodes.len() {
                            depth.resize(self.nodes.len(), u32::MAX);
                        }
                        if depth[c] != u32::MAX || k + 1 + self.estimate[c] > bound {
                            continue;
                        }
                        depth[c] = k + 1;
                        kept.push(c as u32);
                        next.push(c as u32);
                        found |= shared.may_end(&self.nodes[c].key);
                    }
                }
                frontier = next;
            }
            if !found {
                continue;
            }
            depth.resize(self.nodes.len(), u32::MAX);
            // Distances to an end among the kept nodes, deepest first until nothing changes.
            kept.sort_by_key(|&n| std::cmp::Reverse(depth[n as usize]));
            for &n in &kept {
                if shared.may_end(&self.nodes[n as usize].key) {
                    self.to_end[n as usize] = 0;
                }
            }
            loop {
                let mut changed = false;
                for &n in &kept {
                    let Some(edges) = &self.nodes[n as usize].edges else {
                        continue;
                    };
                    let best = edges
                        .iter()
                        .filter(|&&(_, c)| depth[c as usize] != u32::MAX)
                        .map(|&(_, c)| self.to_end[c as usize].saturating_add(1))
                        .min()
                        .unwrap_or(u32::MAX);
                    if best < self.to_end[n as usize] {
                        self.to_end[n as usize] = best;
                        changed = true;
                    }
                }
                if !changed {
                    break;
                }
            }
            self.labelled = true;
            return Search::Found {
                steps: self.to_end[0],
                states: self.nodes.len(),
            };
        }
        Search::NoPlan
    }
}

/// The steps that can be on a shortest plan to `goal`: those that handle the objects that could
/// meet a want, the objects blocking them and what is in the hand; that go to where those are
/// and where they should go (and back); that open and close the drawers holding them or asked
/// for; and the steps the person asked for. Any other step could be left out of a plan without
/// changing what the rest does, making it shorter — so the search never needs it, however many
/// objects the scene has.
fn relevant_steps(shared: &Shared, goal: &Goal, world: &World, symbolic: &Symbolic) -> Vec<u32> {
    let mut objects: Vec<ObjectId> = goal.wants.iter().flat_map(|w| w.any_of.clone()).collect();
    let held = symbolic.holding.clone();
    objects.extend(held.iter().cloned());
    // What blocks a relevant object is relevant too (and what blocks that, ...).
    let mut k = 0;
    while k < objects.len() {
        if let Err(Violation::Blocked { by, .. }) = shared.reach.get(&objects[k])
            && !objects.contains(&by)
        {
            objects.push(by);
        }
        k += 1;
    }
    let mut drawers: Vec<DrawerId> = goal.closed.clone();
    // A drawer the request opens or closes (its cabinet is where the robot must go).
    for &r in &shared.required {
        if let Step::Open(d) | Step::Close(d) = &shared.steps[r as usize]
            && !drawers.contains(d)
        {
            drawers.push(d.clone());
        }
    }
    let mut sites: Vec<SiteId> = Vec::new();
    let add_site = |s: Option<SiteId>, sites: &mut Vec<SiteId>| {
        if let Some(s) = s
            && !sites.contains(&s)
        {
            sites.push(s);
        }
    };
    for loc in objects
        .iter()
        .filter_map(|o| symbolic.locations.get(o))
        .chain(goal.wants.iter().map(|w| &w.place))
    {
        if let Location::In(d) = loc
            && !drawers.contains(d)
        {
            drawers.push(d.clone());
        }
        add_site(shared.site_of(loc), &mut sites);
    }
    for d in &drawers {
        add_site(world.drawer(d).map(|d| d.cabinet.clone()), &mut sites);
    }
    // Something in the hand that no want needs may have to be put down on any surface.
    if held.is_some_and(|h| !goal.wants.iter().any(|w| w.any_of.contains(&h))) {
        for f in &world.furniture {
            add_site(Some(f.id.clone()), &mut sites);
        }
    }
    for &r in &shared.required {
        if let Step::GoTo(s) = &shared.steps[r as usize] {
            add_site(Some(s.clone()), &mut sites);
        }
    }
    (0..shared.steps.len() as u32)
        .filter(|&i| {
            shared.required.contains(&i)
                || match &shared.steps[i as usize] {
                    Step::GoTo(s) => sites.contains(s),
                    Step::GoBack => true,
                    Step::Pick(o) | Step::Place(o) | Step::HandOver(o) => objects.contains(o),
                    Step::PlaceIn(o, d) => objects.contains(o) && drawers.contains(d),
                    // Into a container only where a want puts something: the hand is never
                    // emptied into a bin.
                    Step::PlaceInto(o, c) => {
                        objects.contains(o)
                            && goal
                                .wants
                                .iter()
                                .any(|w| matches!(&w.place, Location::Inside(x) if x == c))
                    }
                    Step::Open(d) | Step::Close(d) => drawers.contains(d),
                    Step::Turn(_) | Step::LookAt(_) => false,
                }
        })
        .collect()
}

/// A place in the answer: a plan-graph node after `steps_done` steps, and the trie of the steps
/// that may come next there (those after which the plan can still end in time).
#[derive(Debug, Clone)]
struct Context {
    node: u32,
    steps_done: usize,
    trie: Trie,
}

/// The answers the robot may give this turn:
/// `reply := " " (step ("," " " step)* | failure) "."`, where each step is a step of the turn's
/// plan language whose preconditions hold in the symbolic state the steps before it lead to (no
/// no-op moves, nothing put down where it was just picked up), the plan ends only where the
/// request is met (an object picked, or put where the person asked), and a failure is
/// `cannot see X` or `cannot reach X` for the subjects vision and feasibility allow. Every answer
/// it accepts parses and passes validation: executable by construction, and never a dead end for
/// the decoder.
#[derive(Debug, Clone)]
pub struct ReplyGrammar {
    shared: Arc<Shared>,
    inner: RefCell<Inner>,
    search: Search,
}

#[derive(Debug, Clone)]
struct Inner {
    graph: Graph,
    contexts: Vec<Context>,
    by_node: HashMap<(u32, usize), u32>,
}

impl Shared {
    /// The turn's steps (sorted by text), its failure answers, the steps the request requires,
    /// and those a plan may use.
    fn new(language: &Language, allowed: &Allowed, world: &World, reach: &ReachTable) -> Self {
        let mut steps: Vec<Step> = language.steps.values().cloned().collect();
        steps.sort_by_key(|s| s.to_string());
        let texts: Vec<String> = steps.iter().map(|s| s.to_string()).collect();
        let failures: Vec<String> = [
            (FailureKind::Vision, &allowed.cannot_see),
            (FailureKind::Feasibility, &allowed.cannot_reach),
        ]
        .iter()
        .flat_map(|(k, subjects)| {
            subjects
                .iter()
                .filter(|s| is_plain(s))
                .map(move |s| format!("{} {s}", k.phrase()))
        })
        .collect();
        let mut shared = Shared {
            world: world.clone(),
            reach: reach.clone(),
            steps,
            texts,
            require_pick: allowed.require_pick,
            goal: allowed.goal.clone(),
            failures,
            required: Vec::new(),
            usable: Vec::new(),
        };
        for a in allowed.actions.iter().take(8) {
            if let Some(i) = shared.steps.iter().position(|s| s == a)
                && !shared.required.contains(&(i as u32))
            {
                shared.required.push(i as u32);
            }
        }
        shared.usable = match &shared.goal {
            Some(goal) => relevant_steps(&shared, goal, world, &world.symbolic()),
            None => (0..shared.steps.len() as u32).collect(),
        };
        shared
    }

    /// The plan graph's first node: the world now, the robot at `origin`, nothing done yet.
    /// Preconditions and effects read only the locations of the objects a step names, so the
    /// state keeps only the objects this language can move (fewer, smaller states).
    fn root(&self, world: &World, origin: &SiteId) -> Key {
        let movable: std::collections::BTreeSet<&ObjectId> = self
            .steps
            .iter()
            .filter_map(|s| match s {
                Step::Pick(o) | Step::Place(o) | Step::PlaceIn(o, _) | Step::HandOver(o) => Some(o),
                _ => None,
            })
            .collect();
        let mut symbolic = world.symbolic();
        symbolic.locations.retain(|o, _| movable.contains(o));
        Key {
            state: PlanState::new(symbolic, origin.clone()),
            last: None,
            picked: false,
            done: 0,
        }
    }
}

impl ReplyGrammar {
    /// `origin` is where `go back` leads.
    pub fn new(
        language: &Language,
        allowed: &Allowed,
        world: &World,
        reach: &ReachTable,
        origin: &SiteId,
    ) -> Self {
        let can_pick = language.steps.values().any(|s| matches!(s, Step::Pick(_)));
        let shared = Shared::new(language, allowed, world, reach);
        let root = shared.root(world, origin);
        let mut graph = Graph::new(&shared, root);
        let mut search = Search::Free;
        let mut plans = !allowed.require_pick || can_pick;
        if plans && shared.has_end() {
            search = graph.explore(&shared);
            plans = matches!(search, Search::Found { .. });
        }
        let shared = Arc::new(shared);
        let mut inner = Inner {
            graph,
            contexts: Vec::new(),
            by_node: HashMap::default(),
        };
        let first_steps = if plans {
            Self::next_steps(&shared, &mut inner.graph, 0, 0)
        } else {
            Vec::new()
        };
        let trie = Trie::new(
            first_steps
                .iter()
                .map(|&(i, _)| (shared.texts[i as usize].as_str(), End::Step(i)))
                .chain(shared.failures.iter().map(|f| (f.as_str(), End::Failure))),
        );
        inner.contexts.push(Context {
            node: 0,
            steps_done: 0,
            trie,
        });
        Self {
            shared,
            inner: RefCell::new(inner),
            search,
        }
    }

    /// How the plan search ended: `NoPlan` and `TooLarge` leave only failure answers, and the
    /// agent says why no plan was offered.
    pub fn search(&self) -> Search {
        self.search
    }

    /// The turn's plan language as a llama.cpp GBNF grammar, the way a Python user of llama.cpp
    /// would constrain a model: any sequence of the language's steps, or one of the allowed
    /// failures. It knows nothing of preconditions or goals; the benchmark's peer uses it.
    pub fn gbnf(&self) -> String {
        let quote = |t: &str| format!("\"{t}\"");
        let mut g = String::new();
        let mut alternatives = Vec::new();
        if !self.shared.texts.is_empty() {
            alternatives.push("plan");
            g.push_str("plan ::= step (\", \" step)*\n");
            let steps: Vec<String> = self.shared.texts.iter().map(|t| quote(t)).collect();
            g.push_str(&format!("step ::= {}\n", steps.join(" | ")));
        }
        if !self.shared.failures.is_empty() {
            alternatives.push("failure");
            let failures: Vec<String> = self.shared.failures.iter().map(|t| quote(t)).collect();
            g.push_str(&format!("failure ::= {}\n", failures.join(" | ")));
        }
        format!("root ::= \" \" ({}) \".\"\n{g}", alternatives.join(" | "))
    }

    /// Steps from `node` after which the plan can still end within the step limit.
    fn next_steps(
        shared: &Shared,
        graph: &mut Graph,
        node: u32,
        steps_done: usize,
    ) -> Vec<(u32, u32)> {
        if steps_done >= MAX_STEPS {
            return Vec::new();
        }
        let edges = graph.expand(shared, node);
        if !graph.labelled || shared.free_after(&graph.nodes[node as usize].key) {
            return edges;
        }
        // A request with an end condition gets a shortest plan: the model chooses among those.
        let Some(budget) = graph.to_end[0].checked_sub(steps_done as u32 + 1) else {
            return Vec::new();
        };
        edges
            .into_iter()
            .filter(|&(_, c)| graph.to_end[c as usize] <= budget)
            .collect()
    }

    /// No answer at all is possible (nothing to do and nothing to report).
    pub fn is_empty(&self) -> bool {
        self.inner.borrow().contexts[0].trie.nodes[0]
            .children
            .is_empty()
    }

    /// The context after completing step `step` in context `ctx`, and whether the plan may end there.
    fn after(&self, ctx: u32, step: u32) -> (u32, bool) {
        let mut inner = self.inner.borrow_mut();
        let Inner {
            graph,
            contexts,
            by_node,
        } = &mut *inner;
        let (node, steps_done) = (
            contexts[ctx as usize].node,
            contexts[ctx as usize].steps_done + 1,
        );
        let child = graph
            .expand(&self.shared, node)
            .into_iter()
            .find(|&(i, _)| i == step)
            .map(|(_, c)| c)
            .unwrap_or(node);
        let may_end = self.shared.may_end(&graph.nodes[child as usize].key);
        if let Some(&c) = by_node.get(&(child, steps_done)) {
            return (c, may_end);
        }
        let next = Self::next_steps(&self.shared, graph, child, steps_done);
        let trie = Trie::new(
            next.iter()
                .map(|&(i, _)| (self.shared.texts[i as usize].as_str(), End::Step(i))),
        );
        contexts.push(Context {
            node: child,
            steps_done,
            trie,
        });
        let id = (contexts.len() - 1) as u32;
        by_node.insert((child, steps_done), id);
        (id, may_end)
    }

    pub fn start(&self) -> GrammarState {
        GrammarState::Start
    }

    /// Feeds bytes; `None` when they leave the language.
    pub fn advance(&self, state: GrammarState, bytes: &[u8]) -> Option<GrammarState> {
        crate::domain::answer::feed(state, bytes, |s, b| self.step(s, b))
    }

    fn step(&self, state: GrammarState, b: u8) -> Option<GrammarState> {
        use GrammarState::*;
        match state {
            Start => (b == b' ').then_some(Item { ctx: 0, node: 0 }),
            Item { ctx, node } => {
                let (child, end) = {
                    let inner = self.inner.borrow();
                    let c = &inner.contexts[ctx as usize];
                    (c.trie.child(node, b), c.trie.nodes[node as usize].end)
                };
                if let Some(next) = child {
                    return Some(Item { ctx, node: next });
                }
                match (end, b) {
                    (End::Failure, b'.') => Some(Done),
                    (End::Step(i), b'.') => self.after(ctx, i).1.then_some(Done),
                    (End::Step(i), b',') => {
                        // Only continue if some step can follow (never leave a dead end).
                        let (next, _) = self.after(ctx, i);
                        let open = !self.inner.borrow().contexts[next as usize].trie.nodes[0]
                            .children
                            .is_empty();
                        open.then_some(Comma { ctx: next })
                    }
                    _ => None,
                }
            }
            Comma { ctx } => (b == b' ').then_some(Item { ctx, node: 0 }),
            Done => None,
        }
    }

    /// The bytes the grammar allows exactly one way to continue from `state` (a name once it is
    /// unambiguous, ", " between steps), and the state after them.
    pub fn forced(&self, state: GrammarState) -> (Vec<u8>, GrammarState) {
        crate::domain::answer::forced_bytes(state, |s, b| self.step(s, b), |s| self.is_complete(s))
    }

    pub fn is_complete(&self, state: GrammarState) -> bool {
        state == GrammarState::Done
    }

    /// Whether a whole text is in the language.
    pub fn accepts(&self, text: &str) -> bool {
        self.advance(self.start(), text.as_bytes())
            .is_some_and(|s| self.is_complete(s))
    }
}

impl ReplyGrammar {
    /// The first complete plan of the grammar in byte order, ending as soon as it may: the
    /// planner's own choice among the shortest plans (no failures).
    pub fn first_plan(&self) -> Option<String> {
        // Depth-first, bytes in ascending order, '.' first. The grammar has no dead ends, so
        // this backtracks only out of failures.
        fn walk(
            g: &ReplyGrammar,
            state: GrammarState,
            text: &mut Vec<u8>,
            budget: &mut usize,
        ) -> bool {
            if g.is_complete(state) {
                return true;
            }
            for b in std::iter::once(b'.').chain((32u8..127).filter(|&b| b != b'.')) {
                if *budget == 0 {
                    return false;
                }
                *budget -= 1;
                let Some(next) = g.advance(state, &[b]) else {
                    continue;
                };
                text.push(b);
                let failure = text.len() >= 7 && text.starts_with(b" cannot");
                if !failure && walk(g, next, text, budget) {
                    return true;
                }
                text.pop();
            }
            false
        }
        let mut text = Vec::new();
        let mut budget = 200_000;
        walk(self, self.start(), &mut text, &mut budget)
            .then(|| String::from_utf8_lossy(&text).into_owned())
    }
}

/// What the planner makes of the goals the model wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Planned {
    /// Every goal already holds: nothing to do.
    AlreadyMet,
    /// A shortest plan to all of them (`states`: plan states the search generated).
    Plan { plan: Plan, states: usize },
    /// No plan of at most `MAX_STEPS` steps meets them all.
    NoPlan,
    /// The search stopped at `MAX_GRAPH_NODES` states.
    TooLarge { states: usize },
}

/// The goal and the steps the plan must do for `aims`, in `world`; the aims that already hold
/// add nothing. `None` for a `O to user` in a home without a person's place, or a room no
/// site stands in.
pub fn goal_of(aims: &[crate::domain::answer::Aim], world: &World) -> Option<(Goal, Vec<Step>)> {
    use crate::domain::answer::Aim;
    let mut goal = Goal {
        wants: Vec::new(),
        closed: Vec::new(),
    };
    let mut required = Vec::new();
    let close = |d: &DrawerId, goal: &mut Goal| {
        if !goal.closed.contains(d) {
            goal.closed.push(d.clone());
        }
    };
    let is_open = |d: &DrawerId| world.drawer(d).is_some_and(|d| d.is_open());
    for aim in aims {
        let want = |o: &ObjectId, place: Location| Want {
            any_of: vec![o.clone()],
            place,
        };
        match aim {
            Aim::Bring(o) => goal
                .wants
                .push(want(o, Location::At(world.person_place()?.id.clone()))),
            Aim::PutOn(o, s) if world.place(s).is_some() => {
                goal.wants.push(want(o, Location::At(s.clone())))
            }
            Aim::PutOn(o, s) => goal.wants.push(want(o, Location::On(s.clone()))),
            Aim::PutInto(o, c) => goal.wants.push(want(o, Location::Inside(c.clone()))),
            Aim::PutIn(o, d) => {
                goal.wants.push(want(o, Location::In(d.clone())));
                if !is_open(d) {
                    close(d, &mut goal);
                }
            }
            Aim::Hold(o) => goal.wants.push(want(o, Location::Held)),
            Aim::GoTo(s) if s != &world.robot.at => required.push(Step::GoTo(s.clone())),
            Aim::GoTo(_) => {}
            Aim::GoToRoom(r) => {
                let inside = world
                    .room_of_site(&world.robot.at)
                    .is_some_and(|x| &x.name == r);
                if !inside {
                    required.push(Step::GoTo(world.room_site(r)?));
                }
            }
            Aim::LookAt(o) => required.push(Step::LookAt(o.clone())),
            Aim::Turn(d) => required.push(Step::Turn(*d)),
            Aim::Open(d) if !is_open(d) => required.push(Step::Open(d.clone())),
            Aim::Open(_) => {}
            Aim::Close(d) => close(d, &mut goal),
            // What the person said is believed before planning; it asks for nothing.
            Aim::Told(..) => {}
        }
    }
    for d in reclosed(aims, world) {
        close(&d, &mut goal);
    }
    Some((goal, required))
}

/// The closed drawers `aims` take something out of in `world`: closed again at the end of the
/// plan, unless the person asked for one open, or the object is to stay in the hand (closing
/// takes the hand). A turn keeps them as `close` aims, so that a plan made again halfway (the
/// drawer open by then) still closes them.
pub fn reclosed(aims: &[crate::domain::answer::Aim], world: &World) -> Vec<DrawerId> {
    use crate::domain::answer::Aim;
    let mut out: Vec<DrawerId> = Vec::new();
    for aim in aims {
        if let Some(o) = aim.moved()
            && !matches!(aim, Aim::Hold(_))
            && let Some(Location::In(d)) = world.object(o).map(|obj| world.location_of(obj))
            && world.drawer(&d).is_some_and(|x| !x.is_open())
            && !aims.iter().any(|a| matches!(a, Aim::Open(x) if *x == d))
            && !out.contains(&d)
        {
            out.push(d);
        }
    }
    out
}

/// The shortest valid plan to `aims` (the planner's first in byte order when several are as
/// short), from `world` with `origin` where `go back` leads.
pub fn plan_goals(
    aims: &[crate::domain::answer::Aim],
    world: &World,
    reach: &ReachTable,
    origin: &SiteId,
) -> Planned {
    let Some((goal, required)) = goal_of(aims, world) else {
        return Planned::NoPlan;
    };
    if required.is_empty() && goal.met_in(&world.symbolic()) {
        return Planned::AlreadyMet;
    }
    let language = Language::new(world);
    let allowed = Allowed {
        goal: Some(goal),
        actions: required,
        ..Allowed::default()
    };
    let grammar = ReplyGrammar::new(&language, &allowed, world, reach, origin);
    match grammar.search() {
        Search::Found { states, .. } => {
            match grammar.first_plan().and_then(|t| language.parse(&t).ok()) {
                Some(Reply::Plan(plan)) => Planned::Plan { plan, states },
                _ => Planned::NoPlan,
            }
        }
        Search::TooLarge { states } => Planned::TooLarge { states },
        Search::NoPlan | Search::Free => Planned::NoPlan,
    }
}

/// Subjects must not contain the plan language's punctuation.
fn is_plain(s: &str) -> bool {
    !s.is_empty() && !s.contains([',', '.', '\n'])
}

// ---- validation --------------------------------------------------------------------------------

/// A plan whose every step was checked, in order, on the symbolic state it would meet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ValidatedPlan {
    plan: Plan,
}

impl ValidatedPlan {
    pub fn steps(&self) -> &[Step] {
        self.plan.steps()
    }
}

/// Which step of a plan would fail, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("step {index} \"{step}\" cannot run: {violation}")]
pub struct Rejection {
    /// 1-based.
    pub index: usize,
    pub step: Step,
    pub violation: Violation,
}

/// Simulates the plan symbolically from the current world; nothing moves.
pub fn validate(
    plan: Plan,
    world: &World,
    reach: &ReachTable,
    origin: &SiteId,
) -> Result<ValidatedPlan, Box<Rejection>> {
    let mut state = PlanState::new(world.symbolic(), origin.clone());
    for (i, step) in plan.steps.iter().enumerate() {
        skills::check(step, &state, world, reach).map_err(|violation| {
            Box::new(Rejection {
                index: i + 1,
                step: step.clone(),
                violation,
            })
        })?;
        skills::apply(step, &mut state, reach);
    }
    Ok(ValidatedPlan { plan })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::world::ObjectId;

    fn setup() -> (World, ReachTable) {
        crate::testing::home()
    }

    #[test]
    fn parse_plans_and_failures() {
        let (world, _) = setup();
        let lang = Language::new(&world);
        let check = |text: &str, expected: &str| {
            let got = match lang.parse(text) {
                Ok(r) => format!("{r:?}"),
                Err(e) => format!("error: {e}"),
            };
            assert!(got.contains(expected), "{text}: {got}");
        };
        check(
            " go to kitchen table, pick apple, go back, hand over apple.",
            "Pick(ObjectId(\"apple\"))",
        );
        check(
            " place banana in drawer.",
            "PlaceIn(ObjectId(\"banana\"), DrawerId(\"drawer\"))",
        );
        check(
            " cannot see pineapple.",
            "Failure { kind: Vision, subject: \"pineapple\" }",
        );
        check(
            " cannot reach cereal.",
            "Failure { kind: Feasibility, subject: \"cereal\" }",
        );
        check(
            " pick pineapple.",
            "error: \"pick pineapple\" is not a step I know",
        );
        check(
            " go to kitchen table",
            "error: the answer does not end with '.'",
        );
        check("  ", "error: the answer is empty");
    }

    fn grammar(world: &World, env: &ReachTable, subjects: &[&str]) -> (Language, ReplyGrammar) {
        let lang = Language::new(world);
        let subjects: Vec<String> = subjects.iter().map(|s| s.to_string()).collect();
        let allowed = Allowed {
            cannot_see: subjects.clone(),
            cannot_reach: subjects,
            ..Allowed::default()
        };
        let g = ReplyGrammar::new(&lang, &allowed, world, env, &world.robot.at);
        (lang, g)
    }

    #[test]
    fn nothing_is_put_where_the_hand_cannot_get_above() {
        use crate::domain::answer::Aim;
        let (world, reach) = setup();
        let origin = world.robot.at.clone();
        let (apple, shelf) = (ObjectId::new("apple"), SiteId::new("kitchen shelf"));
        assert!(reach.surfaces.contains_key(&shelf), "{:?}", reach.surfaces);
        let steps = vec![
            Step::GoTo(SiteId::new("kitchen table")),
            Step::Pick(apple.clone()),
            Step::GoTo(shelf.clone()),
            Step::Place(apple.clone()),
        ];
        let rejected = validate(Plan { steps }, &world, &reach, &origin).unwrap_err();
        assert_eq!(rejected.index, 4);
        assert!(
            matches!(&rejected.violation, Violation::SurfaceOutOfReach { object, site, .. }
                if *object == apple && *site == shelf),
            "{rejected}"
        );
        // The goal has no plan at all (not a longer one that fails at the shelf); a surface in
        // reach still has one.
        assert!(matches!(
            plan_goals(&[Aim::PutOn(apple.clone(), shelf)], &world, &reach, &origin),
            Planned::NoPlan
        ));
        let counter = SiteId::new("kitchen counter");
        assert!(matches!(
            plan_goals(&[Aim::PutOn(apple, counter)], &world, &reach, &origin),
            Planned::Plan { .. }
        ));
    }

    #[test]
    fn a_drawer_opened_to_take_something_out_is_closed_again_unless_asked_open() {
        use crate::domain::answer::Aim;
        let (world, env) = setup();
        let origin = world.robot.at.clone();
        let bar = ObjectId::new("chocolate bar");
        let drawer = DrawerId::new("drawer");
        assert_eq!(
            world.location_of(world.object(&bar).unwrap()),
            Location::In(drawer.clone())
        );
        let plan = |aims: &[Aim]| match plan_goals(aims, &world, &env, &origin) {
            Planned::Plan { plan, .. } => plan.steps,
            other => panic!("{aims:?}: {other:?}"),
        };
        // Handed over, then the drawer closed: the hand is free only once the bar is given.
        let brought = plan(&[Aim::Bring(bar.clone())]);
        assert_eq!(
            brought.last(),
            Some(&Step::Close(drawer.clone())),
            "{brought:?}"
        );
        assert_eq!(
            reclosed(&[Aim::Bring(bar.clone())], &world),
            vec![drawer.clone()]
        );
        // Asked open, or the bar to stay in the hand: left open.
        let asked = [Aim::Open(drawer.clone()), Aim::Bring(bar.clone())];
        assert!(!plan(&asked).contains(&Step::Close(drawer.clone())));
        assert!(reclosed(&asked, &world).is_empty());
        let held = [Aim::Hold(bar.clone())];
        assert!(!plan(&held).contains(&Step::Close(drawer.clone())));
        // Taken from an open drawer: nothing to close.
        let mut open = world.clone();
        open.drawers[0].opening_m = open.drawers[0].travel_m;
        assert!(reclosed(&[Aim::Bring(bar)], &open).is_empty());
    }

    #[test]
    fn a_room_is_a_destination_and_being_in_it_is_enough() {
        use crate::domain::answer::Aim;
        let (mut world, env) = setup();
        let origin = world.robot.at.clone();
        let go =
            |world: &World| plan_goals(&[Aim::GoToRoom("kitchen".into())], world, &env, &origin);
        let kitchen = world.room_site("kitchen").unwrap();
        match go(&world) {
            Planned::Plan { plan, .. } => assert_eq!(plan.steps, vec![Step::GoTo(kitchen.clone())]),
            other => panic!("{other:?}"),
        }
        // Anywhere in the kitchen already is there.
        world.robot.at = SiteId::new("kitchen counter");
        assert_ne!(world.robot.at, kitchen);
        assert!(
            matches!(go(&world), Planned::AlreadyMet),
            "{:?}",
            go(&world)
        );
        assert!(matches!(
            plan_goals(&[Aim::GoToRoom("attic".into())], &world, &env, &origin),
            Planned::NoPlan
        ));
    }

    #[test]
    fn steps_the_person_asked_for_are_done_once_by_a_shortest_plan() {
        let (world, env) = setup();
        let sofa = SiteId::new("sofa");
        let lang = Language::restricted(&world, &[], std::slice::from_ref(&sofa))
            .with_steps([Step::Turn(crate::domain::world::Direction::Around)]);
        let with = |actions: Vec<Step>| {
            let allowed = Allowed {
                actions,
                ..Allowed::default()
            };
            ReplyGrammar::new(&lang, &allowed, &world, &env, &world.robot.at)
        };
        let g = with(vec![Step::Turn(crate::domain::world::Direction::Around)]);
        assert!(g.accepts(" turn around."));
        for text in [
            " go to sofa.",
            " turn around, turn around.",
            " go to sofa, turn around.",
            " turn around, go to sofa.",
        ] {
            assert!(!g.accepts(text), "{text}");
        }
        let g = with(vec![
            Step::Turn(crate::domain::world::Direction::Around),
            Step::GoTo(sofa),
        ]);
        assert!(g.accepts(" turn around, go to sofa."));
        assert!(g.accepts(" go to sofa, turn around."));
        assert!(!g.accepts(" turn around."));
        assert!(!g.accepts(" go to sofa."));
        // Without the request asking, turning is not part of the plan language.
        let plain = Language::restricted(&world, &[], &[SiteId::new("sofa")]);
        assert!(plain.parse(" turn around.").is_err());
    }

    #[test]
    fn grammar_expresses_every_skill_and_object() {
        let (world, env) = setup();
        let (_, g) = grammar(&world, &env, &[]);
        // Each skill, and each object, in a plan that makes it executable.
        for text in [
            " go to cabinet, open drawer.",
            " go to cabinet, open drawer, pick chocolate bar, place chocolate bar in drawer, close drawer, go back.",
            " turn around.",
            " go to kitchen table, look at apple, pick apple, go back, turn left, hand over apple.",
        ] {
            assert!(g.accepts(text), "{text}");
        }
        for o in &world.objects {
            let site = match world.location_of(o) {
                Location::On(s) => s,
                Location::In(_) => SiteId::new("cabinet"),
                other => panic!("{other:?}"),
            };
            let opening = if site.as_str() == "cabinet" {
                "open drawer, "
            } else {
                ""
            };
            let text = format!(
                " go to {site}, {opening}pick {o}, go back, hand over {o}.",
                o = o.id
            );
            let reachable = skills::feasibility(&env, &o.id).feasible;
            assert_eq!(g.accepts(&text), reachable, "{text}");
        }
        for site in world.sites().into_iter().filter(|s| s != &world.robot.at) {
            assert!(g.accepts(&format!(" go to {site}.")), "{site}");
        }
    }

    #[test]
    fn grammar_refuses_everything_else() {
        let (world, env) = setup();
        let (_, g) = grammar(&world, &env, &["pineapple", "apple"]);
        for text in [
            " cannot see pineapple.",
            " cannot reach apple.",
            " go to kitchen table, pick apple, go back.",
        ] {
            assert!(g.accepts(text), "{text}");
        }
        for text in [
            " pick apple.",                                   // not at the kitchen table
            " go to kitchen table, pick pineapple.",          // not in the scene
            " go to kitchen table, open drawer.",             // the drawer is in the cabinet
            " go to cabinet, pick chocolate bar.",            // drawer closed
            " go to kitchen shelf, pick cereal.",             // out of reach
            " go to kitchen table, pick apple, pick banana.", // hand full
            " cannot see banana.",                            // not a subject this turn
            "go back.",
            " go back",
            " go back.\n",
            " go back,go back.",
            " go back, cannot see pineapple.",
            " cannot see pineapple, go back.",
            " go to kitchen.",
            " go back, .",
        ] {
            assert!(!g.accepts(text), "{text:?} accepted");
        }
        let cycle = [
            "go to kitchen counter",
            "place apple",
            "pick apple",
            "go to kitchen table",
            "place apple",
            "pick apple",
        ];
        let plan = |n: usize| {
            let steps: Vec<&str> = ["go to kitchen table", "pick apple"]
                .into_iter()
                .chain(cycle.iter().copied().cycle())
                .take(n)
                .collect();
            format!(" {}.", steps.join(", "))
        };
        assert!(g.accepts(&plan(MAX_STEPS)), "{}", plan(MAX_STEPS));
        assert!(!g.accepts(&plan(MAX_STEPS + 1)));
    }

    #[test]
    fn every_grammatical_answer_parses_and_validates() {
        let (world, env) = setup();
        let (lang, g) = grammar(&world, &env, &["pineapple"]);
        let user = world.robot.at.clone();
        for text in [
            " go to cabinet, open drawer, go to kitchen table, pick banana, go to cabinet, place banana in drawer, close drawer.",
            " go to kitchen counter, pick cola, go back, hand over cola.",
            " cannot see pineapple.",
        ] {
            assert!(g.accepts(text), "{text}");
            match lang.parse(text).unwrap() {
                Reply::Plan(p) => assert!(validate(p, &world, &env, &user).is_ok(), "{text}"),
                Reply::Failure { .. } => {}
            }
        }
    }

    #[test]
    fn restricted_language_moves_only_the_named_objects() {
        let (world, env) = setup();
        let lang = Language::restricted(&world, &[ObjectId::new("apple")], &world.sites());
        let g = ReplyGrammar::new(&lang, &Allowed::default(), &world, &env, &world.robot.at);
        assert!(g.accepts(" go to kitchen table, pick apple, go back, hand over apple."));
        assert!(!g.accepts(" go to kitchen table, pick banana, go back, hand over banana."));
        assert!(g.accepts(" go to cabinet, open drawer."));
    }

    #[test]
    fn forced_text_is_the_only_continuation() {
        let (world, env) = setup();
        let objects = [ObjectId::new("apple")];
        let lang = Language::restricted(
            &world,
            &objects,
            &[SiteId::new("kitchen table"), SiteId::new("user")],
        );
        let allowed = Allowed {
            require_pick: true,
            ..Allowed::default()
        };
        let g = ReplyGrammar::new(&lang, &allowed, &world, &env, &world.robot.at);
        let (bytes, s) = g.forced(g.start());
        assert_eq!(
            String::from_utf8(bytes).unwrap(),
            " go to kitchen table, pick apple"
        );
        let s = g.advance(s, b",").unwrap();
        let (bytes, _) = g.forced(s);
        assert_eq!(String::from_utf8(bytes).unwrap(), " go ");
        assert!(
            g.forced(
                g.advance(g.start(), b" go to kitchen table, pick apple.")
                    .unwrap()
            )
            .0
            .is_empty()
        );
    }

    #[test]
    fn the_peer_gbnf_lists_the_same_language() {
        let (world, env) = setup();
        let lang = Language::restricted(
            &world,
            &[ObjectId::new("apple")],
            &[SiteId::new("kitchen table")],
        );
        let allowed = Allowed {
            cannot_see: vec!["pineapple".into()],
            ..Allowed::default()
        };
        let g = ReplyGrammar::new(&lang, &allowed, &world, &env, &world.robot.at);
        let gbnf = g.gbnf();
        assert!(
            gbnf.starts_with("root ::= \" \" (plan | failure) \".\"\n"),
            "{gbnf}"
        );
        for t in lang.step_texts().chain(["cannot see pineapple"]) {
            assert!(
                gbnf.contains(&format!("\"{t}\"")),
                "{t} missing from {gbnf}"
            );
        }
        assert!(!gbnf.contains("cannot reach"));
    }

    #[test]
    fn no_op_steps_are_not_in_the_language() {
        let (world, env) = setup();
        let (_, g) = grammar(&world, &env, &[]);
        for text in [
            " go to kitchen table, go to kitchen counter.",
            " go to user.",
            " go back.",
            " go to kitchen table, pick apple, place apple.",
        ] {
            assert!(!g.accepts(text), "{text}");
        }
        assert!(g.accepts(" go to kitchen table, pick apple, go to kitchen counter, place apple."));
    }

    #[test]
    fn a_request_about_objects_must_pick_one_or_report_why_not() {
        let (world, env) = setup();
        let objects = [ObjectId::new("apple")];
        let lang = Language::restricted(&world, &objects, &world.sites());
        let allowed = Allowed {
            require_pick: true,
            ..Allowed::default()
        };
        let g = ReplyGrammar::new(&lang, &allowed, &world, &env, &world.robot.at);
        assert!(g.accepts(" go to kitchen table, pick apple, go back, hand over apple."));
        assert!(!g.accepts(" go to cabinet, open drawer."));
        assert!(!g.accepts(
            " go to cabinet, open drawer, close drawer, go to kitchen table, pick apple."
        ));
        assert!(!g.accepts(" cannot see apple."));
        // Nothing pickable: only the failures vision and feasibility allow.
        let lang = Language::restricted(&world, &[], &world.sites());
        let allowed = Allowed {
            require_pick: true,
            cannot_see: vec!["pineapple".into()],
            ..Allowed::default()
        };
        let g = ReplyGrammar::new(&lang, &allowed, &world, &env, &world.robot.at);
        assert!(g.accepts(" cannot see pineapple."));
        assert!(!g.accepts(" cannot reach pineapple."));
        assert!(!g.accepts(" go to kitchen table."));
        let nothing = ReplyGrammar::new(
            &lang,
            &Allowed {
                require_pick: true,
                ..Allowed::default()
            },
            &world,
            &env,
            &world.robot.at,
        );
        assert!(nothing.is_empty());
    }

    #[test]
    fn a_request_with_a_destination_ends_only_when_it_is_met() {
        let (world, env) = setup();
        let banana = ObjectId::new("banana");
        let lang = Language::restricted(
            &world,
            std::slice::from_ref(&banana),
            &[SiteId::new("kitchen table"), SiteId::new("cabinet")],
        );
        let drawer = crate::domain::world::DrawerId::new("drawer");
        let allowed = Allowed {
            require_pick: true,
            goal: Some(Goal::one_of(
                vec![banana.clone()],
                Location::In(drawer.clone()),
                vec![drawer],
            )),
            ..Allowed::default()
        };
        let g = ReplyGrammar::new(&lang, &allowed, &world, &env, &world.robot.at);
        assert!(g.accepts(" go to cabinet, open drawer, go to kitchen table, pick banana, go to cabinet, place banana in drawer, close drawer."));
        assert!(!g.accepts(" go to cabinet, open drawer, go to kitchen table, pick banana, go to cabinet, place banana in drawer."));
        assert!(!g.accepts(" go to kitchen table, pick banana, go to cabinet, place banana."));
        // Only shortest plans: the long way round is out.
        assert!(!g.accepts(" go to kitchen table, pick banana, go to cabinet, place banana, open drawer, pick banana, place banana in drawer, close drawer."));
        // Every prefix of the grammar leads somewhere: walk greedily by first allowed byte.
        let mut state = g.start();
        let mut text = String::new();
        while !g.is_complete(state) {
            let b = (0u8..128)
                .find(|&b| g.advance(state, &[b]).is_some())
                .expect("dead end");
            state = g.advance(state, &[b]).unwrap();
            text.push(b as char);
        }
        assert!(text.ends_with("close drawer."), "{text}");
    }

    #[test]
    fn validation_rejects_the_first_bad_step() {
        let (world, env) = setup();
        let lang = Language::new(&world);
        let user = SiteId::new("user");
        let Reply::Plan(good) = lang
            .parse(" go to kitchen table, pick apple, go back, hand over apple.")
            .unwrap()
        else {
            panic!()
        };
        assert_eq!(
            validate(good, &world, &env, &user).unwrap().steps().len(),
            4
        );
        let Reply::Plan(bad) = lang
            .parse(" go to cabinet, pick banana, place banana in drawer.")
            .unwrap()
        else {
            panic!()
        };
        let r = validate(bad, &world, &env, &user).unwrap_err();
        assert_eq!(r.index, 2);
        assert_eq!(
            r.to_string(),
            "step 2 \"pick banana\" cannot run: I am at the cabinet, not where the banana is (kitchen table)"
        );
        let Reply::Plan(drawer) = lang
            .parse(" go to cabinet, open drawer, go to kitchen table, pick banana, go to cabinet, place banana in drawer, close drawer.")
            .unwrap()
        else {
            panic!()
        };
        assert!(validate(drawer, &world, &env, &user).is_ok());
    }
}

#[cfg(test)]
mod scale_tests {
    use super::*;
    use std::collections::VecDeque;
    use std::path::Path;

    /// The home with 22 more objects (40 in all, 11 of them drinks) spread over its furniture,
    /// every one reachable.
    fn crowded() -> (World, ReachTable) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenes/home.toml");
        let mut text = std::fs::read_to_string(&path).unwrap();
        let surfaces = [
            "kitchen table",
            "kitchen counter",
            "coffee table",
            "tv stand",
            "kitchen shelf",
            "sofa",
        ];
        for k in 0..22 {
            let kind = if k < 8 { "drink" } else { "thing" };
            let x = -0.15 + 0.1 * (k / surfaces.len()) as f64;
            text.push_str(&format!(
                "\n[[objects]]\nname = \"{kind} {k}\"\ncategories = [\"{kind}\"]\non = \"{}\"\nat = [{x:.2}, -0.05]\nsize = [0.04, 0.04, 0.08]\n",
                surfaces[k % surfaces.len()]
            ));
        }
        let world = World::from_toml(&text, &path, 0.25).unwrap();
        let reach = ReachTable {
            entries: world
                .objects
                .iter()
                .map(|o| (o.id.clone(), Ok(1.0)))
                .collect(),
            ..ReachTable::default()
        };
        (world, reach)
    }

    /// The oracle: plain breadth-first search over every executable step, no estimate.
    fn shortest(world: &World, reach: &ReachTable, lang: &Language, goal: &Goal) -> usize {
        let steps: Vec<&Step> = lang.steps.values().collect();
        let root = PlanState::new(world.symbolic(), world.robot.at.clone());
        let mut seen = std::collections::HashSet::new();
        let mut queue = VecDeque::from([(root, 0usize)]);
        while let Some((state, d)) = queue.pop_front() {
            if goal.met_in(&state.symbolic) {
                return d;
            }
            for s in &steps {
                if skills::check(s, &state, world, reach).is_ok() {
                    let mut next = state.clone();
                    skills::apply(s, &mut next, reach);
                    if seen.insert(format!("{:?}", next.symbolic)) {
                        queue.push_back((next, d + 1));
                    }
                }
            }
        }
        usize::MAX
    }

    /// Walks the grammar taking the first allowed byte each time (it must never dead-end).
    fn walk(g: &ReplyGrammar) -> String {
        let mut state = g.start();
        let mut text = String::new();
        while !g.is_complete(state) {
            let b = (0u8..128)
                .find(|&b| g.advance(state, &[b]).is_some())
                .unwrap_or_else(|| panic!("dead end after {text:?}"));
            state = g.advance(state, &[b]).unwrap();
            text.push(b as char);
        }
        text
    }

    fn met(world: &World, reach: &ReachTable, lang: &Language, text: &str, goal: &Goal) -> usize {
        let Ok(Reply::Plan(plan)) = lang.parse(text) else {
            panic!("{text}")
        };
        let mut state = PlanState::new(world.symbolic(), world.robot.at.clone());
        for s in plan.steps() {
            skills::check(s, &state, world, reach).unwrap();
            skills::apply(s, &mut state, reach);
        }
        assert!(goal.met_in(&state.symbolic), "{text}");
        plan.steps().len()
    }

    #[test]
    fn a_drink_among_many_objects_is_handed_over_by_a_shortest_plan() {
        let (world, reach) = crowded();
        assert_eq!(world.objects.len(), 40);
        let lang = Language::new(&world);
        let drinks: Vec<ObjectId> = world
            .objects
            .iter()
            .filter(|o| o.categories.iter().any(|c| c == "drink"))
            .map(|o| o.id.clone())
            .collect();
        assert_eq!(drinks.len(), 11);
        let user = world.person_place().unwrap().id.clone();
        let goal = Goal::one_of(drinks, Location::At(user), Vec::new());
        let allowed = Allowed {
            require_pick: true,
            goal: Some(goal.clone()),
            ..Allowed::default()
        };
        let g = ReplyGrammar::new(&lang, &allowed, &world, &reach, &world.robot.at);
        let Search::Found { steps, states } = g.search() else {
            panic!("{:?}", g.search())
        };
        assert_eq!(steps, 4);
        assert!(states < MAX_GRAPH_NODES / 10, "{states} states");
        let text = walk(&g);
        assert_eq!(met(&world, &reach, &lang, &text, &goal), 4, "{text}");
        assert!(text.contains("hand over drink") || text.contains("hand over cola"));
    }

    #[test]
    fn goals_over_several_objects_and_places_get_shortest_plans() {
        let (world, reach) = crowded();
        let lang = Language::new(&world);
        let user = world.person_place().unwrap().id.clone();
        let drawer = DrawerId::new("drawer");
        let want = |o: &str, place: Location| Want {
            any_of: vec![ObjectId::new(o)],
            place,
        };
        let goals = [
            Goal {
                wants: vec![
                    want("apple", Location::On(SiteId::new("sofa"))),
                    want("cola", Location::At(user.clone())),
                ],
                closed: Vec::new(),
            },
            Goal {
                wants: vec![
                    want("banana", Location::In(drawer.clone())),
                    want("drink 3", Location::On(SiteId::new("kitchen table"))),
                    want("orange", Location::At(user.clone())),
                ],
                closed: vec![drawer.clone()],
            },
            Goal {
                wants: vec![
                    want("apple", Location::On(SiteId::new("coffee table"))),
                    want("banana", Location::On(SiteId::new("coffee table"))),
                ],
                closed: Vec::new(),
            },
        ];
        for goal in goals {
            // The oracle searches only the steps of the goal's objects; the grammar has all 40.
            let objects: Vec<ObjectId> = goal.wants.iter().flat_map(|w| w.any_of.clone()).collect();
            let small = Language::restricted(&world, &objects, &world.sites());
            let expected = shortest(&world, &reach, &small, &goal);
            let allowed = Allowed {
                goal: Some(goal.clone()),
                ..Allowed::default()
            };
            let g = ReplyGrammar::new(&lang, &allowed, &world, &reach, &world.robot.at);
            assert_eq!(
                g.search(),
                Search::Found {
                    steps: expected as u32,
                    states: match g.search() {
                        Search::Found { states, .. } => states,
                        other => panic!("{other:?}"),
                    }
                },
                "{goal:?}"
            );
            let text = walk(&g);
            assert_eq!(met(&world, &reach, &lang, &text, &goal), expected, "{text}");
            if let Search::Found { states, .. } = g.search() {
                assert!(
                    states < MAX_GRAPH_NODES / 10,
                    "{states} states for {goal:?}"
                );
            }
        }
    }

    #[test]
    fn a_goal_no_plan_reaches_is_said_not_dropped() {
        let (world, reach) = crowded();
        let lang = Language::new(&world);
        // The cereal is out of reach: no plan can put it anywhere.
        let mut reach = reach;
        reach.entries.insert(
            ObjectId::new("cereal"),
            Err(Violation::Unknown("cereal".into())),
        );
        let allowed = Allowed {
            goal: Some(Goal::one_of(
                vec![ObjectId::new("cereal")],
                Location::On(SiteId::new("sofa")),
                Vec::new(),
            )),
            ..Allowed::default()
        };
        let g = ReplyGrammar::new(&lang, &allowed, &world, &reach, &world.robot.at);
        assert_eq!(g.search(), Search::NoPlan);
        assert!(g.is_empty());
        // With a failure to report, that is the only answer.
        let allowed = Allowed {
            cannot_reach: vec!["cereal".into()],
            ..allowed
        };
        let g = ReplyGrammar::new(&lang, &allowed, &world, &reach, &world.robot.at);
        assert_eq!(walk(&g), " cannot reach cereal.");
    }
}
