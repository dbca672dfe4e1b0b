//! Lexicon: finds what a user's sentence refers to in the scene — objects by name (and simple
//! plurals), drawers and sites, categories ("something to drink", "salty"), and nouns the scene
//! does not have ("the pineapple").
//!
//! Pure text over the world's names; no fuzzy guessing: a word either names something or it is
//! reported as unknown.

use super::{Direction, DrawerId, ObjectId, SiteId, World};

/// Everything a sentence refers to, in the order first mentioned, without repeats.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Mentions {
    pub objects: Vec<ObjectId>,
    /// A category and the scene objects in it.
    pub categories: Vec<(String, Vec<ObjectId>)>,
    pub sites: Vec<SiteId>,
    pub drawers: Vec<DrawerId>,
    /// Nouns after a determiner that name nothing in the scene.
    pub unknown: Vec<String>,
    /// Where the person wants the objects to end up, when the sentence says so.
    pub goal: Option<Destination>,
    /// What the person asks the robot to do besides moving things ("turn around", "look at the
    /// apple", "go to the sofa"), in the order said: a plan of the request must do each.
    pub actions: Vec<Action>,
    /// The sentence has a verb of taking or moving things ("bring", "pick", "put").
    pub handles: bool,
}

/// Something a request asks the robot to do that is not moving an object.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Action {
    Turn(Direction),
    LookAt(ObjectId),
    GoTo(SiteId),
}

/// Where a request wants its object: `in the drawer`, `on the coffee table`, `bring me`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Destination {
    In(DrawerId),
    On(SiteId),
    /// To the person (the place they are at).
    ToPerson,
    /// In the robot's hand: "pick up the apple", "grab the cup".
    InHand,
}

impl Mentions {
    /// Objects named directly or through a category, without repeats.
    pub fn target_objects(&self) -> Vec<ObjectId> {
        let mut out: Vec<ObjectId> = Vec::new();
        for o in self
            .objects
            .iter()
            .chain(self.categories.iter().flat_map(|(_, os)| os.iter()))
        {
            if !out.contains(o) {
                out.push(o.clone());
            }
        }
        out
    }

    pub fn is_empty(&self) -> bool {
        self.objects.is_empty()
            && self.categories.is_empty()
            && self.sites.is_empty()
            && self.drawers.is_empty()
            && self.unknown.is_empty()
            && self.actions.is_empty()
    }

    /// The request only asks to look at things (or turn, or go somewhere): its objects are not
    /// to be picked.
    pub fn only_looking(&self) -> bool {
        !self.handles
            && self.goal.is_none()
            && self.categories.is_empty()
            && self.unknown.is_empty()
            && self
                .objects
                .iter()
                .all(|o| self.actions.contains(&Action::LookAt(o.clone())))
    }

    /// Adds what `other` mentions that this does not have yet.
    pub fn merge(&mut self, other: &Mentions) {
        fn add<T: Clone + PartialEq>(into: &mut Vec<T>, from: &[T]) {
            for x in from {
                if !into.contains(x) {
                    into.push(x.clone());
                }
            }
        }
        add(&mut self.objects, &other.objects);
        add(&mut self.categories, &other.categories);
        add(&mut self.sites, &other.sites);
        add(&mut self.drawers, &other.drawers);
        add(&mut self.unknown, &other.unknown);
        // A guidance line saying where something *is* ("it's in the drawer") is not a new
        // destination: the request's goal stays. One that says where to put it ("put it on the
        // coffee table instead") replaces the goal.
        if other.goal.is_some() {
            self.goal = other.goal.clone();
        }
    }
}

/// Words that stand for a category, beside the category names themselves.
const CATEGORY_WORDS: &[(&str, &str)] = &[
    ("drink", "drink"),
    ("drinks", "drink"),
    ("thirsty", "drink"),
    ("beverage", "drink"),
    ("snacks", "snack"),
    ("hungry", "food"),
    ("eat", "food"),
    ("fruits", "fruit"),
    ("sugary", "sweet"),
    ("sweets", "sweet"),
    ("dishes", "dish"),
    ("cups", "cup"),
];

