//! Vision: the `Detector` trait and the simulated head camera.
//!
//! The simulated camera sees an object when it is within the camera's range, inside the field of
//! view that the head can sweep (pan over its joint limits, the lens's horizontal and vertical
//! field of view), not inside a closed drawer and not behind furniture (a ray from the lens to the
//! object's centre must not pass through any piece of furniture but the one it stands on). What it
//! reports carries seeded position noise. Faults can hide an object or lose the whole frame.
//! Recorded and live detections (later issues) come through the same trait. Must not print.

use std::collections::BTreeSet;
use std::fmt;

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64Mcg;

use crate::common::geometry::wrap_angle;
use crate::domain::world::{DrawerId, Location, ObjectId, SiteId, World};
use crate::motion::robot::Robot;

/// What the camera reports about one object it was asked to look for.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
pub struct Detection {
    pub object: ObjectId,
    /// Where it was seen: its symbolic location and the measured position (with the camera's
    /// noise); `None` when not seen.
    pub seen: Option<(Location, [f64; 3])>,
    /// Why it was not seen (for recordings and explanations; the model is only told "not seen").
    pub unseen: Option<Unseen>,
}

/// Why the camera did not see an object.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
pub enum Unseen {
    /// A lighting fault: the frame was lost.
    Dark,
    /// An injected fault hides this object.
    Hidden,
    InClosedDrawer(DrawerId),
    OutOfRange {
        distance_m: f64,
    },
    /// The head cannot turn or tilt far enough.
    OutOfView,
    /// Behind a piece of furniture.
    Occluded(SiteId),
    /// Not in this scene.
    NotHere,
    /// Not among what the robot's detector reported (a real robot does not say why).
    NotReported,
}

impl fmt::Display for Unseen {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Dark => f.write_str("the image is too dark (lighting fault)"),
            Self::Hidden => f.write_str("hidden (injected fault)"),
            Self::InClosedDrawer(d) => write!(f, "inside the closed {d}"),
            Self::OutOfRange { distance_m } => write!(f, "{distance_m:.1} m away, out of range"),
            Self::OutOfView => f.write_str("outside what the head can turn to"),
            Self::Occluded(s) => write!(f, "behind the {s}"),
            Self::NotHere => f.write_str("not in this scene"),
            Self::NotReported => f.write_str("not among what the robot's detector reported"),
        }
    }
}

/// Anything that can tell which objects are in view.
pub trait Detector {
    fn observe(&mut self, world: &World, targets: &[ObjectId]) -> Vec<Detection>;
    /// A close look for one object where the robot was told it is (the whole frame given to
    /// finding it).
    fn observe_closely(&mut self, world: &World, target: &ObjectId) -> Detection {
        self.observe(world, std::slice::from_ref(target)).remove(0)
    }
    /// Whether the camera would see a point resting on the piece `on` from where the robot
    /// stands now, whatever is there (its range, field of view and the furniture in the way):
    /// the sensor's model, for choosing where to look from. `None` when it cannot tell.
    fn could_see(&self, _world: &World, _p: [f64; 3], _on: &SiteId) -> Option<bool> {
        None
    }
    /// The faults this detector can be given, if it is a simulation.
    fn faults_mut(&mut self) -> Option<&mut Faults> {
        None
    }
}

/// Faults injected into the simulated camera.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Faults {
    /// Objects the camera will not report.
    pub hidden: BTreeSet<ObjectId>,
    /// Bad lighting: the whole frame is lost.
    pub lighting: bool,
}

impl Faults {
    /// Applies a fault command: `hide OBJECT`, `show OBJECT`, `lighting [on|off]`, `clear`.
    /// Returns what now holds, in words, or why the command was not understood.
    pub fn apply(&mut self, command: &str, world: &World) -> Result<String, String> {
        let words: Vec<&str> = command.split_whitespace().collect();
        let object = |rest: &[&str]| world.object_named(&rest.join(" "), "hide apple");
        match words.as_slice() {
            ["hide", rest @ ..] => {
                let o = object(rest)?;
                self.hidden.insert(o.clone());
                Ok(format!("the camera will not report the {o}"))
            }
            ["show" | "unhide", rest @ ..] => {
                let o = object(rest)?;
                if self.hidden.remove(&o) {
                    Ok(format!("the camera reports the {o} again"))
                } else {
                    Err(format!("the {o} was not hidden"))
                }
            }
            ["lighting"] | ["lighting", "on"] | ["dark"] => {
                self.lighting = true;
                Ok("bad lighting: every frame is lost until \"lighting off\"".into())
            }
            ["lighting", "off"] => {
                self.lighting = false;
                Ok("lighting is normal again".into())
            }
            ["clear"] | ["none"] => {
                *self = Faults::default();
                Ok("no faults".into())
            }
            _ => Err(format!(
                "unknown fault \"{command}\"; try: hide OBJECT, show OBJECT, lighting [on|off], clear"
            )),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.hidden.is_empty() && !self.lighting
    }
}

impl fmt::Display for Faults {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.is_empty() {
            return f.write_str("none");
        }
        let mut parts = Vec::new();
        if self.lighting {
            parts.push("bad lighting".to_string());
        }
        for o in &self.hidden {
            parts.push(format!("{o} hidden"));
        }
        f.write_str(&parts.join(", "))
    }
}

