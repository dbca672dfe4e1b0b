//! Skills: the registry of what the robot can do, with symbolic preconditions and effects, and the
//! feasibility question each skill asks of the motion layer.
//!
//! One source for the plan language (every step text comes from `Step`'s `Display`), the grammar
//! the LLM is held to, and the validator. Must not print, move the robot or talk to the LLM.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use crate::domain::world::{Direction, DrawerId, Location, ObjectId, SiteId, Symbolic, World};
use crate::motion::reach::ReachLimit;

/// One skill of the registry, as the user and the LLM see it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SkillSpec {
    /// The words that start the step (`go to`).
    pub verb: &'static str,
    /// What it takes, in order.
    pub args: &'static [ArgKind],
    /// Joins the arguments (`place apple in drawer`).
    pub joiner: &'static str,
    pub summary: &'static str,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArgKind {
    Site,
    Object,
    Drawer,
    /// An open-top container (trash can, basket).
    Container,
    Direction,
}

/// The skill registry, in the order the grammar lists them.
pub const SKILLS: &[SkillSpec] = &[
    SkillSpec {
        verb: "go to",
        args: &[ArgKind::Site],
        joiner: "",
        summary: "drive to a piece of furniture or a place",
    },
    SkillSpec {
        verb: "go back",
        args: &[],
        joiner: "",
        summary: "return to the person",
    },
    SkillSpec {
        verb: "pick",
        args: &[ArgKind::Object],
        joiner: "",
        summary: "grasp an object within reach; the hand must be empty",
    },
    SkillSpec {
        verb: "place",
        args: &[ArgKind::Object, ArgKind::Drawer],
        joiner: "in",
        summary: "put the held object into an open drawer here",
    },
    SkillSpec {
        verb: "place",
        args: &[ArgKind::Object, ArgKind::Container],
        joiner: "in",
        summary: "drop the held object into the container here (trash can, basket)",
    },
    SkillSpec {
        verb: "place",
        args: &[ArgKind::Object],
        joiner: "",
        summary: "put the held object down on the furniture here",
    },
    SkillSpec {
        verb: "hand over",
        args: &[ArgKind::Object],
        joiner: "",
        summary: "give the held object to the person; only where the person is",
    },
    SkillSpec {
        verb: "open",
        args: &[ArgKind::Drawer],
        joiner: "",
        summary: "pull a drawer open; the hand must be empty",
    },
    SkillSpec {
        verb: "close",
        args: &[ArgKind::Drawer],
        joiner: "",
        summary: "push a drawer shut; the hand must be empty",
    },
    SkillSpec {
        verb: "turn",
        args: &[ArgKind::Direction],
        joiner: "",
        summary: "turn on the spot: left, right or around",
    },
    SkillSpec {
        verb: "look at",
        args: &[ArgKind::Object],
        joiner: "",
        summary: "turn to face an object in view",
    },
];

/// One step of a plan, with its arguments resolved against the world.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Step {
    GoTo(SiteId),
    GoBack,
    Pick(ObjectId),
    Place(ObjectId),
    PlaceIn(ObjectId, DrawerId),
    /// Into an open-top container the robot stands at.
    PlaceInto(ObjectId, SiteId),
    HandOver(ObjectId),
    Open(DrawerId),
    Close(DrawerId),
    Turn(Direction),
    LookAt(ObjectId),
}

impl fmt::Display for Step {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::GoTo(s) => write!(f, "go to {s}"),
            Self::GoBack => f.write_str("go back"),
            Self::Pick(o) => write!(f, "pick {o}"),
            Self::Place(o) => write!(f, "place {o}"),
            Self::PlaceIn(o, d) => write!(f, "place {o} in {d}"),
            Self::PlaceInto(o, c) => write!(f, "place {o} in {c}"),
            Self::HandOver(o) => write!(f, "hand over {o}"),
            Self::Open(d) => write!(f, "open {d}"),
            Self::Close(d) => write!(f, "close {d}"),
            Self::Turn(d) => write!(f, "turn {d}"),
            Self::LookAt(o) => write!(f, "look at {o}"),
        }
    }
}

impl Step {
    /// The registry entry this step instantiates.
    pub fn spec(&self) -> &'static SkillSpec {
        let i = match self {
            Self::GoTo(_) => 0,
            Self::GoBack => 1,
            Self::Pick(_) => 2,
            Self::PlaceIn(..) => 3,
            Self::PlaceInto(..) => 4,
            Self::Place(_) => 5,
            Self::HandOver(_) => 6,
            Self::Open(_) => 7,
            Self::Close(_) => 8,
            Self::Turn(_) => 9,
            Self::LookAt(_) => 10,
        };
        &SKILLS[i]
    }
}