/// Verbs that move an object somewhere.
const MOVING_VERBS: &[&str] = &[
    "put", "place", "move", "store", "drop", "leave", "set", "keep", "bring", "take", "carry",
    "give", "hand", "stash",
];

/// Verbs of taking hold of an object (besides the moving ones).
const TAKING_VERBS: &[&str] = &[
    "pick", "grab", "get", "fetch", "grasp", "hold", "lift", "pass", "want", "need", "find",
];

/// Words for pronouns that stand for the request's object in guidance ("put it there").
const PRONOUNS: &[&str] = &["it", "them", "one"];

const DETERMINERS: &[&str] = &[
    "the", "a", "an", "some", "my", "any", "that", "this", "those", "these",
];

/// Words that never name a thing, even after a determiner.
const NOT_NOUNS: &[&str] = &[
    "other",
    "same",
    "one",
    "ones",
    "thing",
    "things",
    "something",
    "anything",
    "way",
    "side",
    "left",
    "right",
    "back",
    "front",
    "top",
    "bottom",
    "inside",
    "outside",
    "room",
    "kitchen",
    "living",
    "floor",
    "house",
    "home",
    "place",
    "next",
    "first",
    "last",
    "middle",
    "corner",
    "end",
    "again",
    "instead",
    "please",
    "robot",
    "you",
    "me",
    "it",
    "them",
    "there",
    "here",
    "now",
    "big",
    "small",
    "little",
    "red",
    "green",
    "blue",
    "yellow",
    "white",
    "black",
    "open",
    "closed",
    "new",
    "old",
    "behind",
    "under",
    "near",
];