/// Standard deviation of the simulated camera's position error, per axis.
pub const POSITION_NOISE_M: f64 = 0.01;

/// The simulated head camera of a robot.
#[derive(Debug, Clone)]
pub struct SimCamera {
    camera_link: usize,
    pan_limits: (f64, f64),
    tilt_limits: (f64, f64),
    half_hfov: f64,
    half_vfov: f64,
    range_m: f64,
    q_nominal: Vec<f64>,
    base_joints: [usize; 3],
    robot: Robot,
    rng: Pcg64Mcg,
    noise: Normal<f64>,
    pub faults: Faults,
}

impl SimCamera {
    /// A camera on `robot` whose position noise is drawn from `seed`.
    pub fn new(robot: &Robot, seed: u64) -> SimCamera {
        let cm = &robot.config.camera_model;
        let pan = robot
            .joint_index(&cm.pan_joint)
            .map(|i| robot.active_limits[i])
            .unwrap_or((0.0, 0.0));
        let tilt = robot
            .active_names
            .iter()
            .position(|n| n.contains("head_tilt"))
            .map(|i| robot.active_limits[i])
            .unwrap_or((0.0, 0.0));
        let b = &robot.config.base_joints;
        SimCamera {
            camera_link: robot.link_index(&robot.config.camera).unwrap_or(0),
            pan_limits: pan,
            tilt_limits: tilt,
            half_hfov: cm.horizontal_fov_deg.to_radians() / 2.0,
            half_vfov: cm.vertical_fov_deg.to_radians() / 2.0,
            range_m: cm.range_m,
            q_nominal: robot.nominal(),
            base_joints: [0, 1, 2].map(|k| robot.joint_index(&b[k]).unwrap_or(k)),
            robot: robot.clone(),
            rng: Pcg64Mcg::seed_from_u64(seed),
            noise: Normal::new(0.0, POSITION_NOISE_M).expect("a positive standard deviation"),
            faults: Faults::default(),
        }
    }

    /// Its noise drawn from `seed` again, from the start (as `new` with `seed`).
    pub fn reseed(&mut self, seed: u64) {
        self.rng = Pcg64Mcg::seed_from_u64(seed);
    }

    /// Where the lens is with the robot standing at its current base pose.
    pub fn lens(&self, world: &World) -> [f64; 3] {
        let mut q = self.q_nominal.clone();
        let base = world.robot.base;
        q[self.base_joints[0]] = base.x_m;
        q[self.base_joints[1]] = base.y_m;
        q[self.base_joints[2]] = base.yaw_rad;
        let cam = self.robot.forward_kinematics(&q)[self.camera_link]
            .translation
            .vector;
        [cam.x, cam.y, cam.z]
    }

    /// Whether the camera could see a point from the robot's current base pose (range, the cone
    /// the head can sweep, furniture in the way except `resting_on`).
    pub fn sight(
        &self,
        world: &World,
        p: [f64; 3],
        resting_on: Option<&SiteId>,
    ) -> Result<(), Unseen> {
        self.sight_from(self.lens(world), world, p, resting_on)
    }

    /// `sight` with the lens position already known (it depends only on the base pose).
    fn sight_from(
        &self,
        cam: [f64; 3],
        world: &World,
        p: [f64; 3],
        resting_on: Option<&SiteId>,
    ) -> Result<(), Unseen> {
        let base = world.robot.base;
        let d = [p[0] - cam[0], p[1] - cam[1], p[2] - cam[2]];
        let horizontal = d[0].hypot(d[1]);
        let distance = (horizontal * horizontal + d[2] * d[2]).sqrt();
        if distance > self.range_m {
            return Err(Unseen::OutOfRange {
                distance_m: distance,
            });
        }
        // Bearing relative to the base heading must be coverable by pan ± half the field of view.
        let bearing = wrap_angle(d[1].atan2(d[0]) - base.yaw_rad);
        let (lo, hi) = (
            self.pan_limits.0 - self.half_hfov,
            self.pan_limits.1 + self.half_hfov,
        );
        let pan_ok = [
            bearing,
            bearing + std::f64::consts::TAU,
            bearing - std::f64::consts::TAU,
        ]
        .iter()
        .any(|b| *b >= lo && *b <= hi);
        // Elevation: the tilt axis is -y, so a positive tilt looks up.
        let elevation = d[2].atan2(horizontal);
        let tilt_ok = elevation >= self.tilt_limits.0 - self.half_vfov
            && elevation <= self.tilt_limits.1 + self.half_vfov;
        if !(pan_ok && tilt_ok) {
            return Err(Unseen::OutOfView);
        }
        // The nearest piece of furniture the line of sight passes through.
        let blocker = world
            .furniture
            .iter()
            .filter(|f| Some(&f.id) != resting_on)
            .filter_map(|f| f.aabb().segment_entry(cam, p).map(|t| (t, f)))
            .min_by(|a, b| a.0.total_cmp(&b.0));
        match blocker {
            Some((_, f)) => Err(Unseen::Occluded(f.id.clone())),
            None => Ok(()),
        }
    }