/// Every step the registry can express in this world: the plan language, enumerated.
pub fn all_steps(world: &World) -> Vec<Step> {
    let objects: Vec<ObjectId> = world.objects.iter().map(|o| o.id.clone()).collect();
    let mut out = steps_for(world, &objects, &world.sites());
    out.extend(Direction::ALL.map(Step::Turn));
    out.extend(objects.into_iter().map(Step::LookAt));
    out
}

/// The steps that move only `objects` and go only to `sites` (every drawer may be opened and
/// closed): the plan language of a request about these objects and places. Turning and looking
/// are not among them: a plan does those only when the person asks (the agent adds them).
pub fn steps_for(world: &World, objects: &[ObjectId], sites: &[SiteId]) -> Vec<Step> {
    let drawers: Vec<DrawerId> = world.drawers.iter().map(|d| d.id.clone()).collect();
    let containers: Vec<&SiteId> = world
        .furniture
        .iter()
        .filter(|f| f.container && sites.contains(&f.id))
        .map(|f| &f.id)
        .collect();
    let mut out = Vec::new();
    for spec in SKILLS {
        match (spec.verb, spec.args) {
            ("place", [_, ArgKind::Container]) => {
                for o in objects {
                    out.extend(
                        containers
                            .iter()
                            .map(|&c| Step::PlaceInto(o.clone(), c.clone())),
                    );
                }
            }
            ("go to", _) => out.extend(sites.iter().cloned().map(Step::GoTo)),
            ("go back", _) => out.push(Step::GoBack),
            ("pick", _) => out.extend(objects.iter().cloned().map(Step::Pick)),
            ("place", [_, _]) => {
                for o in objects {
                    out.extend(drawers.iter().map(|d| Step::PlaceIn(o.clone(), d.clone())));
                }
            }
            ("place", _) => out.extend(objects.iter().cloned().map(Step::Place)),
            ("hand over", _) => out.extend(objects.iter().cloned().map(Step::HandOver)),
            ("open", _) => out.extend(drawers.iter().cloned().map(Step::Open)),
            ("close", _) => out.extend(drawers.iter().cloned().map(Step::Close)),
            _ => {}
        }
    }
    out
}

/// A precondition that does not hold, in words a person can act on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Violation {
    #[error("my hand is not empty (I am holding the {0})")]
    HandFull(ObjectId),
    #[error("I am not holding the {0}")]
    NotHolding(ObjectId),
    #[error("I am at the {at}, not where the {object} is ({location})")]
    NotThere {
        object: ObjectId,
        at: SiteId,
        location: String,
    },
    #[error("the {0} is closed")]
    DrawerClosed(DrawerId),
    #[error("the {0} is already open")]
    AlreadyOpen(DrawerId),
    #[error("the {0} is already closed")]
    AlreadyClosed(DrawerId),
    #[error("the {drawer} is in the {cabinet} and I am at the {at}")]
    NotAtDrawer {
        drawer: DrawerId,
        cabinet: SiteId,
        at: SiteId,
    },
    #[error("there is nothing to put the {object} on at the {at}")]
    NoSurface { object: ObjectId, at: SiteId },
    #[error("the {at} is a container: I put the {object} in it, not on it")]
    IntoContainer { object: ObjectId, at: SiteId },
    #[error("I am at the {at}, not at the {container}")]
    NotAtContainer { container: SiteId, at: SiteId },
    #[error("the {0} is not a container")]
    NotAContainer(SiteId),
    #[error("there is no one to hand the {object} to at the {at}")]
    NoPerson { object: ObjectId, at: SiteId },
    #[error("I cannot turn here: {why}")]
    NoRoomToTurn { why: String },
    #[error("I cannot look at the {object}: {why}")]
    CannotLook { object: ObjectId, why: String },
    #[error("I cannot reach the {object}: {limit}")]
    OutOfReach { object: ObjectId, limit: ReachLimit },
    #[error("I cannot put the {object} on the {site}: {limit}")]
    SurfaceOutOfReach {
        object: ObjectId,
        site: SiteId,
        limit: ReachLimit,
    },
    /// The motion planner's answer when it is not a plain reach limit.
    #[error("I cannot reach the {object}: {why}")]
    Unreachable { object: ObjectId, why: String },
    /// Another object stands in the way: moving it first makes the object reachable.
    #[error("I cannot reach the {object}: the {by} is in the way")]
    Blocked { object: ObjectId, by: ObjectId },
    #[error("I cannot drive to the {site}: {why}")]
    NoRoute { site: SiteId, why: String },
    #[error("the {0} is not in this scene")]
    Unknown(String),
    #[error("the {0} is on the floor and I only pick from furniture")]
    OnFloor(ObjectId),
    #[error("I am already at the {0}")]
    AlreadyThere(SiteId),
}

