//! Geometry: planar poses, boxes and the 3-D transforms the rest of the crate shares.
//!
//! Owns units and frames: metres and radians everywhere, f64, names carry frames
//! (`base_in_world`). Must not know about robots, scenes or skills.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// A planar pose of the mobile base in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pose2 {
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
}

impl Pose2 {
    pub fn new(x_m: f64, y_m: f64, yaw_rad: f64) -> Self {
        Self { x_m, y_m, yaw_rad }
    }

    pub fn xy(&self) -> [f64; 2] {
        [self.x_m, self.y_m]
    }

    /// The 3-D transform world_from_base of this planar pose.
    pub fn to_isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.x_m, self.y_m, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_rad),
        )
    }
}

/// An axis-aligned box, `min` and `max` corners in the world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Aabb {
    pub fn contains(&self, p: [f64; 3], tol_m: f64) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] - tol_m && p[i] <= self.max[i] + tol_m)
    }

    pub fn contains_xy(&self, p: [f64; 2], tol_m: f64) -> bool {
        (0..2).all(|i| p[i] >= self.min[i] - tol_m && p[i] <= self.max[i] + tol_m)
    }

    /// Where the segment a→b first enters the box, as a fraction of its length in (0, 1), if it
    /// passes through the interior (slab method). Touching a face or an end inside does not count.
    pub fn segment_entry(&self, a: [f64; 3], b: [f64; 3]) -> Option<f64> {
        let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
        for i in 0..3 {
            let d = b[i] - a[i];
            if d.abs() < 1e-12 {
                if a[i] <= self.min[i] || a[i] >= self.max[i] {
                    return None;
                }
                continue;
            }
            let (mut lo, mut hi) = ((self.min[i] - a[i]) / d, (self.max[i] - a[i]) / d);
            if lo > hi {
                std::mem::swap(&mut lo, &mut hi);
            }
            t0 = t0.max(lo);
            t1 = t1.min(hi);
            if t0 >= t1 {
                return None;
            }
        }
        (t1 - t0 > 1e-9 && t0 < 1.0).then_some(t0)
    }

    /// Horizontal distance from a point to the box footprint (0 inside).
    pub fn distance_xy(&self, p: [f64; 2]) -> f64 {
        let dx = (self.min[0] - p[0]).max(p[0] - self.max[0]).max(0.0);
        let dy = (self.min[1] - p[1]).max(p[1] - self.max[1]).max(0.0);
        dx.hypot(dy)
    }
}

/// Euclidean distance between two planar points.
pub fn dist_xy(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a_rad: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut a = a_rad % two_pi;
    if a <= -std::f64::consts::PI {
        a += two_pi;
    } else if a > std::f64::consts::PI {
        a -= two_pi;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_stays_in_range() {
        for (input, expected) in [
            (0.0, 0.0),
            (4.0, 4.0 - std::f64::consts::TAU),
            (-4.0, -4.0 + std::f64::consts::TAU),
        ] {
            assert!((wrap_angle(input) - expected).abs() < 1e-12, "{input}");
        }
    }

    #[test]
    fn segments_through_boxes() {
        let b = Aabb {
            min: [0.0, 0.0, 0.0],
            max: [1.0, 1.0, 1.0],
        };
        let t = b.segment_entry([-1.0, 0.5, 0.5], [2.0, 0.5, 0.5]).unwrap();
        assert!((t - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(
            b.segment_entry([-1.0, 0.5, 1.5], [2.0, 0.5, 1.5]),
            None,
            "above"
        );
        assert_eq!(
            b.segment_entry([-1.0, 0.5, 1.0], [2.0, 0.5, 1.0]),
            None,
            "along the top face"
        );
        assert_eq!(
            b.segment_entry([-1.0, 0.5, 0.5], [-0.1, 0.5, 0.5]),
            None,
            "stops short"
        );
        assert_eq!(
            b.segment_entry([0.5, 0.5, 0.5], [3.0, 3.0, 3.0]),
            Some(0.0),
            "starts inside"
        );
        assert_eq!(
            b.segment_entry([0.5, 0.5, 2.0], [0.5, 0.5, 1.0]),
            None,
            "ends on the top"
        );
    }

    #[test]
    fn box_distance_is_zero_inside_and_euclidean_outside() {
        let b = Aabb {
            min: [0.0, 0.0, 0.0],
            max: [1.0, 1.0, 1.0],
        };
        assert_eq!(b.distance_xy([0.5, 0.5]), 0.0);
        assert!((b.distance_xy([2.0, 2.0]) - 2f64.sqrt()).abs() < 1e-12);
        assert!((b.distance_xy([0.5, -0.3]) - 0.3).abs() < 1e-12);
    }
}
