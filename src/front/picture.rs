//! Pictures: the scene from above with the reachability graph, a queried path and the base's
//! trajectory along it, as SVG — the R-LGP paper's Fig. 7 for our scenes.
//!
//! Furniture is drawn as grey boxes (darker is taller), objects as small squares, places as
//! circles; graph nodes are the end-effector positions, coloured by height (blue low, red high),
//! edges thin lines between them; a path is the end effector's trace in orange and the base's in
//! green, with the base footprint at its start and end.

use std::fmt::Write;

use crate::domain::world::World;
use crate::motion::graph::{Graph, PathPlan};
use crate::motion::kin::Chain;

const PX_PER_M: f64 = 100.0;
const PAD_PX: f64 = 30.0;

struct Frame {
    min: [f64; 2],
    height_m: f64,
}

impl Frame {
    fn x(&self, x: f64) -> f64 {
        PAD_PX + (x - self.min[0]) * PX_PER_M
    }
    fn y(&self, y: f64) -> f64 {
        PAD_PX + (self.height_m - (y - self.min[1])) * PX_PER_M
    }
}

/// Blue → red over 0 … 1.5 m.
fn height_colour(z: f64) -> String {
    let t = (z / 1.5).clamp(0.0, 1.0);
    let r = (40.0 + 215.0 * t) as u8;
    let b = (255.0 - 215.0 * t) as u8;
    format!("rgb({r},60,{b})")
}

/// The scene, the graph and (optionally) one path, as an SVG document.
pub fn render(world: &World, graph: &Graph, path: Option<&PathPlan>, title: &str) -> String {
    let ws = graph.workspace();
    let frame = Frame {
        min: [ws.min[0], ws.min[1]],
        height_m: ws.max[1] - ws.min[1],
    };
    let w = (ws.max[0] - ws.min[0]) * PX_PER_M + 2.0 * PAD_PX;
    let h = frame.height_m * PX_PER_M + 2.0 * PAD_PX + 24.0;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}" font-family="sans-serif" font-size="11">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{PAD_PX}" y="{:.0}" font-size="13">{}</text>"#,
        h - 8.0,
        escape(title)
    );
    for room in &world.rooms {
        let _ = writeln!(
            s,
            r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="#fafafa" stroke="#999" stroke-dasharray="4 3"/><text x="{:.1}" y="{:.1}" fill="#777">{}</text>"##,
            frame.x(room.min[0]),
            frame.y(room.max[1]),
            (room.max[0] - room.min[0]) * PX_PER_M,
            (room.max[1] - room.min[1]) * PX_PER_M,
            frame.x(room.min[0]) + 4.0,
            frame.y(room.max[1]) + 13.0,
            escape(&room.name)
        );
    }
    for f in &world.furniture {
        let b = f.aabb();
        let shade = (210.0 - 60.0 * (b.max[2] / 2.0).min(1.0)) as u8;
        let _ = writeln!(
            s,
            r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="rgb({shade},{shade},{shade})" stroke="#555"/><text x="{:.1}" y="{:.1}" fill="#222">{} ({:.2} m)</text>"##,
            frame.x(b.min[0]),
            frame.y(b.max[1]),
            (b.max[0] - b.min[0]) * PX_PER_M,
            (b.max[1] - b.min[1]) * PX_PER_M,
            frame.x(b.min[0]) + 2.0,
            frame.y(b.min[1]) - 3.0,
            escape(f.id.as_str()),
            b.max[2]
        );
    }
    for (name, b) in world.movable_obstacles() {
        let _ = writeln!(
            s,
            r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="#c9a227" stroke="#7a5f00"><title>{}</title></rect>"##,
            frame.x(b.min[0]),
            frame.y(b.max[1]),
            ((b.max[0] - b.min[0]) * PX_PER_M).max(2.0),
            ((b.max[1] - b.min[1]) * PX_PER_M).max(2.0),
            escape(&name)
        );
    }
    for p in &world.places {
        let _ = writeln!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="6" fill="none" stroke="#2a7"/><text x="{:.1}" y="{:.1}" fill="#2a7">{}</text>"##,
            frame.x(p.pose.x_m),
            frame.y(p.pose.y_m),
            frame.x(p.pose.x_m) + 8.0,
            frame.y(p.pose.y_m) + 4.0,
            escape(p.id.as_str())
        );
    }
    // Edges, then nodes on top.
    let _ = writeln!(s, r##"<g stroke="#9ab" stroke-width="0.5" opacity="0.6">"##);
    for (i, adj) in graph.edges.iter().enumerate() {
        for &(j, _) in adj {
            if j > i {
                let (a, b) = (graph.nodes[i].x, graph.nodes[j].x);
                let _ = writeln!(
                    s,
                    r#"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}"/>"#,
                    frame.x(a[0]),
                    frame.y(a[1]),
                    frame.x(b[0]),
                    frame.y(b[1])
                );
            }
        }
    }
    let _ = writeln!(s, "</g>");
    for n in &graph.nodes {
        let _ = writeln!(
            s,
            r#"<circle cx="{:.1}" cy="{:.1}" r="2.5" fill="{}"><title>z {:.2} m, posture cost {:.2}</title></circle>"#,
            frame.x(n.x[0]),
            frame.y(n.x[1]),
            height_colour(n.x[2]),
            n.x[2],
            n.cost
        );
    }
    if let Some(plan) = path {
        let chain: &Chain = graph.chain();
        let mut scratch = chain.scratch();
        let tip: Vec<[f64; 2]> = plan
            .waypoints
            .iter()
            .map(|q| {
                let t = chain.fk(q, &mut scratch).translation.vector;
                [t.x, t.y]
            })
            .collect();
        let base: Vec<[f64; 2]> = plan.waypoints.iter().map(|q| [q[0], q[1]]).collect();
        for (pts, colour, label) in [(&base, "#1a9850", "base"), (&tip, "#f46d43", "hand")] {
            let d: Vec<String> = pts
                .iter()
                .map(|p| format!("{:.1},{:.1}", frame.x(p[0]), frame.y(p[1])))
                .collect();
            let _ = writeln!(
                s,
                r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="2.5"><title>{label}</title></polyline>"#,
                d.join(" ")
            );
        }
        let radius = graph.robot().config.base_radius_m * PX_PER_M;
        for q in [plan.waypoints.first(), plan.waypoints.last()]
            .into_iter()
            .flatten()
        {
            let _ = writeln!(
                s,
                r##"<circle cx="{:.1}" cy="{:.1}" r="{radius:.1}" fill="none" stroke="#1a9850" stroke-dasharray="3 2"/>"##,
                frame.x(q[0]),
                frame.y(q[1])
            );
        }
    }
    let _ = writeln!(s, "</svg>");
    s
}

fn escape(t: &str) -> String {
    t.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::feasibility::MotionPlanner;
    use crate::domain::world::ObjectId;

    #[test]
    fn draws_the_scene_graph_and_a_path() {
        let (world, _) = crate::testing::home();
        let robot = crate::testing::hsr();
        let mut planner = MotionPlanner::new(&robot, &world, None);
        let reached = planner.reach(&world, &ObjectId::new("apple")).unwrap();
        let svg = render(&world, planner.graph(), Some(&reached.path), "apple <&>");
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(svg.matches("<circle").count() >= planner.graph().nodes.len());
        assert!(svg.contains("kitchen table (0.72 m)") && svg.contains("apple &lt;&amp;&gt;"));
        // Well-formed enough for an XML reader: every element opened is closed.
        assert_eq!(svg.matches("<g ").count(), svg.matches("</g>").count());
    }
}