/// The symbolic state a plan is checked and simulated on.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PlanState {
    pub symbolic: Symbolic,
    /// Where the request was made: the target of `go back`.
    pub origin: SiteId,
    /// Objects that block another one (by the reach table) and that the plan has picked up: the
    /// way past them is clear from then on, wherever they were put down.
    pub cleared: BTreeSet<ObjectId>,
}

impl PlanState {
    pub fn new(symbolic: Symbolic, origin: SiteId) -> Self {
        Self {
            symbolic,
            origin,
            cleared: BTreeSet::new(),
        }
    }
}

/// Checks a step's preconditions. `world` gives the static structure (which cabinet holds which
/// drawer) and, for picks of objects that have not moved yet, the positions for the reach check.
/// Long on purpose: one arm per skill, each that skill's preconditions in the order they are
/// reported, so the whole precondition table reads in one place (as `apply` does the effects).
pub fn check(
    step: &Step,
    state: &PlanState,
    world: &World,
    reach: &ReachTable,
) -> Result<(), Violation> {
    let s = &state.symbolic;
    let at = &s.robot_at;
    match step {
        Step::GoTo(site) => {
            if !world.is_site(site.as_str()) {
                return Err(Violation::Unknown(site.to_string()));
            }
            if site == at {
                return Err(Violation::AlreadyThere(site.clone()));
            }
            Ok(())
        }
        Step::GoBack => {
            if &state.origin == at {
                return Err(Violation::AlreadyThere(at.clone()));
            }
            Ok(())
        }
        Step::Pick(o) => {
            if let Some(h) = &s.holding {
                return Err(Violation::HandFull(h.clone()));
            }
            let loc = s
                .locations
                .get(o)
                .ok_or_else(|| Violation::Unknown(o.to_string()))?;
            let not_there = || Violation::NotThere {
                object: o.clone(),
                at: at.clone(),
                location: loc.to_string(),
            };
            match loc {
                Location::On(f) | Location::At(f) | Location::Inside(f) if f == at => {}
                Location::In(d) => {
                    let cabinet = drawer_cabinet(world, d)?;
                    if &cabinet != at {
                        return Err(not_there());
                    }
                    if !s.drawers_open.get(d).copied().unwrap_or(false) {
                        return Err(Violation::DrawerClosed(d.clone()));
                    }
                }
                _ => return Err(not_there()),
            }
            // The reach check needs the object's real position: only objects still where the
            // world has them (not moved earlier in the plan) can be checked before moving.
            let live = world.object(o).map(|obj| world.location_of(obj));
            if live.as_ref() != Some(loc) {
                return Ok(());
            }
            match reach.get(o) {
                // Blocked by an object the plan has already moved: the way is clear now (the
                // robot plans the real motion again when it gets there).
                Err(Violation::Blocked { by, .. }) if state.cleared.contains(&by) => Ok(()),
                r => r.map(|_| ()),
            }
        }
        Step::Place(o) => {
            if s.holding.as_ref() != Some(o) {
                return Err(Violation::NotHolding(o.clone()));
            }
            match world.furniture_by_name(at.as_str()) {
                None => Err(Violation::NoSurface {
                    object: o.clone(),
                    at: at.clone(),
                }),
                Some(f) if f.container => Err(Violation::IntoContainer {
                    object: o.clone(),
                    at: at.clone(),
                }),
                Some(_) => reach.can_put(o, at),
            }
        }
        Step::PlaceInto(o, c) => {
            if s.holding.as_ref() != Some(o) {
                return Err(Violation::NotHolding(o.clone()));
            }
            if !world
                .furniture_by_name(c.as_str())
                .is_some_and(|f| f.container)
            {
                return Err(Violation::NotAContainer(c.clone()));
            }
            if c != at {
                return Err(Violation::NotAtContainer {
                    container: c.clone(),
                    at: at.clone(),
                });
            }
            reach.can_put(o, c)
        }
        Step::HandOver(o) => {
            if s.holding.as_ref() != Some(o) {
                return Err(Violation::NotHolding(o.clone()));
            }
            if world.person_place().is_none_or(|p| &p.id != at) {
                return Err(Violation::NoPerson {
                    object: o.clone(),
                    at: at.clone(),
                });
            }
            Ok(())
        }
        Step::Turn(_) => Ok(()),
        Step::LookAt(o) => {
            let loc = s
                .locations
                .get(o)
                .cloned()
                .or_else(|| world.object(o).map(|obj| world.location_of(obj)))
                .ok_or_else(|| Violation::Unknown(o.to_string()))?;
            let why = match loc {
                Location::Held => "it is in my hand",
                Location::In(d) if !s.drawers_open.get(&d).copied().unwrap_or(false) => {
                    "it is in a closed drawer"
                }
                _ => return Ok(()),
            };
            Err(Violation::CannotLook {
                object: o.clone(),
                why: why.to_string(),
            })
        }
        Step::PlaceIn(o, d) => {
            if s.holding.as_ref() != Some(o) {
                return Err(Violation::NotHolding(o.clone()));
            }
            at_drawer(world, d, at)?;
            if !s.drawers_open.get(d).copied().unwrap_or(false) {
                return Err(Violation::DrawerClosed(d.clone()));
            }
            Ok(())
        }
        Step::Open(d) | Step::Close(d) => {
            if let Some(h) = &s.holding {
                return Err(Violation::HandFull(h.clone()));
            }
            at_drawer(world, d, at)?;
            let open = s.drawers_open.get(d).copied().unwrap_or(false);
            match (step, open) {
                (Step::Open(_), true) => Err(Violation::AlreadyOpen(d.clone())),
                (Step::Close(_), false) => Err(Violation::AlreadyClosed(d.clone())),
                _ => Ok(()),
            }
        }
    }
}

