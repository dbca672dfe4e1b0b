//! The loss curve as an SVG picture: training loss per step (blue), validation loss per epoch
//! (orange points, the one before training at step 0).

use std::fmt::Write;

use super::TrainLog;

pub fn svg(log: &TrainLog) -> String {
    let (w, h, pad) = (720.0, 360.0, 48.0);
    let steps = log.steps.last().map_or(1, |s| s.step).max(1) as f64;
    let mut val: Vec<(f64, f64)> = Vec::new();
    if let Some(v) = log.initial_val_loss {
        val.push((0.0, v));
    }
    let per_epoch = steps / log.epochs.len().max(1) as f64;
    for e in &log.epochs {
        if let Some(v) = e.val_loss {
            val.push((e.epoch as f64 * per_epoch, v));
        }
    }
    let max = log
        .steps
        .iter()
        .map(|s| s.loss)
        .chain(val.iter().map(|v| v.1))
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-6);
    let x = |s: f64| pad + (w - 2.0 * pad) * s / steps;
    let y = |l: f64| h - pad - (h - 2.0 * pad) * (l / max).clamp(0.0, 1.0);
    let mut out = String::new();
    let _ = writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(out, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    let _ = writeln!(
        out,
        r#"<line x1="{pad}" y1="{}" x2="{}" y2="{}" stroke="black"/><line x1="{pad}" y1="{pad}" x2="{pad}" y2="{}" stroke="black"/>"#,
        h - pad,
        w - pad,
        h - pad,
        h - pad
    );
    for k in 0..=4 {
        let l = max * k as f64 / 4.0;
        let _ = writeln!(
            out,
            r#"<text x="{}" y="{}" text-anchor="end">{l:.2}</text>"#,
            pad - 4.0,
            y(l) + 4.0
        );
    }
    let _ = writeln!(
        out,
        r#"<text x="{}" y="{}" text-anchor="middle">step (of {steps})</text>"#,
        w / 2.0,
        h - 12.0
    );
    let _ = writeln!(
        out,
        r#"<text x="{pad}" y="20">loss per completion token: training (blue), validation (orange)</text>"#
    );
    let points: Vec<String> = log
        .steps
        .iter()
        .filter(|s| s.loss.is_finite())
        .map(|s| format!("{:.1},{:.1}", x(s.step as f64), y(s.loss)))
        .collect();
    let _ = writeln!(
        out,
        r##"<polyline fill="none" stroke="#1f77b4" stroke-width="1.5" points="{}"/>"##,
        points.join(" ")
    );
    for (s, l) in &val {
        let _ = writeln!(
            out,
            r##"<circle cx="{:.1}" cy="{:.1}" r="4" fill="#ff7f0e"><title>validation {l:.4}</title></circle>"##,
            x(*s),
            y(*l)
        );
    }
    out.push_str("</svg>\n");
    out
}
