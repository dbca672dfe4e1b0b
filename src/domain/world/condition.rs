//! World conditions: what an eval task's goal and a dialogue script's `expect:` say must hold
//! in the world — one language, one parser, one check.
//!
//! ```text
//! OBJECT at|on|in PLACE      apple at user, apple on kitchen table, apple in drawer
//! some|no CATEGORY at|on|in PLACE
//! OBJECT held                holding nothing        holding OBJECT
//! DRAWER open|closed         robot at PLACE         robot in ROOM
//! ```
//!
//! A leading "the" before a name is dropped. Text is read in two steps: [`Condition::parse`]
//! reads the form (a script is read before its scene is known), [`Condition::resolve`] checks
//! every name against a scene and reads `in` and `on` as the scene means them (`in` a drawer or
//! a container; `on` a place such as `user` is `at` it).

use std::fmt;

use super::{DrawerId, Location, ObjectId, SiteId, Symbolic, World};

/// Which objects a located condition is about.
#[derive(Debug, Clone, PartialEq)]
pub enum Subject {
    Object(ObjectId),
    /// At least one object of the category.
    Some(String),
    /// No object of the category.
    No(String),
}

#[derive(Debug, Clone, PartialEq)]
pub enum Condition {
    /// Before `resolve`, `in` is `Location::In` and `on` is `Location::On`, whatever the place.
    Located(Subject, Location),
    Drawer(DrawerId, bool),
    Holding(Option<ObjectId>),
    RobotAt(SiteId),
    /// The robot stands at a site in this room.
    RobotIn(String),
}

/// What a condition may say, for error messages.
pub const CONDITION_FORMS: &str = "OBJECT at|on|in PLACE, OBJECT held, some/no CATEGORY at|on|in PLACE, DRAWER open|closed, holding nothing, holding OBJECT, robot at PLACE, robot in ROOM";

/// "the kitchen table" names the kitchen table.
fn name(s: &str) -> String {
    s.trim().trim_start_matches("the ").trim().to_string()
}

impl Condition {
    /// Reads the form of a condition; `None` if the text is none of the forms.
    pub fn parse(text: &str) -> Option<Condition> {
        let t = text.trim();
        if t == "holding nothing" {
            return Some(Condition::Holding(None));
        }
        if let Some(o) = t.strip_prefix("holding ") {
            return Some(Condition::Holding(Some(ObjectId::new(name(o)))));
        }
        if let Some(s) = t.strip_prefix("robot at ") {
            return Some(Condition::RobotAt(SiteId::new(name(s))));
        }
        if let Some(r) = t.strip_prefix("robot in ") {
            return Some(Condition::RobotIn(name(r)));
        }
        if let Some(o) = t.strip_suffix(" held") {
            return Some(Condition::Located(
                Subject::Object(ObjectId::new(name(o))),
                Location::Held,
            ));
        }
        for (suffix, open) in [(" open", true), (" closed", false)] {
            if let Some(d) = t.strip_suffix(suffix) {
                return Some(Condition::Drawer(DrawerId::new(name(d)), open));
            }
        }
        for sep in [" at ", " on ", " in "] {
            let Some((who, place)) = t.split_once(sep) else {
                continue;
            };
            let place = name(place);
            let at = match sep {
                " at " => Location::At(SiteId::new(place)),
                " on " => Location::On(SiteId::new(place)),
                _ => Location::In(DrawerId::new(place)),
            };
            let who = who.trim();
            let subject = if let Some(c) = who.strip_prefix("some ") {
                Subject::Some(c.trim().to_string())
            } else if let Some(c) = who.strip_prefix("no ") {
                Subject::No(c.trim().to_string())
            } else {
                Subject::Object(ObjectId::new(name(who)))
            };
            return Some(Condition::Located(subject, at));
        }
        None
    }

    /// Reads and resolves against a scene in one go (an error names what is wrong).
    pub fn parse_in(text: &str, world: &World) -> Result<Condition, String> {
        Condition::parse(text)
            .ok_or_else(|| format!("\"{}\" is not a condition ({CONDITION_FORMS})", text.trim()))?
            .resolve(world)
    }