/// Applies a step's symbolic effects (after `check` passed).
pub fn apply(step: &Step, state: &mut PlanState, reach: &ReachTable) {
    let s = &mut state.symbolic;
    match step {
        Step::GoTo(site) => s.robot_at = site.clone(),
        Step::GoBack => s.robot_at = state.origin.clone(),
        Step::Pick(o) => {
            s.holding = Some(o.clone());
            s.locations.insert(o.clone(), Location::Held);
            if reach.blocks(o) {
                state.cleared.insert(o.clone());
            }
        }
        Step::Place(o) => {
            s.holding = None;
            s.locations
                .insert(o.clone(), Location::On(s.robot_at.clone()));
        }
        Step::HandOver(o) => {
            s.holding = None;
            s.locations
                .insert(o.clone(), Location::At(s.robot_at.clone()));
        }
        // The site stays: the robot only faces another way.
        Step::Turn(_) | Step::LookAt(_) => {}
        Step::PlaceIn(o, d) => {
            s.holding = None;
            s.locations.insert(o.clone(), Location::In(d.clone()));
        }
        Step::PlaceInto(o, c) => {
            s.holding = None;
            s.locations.insert(o.clone(), Location::Inside(c.clone()));
        }
        Step::Open(d) => {
            s.drawers_open.insert(d.clone(), true);
        }
        Step::Close(d) => {
            s.drawers_open.insert(d.clone(), false);
        }
    }
}

fn drawer_cabinet(world: &World, d: &DrawerId) -> Result<SiteId, Violation> {
    world
        .drawer(d)
        .map(|d| d.cabinet.clone())
        .ok_or_else(|| Violation::Unknown(d.to_string()))
}

fn at_drawer(world: &World, d: &DrawerId, at: &SiteId) -> Result<(), Violation> {
    let cabinet = drawer_cabinet(world, d)?;
    if &cabinet != at {
        return Err(Violation::NotAtDrawer {
            drawer: d.clone(),
            cabinet,
            at: at.clone(),
        });
    }
    Ok(())
}

/// Height of the pre-grasp point above an object's top: the hand comes here first (any
/// orientation), then closes in. Feasibility asks the motion planner for this point, so the hand
/// and wrist clear the surface the object stands on.
pub const PREGRASP_CLEARANCE_M: f64 = 0.12;

/// Where the gripper must get to for a grasp of `o`: above the middle of its top.
pub fn pregrasp_point(world: &World, o: &ObjectId) -> Option<[f64; 3]> {
    let obj = world.object(o)?;
    let p = obj.position;
    Some([p[0], p[1], p[2] + obj.size_m[2] + PREGRASP_CLEARANCE_M])
}

