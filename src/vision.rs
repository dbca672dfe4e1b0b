//! Vision: the `Detector` trait and the simulated head camera.
//!
//! The simulated camera sees an object when it is within the camera's range, inside the field of
//! view that the head can sweep (pan over its joint limits, the lens's horizontal and vertical
//! field of view), and not inside a closed drawer. Faults can hide an object or lose the whole
//! frame. Recorded and live detections (later issues) come through the same trait. Must not print.

use std::collections::BTreeSet;

use crate::geometry::wrap_angle;
use crate::robot::Robot;
use crate::world::{Location, ObjectId, World};

/// What the camera reports about one object it was asked to look for.
#[derive(Debug, Clone, PartialEq)]
pub struct Detection {
    pub object: ObjectId,
    /// Where it was seen: its symbolic location and position; `None` when not seen.
    pub seen: Option<(Location, [f64; 3])>,
}

/// Anything that can tell which objects are in view.
pub trait Detector {
    fn observe(&mut self, world: &World, targets: &[ObjectId]) -> Vec<Detection>;
}

/// Faults injected into the simulated camera.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Faults {
    /// Objects the camera will not report.
    pub hidden: BTreeSet<ObjectId>,
    /// Bad lighting: the whole frame is lost.
    pub lighting: bool,
}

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
    pub faults: Faults,
}

impl SimCamera {
    pub fn new(robot: &Robot) -> SimCamera {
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
            faults: Faults::default(),
        }
    }

    /// Whether the camera could see a point from the robot's current base pose.
    pub fn can_see(&self, world: &World, p: [f64; 3]) -> bool {
        let mut q = self.q_nominal.clone();
        let base = world.robot.base;
        q[self.base_joints[0]] = base.x_m;
        q[self.base_joints[1]] = base.y_m;
        q[self.base_joints[2]] = base.yaw_rad;
        let cam = self.robot.forward_kinematics(&q)[self.camera_link]
            .translation
            .vector;
        let d = [p[0] - cam.x, p[1] - cam.y, p[2] - cam.z];
        let horizontal = d[0].hypot(d[1]);
        if (horizontal * horizontal + d[2] * d[2]).sqrt() > self.range_m {
            return false;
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
        pan_ok && tilt_ok
    }
}

impl Detector for SimCamera {
    fn observe(&mut self, world: &World, targets: &[ObjectId]) -> Vec<Detection> {
        targets
            .iter()
            .map(|id| {
                let seen = world.object(id).and_then(|o| {
                    if self.faults.lighting || self.faults.hidden.contains(id) {
                        return None;
                    }
                    let loc = world.location_of(o);
                    if let Location::In(d) = &loc
                        && !world.drawer(d).is_some_and(|d| d.is_open())
                    {
                        return None;
                    }
                    let centre = [
                        o.position[0],
                        o.position[1],
                        o.position[2] + o.size_m[2] / 2.0,
                    ];
                    (loc == Location::Held || self.can_see(world, centre))
                        .then_some((loc, o.position))
                });
                Detection {
                    object: id.clone(),
                    seen,
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> (World, SimCamera) {
        (
            crate::testing::home().0,
            SimCamera::new(&crate::testing::hsr()),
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
        world.robot.base = crate::geometry::Pose2::new(0.0, 0.0, 0.0);
        assert!(cam.can_see(&world, [3.0, 0.0, 0.7]));
        assert!(!cam.can_see(&world, [9.0, 0.0, 0.7]), "beyond range");
        // The head sweeps all round (pan -3.84..1.75 rad plus half the lens's field of view) ...
        assert!(cam.can_see(&world, [-3.0, 0.1, 0.7]), "behind");
        // ... but tilts up at most 0.52 rad plus half the vertical field of view.
        assert!(!cam.can_see(&world, [0.5, 0.0, 4.0]), "straight above");
    }

    #[test]
    fn faults_hide_objects() {
        let (world, mut cam) = setup();
        cam.faults.hidden.insert(ObjectId::new("apple"));
        assert!(!seen(&mut cam, &world, "apple"));
        assert!(seen(&mut cam, &world, "banana"));
        cam.faults.lighting = true;
        assert!(!seen(&mut cam, &world, "banana"));
    }
}
