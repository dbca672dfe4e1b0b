//! Generated homes: random, valid scenes in the scene-file format, for tests, benchmarks and the
//! dataset's held-out homes (`inteliplan scene generate --seed N`).
//!
//! A home is two to four rooms side by side on one open floor (kitchen, living room, bedroom,
//! office; always a living room, where the person is). Furniture stands along the long walls facing
//! into the room, with one piece (a table, a bed) in the middle facing along the room; every piece
//! keeps [`FRONT_CLEAR_M`] free in front of its facing side, where the robot stands and drawers
//! open. Cabinets have one to three drawers at different heights; some furniture is a container
//! (trash can, basket, box); objects stand on surfaces near the front edge, lie in drawers and in
//! containers. Names come from a fixed catalogue, so every home speaks the same language; where
//! things are, how many and how big the rooms are changes with the seed. The same seed always
//! gives the same text. Every generated text loads (the tests check 60 seeds).

use std::fmt::Write as _;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Free floor kept in front of every piece's facing side: the widest base's stand-off (its
/// radius and 5 cm), a drawer's travel, and the base once more with room to spare — a whole-body
/// grasp of a handle may put the base up to 0.3 m farther back than the stand pose, and the
/// pull carries it back by the travel (measured with `bench skills`: 1.2 m left the PR2's base
/// touching a table in the middle of the room in 2 of 147 drawers).
pub const FRONT_CLEAR_M: f64 = 1.45;
/// Half the width of floor kept free where the robot stands in front of a piece: the widest
/// base's radius (the PR2's, 0.36 m) and a margin.
const STAND_HALF_WIDTH_M: f64 = 0.45;
/// Gap between a wall piece and the wall.
const WALL_GAP_M: f64 = 0.05;
/// How far behind a surface's front edge objects stand (centre).
const OBJECT_DEPTH_M: f64 = 0.12;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RoomKind {
    Kitchen,
    Living,
    Bedroom,
    Office,
}

impl RoomKind {
    fn name(self) -> &'static str {
        match self {
            Self::Kitchen => "kitchen",
            Self::Living => "living room",
            Self::Bedroom => "bedroom",
            Self::Office => "office",
        }
    }
}

/// Where a room is on the floor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Position {
    First,
    Between,
    Last,
}

/// How a catalogue piece is built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// A surface things stand on.
    Surface,
    /// A surface with drawers below it (1 to the number given).
    Drawers(usize),
    /// An open-top container.
    Container,
    /// A surface too high for either robot to reach (things on it are out of reach on purpose).
    Tall,
}

struct PieceSpec {
    name: &'static str,
    /// Width along the wall, depth, height (m).
    size: [f64; 3],
    kind: Kind,
    keeps: &'static [&'static str],
}

const fn piece(
    name: &'static str,
    size: [f64; 3],
    kind: Kind,
    keeps: &'static [&'static str],
) -> PieceSpec {
    PieceSpec {
        name,
        size,
        kind,
        keeps,
    }
}

/// The pieces along a room's walls, and the one in its middle.
fn pieces(room: RoomKind) -> (&'static [PieceSpec], Option<PieceSpec>) {
    use Kind::*;
    match room {
        RoomKind::Kitchen => (
            const {
                &[
                    piece(
                        "kitchen counter",
                        [1.8, 0.6, 0.9],
                        Surface,
                        &["drink", "kitchenware"],
                    ),
                    piece(
                        "kitchen cabinet",
                        [0.8, 0.5, 0.85],
                        Drawers(3),
                        &["cutlery"],
                    ),
                    piece("pantry shelf", [0.8, 0.4, 1.85], Tall, &["food"]),
                    piece("trash can", [0.35, 0.35, 0.45], Container, &[]),
                ]
            },
            Some(piece(
                "kitchen table",
                [1.0, 0.8, 0.74],
                Surface,
                &["fruit"],
            )),
        ),
        RoomKind::Living => (
            const {
                &[
                    piece("sofa", [1.8, 0.85, 0.45], Surface, &[]),
                    piece("tv stand", [1.3, 0.4, 0.5], Drawers(1), &["electronics"]),
                    piece("side table", [0.5, 0.5, 0.55], Surface, &[]),
                    piece("toy box", [0.5, 0.4, 0.4], Container, &["toy"]),
                ]
            },
            Some(piece("coffee table", [0.8, 0.5, 0.45], Surface, &["snack"])),
        ),
        RoomKind::Bedroom => (
            const {
                &[
                    piece("bed", [1.4, 1.9, 0.5], Surface, &[]),
                    piece("dresser", [1.0, 0.5, 0.9], Drawers(3), &["clothes"]),
                    piece("nightstand", [0.5, 0.45, 0.55], Drawers(2), &[]),
                    piece("laundry basket", [0.5, 0.4, 0.4], Container, &["clothes"]),
                ]
            },
            None,
        ),
        RoomKind::Office => (
            const {
                &[
                    piece("desk", [1.4, 0.7, 0.75], Drawers(1), &["office supply"]),
                    piece("bookshelf", [0.8, 0.35, 1.8], Tall, &["book"]),
                    piece("filing cabinet", [0.5, 0.6, 0.75], Drawers(2), &["paper"]),
                    piece("wastebasket", [0.3, 0.3, 0.35], Container, &[]),
                ]
            },
            Some(piece("work table", [1.0, 0.6, 0.72], Surface, &[])),
        ),
    }
}

