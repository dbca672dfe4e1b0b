//! Collision: the robot's primitives (spheres, capsules, boxes) against the scene's boxes
//! (furniture, open drawers, objects: axis-aligned) and against each other.
//!
//! The fast path is analytic: a capsule or sphere against a box is a segment against a box, whose
//! squared distance is a convex piecewise quadratic in the segment parameter and is minimised
//! exactly interval by interval; capsule against capsule is segment against segment; box against
//! box is a separating-axis test. Each robot part's bounding box and the whole robot's are tested
//! first. Signed distances with normals (for the optimisers) come from the same functions, and
//! from parry for the one pair without a closed form (box against box).
//!
//! A cylinder in a URDF is treated as the capsule of the same radius and overall length (inside the
//! cylinder; it loses the rims' edges, at most 0.3 × the radius — planning margins cover that).
//! Self-collision is checked between parts whose relative pose can change, except parts on
//! adjacent links and the pairs `robot.toml` allows (`allowed_collisions`).

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

use crate::common::geometry::Aabb;
use crate::motion::robot::{Geometry, JointKind, Robot};

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    /// A segment from −half_length to +half_length along local z, swept by `radius` (a sphere
    /// when `half_length` is 0).
    Swept {
        half_length: f64,
        radius: f64,
    },
    Box {
        half: Vector3<f64>,
    },
}

#[derive(Debug, Clone)]
struct Part {
    link: usize,
    origin: Isometry3<f64>,
    kind: Kind,
}

/// A part placed in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Placed {
    Swept {
        a: Vector3<f64>,
        b: Vector3<f64>,
        radius: f64,
    },
    Box {
        pose: Isometry3<f64>,
        half: Vector3<f64>,
    },
}

/// What a part is closest to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Other {
    Obstacle(usize),
    Part(usize),
}

/// A signed distance between a robot part and something else: negative when they overlap.
/// `normal` points from the other thing towards the part; `point` is on the other thing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    pub part: usize,
    pub other: Other,
    pub distance: f64,
    pub normal: Vector3<f64>,
    pub point: Vector3<f64>,
}

/// The robot's collision model.
#[derive(Debug, Clone)]
pub struct Body {
    parts: Vec<Part>,
    /// Pairs of parts checked for self-collision.
    pub self_pairs: Vec<(usize, usize)>,
    pub link_names: Vec<String>,
}

/// Per-configuration buffers: link poses, placed parts, their bounding boxes.
#[derive(Debug, Clone)]
pub struct Placement {
    links: Vec<Isometry3<f64>>,
    placed: Vec<Placed>,
    boxes: Vec<Aabb>,
    whole: Aabb,
}

impl Body {
    /// The collision model of `robot`.
    pub fn new(robot: &Robot) -> Body {
        let allowed = &robot.config.allowed_collisions;
        let parts: Vec<Part> = robot
            .shapes
            .iter()
            .map(|s| {
                let kind = match (s.geometry.swept(), s.geometry) {
                    (Some((half_length, radius)), _) => Kind::Swept {
                        half_length,
                        radius,
                    },
                    (None, Geometry::Box { size }) => Kind::Box {
                        half: Vector3::from(size) / 2.0,
                    },
                    (None, _) => unreachable!("only a box is not swept"),
                };
                Part {
                    link: s.link,
                    origin: s.origin,
                    kind,
                }
            })
            .collect();
        let parent = |link: usize| {
            robot
                .joints
                .iter()
                .find(|j| j.child_link == link)
                .map(|j| (j.parent_link, j.kind != JointKind::Fixed))
        };
        let has_shape = |link: usize| parts.iter().any(|p| p.link == link);
        // The nearest ancestor with a shape, and the links up to the root with whether a moving
        // joint lies below each.
        let ancestors = |link: usize| {
            let mut out = Vec::new();
            let mut at = link;
            let mut moved = false;
            while let Some((p, moving)) = parent(at) {
                moved |= moving;
                out.push((p, moved));
                at = p;
            }
            out
        };
        let shaped_parent = |link: usize| {
            ancestors(link)
                .into_iter()
                .map(|(l, _)| l)
                .find(|&l| has_shape(l))
        };
        let rigid = |a: usize, b: usize| {
            // No moving joint on the tree path between the two links.
            let (ua, ub) = (ancestors(a), ancestors(b));
            let up = |list: &[(usize, bool)], from: usize, to: usize| -> Option<bool> {
                if from == to {
                    return Some(false);
                }
                list.iter().find(|(l, _)| *l == to).map(|(_, m)| *m)
            };
            let common = std::iter::once(a)
                .chain(ua.iter().map(|x| x.0))
                .find(|&l| l == b || ub.iter().any(|x| x.0 == l))
                .unwrap_or(0);
            let ma = up(&ua, a, common).unwrap_or(true);
            let mb = up(&ub, b, common).unwrap_or(true);
            !ma && !mb
        };
        let name = |l: usize| robot.links[l].as_str();
        let mut self_pairs = Vec::new();
        for i in 0..parts.len() {
            for j in i + 1..parts.len() {
                let (a, b) = (parts[i].link, parts[j].link);
                let adjacent = a == b || shaped_parent(a) == Some(b) || shaped_parent(b) == Some(a);
                let listed = allowed
                    .iter()
                    .any(|[x, y]| (x == name(a) && y == name(b)) || (x == name(b) && y == name(a)));
                if !adjacent && !listed && !rigid(a, b) {
                    self_pairs.push((i, j));
                }
            }
        }
        Body {
            parts,
            self_pairs,
            link_names: robot.links.clone(),
        }
    }

