//! PNG plots with plotters' bitmap backend (no system font libraries): a TTF font is loaded
//! from the machine (DejaVu Sans, Liberation Sans, or `SDPGD_FONT`) and registered with
//! plotters' `ab_glyph` backend; without one, plots are drawn without text.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::score::Profiles;
use crate::sim::seabed::Seabed;

static FONT: OnceLock<bool> = OnceLock::new();

/// Register a TTF font for plot text; whether one was found.
pub fn font_available() -> bool {
    *FONT.get_or_init(|| {
        let mut candidates: Vec<String> = std::env::var("SDPGD_FONT").into_iter().collect();
        candidates.extend(
            [
                "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/TTF/DejaVuSans.ttf",
                "/usr/share/fonts/dejavu/DejaVuSans.ttf",
                "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
                "/Library/Fonts/Arial.ttf",
                "C:\\Windows\\Fonts\\arial.ttf",
            ]
            .map(String::from),
        );
        for path in candidates {
            if let Ok(bytes) = std::fs::read(&path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

type PlotResult = Result<(), Box<dyn std::error::Error>>;

const COLORS: [RGBColor; 5] = [RGBColor(214, 39, 40), RGBColor(31, 119, 180), RGBColor(44, 160, 44), RGBColor(148, 103, 189), RGBColor(255, 127, 14)];

fn bounds(series: &[&[f64]]) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for s in series {
        for v in s.iter().filter(|v| v.is_finite()) {
            lo = lo.min(*v);
            hi = hi.max(*v);
        }
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    (lo - pad, hi + pad)
}

fn segments(x: &[f64], y: &[f64]) -> Vec<Vec<(f64, f64)>> {
    let mut out = vec![];
    let mut cur = vec![];
    for (a, b) in x.iter().zip(y) {
        if a.is_finite() && b.is_finite() {
            cur.push((*a, *b));
        } else if !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// Depth-beam range along the track: truth, measurement (dots) and each method.
pub fn profile_png(path: &Path, p: &Profiles, title: &str) -> PlotResult {
    let text = font_available();
    let root = BitMapBackend::new(path, (1100, 550)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut all: Vec<&[f64]> = vec![&p.true_range, &p.measured_range];
    all.extend(p.methods.iter().map(|m| m.3.as_slice()));
    let (y0, y1) = bounds(&all);
    let (x0, x1) = bounds(&[&p.times]);
    let mut b = ChartBuilder::on(&root);
    b.margin(15).x_label_area_size(if text { 40 } else { 5 }).y_label_area_size(if text { 60 } else { 5 });
    if text {
        b.caption(title, ("sans-serif", 22));
    }
    let mut chart = b.build_cartesian_2d(x0..x1, y1..y0)?; // range grows downwards (towards the seabed)
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc("t (s)").y_desc("range of beam (m)");
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw()?;
    chart
        .draw_series(p.times.iter().zip(&p.measured_range).filter(|(_, r)| r.is_finite()).map(|(t, r)| Circle::new((*t, *r), 2, RGBColor(150, 150, 150).filled())))?
        .label("measurement")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, RGBColor(150, 150, 150).filled()));
    for (k, seg) in segments(&p.times, &p.true_range).into_iter().enumerate() {
        let s = chart.draw_series(LineSeries::new(seg, BLACK.stroke_width(2)))?;
        if k == 0 {
            s.label("ground truth").legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(2)));
        }
    }
    for (i, (name, _, _, r)) in p.methods.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        for (k, seg) in segments(&p.times, r).into_iter().enumerate() {
            let s = chart.draw_series(LineSeries::new(seg, c.stroke_width(2)))?;
            if k == 0 {
                s.label(name.as_str()).legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(2)));
            }
        }
    }
    if text {
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).position(SeriesLabelPosition::LowerRight).draw()?;
    }
    root.present()?;
    Ok(())
}

/// Line chart of several named series over a common x (NaN = gap).
pub fn lines_png(path: &Path, x: &[f64], series: &[(String, Vec<f64>)], title: &str, x_desc: &str, y_desc: &str) -> PlotResult {
    let text = font_available();
    let root = BitMapBackend::new(path, (900, 550)).into_drawing_area();
    root.fill(&WHITE)?;
    let all: Vec<&[f64]> = series.iter().map(|s| s.1.as_slice()).collect();
    let (y0, y1) = bounds(&all);
    let (x0, x1) = bounds(&[x]);
    let mut b = ChartBuilder::on(&root);
    b.margin(15).x_label_area_size(if text { 40 } else { 5 }).y_label_area_size(if text { 60 } else { 5 });
    if text {
        b.caption(title, ("sans-serif", 20));
    }
    let mut chart = b.build_cartesian_2d(x0..x1, y0.min(0.0)..y1)?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc(x_desc).y_desc(y_desc);
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw()?;
    for (i, (name, y)) in series.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        for (k, seg) in segments(x, y).into_iter().enumerate() {
            chart.draw_series(seg.iter().map(|p| Circle::new(*p, 3, c.filled())))?;
            let s = chart.draw_series(LineSeries::new(seg, c.stroke_width(2)))?;
            if k == 0 {
                s.label(name.as_str()).legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(2)));
            }
        }
    }
    if text {
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).position(SeriesLabelPosition::UpperLeft).draw()?;
    }
    root.present()?;
    Ok(())
}