struct ThingSpec {
    name: &'static str,
    categories: &'static [&'static str],
    size: [f64; 3],
}

const fn thing(
    name: &'static str,
    categories: &'static [&'static str],
    size: [f64; 3],
) -> ThingSpec {
    ThingSpec {
        name,
        categories,
        size,
    }
}

/// The objects a room may hold.
fn things(room: RoomKind) -> &'static [ThingSpec] {
    match room {
        RoomKind::Kitchen => {
            const {
                &[
                    thing("apple", &["fruit", "food", "sweet"], [0.08, 0.08, 0.08]),
                    thing("banana", &["fruit", "food", "sweet"], [0.18, 0.05, 0.04]),
                    thing("orange", &["fruit", "food", "sweet"], [0.08, 0.08, 0.08]),
                    thing(
                        "cola can",
                        &["drink", "soda", "can", "sweet"],
                        [0.066, 0.066, 0.12],
                    ),
                    thing("water bottle", &["drink", "bottle"], [0.07, 0.07, 0.22]),
                    thing("milk carton", &["drink", "dairy"], [0.07, 0.07, 0.2]),
                    thing("mug", &["dish", "cup", "kitchenware"], [0.08, 0.08, 0.1]),
                    thing("bowl", &["dish", "kitchenware"], [0.15, 0.15, 0.06]),
                    thing("sponge", &["cleaning", "kitchenware"], [0.1, 0.07, 0.03]),
                    thing("spoon", &["cutlery", "kitchenware"], [0.15, 0.03, 0.02]),
                    thing("fork", &["cutlery", "kitchenware"], [0.18, 0.03, 0.02]),
                    thing("cereal box", &["food", "breakfast"], [0.2, 0.07, 0.28]),
                ]
            }
        }
        RoomKind::Living => {
            const {
                &[
                    thing("remote control", &["electronics"], [0.18, 0.05, 0.02]),
                    thing(
                        "potato chips",
                        &["snack", "food", "salty"],
                        [0.2, 0.08, 0.25],
                    ),
                    thing("crackers", &["snack", "food", "salty"], [0.2, 0.06, 0.15]),
                    thing("cookies", &["snack", "food", "sweet"], [0.15, 0.1, 0.05]),
                    thing(
                        "chocolate bar",
                        &["snack", "food", "sweet"],
                        [0.15, 0.06, 0.02],
                    ),
                    thing("magazine", &["reading", "paper"], [0.28, 0.21, 0.01]),
                    thing("candle", &["decoration"], [0.07, 0.07, 0.1]),
                    thing("toy car", &["toy"], [0.1, 0.05, 0.05]),
                ]
            }
        }
        RoomKind::Bedroom => {
            const {
                &[
                    thing("alarm clock", &["electronics"], [0.1, 0.06, 0.1]),
                    thing("novel", &["book", "reading"], [0.2, 0.14, 0.03]),
                    thing("glasses case", &["accessory"], [0.16, 0.06, 0.04]),
                    thing("socks", &["clothes"], [0.15, 0.1, 0.04]),
                    thing("t-shirt", &["clothes"], [0.25, 0.2, 0.03]),
                    thing("hand lotion", &["toiletry", "bottle"], [0.06, 0.04, 0.15]),
                ]
            }
        }
        RoomKind::Office => {
            const {
                &[
                    thing("stapler", &["office supply"], [0.15, 0.05, 0.06]),
                    thing("notebook", &["paper", "office supply"], [0.21, 0.15, 0.02]),
                    thing("pen", &["office supply"], [0.14, 0.015, 0.015]),
                    thing("tape", &["office supply"], [0.08, 0.08, 0.04]),
                    thing("headphones", &["electronics"], [0.18, 0.16, 0.08]),
                    thing(
                        "calculator",
                        &["electronics", "office supply"],
                        [0.15, 0.08, 0.02],
                    ),
                    thing("dictionary", &["book", "reading"], [0.22, 0.15, 0.06]),
                ]
            }
        }
    }
}