/// The motion planner's answers for the objects of one world state: for each object, the cost of
/// the whole-body path to its pre-grasp point, or why there is none. F is read from it, and so is
/// the reach precondition of `pick`; a value, so the reply grammar can carry it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReachTable {
    pub entries: BTreeMap<ObjectId, Result<f64, Violation>>,
    /// Furniture whose top (a container's rim) is above the arm's highest reach: nothing can be
    /// put on it or in it, whatever the plan.
    pub surfaces: BTreeMap<SiteId, ReachLimit>,
}

impl ReachTable {
    /// Whether the hand can get above `site`'s top to let `o` go there.
    pub fn can_put(&self, o: &ObjectId, site: &SiteId) -> Result<(), Violation> {
        match self.surfaces.get(site) {
            Some(limit) => Err(Violation::SurfaceOutOfReach {
                object: o.clone(),
                site: site.clone(),
                limit: limit.clone(),
            }),
            None => Ok(()),
        }
    }

    /// Whether `o` stands in the way of another object of the table.
    pub fn blocks(&self, o: &ObjectId) -> bool {
        self.entries
            .values()
            .any(|r| matches!(r, Err(Violation::Blocked { by, .. }) if by == o))
    }

    pub fn get(&self, o: &ObjectId) -> Result<f64, Violation> {
        self.entries.get(o).cloned().unwrap_or_else(|| {
            Err(Violation::Unreachable {
                object: o.clone(),
                why: "this request is not about it, so I have not planned a motion to it".into(),
            })
        })
    }
}

/// The feasibility signal F for one object: can the robot get to a configuration that grasps it
/// from where it stands?
#[derive(Debug, Clone, PartialEq)]
pub struct Feasibility {
    pub object: ObjectId,
    pub feasible: bool,
    /// Cost of the path (the graph's edge costs) when feasible.
    pub cost: f64,
    pub reason: Option<String>,
}

/// F for an object, read from the turn's reach table.
pub fn feasibility(reach: &ReachTable, o: &ObjectId) -> Feasibility {
    match reach.get(o) {
        Ok(cost) => Feasibility {
            object: o.clone(),
            feasible: true,
            cost,
            reason: None,
        },
        Err(v) => Feasibility {
            object: o.clone(),
            feasible: false,
            cost: 0.0,
            reason: Some(reason_of(&v)),
        },
    }
}