    pub fn parts(&self) -> usize {
        self.parts.len()
    }

    /// The link a part belongs to.
    pub fn link_of(&self, part: usize) -> &str {
        &self.link_names[self.parts[part].link]
    }

    /// The index (into the robot's links) of the link a part belongs to.
    pub fn link_index_of(&self, part: usize) -> usize {
        self.parts[part].link
    }

    pub fn placement(&self) -> Placement {
        let empty = Aabb {
            min: [0.0; 3],
            max: [0.0; 3],
        };
        Placement {
            links: vec![Isometry3::identity(); self.link_names.len()],
            placed: vec![
                Placed::Swept {
                    a: Vector3::zeros(),
                    b: Vector3::zeros(),
                    radius: 0.0
                };
                self.parts.len()
            ],
            boxes: vec![empty; self.parts.len()],
            whole: empty,
        }
    }

    /// Places every part for configuration `q`.
    pub fn place(&self, robot: &Robot, q: &[f64], at: &mut Placement) {
        robot.forward_kinematics_into(q, &mut at.links);
        self.place_links(at);
    }

    /// Places every part from link poses already in `at` (see `Placement::links_mut`).
    pub fn place_links(&self, at: &mut Placement) {
        let mut whole_min = [f64::INFINITY; 3];
        let mut whole_max = [f64::NEG_INFINITY; 3];
        for (k, part) in self.parts.iter().enumerate() {
            let pose = at.links[part.link] * part.origin;
            let (placed, bb) = match part.kind {
                Kind::Swept {
                    half_length,
                    radius,
                } => {
                    let axis = pose.rotation * Vector3::new(0.0, 0.0, half_length);
                    let c = pose.translation.vector;
                    let (a, b) = (c - axis, c + axis);
                    let bb = Aabb {
                        min: [0, 1, 2].map(|i| a[i].min(b[i]) - radius),
                        max: [0, 1, 2].map(|i| a[i].max(b[i]) + radius),
                    };
                    (Placed::Swept { a, b, radius }, bb)
                }
                Kind::Box { half } => {
                    let r = pose.rotation.to_rotation_matrix();
                    let ext = r.matrix().abs() * half;
                    let c = pose.translation.vector;
                    let bb = Aabb {
                        min: [0, 1, 2].map(|i| c[i] - ext[i]),
                        max: [0, 1, 2].map(|i| c[i] + ext[i]),
                    };
                    (Placed::Box { pose, half }, bb)
                }
            };
            for i in 0..3 {
                whole_min[i] = whole_min[i].min(bb.min[i]);
                whole_max[i] = whole_max[i].max(bb.max[i]);
            }
            at.placed[k] = placed;
            at.boxes[k] = bb;
        }
        at.whole = Aabb {
            min: whole_min,
            max: whole_max,
        };
    }

    /// Whether any part is within `margin` of an obstacle, or touches another part it is checked
    /// against (self-collision has no margin: the primitives are fitted to the links already).
    pub fn collides(&self, at: &Placement, obstacles: &[Aabb], margin: f64) -> bool {
        for ob in obstacles {
            if !overlaps(&at.whole, ob, margin) {
                continue;
            }
            for k in 0..self.parts.len() {
                if overlaps(&at.boxes[k], ob, margin) && placed_hits_box(&at.placed[k], ob, margin)
                {
                    return true;
                }
            }
        }
        self.self_pairs.iter().any(|&(i, j)| {
            overlaps(&at.boxes[i], &at.boxes[j], 0.0)
                && pair_within(&at.placed[i], &at.placed[j], 0.0)
        })
    }

    /// Every pair closer than `within` (obstacles, then self-collision pairs), with signed
    /// distances and normals.
    pub fn contacts(
        &self,
        at: &Placement,
        obstacles: &[Aabb],
        within: f64,
        out: &mut Vec<Contact>,
    ) {
        out.clear();
        for (o, ob) in obstacles.iter().enumerate() {
            if !overlaps(&at.whole, ob, within) {
                continue;
            }
            for k in 0..self.parts.len() {
                if overlaps(&at.boxes[k], ob, within)
                    && let Some(c) = placed_vs_box(&at.placed[k], ob, within, k, o)
                {
                    out.push(c);
                }
            }
        }
        for &(i, j) in &self.self_pairs {
            if overlaps(&at.boxes[i], &at.boxes[j], within) {
                let c = pair_contact(&at.placed[i], &at.placed[j], i, j);
                if c.distance < within {
                    out.push(c);
                }
            }
        }
    }
}