/// One piece as placed: centre, size along x and y, facing.
struct Placed {
    name: String,
    center: [f64; 2],
    size: [f64; 3],
    facing: &'static str,
    kind: Kind,
    keeps: &'static [&'static str],
    drawers: Vec<DrawerOut>,
}

struct DrawerOut {
    name: String,
    floor_m: f64,
    width_m: f64,
    depth_m: f64,
    height_m: f64,
    travel_m: f64,
}

struct ObjectOut {
    name: &'static str,
    categories: &'static [&'static str],
    size: [f64; 3],
    /// `on` or `in`, and what.
    key: &'static str,
    holder: String,
    at: [f64; 2],
}

/// A random home for `seed`, as scene-file text. Every text it returns loads.
pub fn generate(seed: u64) -> String {
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut kinds = vec![RoomKind::Kitchen, RoomKind::Bedroom, RoomKind::Office];
    kinds.shuffle(&mut rng);
    kinds.truncate(rng.random_range(1..=3));
    kinds.insert(rng.random_range(0..=kinds.len()), RoomKind::Living);
    let depth = rng.random_range(5.0..=5.6_f64);
    let mut text = String::new();
    let _ = writeln!(
        text,
        "# A generated home (`inteliplan scene generate --seed {seed}`): {} rooms side by side on one\n\
         # open floor, furniture along the long walls facing in, one piece in the middle of each room.\n\n\
         name = \"generated {seed}\"\n\n[robot]\nstart = \"start\"\n",
        kinds.len()
    );
    let mut x0 = 0.0;
    let mut placed = Vec::new();
    let mut rooms = Vec::new();
    for (i, &kind) in kinds.iter().enumerate() {
        let width = rng.random_range(3.6..=5.0_f64);
        let position = match i {
            0 => Position::First,
            _ if i + 1 == kinds.len() => Position::Last,
            _ => Position::Between,
        };
        rooms.push((kind, x0, x0 + width));
        placed.extend(furnish(&mut rng, kind, [x0, x0 + width], depth, position));
        x0 += width;
    }
    for (kind, a, b) in &rooms {
        let _ = writeln!(
            text,
            "[[rooms]]\nname = \"{}\"\nmin = [{a:.2}, 0.0]\nmax = [{b:.2}, {depth:.2}]\n",
            kind.name()
        );
    }
    // The person is in front of the sofa; the dock in the first room, by its free side wall.
    let sofa = placed
        .iter()
        .find(|p| p.name == "sofa")
        .expect("every home has a living room with a sofa");
    let n = normal(sofa.facing);
    let half = if n[0] != 0.0 {
        sofa.size[0]
    } else {
        sofa.size[1]
    } / 2.0;
    let user = [
        sofa.center[0] + n[0] * (half + 0.5),
        sofa.center[1] + n[1] * (half + 0.5),
    ];
    let user_yaw = n[1].atan2(n[0]).to_degrees() + 180.0;
    let _ = writeln!(
        text,
        "[[places]]\nname = \"user\"\nxy = [{:.2}, {:.2}]\nyaw_deg = {:.1}\ndescription = \"beside the person on the sofa\"\n",
        user[0],
        user[1],
        wrap_deg(user_yaw)
    );
    let _ = writeln!(
        text,
        "[[places]]\nname = \"start\"\nxy = [0.5, {:.2}]\nyaw_deg = 0.0\ndescription = \"the charging dock\"\n",
        depth / 2.0
    );
    let objects = fill(&mut rng, &placed, &rooms);
    for p in &placed {
        write_piece(&mut text, p);
    }
    for o in &objects {
        let cats: Vec<String> = o.categories.iter().map(|c| format!("\"{c}\"")).collect();
        let _ = writeln!(
            text,
            "[[objects]]\nname = \"{}\"\ncategories = [{}]\n{} = \"{}\"\nat = [{:.3}, {:.3}]\nsize = [{:?}, {:?}, {:?}]\n",
            o.name,
            cats.join(", "),
            o.key,
            o.holder,
            o.at[0],
            o.at[1],
            o.size[0],
            o.size[1],
            o.size[2]
        );
    }
    text
}