fn reason_of(v: &Violation) -> String {
    match v {
        Violation::OutOfReach { limit, .. } => limit.to_string(),
        Violation::Unreachable { why, .. } => why.clone(),
        Violation::Blocked { by, .. } => format!("the {by} is in the way"),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> (World, ReachTable) {
        crate::testing::home()
    }

    fn state(world: &World) -> PlanState {
        PlanState::new(world.symbolic(), world.robot.at.clone())
    }

    fn id(s: &str) -> ObjectId {
        ObjectId::new(s)
    }

    #[test]
    fn every_registered_skill_appears_in_the_plan_language() {
        let (world, _) = setup();
        let steps = all_steps(&world);
        for spec in SKILLS {
            assert!(
                steps.iter().any(|s| s.spec() == spec),
                "{} has no step",
                spec.verb
            );
        }
        for o in &world.objects {
            assert!(steps.contains(&Step::Pick(o.id.clone())));
        }
        for s in world.sites() {
            assert!(steps.contains(&Step::GoTo(s)));
        }
        let texts: std::collections::BTreeSet<String> =
            steps.iter().map(|s| s.to_string()).collect();
        assert_eq!(texts.len(), steps.len(), "two steps share a text");
    }

    #[test]
    fn preconditions() {
        let (world, env) = setup();
        let table = SiteId::new("kitchen table");
        let cabinet = SiteId::new("cabinet");
        let drawer = DrawerId::new("drawer");
        let check_at = |at: &SiteId, holding: Option<&str>, step: Step| {
            let mut st = state(&world);
            st.symbolic.robot_at = at.clone();
            if let Some(h) = holding {
                st.symbolic.holding = Some(id(h));
                st.symbolic.locations.insert(id(h), Location::Held);
            }
            check(&step, &st, &world, &env).map_err(|v| v.to_string())
        };
        let user = SiteId::new("user");
        for (at, holding, step, expected) in [
            (&table, None, Step::Pick(id("apple")), Ok(())),
            (
                &user,
                None,
                Step::Pick(id("apple")),
                Err("I am at the user, not where the apple is (kitchen table)"),
            ),
            (
                &table,
                Some("banana"),
                Step::Pick(id("apple")),
                Err("my hand is not empty (I am holding the banana)"),
            ),
            (
                &cabinet,
                None,
                Step::Pick(id("chocolate bar")),
                Err("the drawer is closed"),
            ),
            (
                &table,
                None,
                Step::Open(drawer.clone()),
                Err("the drawer is in the cabinet and I am at the kitchen table"),
            ),
            (
                &cabinet,
                Some("apple"),
                Step::Open(drawer.clone()),
                Err("my hand is not empty (I am holding the apple)"),
            ),
            (
                &cabinet,
                None,
                Step::Close(drawer.clone()),
                Err("the drawer is already closed"),
            ),
            (
                &cabinet,
                Some("apple"),
                Step::PlaceIn(id("apple"), drawer.clone()),
                Err("the drawer is closed"),
            ),
            (
                &user,
                None,
                Step::Place(id("apple")),
                Err("I am not holding the apple"),
            ),
            (
                &SiteId::new("start"),
                Some("apple"),
                Step::Place(id("apple")),
                Err("there is nothing to put the apple on at the start"),
            ),
            (
                &user,
                Some("apple"),
                Step::Place(id("apple")),
                Err("there is nothing to put the apple on at the user"),
            ),
            (&user, Some("apple"), Step::HandOver(id("apple")), Ok(())),
            (
                &table,
                Some("apple"),
                Step::HandOver(id("apple")),
                Err("there is no one to hand the apple to at the kitchen table"),
            ),
            (
                &user,
                None,
                Step::HandOver(id("apple")),
                Err("I am not holding the apple"),
            ),
            (&user, None, Step::Turn(Direction::Around), Ok(())),
            (&user, None, Step::LookAt(id("apple")), Ok(())),
            (
                &table,
                Some("apple"),
                Step::LookAt(id("apple")),
                Err("I cannot look at the apple: it is in my hand"),
            ),
            (
                &cabinet,
                None,
                Step::LookAt(id("chocolate bar")),
                Err("I cannot look at the chocolate bar: it is in a closed drawer"),
            ),
            (
                &SiteId::new("kitchen shelf"),
                None,
                Step::Pick(id("cereal")),
                Err("I cannot reach the cereal: it is 1.95 m up and my highest grasp is"),
            ),
        ] {
            let got = check_at(at, holding, step.clone());
            match (&got, expected) {
                (Ok(()), Ok(())) => {}
                (Err(g), Err(e)) if g.starts_with(e) => {}
                _ => panic!("{step}: got {got:?}, expected {expected:?}"),
            }
        }
    }

    #[test]
    fn feasibility_of_home_objects() {
        let (world, env) = setup();
        // Everything in the home can be grasped from where it stands except the cereal on top of
        // the tall shelf, which is there to be out of reach, and the mug behind the kettle.
        for o in world
            .objects
            .iter()
            .filter(|o| !["cereal", "mug"].contains(&o.id.as_str()))
        {
            let f = feasibility(&env, &o.id);
            assert!(f.feasible, "{}: {:?}", o.id, f.reason);
        }
        let cereal = feasibility(&env, &id("cereal"));
        assert!(!cereal.feasible && cereal.reason.unwrap().contains("highest grasp"));
        assert_eq!(
            env.get(&id("mug")),
            Err(Violation::Blocked {
                object: id("mug"),
                by: id("kettle")
            })
        );
        assert!(env.blocks(&id("kettle")) && !env.blocks(&id("mug")));
        assert!(!feasibility(&env, &id("pineapple")).feasible);
    }

    #[test]
    fn effects_simulate_a_fetch() {
        let (world, env) = setup();
        let mut st = state(&world);
        for step in [
            Step::GoTo(SiteId::new("kitchen table")),
            Step::Pick(id("apple")),
            Step::GoBack,
            Step::HandOver(id("apple")),
        ] {
            check(&step, &st, &world, &env).unwrap();
            apply(&step, &mut st, &env);
        }
        assert_eq!(
            st.symbolic.locations[&id("apple")],
            Location::At(SiteId::new("user"))
        );
        assert_eq!(st.symbolic.robot_at, SiteId::new("user"));
        assert_eq!(st.symbolic.holding, None);
    }
}