impl Body {
    /// The same question as `collides`, answered by parry's generic shape queries behind the same
    /// bounding-box tests: the reference the analytic path is measured and tested against.
    pub fn collides_parry(&self, at: &Placement, obstacles: &[Aabb]) -> bool {
        use parry3d_f64::math::Vector as V;
        use parry3d_f64::shape::{Ball, Capsule, Cuboid, Shape};
        let shape = |p: &Placed| -> (parry3d_f64::math::Pose, Box<dyn Shape>) {
            match p {
                Placed::Swept { a, b, radius } if (b - a).norm() < 1e-12 => (
                    to_parry(&Isometry3::translation(a.x, a.y, a.z)),
                    Box::new(Ball::new(*radius)),
                ),
                Placed::Swept { a, b, radius } => (
                    to_parry(&Isometry3::identity()),
                    Box::new(Capsule::new(
                        V::new(a.x, a.y, a.z),
                        V::new(b.x, b.y, b.z),
                        *radius,
                    )),
                ),
                Placed::Box { pose, half } => (
                    to_parry(pose),
                    Box::new(Cuboid::new(V::new(half.x, half.y, half.z))),
                ),
            }
        };
        let hit = |pa: &parry3d_f64::math::Pose,
                   a: &dyn Shape,
                   pb: &parry3d_f64::math::Pose,
                   b: &dyn Shape| {
            parry3d_f64::query::intersection_test(pa, a, pb, b).is_ok_and(|r| r.intersecting)
        };
        for ob in obstacles {
            if !overlaps(&at.whole, ob, 0.0) {
                continue;
            }
            let c = Vector3::from(ob.min).lerp(&Vector3::from(ob.max), 0.5);
            let h = (Vector3::from(ob.max) - Vector3::from(ob.min)) / 2.0;
            let cuboid = Cuboid::new(V::new(h.x, h.y, h.z));
            let pose = to_parry(&Isometry3::translation(c.x, c.y, c.z));
            for k in 0..self.parts.len() {
                if overlaps(&at.boxes[k], ob, 0.0) {
                    let (pk, sk) = shape(&at.placed[k]);
                    if hit(&pk, sk.as_ref(), &pose, &cuboid) {
                        return true;
                    }
                }
            }
        }
        self.self_pairs.iter().any(|&(i, j)| {
            overlaps(&at.boxes[i], &at.boxes[j], 0.0) && {
                let (pi, si) = shape(&at.placed[i]);
                let (pj, sj) = shape(&at.placed[j]);
                hit(&pi, si.as_ref(), &pj, sj.as_ref())
            }
        })
    }
}

impl Placement {
    /// Link poses, for callers that computed forward kinematics themselves.
    pub fn links_mut(&mut self) -> &mut [Isometry3<f64>] {
        &mut self.links
    }

    pub fn links(&self) -> &[Isometry3<f64>] {
        &self.links
    }

    /// The bounding box of the whole robot.
    pub fn whole(&self) -> Aabb {
        self.whole
    }
}

fn overlaps(a: &Aabb, b: &Aabb, margin: f64) -> bool {
    (0..3).all(|i| a.min[i] <= b.max[i] + margin && b.min[i] <= a.max[i] + margin)
}

/// Squared distance from a point to a box.
fn point_box_sq(p: &Vector3<f64>, lo: &[f64; 3], hi: &[f64; 3]) -> f64 {
    let mut s = 0.0;
    for i in 0..3 {
        let d = (lo[i] - p[i]).max(p[i] - hi[i]).max(0.0);
        s += d * d;
    }
    s
}

/// Exact minimum over t ∈ [0, 1] of the squared distance from `a + t d` to the box, and its t.
/// The function is convex and quadratic between the parameters where a coordinate crosses a
/// face plane; each piece is minimised in closed form.
pub fn segment_box_sq(
    a: &Vector3<f64>,
    d: &Vector3<f64>,
    lo: &[f64; 3],
    hi: &[f64; 3],
) -> (f64, f64) {
    let mut ts = [0.0f64; 8];
    let mut n = 0;
    ts[n] = 0.0;
    n += 1;
    for i in 0..3 {
        if d[i] != 0.0 {
            for bound in [lo[i], hi[i]] {
                let t = (bound - a[i]) / d[i];
                if t > 0.0 && t < 1.0 {
                    ts[n] = t;
                    n += 1;
                }
            }
        }
    }
    ts[n] = 1.0;
    n += 1;
    ts[..n].sort_unstable_by(f64::total_cmp);
    let mut best = (f64::INFINITY, 0.0);
    for k in 0..n - 1 {
        let (t0, t1) = (ts[k], ts[k + 1]);
        let tm = 0.5 * (t0 + t1);
        let (mut num, mut den) = (0.0, 0.0);
        for i in 0..3 {
            let p = a[i] + tm * d[i];
            let bound = if p < lo[i] {
                lo[i]
            } else if p > hi[i] {
                hi[i]
            } else {
                continue;
            };
            num += (a[i] - bound) * d[i];
            den += d[i] * d[i];
        }
        let t = if den > 0.0 {
            (-num / den).clamp(t0, t1)
        } else {
            tm
        };
        let f = point_box_sq(&(a + d * t), lo, hi);
        if f < best.0 {
            best = (f, t);
        }
    }
    best
}