fn wrap_deg(d: f64) -> f64 {
    let w = (d + 180.0).rem_euclid(360.0) - 180.0;
    if w == -180.0 { 180.0 } else { w }
}

fn normal(facing: &str) -> [f64; 2] {
    match facing {
        "+x" => [1.0, 0.0],
        "-x" => [-1.0, 0.0],
        "+y" => [0.0, 1.0],
        _ => [0.0, -1.0],
    }
}

/// The room's pieces: the wall pieces in a random order along the two long walls (each kept if
/// it fits), and the middle piece.
fn furnish(
    rng: &mut Pcg64,
    kind: RoomKind,
    [x0, x1]: [f64; 2],
    depth: f64,
    position: Position,
) -> Vec<Placed> {
    let (wall, middle) = pieces(kind);
    // The room's first piece (the sofa of the living room, where the person sits) always goes
    // up first; the others in a random order, each where it fits.
    let mut order: Vec<&PieceSpec> = wall.iter().collect();
    order[1..].shuffle(rng);
    let mut out = Vec::new();
    // Cursor along each wall: top (y = depth, facing -y) and bottom (y = 0, facing +y).
    let mut cursor = [
        x0 + rng.random_range(0.2..0.6),
        x0 + rng.random_range(0.2..0.6),
    ];
    // The first room keeps its left end free for the dock.
    if position == Position::First {
        cursor = [cursor[0].max(1.2), cursor[1].max(1.2)];
    }
    for spec in order {
        let w = rng.random_range(0..2);
        let width = spec.size[0];
        if cursor[w] + width > x1 - 0.2 {
            continue;
        }
        let (y, facing) = if w == 0 {
            (depth - WALL_GAP_M - spec.size[1] / 2.0, "-y")
        } else {
            (WALL_GAP_M + spec.size[1] / 2.0, "+y")
        };
        let p = build(
            rng,
            spec,
            [cursor[w] + width / 2.0, y],
            [width, spec.size[1], spec.size[2]],
            facing,
        );
        if fits(&p, &out) {
            out.push(p);
            cursor[w] += width + rng.random_range(0.15..0.5);
        }
    }
    // The middle piece faces along the room (its long side across it): away from the dock in
    // the first room, away from the end of the floor in the last.
    if let Some(middle) = middle {
        let (along, across) = (middle.size[1], middle.size[0]);
        let cx = (x0 + x1) / 2.0 + rng.random_range(-0.3..0.3);
        let facing = match position {
            Position::First => "+x",
            Position::Last => "-x",
            Position::Between if rng.random_bool(0.5) => "+x",
            Position::Between => "-x",
        };
        let p = build(
            rng,
            &middle,
            [cx, depth / 2.0],
            [along, across, middle.size[2]],
            facing,
        );
        if fits(&p, &out) {
            out.push(p);
        }
    }
    out
}

/// `p` stands on no other piece and out of the floor in front of each, and none stands in front
/// of it.
fn fits(p: &Placed, others: &[Placed]) -> bool {
    others.iter().all(|q| {
        !overlap(footprint(p), footprint(q))
            && !overlap(footprint(p), in_front(q))
            && !overlap(in_front(p), footprint(q))
    })
}

/// [min x, min y, max x, max y].
fn footprint(p: &Placed) -> [f64; 4] {
    [
        p.center[0] - p.size[0] / 2.0,
        p.center[1] - p.size[1] / 2.0,
        p.center[0] + p.size[0] / 2.0,
        p.center[1] + p.size[1] / 2.0,
    ]
}