    /// `sight` as a yes/no.
    pub fn can_see(&self, world: &World, p: [f64; 3]) -> bool {
        self.sight(world, p, None).is_ok()
    }

    /// Looks for `id`; `closely`, at one object where it is said to be, a `hide` fault does not
    /// hide it (it models a detector missing it among everything in a wide view).
    fn look_for(
        &mut self,
        cam: [f64; 3],
        world: &World,
        id: &ObjectId,
        closely: bool,
    ) -> Result<(Location, [f64; 3]), Unseen> {
        let o = world.object(id).ok_or(Unseen::NotHere)?;
        if self.faults.lighting {
            return Err(Unseen::Dark);
        }
        if !closely && self.faults.hidden.contains(id) {
            return Err(Unseen::Hidden);
        }
        let loc = world.location_of(o);
        if loc != Location::Held {
            if let Location::In(d) = &loc
                && !world.drawer(d).is_some_and(|d| d.is_open())
            {
                return Err(Unseen::InClosedDrawer(d.clone()));
            }
            let centre = [
                o.position[0],
                o.position[1],
                o.position[2] + o.size_m[2] / 2.0,
            ];
            let resting_on = world.furniture_holding(o).map(|f| f.id.clone());
            self.sight_from(cam, world, centre, resting_on.as_ref())?;
        }
        let mut p = o.position;
        for v in p.iter_mut() {
            *v += self.noise.sample(&mut self.rng);
        }
        Ok((loc, p))
    }
}

fn detection(id: &ObjectId, result: Result<(Location, [f64; 3]), Unseen>) -> Detection {
    Detection {
        object: id.clone(),
        unseen: result.as_ref().err().cloned(),
        seen: result.ok(),
    }
}

impl Detector for SimCamera {
    fn could_see(&self, world: &World, p: [f64; 3], on: &SiteId) -> Option<bool> {
        Some(self.sight(world, p, Some(on)).is_ok())
    }

    fn observe(&mut self, world: &World, targets: &[ObjectId]) -> Vec<Detection> {
        // One forward-kinematics pass per frame, not per object.
        let cam = self.lens(world);
        targets
            .iter()
            .map(|id| {
                let result = self.look_for(cam, world, id, false);
                detection(id, result)
            })
            .collect()
    }

    fn observe_closely(&mut self, world: &World, target: &ObjectId) -> Detection {
        let result = self.look_for(self.lens(world), world, target, true);
        detection(target, result)
    }

