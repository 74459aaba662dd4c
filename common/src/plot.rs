//! Learning curves as SVG, in plain Rust: one or more panels stacked, each a set of lines
//! (mean) with a band (± one standard deviation) against kept episodes. `awet report` draws a
//! task's settings with it, the learners each run's `curves.svg`.

use std::fmt::Write;

/// One line: `(x, mean, std)` points (std 0 draws no band).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64, f64)>,
}

/// One panel: a title, the y axis' unit and range (`None`: the data's, padded), its lines.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    pub title: String,
    pub unit: String,
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

const COLORS: [&str; 8] = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf"];
const WIDTH: f64 = 760.0;
const PLOT_HEIGHT: f64 = 420.0;
const LEFT: f64 = 70.0;
const RIGHT: f64 = 20.0;
const TOP: f64 = 30.0;

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// The y range of a panel: its own, or the data's (mean ± std) padded by 5%, never empty.
fn y_range(p: &Panel) -> (f64, f64) {
    if let Some(r) = p.y_range {
        return r;
    }
    let values = p.series.iter().flat_map(|s| s.points.iter().flat_map(|q| [q.1 - q.2, q.1 + q.2])).filter(|v| v.is_finite());
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-6);
    (lo - pad, hi + pad)
}

fn panel_height(p: &Panel) -> f64 {
    PLOT_HEIGHT + 18.0 * p.series.len() as f64
}

/// The panels stacked top to bottom in one SVG, against a shared x axis (`x_label`) from 0 to
/// the largest x. `None` when no panel has a point.
pub fn svg(panels: &[Panel], x_label: &str) -> Option<String> {
    let x_max = panels.iter().flat_map(|p| p.series.iter().flat_map(|s| s.points.iter().map(|q| q.0))).fold(f64::NAN, f64::max);
    if !x_max.is_finite() {
        return None;
    }
    let x_max = x_max.max(1.0);
    let height: f64 = panels.iter().map(panel_height).sum();
    let mut s = String::new();
    let _ = writeln!(s, r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{height}" font-family="sans-serif" font-size="12">"#);
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let mut y0 = 0.0;
    for p in panels {
        draw_panel(&mut s, p, y0, x_max, x_label);
        y0 += panel_height(p);
    }
    s.push_str("</svg>\n");
    Some(s)
}

fn draw_panel(s: &mut String, p: &Panel, y0: f64, x_max: f64, x_label: &str) {
    let (lo, hi) = y_range(p);
    let px = |x: f64| LEFT + (WIDTH - LEFT - RIGHT) * x / x_max;
    let py = |y: f64| y0 + TOP + (PLOT_HEIGHT - TOP - 50.0) * (1.0 - ((y - lo) / (hi - lo)).clamp(0.0, 1.0));
    let _ = writeln!(s, r#"<text x="{}" y="{}" text-anchor="middle" font-size="14">{}</text>"#, WIDTH / 2.0, y0 + 18.0, xml_escape(&p.title));
    for k in 0..=5 {
        let y = lo + (hi - lo) * k as f64 / 5.0;
        let digits = if (hi - lo) >= 50.0 { 0 } else if (hi - lo) >= 5.0 { 1 } else { 2 };
        let _ = writeln!(
            s,
            r##"<line x1="{LEFT}" x2="{0}" y1="{1}" y2="{1}" stroke="#ddd"/><text x="{2}" y="{3}" text-anchor="end">{y:.digits$}{4}</text>"##,
            WIDTH - RIGHT,
            py(y),
            LEFT - 6.0,
            py(y) + 4.0,
            xml_escape(&p.unit)
        );
    }
    for k in 0..=4 {
        let x = x_max * k as f64 / 4.0;
        let _ = writeln!(s, r#"<text x="{}" y="{}" text-anchor="middle">{x:.0}</text>"#, px(x), py(lo) + 16.0);
    }
    let _ = writeln!(s, r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#, (LEFT + WIDTH - RIGHT) / 2.0, py(lo) + 32.0, xml_escape(x_label));
    for (i, series) in p.series.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        let pts = &series.points;
        if pts.iter().any(|q| q.2 > 0.0) {
            let upper: Vec<String> = pts.iter().map(|q| format!("{:.1},{:.1}", px(q.0), py(q.1 + q.2))).collect();
            let lower: Vec<String> = pts.iter().rev().map(|q| format!("{:.1},{:.1}", px(q.0), py(q.1 - q.2))).collect();
            let _ = writeln!(s, r#"<polygon points="{} {}" fill="{c}" fill-opacity="0.15" stroke="none"/>"#, upper.join(" "), lower.join(" "));
        }
        let line: Vec<String> = pts.iter().map(|q| format!("{:.1},{:.1}", px(q.0), py(q.1))).collect();
        let _ = writeln!(s, r#"<polyline points="{}" fill="none" stroke="{c}" stroke-width="2"/>"#, line.join(" "));
        let ly = y0 + PLOT_HEIGHT + 18.0 * i as f64 + 12.0;
        let _ = writeln!(s, r#"<rect x="{LEFT}" y="{}" width="14" height="4" fill="{c}"/><text x="{}" y="{ly}">{}</text>"#, ly - 6.0, LEFT + 20.0, xml_escape(&series.name));
    }
}

/// A run's `curves.svg`: its success (%) and mean return at each evaluation of its
/// `eval.jsonl` text, against kept episodes. `None` when it holds no evaluation.
pub fn run_curves(eval_jsonl: &str, title: &str) -> Option<String> {
    let points: Vec<(f64, f64, f64)> = eval_jsonl
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| Some((v["episodes_kept"].as_f64()?, v["success_rate"].as_f64()?, v["mean_return"].as_f64()?)))
        .collect();
    let line = |name: &str, f: &dyn Fn(&(f64, f64, f64)) -> f64| Series { name: name.to_owned(), points: points.iter().map(|p| (p.0, f(p), 0.0)).collect() };
    let panels = [
        Panel { title: format!("{title}: success (§7) against kept episodes"), unit: "%".into(), y_range: Some((0.0, 100.0)), series: vec![line("success", &|p| 100.0 * p.1)] },
        Panel { title: format!("{title}: mean return of the test episodes"), unit: String::new(), y_range: None, series: vec![line("mean return", &|p| p.2)] },
    ];
    svg(&panels, "kept episodes")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run's curves: two panels, one line each, the points where the evaluations put them;
    /// nothing for a run without evaluations; names are escaped.
    #[test]
    fn run_curves_draw_both_panels() {
        let eval = "{\"episodes_kept\":0,\"success_rate\":0.0,\"mean_return\":-500.0}\n{\"episodes_kept\":50,\"success_rate\":1.0,\"mean_return\":-150.0}\n";
        let svg = run_curves(eval, "pendulum <seed 0>").expect("svg");
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(svg.contains("pendulum &lt;seed 0&gt;"));
        // success 100% at the right edge: x = 760 − 20, y at the top of the first panel.
        assert!(svg.contains("740.0,30.0"), "{svg}");
        assert_eq!(run_curves("", "x"), None);
        assert_eq!(run_curves("not json\n", "x"), None);
    }
}