/// The floor kept free in front of `p`'s facing side: as wide as the piece, and at least the
/// widest base (and a margin) to each side of where the robot stands, in front of its middle.
fn in_front(p: &Placed) -> [f64; 4] {
    let [mut x0, mut y0, mut x1, mut y1] = footprint(p);
    if matches!(p.facing, "+y" | "-y") {
        x0 = x0.min(p.center[0] - STAND_HALF_WIDTH_M);
        x1 = x1.max(p.center[0] + STAND_HALF_WIDTH_M);
    } else {
        y0 = y0.min(p.center[1] - STAND_HALF_WIDTH_M);
        y1 = y1.max(p.center[1] + STAND_HALF_WIDTH_M);
    }
    match p.facing {
        "+x" => [x1, y0, x1 + FRONT_CLEAR_M, y1],
        "-x" => [x0 - FRONT_CLEAR_M, y0, x0, y1],
        "+y" => [x0, y1, x1, y1 + FRONT_CLEAR_M],
        _ => [x0, y0 - FRONT_CLEAR_M, x1, y0],
    }
}

fn overlap(a: [f64; 4], b: [f64; 4]) -> bool {
    a[0] < b[2] - 1e-9 && b[0] < a[2] - 1e-9 && a[1] < b[3] - 1e-9 && b[1] < a[3] - 1e-9
}

/// A piece at `center` with footprint `size` (x, y, height), with its drawers.
fn build(
    rng: &mut Pcg64,
    spec: &PieceSpec,
    center: [f64; 2],
    size: [f64; 3],
    facing: &'static str,
) -> Placed {
    let mut drawers = Vec::new();
    if let Kind::Drawers(most) = spec.kind {
        let count = rng.random_range(1..=most);
        let along_face = if facing.ends_with('x') {
            size[1]
        } else {
            size[0]
        };
        let deep = if facing.ends_with('x') {
            size[0]
        } else {
            size[1]
        };
        // Stacked from just under the top down, each 0.2 m below the one above.
        let height = 0.14;
        for k in 0..count {
            let floor = size[2] - 0.04 - height - 0.2 * k as f64;
            if floor < 0.08 {
                break;
            }
            let depth_m = (deep - 0.05).min(0.45);
            drawers.push(DrawerOut {
                name: if count == 1 {
                    format!("{} drawer", spec.name)
                } else {
                    format!("{} {} drawer", spec.name, ["top", "middle", "bottom"][k])
                },
                floor_m: round(floor),
                width_m: round((along_face - 0.1).min(0.6)),
                depth_m: round(depth_m),
                height_m: height,
                travel_m: round(depth_m * 0.8),
            });
        }
    }
    Placed {
        name: spec.name.to_string(),
        center: [round(center[0]), round(center[1])],
        size: [round(size[0]), round(size[1]), size[2]],
        facing,
        kind: spec.kind,
        keeps: spec.keeps,
        drawers,
    }
}

fn round(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}

/// The objects: for each room, a few of its things on its surfaces (near the front edge, apart
/// from each other), in its drawers and in its containers; each name once in the home.
fn fill(rng: &mut Pcg64, placed: &[Placed], rooms: &[(RoomKind, f64, f64)]) -> Vec<ObjectOut> {
    let mut out = Vec::new();
    for &(kind, x0, x1) in rooms {
        let mut pool: Vec<&ThingSpec> = things(kind).iter().collect();
        pool.shuffle(rng);
        let here: Vec<&Placed> = placed
            .iter()
            .filter(|p| p.center[0] >= x0 && p.center[0] < x1)
            .collect();
        for p in here {
            match p.kind {
                Kind::Container => {
                    if rng.random_bool(0.5)
                        && let Some(t) = pool.pop()
                    {
                        out.push(object(t, "in", &p.name, [0.0, 0.0]));
                    }
                }
                Kind::Surface | Kind::Drawers(_) | Kind::Tall => {
                    place_on(rng, p, &mut pool, &mut out);
                    for d in &p.drawers {
                        if rng.random_bool(0.6)
                            && let Some(i) = pool.iter().position(|t| {
                                t.size[2] < d.height_m - 0.03 && t.size[0] < d.width_m - 0.1
                            })
                        {
                            let t = pool.remove(i);
                            out.push(object(t, "in", &d.name, [0.0, 0.0]));
                        }
                    }
                }
            }
        }
    }
    out
}

fn object(t: &ThingSpec, key: &'static str, holder: &str, at: [f64; 2]) -> ObjectOut {
    ObjectOut {
        name: t.name,
        categories: t.categories,
        size: t.size,
        key,
        holder: holder.to_string(),
        at,
    }
}