/// Lower case, punctuation to spaces, single spaces.
pub fn normalize(text: &str) -> String {
    let cleaned: String = text
        .chars()
        .map(|c| {
            if c.is_alphanumeric() || c == '-' || c == '\'' {
                c.to_ascii_lowercase()
            } else {
                ' '
            }
        })
        .collect();
    cleaned.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Singular forms a word may stand for (`apples` → `apple`, `peaches` → `peach`, `berries` → `berry`).
fn singulars(word: &str) -> Vec<String> {
    let mut out = vec![word.to_string()];
    if let Some(s) = word.strip_suffix("ies") {
        out.push(format!("{s}y"));
    }
    if let Some(s) = word.strip_suffix("es") {
        out.push(s.to_string());
    }
    if let Some(s) = word.strip_suffix('s') {
        out.push(s.to_string());
    }
    out
}

/// Finds what `text` refers to in `world`.
pub fn mentions(world: &World, text: &str) -> Mentions {
    let norm = normalize(text);
    let words: Vec<&str> = norm.split(' ').filter(|w| !w.is_empty()).collect();

    // Every name in the scene with what it stands for, longest first so "water bottle" wins
    // over "water".
    enum Thing {
        Object(ObjectId),
        Site(SiteId),
        Drawer(DrawerId),
    }
    let mut names: Vec<(Vec<String>, Thing)> = Vec::new();
    for o in &world.objects {
        names.push((
            o.id.as_str().split(' ').map(String::from).collect(),
            Thing::Object(o.id.clone()),
        ));
    }
    for s in world.sites() {
        names.push((
            s.as_str().split(' ').map(String::from).collect(),
            Thing::Site(s),
        ));
    }
    for d in &world.drawers {
        names.push((
            d.id.as_str().split(' ').map(String::from).collect(),
            Thing::Drawer(d.id.clone()),
        ));
    }
    names.sort_by_key(|(w, _)| std::cmp::Reverse(w.len()));
    let categories = world.categories();

    let mut m = Mentions::default();
    let mut i = 0;
    // The preposition that came last, and where ("in the drawer"). Only a sentence with a verb
    // of moving things states a destination ("put it in the drawer", not "it is in the drawer").
    let mut last_prep: Option<(&str, usize)> = None;
    let has_verb = words.iter().any(|w| MOVING_VERBS.contains(w));
    m.handles = has_verb || words.iter().any(|w| TAKING_VERBS.contains(w));
    let pronoun = words.iter().any(|w| PRONOUNS.contains(w));
    // Where the last "look at" / "face" / "go to" ended: a thing named right after is its
    // subject.
    let mut look_at: Option<usize> = None;
    let mut go_to: Option<usize> = None;
    for (k, w) in words.iter().enumerate() {
        let next = words.get(k + 1).copied();
        let direction = if *w == "turn" {
            // "turn left", "turn to the left", "turn around", "turn round", "turn back".
            let said = words[k + 1..]
                .iter()
                .take(3)
                .find(|x| !matches!(**x, "to" | "the" | "your" | "my" | "a" | "bit"));
            match said.copied() {
                Some("left") => Some(Direction::Left),
                Some("right") => Some(Direction::Right),
                Some("around" | "round" | "back") => Some(Direction::Around),
                _ => None,
            }
        } else if *w == "look" && next == Some("behind") {
            // "look behind you", not "look behind the sofa".
            (!words[k + 2..].iter().any(|x| DETERMINERS.contains(x))).then_some(Direction::Around)
        } else {
            None
        };
        if let Some(d) = direction
            && !m.actions.contains(&Action::Turn(d))
        {
            m.actions.push(Action::Turn(d));
        }
    }
    while i < words.len() {
        let mut matched = 0;
        for (name, thing) in &names {
            let n = name.len();
            if i + n > words.len() {
                continue;
            }
            let fits = (0..n).all(|k| {
                let w = words[i + k];
                // Only the last word of a name may be plural.
                if k + 1 == n {
                    singulars(w).iter().any(|s| s == &name[k])
                } else {
                    w == name[k]
                }
            });
            if fits {
                match thing {
                    Thing::Object(o) if look_at.is_some_and(|at| i - at <= 2) => {
                        let a = Action::LookAt(o.clone());
                        if !m.actions.contains(&a) {
                            m.actions.push(a);
                        }
                    }
                    Thing::Site(s) if go_to.is_some_and(|at| i - at <= 2) => {
                        let a = Action::GoTo(s.clone());
                        if !m.actions.contains(&a) {
                            m.actions.push(a);
                        }
                    }
                    _ => {}
                }
                let prep = last_prep
                    .filter(|(_, at)| i - at <= 2 && has_verb)
                    .map(|(p, _)| p);
                match (thing, prep) {
                    (Thing::Drawer(d), Some("in" | "into" | "inside")) => {
                        m.goal = Some(Destination::In(d.clone()))
                    }
                    // "put the apple on the table"; "go to the table" names no object: no goal.
                    (Thing::Site(s), Some("on" | "onto" | "to"))
                        if !m.objects.is_empty() || !m.categories.is_empty() || pronoun =>
                    {
                        m.goal = Some(Destination::On(s.clone()));
                    }
                    _ => {}
                }
                match thing {
                    Thing::Object(o) if !m.objects.contains(o) => m.objects.push(o.clone()),
                    Thing::Site(s) if !m.sites.contains(s) => m.sites.push(s.clone()),
                    Thing::Drawer(d) if !m.drawers.contains(d) => m.drawers.push(d.clone()),
                    _ => {}
                }
                matched = n;
                break;
            }
        }
        if matched > 0 {
            i += matched;
            continue;
        }
        let w = words[i];
        if ["in", "into", "inside", "on", "onto", "to"].contains(&w) {
            last_prep = Some((w, i));
        }
        // "look at", "look towards", "face": what comes next is looked at.
        if (w == "look" && matches!(words.get(i + 1), Some(&("at" | "towards" | "toward"))))
            || w == "face"
        {
            look_at = Some(i + usize::from(w == "look"));
        }
        // "go to", "drive to", "come to", "move to" (without an object to move).
        if matches!(w, "go" | "drive" | "come" | "move" | "head" | "walk")
            && words.get(i + 1) == Some(&"to")
        {
            go_to = Some(i + 1);
        }
        // "can you …", "can i …": the verb, not the category.
        let modal = w == "can"
            && words
                .get(i + 1)
                .is_some_and(|n| ["you", "i", "we", "u"].contains(n));
        let category = singulars(w)
            .into_iter()
            .filter(|_| !modal)
            .find(|s| categories.contains(s))
            .or_else(|| {
                CATEGORY_WORDS
                    .iter()
                    .find(|(word, _)| *word == w)
                    .map(|(_, c)| c.to_string())
            })
            .filter(|c| categories.contains(c));
        if let Some(c) = category {
            if !m.categories.iter().any(|(name, _)| name == &c) {
                let members = world
                    .objects
                    .iter()
                    .filter(|o| o.categories.contains(&c))
                    .map(|o| o.id.clone())
                    .collect();
                m.categories.push((c, members));
            }
        } else if i > 0 && DETERMINERS.contains(&words[i - 1]) && is_noun_candidate(w) {
            let noun = w.to_string();
            if !m.unknown.contains(&noun) {
                m.unknown.push(noun);
            }
        }
        i += 1;
    }
    // "bring me", "give me", "get me", "fetch me", "hand me", "pass me", "bring it to me",
    // "i would like the apple", "i want the apple": to the person.
    let wanting = words.windows(3).any(|w| {
        ["i", "i'd", "would"].contains(&w[0])
            && ["want", "like", "need"].contains(&w[1])
            && DETERMINERS.contains(&w[2])
    }) && !m.objects.is_empty()
        && !has_verb;
    if m.goal.is_none()
        && (words.windows(2).any(|w| {
            ["bring", "give", "get", "fetch", "hand", "pass"].contains(&w[0]) && w[1] == "me"
        }) || (has_verb && words.windows(2).any(|w| w == ["to", "me"]))
            || wanting)
    {
        m.goal = Some(Destination::ToPerson);
    }
    // "pick up the apple", "grab the cup", "take the banana": held, nothing more.
    if m.goal.is_none()
        && !m.objects.is_empty()
        && words
            .iter()
            .any(|w| ["pick", "grab", "grasp", "lift", "take", "hold"].contains(w))
        && !words.contains(&"me")
    {
        m.goal = Some(Destination::InHand);
    }
    m
}

fn is_noun_candidate(w: &str) -> bool {
    w.len() > 2
        && w.chars().all(|c| c.is_ascii_lowercase() || c == '-')
        && !NOT_NOUNS.contains(&w)
        && !DETERMINERS.contains(&w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn world() -> World {
        World::from_toml(
            include_str!("../../datasets/scenes/home.toml"),
            Path::new("home.toml"),
            0.215,
        )
        .unwrap()
    }

    fn check(text: &str, expected: &str) {
        let m = mentions(&world(), text);
        let mut parts = Vec::new();
        parts.extend(m.objects.iter().map(|o| format!("object {o}")));
        parts.extend(
            m.categories
                .iter()
                .map(|(c, os)| format!("category {c} ({})", os.len())),
        );
        parts.extend(m.sites.iter().map(|s| format!("site {s}")));
        parts.extend(m.drawers.iter().map(|d| format!("drawer {d}")));
        parts.extend(m.unknown.iter().map(|u| format!("unknown {u}")));
        parts.extend(m.goal.iter().map(|g| format!("goal {g:?}")));
        assert_eq!(parts.join("; "), expected, "{text}");
    }

    #[test]
    fn finds_what_sentences_refer_to() {
        check("bring me the apple", "object apple; goal ToPerson");
        check("Bring me the apple!", "object apple; goal ToPerson");
        check("bring me the pineapple", "unknown pineapple; goal ToPerson");
        check(
            "put the banana in the drawer",
            "object banana; drawer drawer; goal In(DrawerId(\"drawer\"))",
        );
        check(
            "put the banana into the drawer please",
            "object banana; drawer drawer; goal In(DrawerId(\"drawer\"))",
        );
        check(
            "bring me two apples and the water bottle",
            "object apple; object water bottle; goal ToPerson",
        );
        check("I want something to drink", "category drink (3)");
        check(
            "get me something salty from the coffee table",
            "category salty (3); site coffee table; goal ToPerson",
        );
        check("go to the kitchen table", "site kitchen table");
        check(
            "put the cookies on the tv stand",
            "object cookies; site tv stand; goal On(SiteId(\"tv stand\"))",
        );
        check(
            "take the apple from the drawer",
            "object apple; drawer drawer; goal InHand",
        );
        check("it is in the drawer", "drawer drawer");
        check("hello there", "");
        check("", "");
        check("¿qué? 🙂 ,,, ... the", "");
        check("bring me the other one", "goal ToPerson");
        check("i would like the bowl", "object bowl; goal ToPerson");
        check("I want the apple", "object apple; goal ToPerson");
        check("can you pick up the sponge", "object sponge; goal InHand");
        check(
            "i need you to grab the sponge",
            "object sponge; goal InHand",
        );
        check("take the apple", "object apple; goal InHand");
        check(
            "take the apple to the sofa",
            "object apple; site sofa; goal On(SiteId(\"sofa\"))",
        );
        check("a can of cola", "object cola; category can (1)");
        check(
            "could you bring the banana to me",
            "object banana; goal ToPerson",
        );
    }

    fn actions(text: &str) -> (Vec<Action>, bool) {
        let m = mentions(&world(), text);
        (m.actions.clone(), m.only_looking())
    }

    #[test]
    fn finds_what_else_a_request_asks_for() {
        use Direction::*;
        assert_eq!(actions("turn around"), (vec![Action::Turn(Around)], true));
        assert_eq!(
            actions("please turn to the left"),
            (vec![Action::Turn(Left)], true)
        );
        assert_eq!(actions("turn right"), (vec![Action::Turn(Right)], true));
        assert_eq!(
            actions("look behind you"),
            (vec![Action::Turn(Around)], true)
        );
        assert_eq!(actions("look behind the sofa"), (vec![], true));
        assert_eq!(
            actions("look at the apple"),
            (vec![Action::LookAt(ObjectId::new("apple"))], true)
        );
        assert_eq!(
            actions("face the kettle"),
            (vec![Action::LookAt(ObjectId::new("kettle"))], true)
        );
        // Looking at something and taking it: the object is to be picked as well.
        assert_eq!(
            actions("look at the apple and bring it to me"),
            (vec![Action::LookAt(ObjectId::new("apple"))], false)
        );
        assert_eq!(
            actions("go to the sofa"),
            (vec![Action::GoTo(SiteId::new("sofa"))], true)
        );
        assert_eq!(
            actions("go to the kitchen table and pick the apple"),
            (vec![Action::GoTo(SiteId::new("kitchen table"))], false)
        );
        assert_eq!(actions("bring me the apple"), (vec![], false));
        assert!(!mentions(&world(), "turn around").is_empty());
    }

    #[test]
    fn guidance_can_change_the_destination() {
        let w = world();
        let mut request = mentions(&w, "put the cookies on the sofa");
        assert_eq!(request.goal, Some(Destination::On(SiteId::new("sofa"))));
        // Where it is: the goal stays.
        request.merge(&mentions(&w, "it is on the coffee table"));
        assert_eq!(request.goal, Some(Destination::On(SiteId::new("sofa"))));
        // Where to put it instead: the goal changes.
        request.merge(&mentions(&w, "put it on the coffee table instead"));
        assert_eq!(
            request.goal,
            Some(Destination::On(SiteId::new("coffee table")))
        );
        request.merge(&mentions(&w, "no, put them in the drawer"));
        assert_eq!(request.goal, Some(Destination::In(DrawerId::new("drawer"))));
    }
}