/// Signed distance from a point to a box (negative inside) and the outward normal there.
fn point_box_sdf(p: &Vector3<f64>, lo: &[f64; 3], hi: &[f64; 3]) -> (f64, Vector3<f64>) {
    let sq = point_box_sq(p, lo, hi);
    if sq > 0.0 {
        let q = Vector3::new(
            p.x.clamp(lo[0], hi[0]),
            p.y.clamp(lo[1], hi[1]),
            p.z.clamp(lo[2], hi[2]),
        );
        return (sq.sqrt(), (p - q) / sq.sqrt());
    }
    let mut depth = f64::NEG_INFINITY;
    let mut normal = Vector3::z();
    for i in 0..3 {
        for (v, sign) in [(lo[i] - p[i], -1.0), (p[i] - hi[i], 1.0)] {
            if v > depth {
                depth = v;
                normal = Vector3::zeros();
                normal[i] = sign;
            }
        }
    }
    (depth, normal)
}

/// Signed distance between a swept segment and a box in the box's own frame.
fn swept_box_local(
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    radius: f64,
    half: &Vector3<f64>,
) -> (f64, Vector3<f64>, Vector3<f64>) {
    let lo = [-half.x, -half.y, -half.z];
    let hi = [half.x, half.y, half.z];
    let d = b - a;
    let (sq, t) = segment_box_sq(a, &d, &lo, &hi);
    let (t, dist) = if sq > 0.0 {
        (t, sq.sqrt())
    } else {
        // Inside: the deepest point of the segment (the box's signed distance is convex along
        // it), by golden-section search.
        let f = |t: f64| point_box_sdf(&(a + d * t), &lo, &hi).0;
        let (mut l, mut r) = (0.0f64, 1.0f64);
        let g = 0.618_033_988_749_895;
        let (mut x1, mut x2) = (r - g * (r - l), l + g * (r - l));
        let (mut f1, mut f2) = (f(x1), f(x2));
        for _ in 0..40 {
            if f1 < f2 {
                r = x2;
                x2 = x1;
                f2 = f1;
                x1 = r - g * (r - l);
                f1 = f(x1);
            } else {
                l = x1;
                x1 = x2;
                f1 = f2;
                x2 = l + g * (r - l);
                f2 = f(x2);
            }
        }
        let t = [0.0, 0.5 * (l + r), 1.0]
            .into_iter()
            .min_by(|x, y| f(*x).total_cmp(&f(*y)))
            .unwrap_or(0.5);
        (t, f(t))
    };
    let p = a + d * t;
    let (_, normal) = point_box_sdf(&p, &lo, &hi);
    let on_box = p - normal * dist;
    (dist - radius, normal, on_box)
}

/// Whether a placed part comes within `margin` of an axis-aligned box (the boolean fast path).
fn placed_hits_box(placed: &Placed, ob: &Aabb, margin: f64) -> bool {
    match placed {
        Placed::Swept { a, b, radius } => {
            let reach = radius + margin;
            segment_box_sq(a, &(b - a), &ob.min, &ob.max).0 <= reach * reach
        }
        Placed::Box { pose, half } => {
            let c = Vector3::from(ob.min).lerp(&Vector3::from(ob.max), 0.5);
            let h = (Vector3::from(ob.max) - Vector3::from(ob.min)) / 2.0;
            boxes_overlap(
                pose,
                half,
                &Isometry3::translation(c.x, c.y, c.z),
                &h.add_scalar(margin),
            )
        }
    }
}