    /// Checks every name against the scene and reads `in` and `on` as the scene means them.
    pub fn resolve(&self, world: &World) -> Result<Condition, String> {
        let site = |s: &SiteId| {
            if world.is_site(s.as_str()) {
                Ok(())
            } else {
                Err(format!("there is no place \"{s}\" in the scene"))
            }
        };
        let object = |o: &ObjectId| {
            world
                .object(o)
                .map(|_| ())
                .ok_or_else(|| format!("there is no object \"{o}\" in the scene"))
        };
        Ok(match self {
            Condition::Located(who, at) => {
                match who {
                    Subject::Object(o) => object(o)?,
                    Subject::Some(c) | Subject::No(c) => {
                        if !world.categories().contains(c) {
                            return Err(format!("there is no category \"{c}\" in the scene"));
                        }
                    }
                }
                let at = match at {
                    Location::In(d) => world.inside_of(d.as_str()).ok_or_else(|| {
                        format!("there is no drawer or container \"{d}\" in the scene")
                    })?,
                    Location::On(s) if world.place(s).is_some() => Location::At(s.clone()),
                    Location::On(s) | Location::At(s) | Location::Inside(s) => {
                        site(s)?;
                        at.clone()
                    }
                    Location::Held | Location::Floor => at.clone(),
                };
                Condition::Located(who.clone(), at)
            }
            Condition::Drawer(d, _) => {
                world
                    .drawer(d)
                    .ok_or_else(|| format!("there is no drawer \"{d}\" in the scene"))?;
                self.clone()
            }
            Condition::Holding(Some(o)) => {
                object(o)?;
                self.clone()
            }
            Condition::RobotAt(s) => {
                site(s)?;
                self.clone()
            }
            Condition::RobotIn(r) => {
                if world.room(r).is_none() {
                    return Err(format!("there is no room \"{r}\" in the scene"));
                }
                self.clone()
            }
            Condition::Holding(None) => self.clone(),
        })
    }

    /// Whether the (resolved) condition holds in a symbolic state of `world`'s scene.
    pub fn holds(&self, s: &Symbolic, world: &World) -> bool {
        let at = |o: &ObjectId, l: &Location| s.locations.get(o) == Some(l);
        match self {
            Condition::Located(Subject::Object(o), l) => at(o, l),
            Condition::Located(Subject::Some(c), l) => members(world, c).any(|o| at(o, l)),
            Condition::Located(Subject::No(c), l) => !members(world, c).any(|o| at(o, l)),
            Condition::Drawer(d, open) => s.drawers_open.get(d).copied().unwrap_or(false) == *open,
            Condition::Holding(h) => &s.holding == h,
            Condition::RobotAt(site) => &s.robot_at == site,
            Condition::RobotIn(room) => world
                .room_of_site(&s.robot_at)
                .is_some_and(|r| &r.name == room),
        }
    }

    /// What the state has where the condition looks (to say what there was when it fails).
    pub fn observed(&self, s: &Symbolic, world: &World) -> String {
        let located = |o: &ObjectId| {
            Condition::Located(
                Subject::Object(o.clone()),
                s.locations.get(o).cloned().unwrap_or(Location::Floor),
            )
            .to_string()
        };
        match self {
            Condition::Located(Subject::Object(o), _) => located(o),
            Condition::Located(Subject::Some(c) | Subject::No(c), l) => {
                let there: Vec<String> = members(world, c)
                    .filter(|o| s.locations.get(*o) == Some(l))
                    .map(|o| o.to_string())
                    .collect();
                if there.is_empty() {
                    format!("no {c} {}", place_phrase(l))
                } else {
                    format!("{} {}", there.join(", "), place_phrase(l))
                }
            }
            Condition::Drawer(d, _) => {
                Condition::Drawer(d.clone(), s.drawers_open.get(d).copied().unwrap_or(false))
                    .to_string()
            }
            Condition::Holding(_) => Condition::Holding(s.holding.clone()).to_string(),
            Condition::RobotAt(_) => Condition::RobotAt(s.robot_at.clone()).to_string(),
            Condition::RobotIn(_) => match world.room_of_site(&s.robot_at) {
                Some(r) => format!("robot in {}", r.name),
                None => format!("robot at {} (in no room)", s.robot_at),
            },
        }
    }
}

