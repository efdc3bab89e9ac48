//! The layer-wise Action Entropy plot (the paper's Figure 1) as a hand-written SVG: one
//! curve per forward, the γ line, and the layers whose entropy exceeds γ (they trigger an
//! injection into the next layer) marked.

use std::fmt::Write;

const W: f64 = 760.0;
const H: f64 = 420.0;
const LEFT: f64 = 60.0;
const RIGHT: f64 = 20.0;
const TOP: f64 = 40.0;
const BOTTOM: f64 = 50.0;
/// Colour-blind-safe palette (Okabe–Ito), cycled over series.
const PALETTE: [&str; 7] = ["#0072B2", "#009E73", "#E69F00", "#56B4E9", "#CC79A7", "#D55E00", "#999999"];
const TRIGGER_COLOR: &str = "#D62728";

/// What to draw.
pub struct Plot<'a> {
    pub title: &'a str,
    pub num_layers: usize,
    pub gamma: f32,
    /// Layers that may decide (`[start, end]`); points outside never trigger.
    pub window: (usize, usize),
    pub series: &'a [uaor::Trace],
}

impl Plot<'_> {
    fn x(&self, layer: usize) -> f64 {
        let span = self.num_layers.saturating_sub(1).max(1) as f64;
        LEFT + (W - LEFT - RIGHT) * layer as f64 / span
    }

    fn y(&self, u: f32) -> f64 {
        TOP + (H - TOP - BOTTOM) * (1.0 - u.clamp(0.0, 1.0) as f64)
    }

    fn triggers(&self, layer: usize, u: f32) -> bool {
        u > self.gamma && layer >= self.window.0 && layer <= self.window.1 && layer + 1 < self.num_layers
    }

    /// Points drawn and how many trigger.
    pub fn counts(&self) -> (usize, usize) {
        let points = self.series.iter().flat_map(|t| &t.layers).filter_map(|l| Some((l.layer, l.entropy?)));
        points.fold((0, 0), |(n, t), (l, u)| (n + 1, t + usize::from(self.triggers(l, u))))
    }

    pub fn svg(&self) -> String {
        let mut s = String::new();
        let _ =
            writeln!(s, r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">"#);
        let _ = writeln!(s, r##"<rect width="{W}" height="{H}" fill="#ffffff"/>"##);
        let _ = writeln!(s, r#"<text x="{}" y="22" font-size="15" text-anchor="middle">{}</text>"#, W / 2.0, escape(self.title));
        self.axes(&mut s);
        for (i, t) in self.series.iter().enumerate() {
            self.curve(&mut s, i, t);
        }
        self.gamma_line(&mut s);
        self.legend(&mut s);
        s.push_str("</svg>\n");
        s
    }

    fn axes(&self, s: &mut String) {
        let (x0, x1, y0, y1) = (LEFT, W - RIGHT, self.y(0.0), self.y(1.0));
        let _ = writeln!(
            s,
            r##"<g class="axes" stroke="#333333" fill="none"><line x1="{x0}" y1="{y0}" x2="{x1}" y2="{y0}"/><line x1="{x0}" y1="{y0}" x2="{x0}" y2="{y1}"/></g>"##
        );
        for i in 0..=5 {
            let u = i as f32 / 5.0;
            let y = self.y(u);
            let _ = writeln!(
                s,
                r##"<line class="grid" x1="{x0}" y1="{y}" x2="{x1}" y2="{y}" stroke="#e5e5e5"/><text x="{}" y="{}" text-anchor="end">{u:.1}</text>"##,
                x0 - 6.0,
                y + 4.0
            );
        }
        // At most ~16 labels so deep stacks stay legible.
        let step = self.num_layers.div_ceil(16).max(1);
        for l in (0..self.num_layers).step_by(step) {
            let x = self.x(l);
            let _ = writeln!(s, r#"<text x="{x}" y="{}" text-anchor="middle">{l}</text>"#, y0 + 16.0);
        }
        let _ = writeln!(s, r#"<text x="{}" y="{}" text-anchor="middle">decoder layer</text>"#, (x0 + x1) / 2.0, H - 10.0);
        let _ = writeln!(s, r#"<text transform="translate(16 {}) rotate(-90)" text-anchor="middle">Action Entropy (normalized top-K)</text>"#, (y0 + y1) / 2.0);
    }

    fn curve(&self, s: &mut String, i: usize, t: &uaor::Trace) {
        let color = PALETTE[i % PALETTE.len()];
        let pts: Vec<(usize, f32)> = t.layers.iter().filter_map(|l| Some((l.layer, l.entropy?))).collect();
        let path: Vec<String> = pts.iter().map(|(l, u)| format!("{:.1},{:.1}", self.x(*l), self.y(*u))).collect();
        let _ = writeln!(
            s,
            r#"<g class="series" data-series="{i}"><polyline points="{}" fill="none" stroke="{color}" stroke-width="1.5" stroke-opacity="0.8"/>"#,
            path.join(" ")
        );
        for (l, u) in pts {
            let (x, y) = (self.x(l), self.y(u));
            if self.triggers(l, u) {
                let _ = writeln!(
                    s,
                    r#"<circle class="point triggered" data-layer="{l}" data-entropy="{u}" cx="{x:.1}" cy="{y:.1}" r="4.5" fill="{TRIGGER_COLOR}" stroke="{TRIGGER_COLOR}"/>"#
                );
            } else {
                let _ = writeln!(
                    s,
                    r##"<circle class="point" data-layer="{l}" data-entropy="{u}" cx="{x:.1}" cy="{y:.1}" r="3" fill="#ffffff" stroke="{color}"/>"##
                );
            }
        }
        s.push_str("</g>\n");
    }

    fn gamma_line(&self, s: &mut String) {
        let y = self.y(self.gamma);
        let _ = writeln!(
            s,
            r##"<line class="gamma" data-gamma="{}" x1="{LEFT}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="{TRIGGER_COLOR}" stroke-dasharray="6 4" stroke-width="1.5"/>"##,
            self.gamma,
            W - RIGHT
        );
        let _ = writeln!(s, r#"<text x="{}" y="{:.1}" text-anchor="end" fill="{TRIGGER_COLOR}">γ = {}</text>"#, W - RIGHT - 4.0, y - 6.0, self.gamma);
    }

    fn legend(&self, s: &mut String) {
        let (n, t) = self.counts();
        let text = format!("{} forward(s), {n} points, {t} triggering (filled: above γ at a deciding layer)", self.series.len());
        let _ = writeln!(s, r##"<text class="legend" x="{}" y="{}" fill="#555555">{}</text>"##, LEFT + 6.0, TOP + 12.0, escape(&text));
    }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;
    use uaor::{LayerTrace, Trace};

    #[test]
    fn marks_only_deciding_layers_above_gamma() {
        let t = Trace {
            layers: [0.9, 0.5, 0.95, 0.99]
                .iter()
                .enumerate()
                .map(|(l, u)| LayerTrace { layer: l, entropy: Some(*u), triggered: false, injected: false })
                .collect(),
        };
        let series = [t];
        let p = Plot { title: "a <b>", num_layers: 4, gamma: 0.8, window: (0, 2), series: &series };
        // Layer 3 is last: it has no next layer to trigger.
        assert_eq!(p.counts(), (4, 2));
        let svg = p.svg();
        assert_eq!(svg.matches("class=\"point triggered\"").count(), 2);
        assert!(svg.contains("a &lt;b&gt;"));
    }
}