/// A placed part against an axis-aligned box: `Some(contact)` when closer than `within`.
fn placed_vs_box(
    placed: &Placed,
    ob: &Aabb,
    within: f64,
    part: usize,
    o: usize,
) -> Option<Contact> {
    match placed {
        Placed::Swept { a, b, radius } => {
            let (sq, _) = segment_box_sq(a, &(b - a), &ob.min, &ob.max);
            let reach = radius + within.max(0.0);
            if sq > reach * reach {
                return None;
            }
            let c = Vector3::from(ob.min).lerp(&Vector3::from(ob.max), 0.5);
            let half = (Vector3::from(ob.max) - Vector3::from(ob.min)) / 2.0;
            let (distance, normal, point) = swept_box_local(&(a - c), &(b - c), *radius, &half);
            (distance < within).then(|| Contact {
                part,
                other: Other::Obstacle(o),
                distance,
                normal,
                point: point + c,
            })
        }
        Placed::Box { pose, half } => {
            let c = Vector3::from(ob.min).lerp(&Vector3::from(ob.max), 0.5);
            let ob_half = (Vector3::from(ob.max) - Vector3::from(ob.min)) / 2.0;
            let ob_pose = Isometry3::translation(c.x, c.y, c.z);
            if !boxes_overlap(pose, half, &ob_pose, &(ob_half.add_scalar(within.max(0.0)))) {
                return None;
            }
            let contact = parry_box_box(pose, half, &ob_pose, &ob_half);
            (contact.0 < within).then(|| Contact {
                part,
                other: Other::Obstacle(o),
                distance: contact.0,
                normal: -contact.1,
                point: contact.2,
            })
        }
    }
}

/// Separating-axis test of two oriented boxes.
fn boxes_overlap(
    pa: &Isometry3<f64>,
    ha: &Vector3<f64>,
    pb: &Isometry3<f64>,
    hb: &Vector3<f64>,
) -> bool {
    let ra: Matrix3<f64> = *pa.rotation.to_rotation_matrix().matrix();
    let rb: Matrix3<f64> = *pb.rotation.to_rotation_matrix().matrix();
    // B's axes in A's frame, and the centre offset in A's frame.
    let r = ra.transpose() * rb;
    let t = ra.transpose() * (pb.translation.vector - pa.translation.vector);
    let abs_r = r.abs().add_scalar(1e-12);
    for i in 0..3 {
        let rb_i = hb.dot(&abs_r.row(i).transpose());
        if t[i].abs() > ha[i] + rb_i {
            return false;
        }
    }
    for j in 0..3 {
        let ra_j = ha.dot(&abs_r.column(j));
        let tj = t.dot(&r.column(j));
        if tj.abs() > ra_j + hb[j] {
            return false;
        }
    }
    for i in 0..3 {
        for j in 0..3 {
            let (i1, i2) = ((i + 1) % 3, (i + 2) % 3);
            let (j1, j2) = ((j + 1) % 3, (j + 2) % 3);
            let rad_a = ha[i1] * abs_r[(i2, j)] + ha[i2] * abs_r[(i1, j)];
            let rad_b = hb[j1] * abs_r[(i, j2)] + hb[j2] * abs_r[(i, j1)];
            let dist = (t[i2] * r[(i1, j)] - t[i1] * r[(i2, j)]).abs();
            if dist > rad_a + rad_b {
                return false;
            }
        }
    }
    true
}