/// Plan view of the tracks: truth and each method's x, y.
pub fn track_png(path: &Path, p: &Profiles, title: &str) -> PlotResult {
    let text = font_available();
    let root = BitMapBackend::new(path, (1100, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut xs: Vec<&[f64]> = vec![&p.true_x];
    let mut ys: Vec<&[f64]> = vec![&p.true_y];
    for m in &p.methods {
        xs.push(&m.1);
        ys.push(&m.2);
    }
    let (x0, x1) = bounds(&xs);
    let (y0, y1) = bounds(&ys);
    let (y0, y1) = if y1 - y0 < 2.0 { ((y0 + y1) / 2.0 - 1.0, (y0 + y1) / 2.0 + 1.0) } else { (y0, y1) };
    let mut b = ChartBuilder::on(&root);
    b.margin(15).x_label_area_size(if text { 40 } else { 5 }).y_label_area_size(if text { 60 } else { 5 });
    if text {
        b.caption(title, ("sans-serif", 22));
    }
    // East (y) to the right, north (x) up would be the map view; along-track runs are long in
    // x, so x is drawn horizontally here.
    let mut chart = b.build_cartesian_2d(x0..x1, y0..y1)?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc("x north (m)").y_desc("y east (m)");
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw()?;
    for seg in segments(&p.true_x, &p.true_y) {
        chart.draw_series(LineSeries::new(seg, BLACK.stroke_width(2)))?;
    }
    for (i, (_, x, y, _)) in p.methods.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        for seg in segments(x, y) {
            chart.draw_series(LineSeries::new(seg, c.stroke_width(2)))?;
        }
    }
    root.present()?;
    Ok(())
}

/// Colour of a value in [0, 1] (blue deep → yellow shallow, a viridis-like ramp).
fn ramp(v: f64) -> RGBColor {
    let stops = [(68.0, 1.0, 84.0), (59.0, 82.0, 139.0), (33.0, 145.0, 140.0), (94.0, 201.0, 98.0), (253.0, 231.0, 37.0)];
    let v = v.clamp(0.0, 1.0) * (stops.len() - 1) as f64;
    let i = (v.floor() as usize).min(stops.len() - 2);
    let w = v - i as f64;
    let l = |a: f64, b: f64| (a + w * (b - a)) as u8;
    RGBColor(l(stops[i].0, stops[i + 1].0), l(stops[i].1, stops[i + 1].1), l(stops[i].2, stops[i + 1].2))
}

/// The seabed height map (shallow = bright) with tracks drawn on top, at most `max_px` wide.
pub fn seabed_png(path: &Path, seabed: &Seabed, tracks: &[Vec<(f64, f64)>], max_px: u32) -> PlotResult {
    let e = seabed.extent();
    let aspect = (e.y_max - e.y_min) / (e.x_max - e.x_min);
    let w = max_px.max(100);
    let h = ((w as f64 * aspect).round() as u32).clamp(50, 4 * max_px);
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    root.fill(&WHITE)?;
    let (nx, ny) = seabed.grid_size();
    let z = seabed.grid();
    let (lo, hi) = z.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
    let span = (hi - lo).max(1e-9);
    // Image x = world x (north) to the right, image y = world y (east) downwards.
    for py in 0..h {
        let y = e.y_min + (py as f64 + 0.5) / h as f64 * (e.y_max - e.y_min);
        for px in 0..w {
            let x = e.x_min + (px as f64 + 0.5) / w as f64 * (e.x_max - e.x_min);
            let v = if nx > 1 && ny > 1 { seabed.height(x, y) } else { lo };
            root.draw_pixel((px as i32, py as i32), &ramp((hi - v) / span))?;
        }
    }
    let to_px = |(x, y): (f64, f64)| {
        (((x - e.x_min) / (e.x_max - e.x_min) * w as f64) as i32, ((y - e.y_min) / (e.y_max - e.y_min) * h as f64) as i32)
    };
    for (i, t) in tracks.iter().enumerate() {
        let c = if i == 0 { WHITE } else { COLORS[(i - 1) % COLORS.len()] };
        root.draw(&PathElement::new(t.iter().map(|p| to_px(*p)).collect::<Vec<_>>(), c.stroke_width(2)))?;
    }
    root.present()?;
    Ok(())
}

/// A gridded seabed (`estimator::grid::SeabedGrid`) as an image, `px` pixels per cell, empty
/// cells white; shallow = bright as in [`seabed_png`].
pub fn grid_png(path: &Path, g: &estimator::grid::SeabedGrid, px: u32) -> PlotResult {
    let px = px.clamp(1, 64);
    let (w, h) = ((g.nx as u32 * px).max(1), (g.ny as u32 * px).max(1));
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    root.fill(&WHITE)?;
    let (lo, hi) = g.elevation.iter().filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
    let span = (hi - lo).max(1e-9);
    for j in 0..g.ny {
        for i in 0..g.nx {
            let z = g.elevation[j * g.nx + i];
            if !z.is_finite() {
                continue;
            }
            let c = ramp((hi - z) / span);
            let (x0, y0) = ((i as u32 * px) as i32, (j as u32 * px) as i32);
            root.draw(&Rectangle::new([(x0, y0), (x0 + px as i32, y0 + px as i32)], c.filled()))?;
        }
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_ends() {
        assert_eq!(ramp(0.0), RGBColor(68, 1, 84));
        assert_eq!(ramp(1.0), RGBColor(253, 231, 37));
        assert_eq!(ramp(2.0), ramp(1.0));
    }

    #[test]
    fn segments_split_at_gaps() {
        let s = segments(&[0.0, 1.0, f64::NAN, 3.0, 4.0], &[0.0, 1.0, 2.0, 3.0, f64::NAN]);
        assert_eq!(s, vec![vec![(0.0, 0.0), (1.0, 1.0)], vec![(3.0, 3.0)]]);
    }
}
