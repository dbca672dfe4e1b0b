//! The robot's belief apart from the true world: it holds only what the robot has seen or been
//! told — an object hidden from where it stands, what lies in a closed drawer and where an object
//! a person moved behind its back went are not in it until the camera sees them. The model is
//! the scripted test double; camera, skills and simulation are the real ones.

use crate::common::{Recorder, agent};
use inteliplan::adapters::llm::ScriptedModel;
use inteliplan::agent::{Agent, Outcome};
use inteliplan::domain::world::{DrawerId, Location, ObjectId, SiteId, World};

fn believed(a: &Agent<ScriptedModel>, o: &str) -> Option<Location> {
    where_in(a.world(), o)
}

fn really(a: &Agent<ScriptedModel>, o: &str) -> Option<Location> {
    where_in(a.truth(), o)
}

fn where_in(w: &World, o: &str) -> Option<Location> {
    w.object(&ObjectId::new(o)).map(|x| w.location_of(x))
}

fn turn(a: &mut Agent<ScriptedModel>, line: &str) -> (Outcome, Vec<String>) {
    let mut rec = Recorder::default();
    let out = a.handle(line, &mut rec).unwrap();
    (out, rec.lines)
}

#[test]
fn the_belief_holds_only_what_the_robot_has_seen_or_been_told() {
    let mut a = agent(ScriptedModel::new([
        " open drawer.",
        " close drawer.",
        " go to kitchen table.",
        " apple to user.",
    ]));
    // Hidden: of the home's objects the robot believes only those the camera sees from where it
    // starts, each where it is.
    let truth = a.truth().objects.len();
    let seen = a.world().objects.len();
    assert!(seen > 0 && seen < truth, "{seen} of {truth} believed");
    for o in &a.world().objects {
        assert_eq!(
            believed(&a, o.id.as_str()),
            really(&a, o.id.as_str()),
            "{}",
            o.id
        );
    }
    // What lies in the closed drawer is not believed until the drawer is opened.
    for o in ["chocolate bar", "peanuts"] {
        assert_eq!(believed(&a, o), None, "{o}");
        assert_eq!(really(&a, o), Some(Location::In(DrawerId::new("drawer"))));
    }
    let (out, lines) = turn(&mut a, "open the drawer");
    assert!(matches!(out, Outcome::Done { .. }), "{lines:?}");
    for o in ["chocolate bar", "peanuts"] {
        assert_eq!(
            believed(&a, o),
            Some(Location::In(DrawerId::new("drawer"))),
            "{o}"
        );
    }
    // Closed again, it remembers what it saw inside.
    let (out, lines) = turn(&mut a, "close it");
    assert!(matches!(out, Outcome::Done { .. }), "{lines:?}");
    assert_eq!(
        believed(&a, "peanuts"),
        Some(Location::In(DrawerId::new("drawer")))
    );

    // Moved: behind the robot's back the apple goes from the kitchen table to the tv stand. The
    // belief keeps it where it was seen until the robot looks there again.
    let kitchen_table = Some(Location::On(SiteId::new("kitchen table")));
    assert_eq!(believed(&a, "apple"), kitchen_table);
    assert!(a.behind_its_back(|w| assert!(w.put_on_top(&ObjectId::new("apple"), "tv stand"))));
    assert_eq!(believed(&a, "apple"), kitchen_table);
    let (_, lines) = turn(&mut a, "go to the kitchen table");
    assert_eq!(
        a.world().robot.at,
        SiteId::new("kitchen table"),
        "{lines:?}"
    );
    // Looking from there, it sees the kitchen table without the apple, and the apple on the tv
    // stand: the belief follows what it saw.
    assert_eq!(believed(&a, "apple"), really(&a, "apple"));
    assert_eq!(
        believed(&a, "apple"),
        Some(Location::On(SiteId::new("tv stand")))
    );
    assert_eq!(believed(&a, "banana"), kitchen_table);
    let (out, lines) = turn(&mut a, "bring me the apple");
    assert!(matches!(out, Outcome::Done { .. }), "{lines:?}");
    assert_eq!(really(&a, "apple"), Some(Location::At(SiteId::new("user"))));
}

/// What the person says is believed until the robot looks: told the chocolate bar is on the coffee
/// table when it lies in the closed drawer, the robot goes there, looks closely, does not see it
/// and says so — it does not pick up what is not there.
#[test]
fn what_the_person_says_is_believed_until_the_robot_looks() {
    let mut a = agent(ScriptedModel::new([
        " chocolate bar is on coffee table; chocolate bar to user.",
        " chocolate bar is in drawer; chocolate bar to user.",
    ]));
    let (out, lines) = turn(&mut a, "the chocolate bar on the coffee table, please");
    assert_eq!(out, Outcome::NeedsGuidance, "{lines:?}");
    assert!(
        lines
            .iter()
            .any(|l| l.contains("failed: I don't see the chocolate bar on the coffee table")),
        "{lines:?}"
    );
    assert_eq!(believed(&a, "chocolate bar"), None);
    let (out, lines) = turn(&mut a, "sorry, it is in the drawer");
    assert!(matches!(out, Outcome::Done { .. }), "{lines:?}");
    // The plan was made from a guess of where in the drawer it lies; once the open drawer showed
    // it, the rest was planned again from what the camera saw.
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("robot: I see the chocolate bar. From here: pick chocolate bar")),
        "{lines:?}"
    );
    assert_eq!(
        really(&a, "chocolate bar"),
        Some(Location::At(SiteId::new("user")))
    );
}