    fn faults_mut(&mut self) -> Option<&mut Faults> {
        Some(&mut self.faults)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> (World, SimCamera) {
        (
            crate::testing::home().0,
            SimCamera::new(&crate::testing::hsr(), 7),
        )
    }

    fn seen(cam: &mut SimCamera, world: &World, name: &str) -> bool {
        cam.observe(world, &[ObjectId::new(name)])[0].seen.is_some()
    }

    #[test]
    fn sees_the_home_but_not_inside_closed_drawers() {
        let (mut world, mut cam) = setup();
        assert!(seen(&mut cam, &world, "apple"));
        assert!(seen(&mut cam, &world, "remote control"));
        assert!(!seen(&mut cam, &world, "chocolate bar"));
        assert!(!seen(&mut cam, &world, "pineapple"));
        world.drawers[0].opening_m = world.drawers[0].travel_m;
        let d = world.drawers[0].id.clone();
        for o in world.objects.iter_mut() {
            if o.id.as_str() == "chocolate bar" {
                o.position[1] += 0.35;
            }
        }
        assert_eq!(
            world.location_of(world.object(&ObjectId::new("chocolate bar")).unwrap()),
            Location::In(d)
        );
        assert!(seen(&mut cam, &world, "chocolate bar"));
    }

    #[test]
    fn range_and_view_cone() {
        let (mut world, cam) = setup();
        world.robot.base = crate::common::geometry::Pose2::new(0.0, 0.0, 0.0);
        assert!(cam.can_see(&world, [3.0, 0.0, 0.7]));
        assert!(!cam.can_see(&world, [9.0, 0.0, 0.7]), "beyond range");
        // The head sweeps all round (pan -3.84..1.75 rad plus half the lens's field of view) ...
        assert!(cam.can_see(&world, [-3.0, 0.1, 0.7]), "behind");
        // ... but tilts up at most 0.52 rad plus half the vertical field of view.
        assert!(!cam.can_see(&world, [0.5, 0.0, 4.0]), "straight above");
    }

    #[test]
    fn furniture_blocks_the_line_of_sight() {
        let (mut world, mut cam) = setup();
        // The tall kitchen shelf stands between the robot and the point.
        world.robot.base = crate::common::geometry::Pose2::new(-1.0, 1.0, 0.0);
        let shelf = SiteId::new("kitchen shelf");
        assert_eq!(
            cam.sight(&world, [1.0, 1.0, 0.8], None),
            Err(Unseen::Occluded(shelf.clone()))
        );
        // What stands on a piece of furniture is not hidden by it.
        assert_eq!(cam.sight(&world, [1.0, 1.0, 0.8], Some(&shelf)), Ok(()));
        // An object on the far side of the kitchen table, seen from low behind the shelf.
        world.robot.base = crate::common::geometry::Pose2::new(0.2, -0.5, 1.2);
        let d = cam.observe(&world, &[ObjectId::new("apple")]).remove(0);
        assert!(d.seen.is_some(), "{:?}", d.unseen);
        world.robot.base =
            crate::common::geometry::Pose2::new(-0.6, 0.6, std::f64::consts::FRAC_PI_4);
        let d = cam.observe(&world, &[ObjectId::new("apple")]).remove(0);
        assert_eq!(d.unseen, Some(Unseen::Occluded(shelf)), "{d:?}");
    }

    #[test]
    fn positions_carry_seeded_noise() {
        let (world, _) = setup();
        let robot = crate::testing::hsr();
        let apple = ObjectId::new("apple");
        let truth = world.object(&apple).unwrap().position;
        let measure = |seed| {
            let mut cam = SimCamera::new(&robot, seed);
            (0..50)
                .map(|_| {
                    cam.observe(&world, std::slice::from_ref(&apple))[0]
                        .seen
                        .clone()
                        .unwrap()
                        .1
                })
                .collect::<Vec<_>>()
        };
        let a = measure(3);
        assert_eq!(a, measure(3), "the same seed measures the same");
        assert_ne!(a, measure(4));
        let mut sq = 0.0;
        for p in &a {
            for i in 0..3 {
                assert!((p[i] - truth[i]).abs() < 6.0 * POSITION_NOISE_M);
                sq += (p[i] - truth[i]).powi(2);
            }
        }
        let rms = (sq / (3.0 * a.len() as f64)).sqrt();
        assert!(
            rms > 0.5 * POSITION_NOISE_M && rms < 1.5 * POSITION_NOISE_M,
            "{rms}"
        );
    }

    #[test]
    fn fault_commands() {
        let (world, _) = setup();
        let mut f = Faults::default();
        assert_eq!(f.to_string(), "none");
        f.apply("hide the Apple", &world).unwrap();
        f.apply("lighting", &world).unwrap();
        assert_eq!(f.to_string(), "bad lighting, apple hidden");
        assert!(
            f.apply("hide unicorn", &world)
                .unwrap_err()
                .contains("no \"unicorn\"")
        );
        assert!(f.apply("hide", &world).is_err());
        assert!(f.apply("show banana", &world).is_err());
        assert!(
            f.apply("explode", &world)
                .unwrap_err()
                .contains("unknown fault")
        );
        f.apply("show apple", &world).unwrap();
        f.apply("lighting off", &world).unwrap();
        assert!(f.is_empty());
        f.apply("hide apple", &world).unwrap();
        f.apply("clear", &world).unwrap();
        assert!(f.is_empty());
    }

    #[test]
    fn faults_hide_objects() {
        let (world, mut cam) = setup();
        cam.faults.hidden.insert(ObjectId::new("apple"));
        assert!(!seen(&mut cam, &world, "apple"));
        assert!(seen(&mut cam, &world, "banana"));
        cam.faults.lighting = true;
        assert!(!seen(&mut cam, &world, "banana"));
        let d = cam.observe(&world, &[ObjectId::new("banana"), ObjectId::new("unicorn")]);
        assert_eq!(d[0].unseen, Some(Unseen::Dark));
        assert_eq!(d[1].unseen, Some(Unseen::NotHere));
    }
}