/// Closest points of segments p1 + s d1 and p2 + t d2, s, t ∈ [0, 1].
fn segment_segment(
    p1: &Vector3<f64>,
    d1: &Vector3<f64>,
    p2: &Vector3<f64>,
    d2: &Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    let r = p1 - p2;
    let (a, e, f) = (d1.dot(d1), d2.dot(d2), d2.dot(&r));
    let (s, t);
    if a <= 1e-18 && e <= 1e-18 {
        return (*p1, *p2);
    }
    if a <= 1e-18 {
        s = 0.0;
        t = (f / e).clamp(0.0, 1.0);
    } else {
        let c = d1.dot(&r);
        if e <= 1e-18 {
            t = 0.0;
            s = (-c / a).clamp(0.0, 1.0);
        } else {
            let b = d1.dot(d2);
            let denom = a * e - b * b;
            let mut s0 = if denom > 1e-18 {
                ((b * f - c * e) / denom).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let mut t0 = (b * s0 + f) / e;
            if t0 < 0.0 {
                t0 = 0.0;
                s0 = (-c / a).clamp(0.0, 1.0);
            } else if t0 > 1.0 {
                t0 = 1.0;
                s0 = ((b - c) / a).clamp(0.0, 1.0);
            }
            s = s0;
            t = t0;
        }
    }
    (p1 + d1 * s, p2 + d2 * t)
}

/// Signed distance between two placed parts; the normal points from `b` towards `a`.
fn pair_contact(a: &Placed, b: &Placed, i: usize, j: usize) -> Contact {
    let contact = |distance: f64, normal: Vector3<f64>, point: Vector3<f64>| Contact {
        part: i,
        other: Other::Part(j),
        distance,
        normal,
        point,
    };
    match (a, b) {
        (
            Placed::Swept {
                a: a1,
                b: b1,
                radius: r1,
            },
            Placed::Swept {
                a: a2,
                b: b2,
                radius: r2,
            },
        ) => {
            let (c1, c2) = segment_segment(a1, &(b1 - a1), a2, &(b2 - a2));
            let v = c1 - c2;
            let n = v.norm();
            let normal = if n > 1e-12 { v / n } else { Vector3::z() };
            contact(n - r1 - r2, normal, c2 + normal * *r2)
        }
        (Placed::Swept { a, b, radius }, Placed::Box { pose, half }) => {
            let inv = pose.inverse();
            let (la, lb) = (
                inv.transform_point(&Point3::from(*a)).coords,
                inv.transform_point(&Point3::from(*b)).coords,
            );
            let (d, n, p) = swept_box_local(&la, &lb, *radius, half);
            contact(
                d,
                pose.rotation * n,
                pose.transform_point(&Point3::from(p)).coords,
            )
        }
        (Placed::Box { .. }, Placed::Swept { .. }) => {
            let c = pair_contact(b, a, j, i);
            // Seen from `a`: flip the normal; the point moves to the box surface side of `b`.
            contact(
                c.distance,
                -c.normal,
                c.point - c.normal * c.distance.max(0.0),
            )
        }
        (Placed::Box { pose: pa, half: ha }, Placed::Box { pose: pb, half: hb }) => {
            let (d, n, p) = parry_box_box(pa, ha, pb, hb);
            contact(d, -n, p)
        }
    }
}

fn pair_within(a: &Placed, b: &Placed, margin: f64) -> bool {
    match (a, b) {
        (Placed::Box { pose: pa, half: ha }, Placed::Box { pose: pb, half: hb }) => {
            boxes_overlap(pa, &ha.add_scalar(margin), pb, hb)
        }
        (
            Placed::Swept {
                a: a1,
                b: b1,
                radius: r1,
            },
            Placed::Swept {
                a: a2,
                b: b2,
                radius: r2,
            },
        ) => {
            let (c1, c2) = segment_segment(a1, &(b1 - a1), a2, &(b2 - a2));
            let reach = r1 + r2 + margin;
            (c1 - c2).norm_squared() <= reach * reach
        }
        (Placed::Swept { a, b, radius }, Placed::Box { pose, half })
        | (Placed::Box { pose, half }, Placed::Swept { a, b, radius }) => {
            let inv = pose.inverse();
            let la = inv.transform_point(&Point3::from(*a)).coords;
            let lb = inv.transform_point(&Point3::from(*b)).coords;
            let reach = radius + margin;
            segment_box_sq(
                &la,
                &(lb - la),
                &[-half.x, -half.y, -half.z],
                &[half.x, half.y, half.z],
            )
            .0 <= reach * reach
        }
    }
}

pub(crate) fn to_parry(p: &Isometry3<f64>) -> parry3d_f64::math::Pose {
    let t = p.translation.vector;
    let q = p.rotation;
    parry3d_f64::math::Pose::from_parts(
        parry3d_f64::math::Vector::new(t.x, t.y, t.z),
        parry3d_f64::math::Rotation::from_xyzw(q.i, q.j, q.k, q.w),
    )
}

/// Box against box by parry: signed distance, the normal from `a` towards `b`, a point on `b`.
fn parry_box_box(
    pa: &Isometry3<f64>,
    ha: &Vector3<f64>,
    pb: &Isometry3<f64>,
    hb: &Vector3<f64>,
) -> (f64, Vector3<f64>, Vector3<f64>) {
    use parry3d_f64::math::Vector as V;
    use parry3d_f64::shape::Cuboid;
    let (a, b) = (
        Cuboid::new(V::new(ha.x, ha.y, ha.z)),
        Cuboid::new(V::new(hb.x, hb.y, hb.z)),
    );
    let (qa, qb) = (to_parry(pa), to_parry(pb));
    match parry3d_f64::query::contact(&qa, &a, &qb, &b, f64::MAX) {
        Ok(Some(c)) => {
            let n = Vector3::new(c.normal1.x, c.normal1.y, c.normal1.z);
            let p2 = Vector3::new(c.point2.x, c.point2.y, c.point2.z);
            (c.dist, n, p2)
        }
        _ => (0.0, Vector3::z(), pb.translation.vector),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use parry3d_f64::math::Vector as V;
    use parry3d_f64::shape::{Ball, Capsule, Cuboid};
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64Mcg;

    fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new(x, y, z)
    }

    fn unit_box() -> Aabb {
        Aabb {
            min: [-1.0, -1.0, -1.0],
            max: [1.0, 1.0, 1.0],
        }
    }

    fn robot(name: &str) -> Robot {
        Robot::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("robots")
                .join(name),
        )
        .unwrap()
    }

    #[test]
    fn robots_are_free_at_their_nominal_pose_and_rigid_pairs_are_skipped() {
        for name in ["hsr", "pr2"] {
            let r = robot(name);
            let body = Body::new(&r);
            let mut at = body.placement();
            body.place(&r, &r.nominal(), &mut at);
            let mut contacts = Vec::new();
            body.contacts(&at, &[], 0.0, &mut contacts);
            assert!(!body.collides(&at, &[], 0.0), "{name}: {contacts:?}");
            assert!(!body.self_pairs.is_empty());
            for &(i, j) in &body.self_pairs {
                let (a, b) = (body.link_of(i), body.link_of(j));
                assert_ne!(a, b);
                // The PR2's tucked left arm never moves against the torso.
                assert!(
                    !(a.starts_with("l_") && b == "torso_lift_link"
                        || b.starts_with("l_") && a == "torso_lift_link"),
                    "{a} {b}"
                );
            }
            // Standing inside a box is a collision, far from it is not.
            let wall = Aabb {
                min: [-0.1, -0.1, 0.0],
                max: [0.1, 0.1, 2.0],
            };
            assert!(body.collides(&at, &[wall], 0.0));
            let far = Aabb {
                min: [3.0, 3.0, 0.0],
                max: [4.0, 4.0, 1.0],
            };
            assert!(!body.collides(&at, &[far], 0.0));
            body.contacts(&at, &[far], 10.0, &mut contacts);
            let to_far: Vec<_> = contacts
                .iter()
                .filter(|c| c.other == Other::Obstacle(0))
                .collect();
            assert_eq!(to_far.len(), body.parts());
            assert!(to_far.iter().all(|c| c.distance > 2.0));
        }
    }

    /// The analytic check and parry's generic one agree on random whole-robot configurations
    /// among random boxes.
    #[test]
    fn whole_robot_checks_agree_with_parry() {
        let mut rng = Pcg64Mcg::seed_from_u64(5);
        for name in ["hsr", "pr2"] {
            let r = robot(name);
            let body = Body::new(&r);
            let mut at = body.placement();
            let mut hits = 0;
            for _ in 0..2000 {
                let obstacles: Vec<Aabb> = (0..6)
                    .map(|_| {
                        let c = [
                            rng.random_range(-1.0..1.0),
                            rng.random_range(-1.0..1.0),
                            rng.random_range(0.0..1.5),
                        ];
                        let h = [
                            rng.random_range(0.02..0.4),
                            rng.random_range(0.02..0.4),
                            rng.random_range(0.02..0.4),
                        ];
                        Aabb {
                            min: [c[0] - h[0], c[1] - h[1], c[2] - h[2]],
                            max: [c[0] + h[0], c[1] + h[1], c[2] + h[2]],
                        }
                    })
                    .collect();
                let q: Vec<f64> = r
                    .active_limits
                    .iter()
                    .map(|&(lo, hi)| rng.random_range(lo.max(-0.5)..=hi.min(0.5).max(lo.max(-0.5))))
                    .collect();
                body.place(&r, &q, &mut at);
                let ours = body.collides(&at, &obstacles, 0.0);
                assert_eq!(ours, body.collides_parry(&at, &obstacles), "{name} {q:?}");
                hits += usize::from(ours);
            }
            assert!(hits > 200 && hits < 1800, "{name}: {hits}");
        }
    }

    #[test]
    fn analytic_cases() {
        let b = unit_box();
        let swept = |a, bb, r| Placed::Swept {
            a,
            b: bb,
            radius: r,
        };
        let d = |p: Placed| placed_vs_box(&p, &b, 10.0, 0, 0).unwrap().distance;
        // A segment parallel to a face, 0.5 above it: distance 0.5 − r.
        assert!((d(swept(v(-3.0, 0.0, 1.5), v(3.0, 0.0, 1.5), 0.1)) - 0.4).abs() < 1e-12);
        // Passing a corner diagonally.
        let got = d(swept(v(3.0, 0.0, 2.0), v(0.0, 3.0, 2.0), 0.0));
        let want = (2.0f64 * 0.5f64.powi(2)).sqrt().hypot(1.0);
        assert!((got - want).abs() < 1e-12, "{got} {want}");
        // A sphere inside, 0.3 from the nearest face: −0.3 − r.
        assert!((d(swept(v(0.7, 0.0, 0.0), v(0.7, 0.0, 0.0), 0.05)) + 0.35).abs() < 1e-12);
        // A segment through the middle: deepest point is the centre, depth 1.
        let c = placed_vs_box(
            &swept(v(-5.0, 0.0, 0.0), v(5.0, 0.0, 0.0), 0.0),
            &b,
            1.0,
            0,
            0,
        )
        .unwrap();
        assert!((c.distance + 1.0).abs() < 1e-6, "{c:?}");
        // Capsules: parallel at distance 1, radii 0.2 + 0.3.
        let c = pair_contact(
            &swept(v(0.0, 0.0, 0.0), v(1.0, 0.0, 0.0), 0.2),
            &swept(v(0.0, 1.0, 0.0), v(1.0, 1.0, 0.0), 0.3),
            0,
            1,
        );
        assert!((c.distance - 0.5).abs() < 1e-12 && (c.normal - v(0.0, -1.0, 0.0)).norm() < 1e-12);
    }

    /// Our analytic distances against parry's on random pairs.
    #[test]
    fn agrees_with_parry_on_random_pairs() {
        let mut rng = Pcg64Mcg::seed_from_u64(11);
        let mut r = |lo: f64, hi: f64| rng.random_range(lo..hi);
        let mut separated = 0;
        for k in 0..10_000 {
            let c = v(r(-1.0, 1.0), r(-1.0, 1.0), r(-1.0, 1.0));
            let h = v(r(0.05, 0.8), r(0.05, 0.8), r(0.05, 0.8));
            let ob = Aabb {
                min: [c.x - h.x, c.y - h.y, c.z - h.z],
                max: [c.x + h.x, c.y + h.y, c.z + h.z],
            };
            let a = v(r(-2.0, 2.0), r(-2.0, 2.0), r(-2.0, 2.0));
            let dir =
                v(r(-1.0, 1.0), r(-1.0, 1.0), r(-1.0, 1.0)) * if k % 5 == 0 { 0.0 } else { 1.0 };
            let b = a + dir;
            let radius = r(0.01, 0.3);
            let ours = placed_vs_box(&Placed::Swept { a, b, radius }, &ob, 100.0, 0, 0)
                .unwrap()
                .distance;
            let cuboid = Cuboid::new(V::new(h.x, h.y, h.z));
            let box_pose = to_parry(&Isometry3::translation(c.x, c.y, c.z));
            let mid = (a + b) / 2.0;
            let (shape_pose, dist): (_, f64) = if dir.norm() == 0.0 {
                let pose = to_parry(&Isometry3::translation(mid.x, mid.y, mid.z));
                let d = parry3d_f64::query::distance(&pose, &Ball::new(radius), &box_pose, &cuboid)
                    .unwrap();
                (pose, d.distance)
            } else {
                let cap = Capsule::new(V::new(a.x, a.y, a.z), V::new(b.x, b.y, b.z), radius);
                let pose = to_parry(&Isometry3::identity());
                (
                    pose,
                    parry3d_f64::query::distance(&pose, &cap, &box_pose, &cuboid)
                        .unwrap()
                        .distance,
                )
            };
            let _ = shape_pose;
            if dist > 1e-9 {
                separated += 1;
                assert!((ours - dist).abs() < 1e-5, "{k}: ours {ours} parry {dist}");
            } else {
                assert!(ours <= 1e-9, "{k}: ours {ours} but parry says they touch");
            }
            // Segment against segment.
            let a2 = v(r(-2.0, 2.0), r(-2.0, 2.0), r(-2.0, 2.0));
            let b2 = a2 + v(r(-1.0, 1.0), r(-1.0, 1.0), r(-1.0, 1.0));
            let r2 = r(0.01, 0.3);
            let ours = pair_contact(
                &Placed::Swept { a, b, radius },
                &Placed::Swept {
                    a: a2,
                    b: b2,
                    radius: r2,
                },
                0,
                1,
            )
            .distance;
            let c1 = Capsule::new(V::new(a.x, a.y, a.z), V::new(b.x, b.y, b.z), radius);
            let c2 = Capsule::new(V::new(a2.x, a2.y, a2.z), V::new(b2.x, b2.y, b2.z), r2);
            let id = to_parry(&Isometry3::identity());
            let dist = parry3d_f64::query::distance(&id, &c1, &id, &c2)
                .unwrap()
                .distance;
            if dist > 1e-9 {
                // parry solves this pair iteratively (GJK) to about 1e-6; ours is closed-form.
                assert!(
                    (ours - dist).abs() < 1e-5,
                    "{k}: capsules ours {ours} parry {dist}"
                );
            } else {
                assert!(ours <= 1e-9);
            }
            // Oriented box against box: the separating-axis test against parry's.
            let rot = nalgebra::UnitQuaternion::from_euler_angles(
                r(-3.0, 3.0),
                r(-3.0, 3.0),
                r(-3.0, 3.0),
            );
            let pose = Isometry3::from_parts(nalgebra::Translation3::from(a), rot);
            let hb = v(r(0.05, 0.6), r(0.05, 0.6), r(0.05, 0.6));
            let ours = boxes_overlap(&pose, &hb, &Isometry3::translation(c.x, c.y, c.z), &h);
            let theirs = parry3d_f64::query::intersection_test(
                &to_parry(&pose),
                &Cuboid::new(V::new(hb.x, hb.y, hb.z)),
                &box_pose,
                &cuboid,
            )
            .unwrap()
            .intersecting;
            assert_eq!(ours, theirs, "{k}: boxes");
        }
        assert!(separated > 3000, "{separated}");
    }
}