/// Up to three things on `p`'s top, side by side behind its front edge.
fn place_on(rng: &mut Pcg64, p: &Placed, pool: &mut Vec<&ThingSpec>, out: &mut Vec<ObjectOut>) {
    let n = normal(p.facing);
    let (along, deep) = if n[0] != 0.0 {
        (p.size[1], p.size[0])
    } else {
        (p.size[0], p.size[1])
    };
    let count = rng.random_range(0..=3usize);
    let mut u = -along / 2.0 + 0.08;
    for _ in 0..count {
        let Some(t) = pool.pop() else { return };
        let wide = t.size[0].max(t.size[1]);
        let gap = rng.random_range(0.1..0.3);
        let centre = u + gap + wide / 2.0;
        if centre + wide / 2.0 > along / 2.0 - 0.08 {
            pool.push(t);
            return;
        }
        u = centre + wide / 2.0;
        let back = deep / 2.0 - OBJECT_DEPTH_M.max(wide / 2.0 + 0.03);
        // Along the face is the axis across the normal.
        let at = if n[0] != 0.0 {
            [n[0] * back, centre]
        } else {
            [centre, n[1] * back]
        };
        out.push(object(t, "on", &p.name, [round(at[0]), round(at[1])]));
    }
}

fn write_piece(text: &mut String, p: &Placed) {
    let _ = writeln!(
        text,
        "[[furniture]]\nname = \"{}\"\ncenter = [{:?}, {:?}]\nsize = [{:?}, {:?}, {:?}]\nfacing = \"{}\"",
        p.name, p.center[0], p.center[1], p.size[0], p.size[1], p.size[2], p.facing
    );
    if p.kind == Kind::Container {
        let _ = writeln!(text, "container = true");
    }
    if !p.keeps.is_empty() {
        let keeps: Vec<String> = p.keeps.iter().map(|c| format!("\"{c}\"")).collect();
        let _ = writeln!(text, "keeps = [{}]", keeps.join(", "));
    }
    let _ = writeln!(text);
    for d in &p.drawers {
        let _ = writeln!(
            text,
            "[[furniture.drawers]]\nname = \"{}\"\nfloor_m = {:?}\nwidth_m = {:?}\ndepth_m = {:?}\nheight_m = {:?}\ntravel_m = {:?}\nopen = false\n",
            d.name, d.floor_m, d.width_m, d.depth_m, d.height_m, d.travel_m
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    use crate::domain::world::{Location, SiteId, World};

    /// The PR2's base radius (`robots/pr2/robot.toml`).
    const WIDEST_BASE_M: f64 = 0.36;

    #[test]
    fn the_same_seed_gives_the_same_home_and_another_seed_another() {
        assert_eq!(generate(7), generate(7));
        assert_ne!(generate(7), generate(8));
    }

    /// Many seeds: each home loads for the widest base, has a living room with the person, a
    /// kitchen or another room beside it, drawers and containers somewhere, objects in and on
    /// things, and the floor in front of every piece (where the robot stands) free of furniture.
    #[test]
    fn generated_homes_load_and_leave_room_to_stand() {
        let (mut drawers, mut containers, mut inside) = (0, 0, 0);
        for seed in 0..60 {
            let text = generate(seed);
            let world = World::from_toml(&text, Path::new("generated"), WIDEST_BASE_M)
                .unwrap_or_else(|e| panic!("seed {seed}: {e}\n{text}"));
            assert!(world.rooms.len() >= 2, "seed {seed}");
            assert!(world.person_place().is_some(), "seed {seed}");
            drawers += world.drawers.len();
            containers += world.furniture.iter().filter(|f| f.container).count();
            inside += world
                .objects
                .iter()
                .filter(|o| matches!(world.location_of(o), Location::In(_) | Location::Inside(_)))
                .count();
            for f in &world.furniture {
                let pose = world
                    .stand_pose(&SiteId::new(f.id.as_str()))
                    .unwrap_or_else(|| panic!("seed {seed}: no stand pose for {}", f.id));
                for g in &world.furniture {
                    assert!(
                        g.aabb().distance_xy([pose.x_m, pose.y_m]) > WIDEST_BASE_M + 0.03,
                        "seed {seed}: standing at the {} touches the {}",
                        f.id,
                        g.id
                    );
                }
            }
            for o in &world.objects {
                assert_ne!(
                    world.location_of(o),
                    Location::Floor,
                    "seed {seed}: {} fell",
                    o.id
                );
            }
        }
        assert!(
            drawers > 60 && containers > 60 && inside > 30,
            "{drawers} {containers} {inside}"
        );
    }
}