fn members<'a>(world: &'a World, category: &'a str) -> impl Iterator<Item = &'a ObjectId> {
    world
        .objects
        .iter()
        .filter(move |o| o.categories.iter().any(|x| x == category))
        .map(|o| &o.id)
}

/// `at user`, `on kitchen table`, `in drawer`, `held`.
fn place_phrase(l: &Location) -> String {
    match l {
        Location::Held => "held".into(),
        Location::On(s) => format!("on {s}"),
        Location::At(s) => format!("at {s}"),
        Location::In(d) => format!("in {d}"),
        Location::Inside(s) => format!("in {s}"),
        Location::Floor => "on the floor".into(),
    }
}

/// Prints as written: `apple at user`, `some fruit on kitchen table`, `drawer open`.
impl fmt::Display for Condition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Condition::Located(Subject::Object(o), Location::Held) => write!(f, "{o} held"),
            Condition::Located(who, l) => {
                match who {
                    Subject::Object(o) => write!(f, "{o}")?,
                    Subject::Some(c) => write!(f, "some {c}")?,
                    Subject::No(c) => write!(f, "no {c}")?,
                }
                write!(f, " {}", place_phrase(l))
            }
            Condition::Drawer(d, open) => {
                write!(f, "{d} {}", if *open { "open" } else { "closed" })
            }
            Condition::Holding(None) => f.write_str("holding nothing"),
            Condition::Holding(Some(o)) => write!(f, "holding {o}"),
            Condition::RobotAt(s) => write!(f, "robot at {s}"),
            Condition::RobotIn(r) => write!(f, "robot in {r}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conditions_parse_and_hold_on_symbolic_states() {
        let (world, _) = crate::testing::home();
        let s = world.symbolic();
        for (text, now) in [
            ("apple on kitchen table", true),
            ("apple on the kitchen table", true),
            ("apple at user", false),
            ("chocolate bar in drawer", true),
            ("drawer closed", true),
            ("drawer open", false),
            ("holding nothing", true),
            ("robot at user", true),
            ("some salty on coffee table", true),
            ("some salty at user", false),
            ("no drink on kitchen counter", false),
            ("no drink on sofa", true),
            ("apple held", false),
        ] {
            let p = Condition::parse_in(text, &world).unwrap_or_else(|e| panic!("{text}: {e}"));
            assert_eq!(p.holds(&s, &world), now, "{text}");
        }
        for (text, err) in [
            ("pineapple at user", "no object \"pineapple\""),
            ("apple on the moon", "no place \"moon\""),
            ("some gadget at user", "no category \"gadget\""),
            ("the apple is nice", "is not a condition"),
            ("cupboard open", "no drawer \"cupboard\""),
        ] {
            let e = Condition::parse_in(text, &world).unwrap_err();
            assert!(e.contains(err), "{text}: {e}");
        }
    }

    #[test]
    fn on_a_place_is_at_it_and_in_is_what_the_scene_has() {
        let (world, _) = crate::testing::home();
        let c = Condition::parse_in("the apple on user", &world).unwrap();
        assert_eq!(
            c,
            Condition::Located(
                Subject::Object(ObjectId::new("apple")),
                Location::At(SiteId::new("user"))
            )
        );
        assert_eq!(c.to_string(), "apple at user");
        let c = Condition::parse_in("apple in trash can", &world).unwrap();
        assert_eq!(
            c,
            Condition::Located(
                Subject::Object(ObjectId::new("apple")),
                Location::Inside(SiteId::new("trash can"))
            )
        );
        let s = world.symbolic();
        assert!(!c.holds(&s, &world));
        assert_eq!(c.observed(&s, &world), "apple on kitchen table");
        let c = Condition::parse_in("no fruit on kitchen table", &world).unwrap();
        assert!(!c.holds(&s, &world));
        assert!(
            c.observed(&s, &world).contains("apple"),
            "{}",
            c.observed(&s, &world)
        );
        assert_eq!(
            Condition::parse_in("holding apple", &world)
                .unwrap()
                .observed(&s, &world),
            "holding nothing"
        );
    }
}
