//! Figures: a small declarative description ([`Figure`], [`Panel`], [`Series`]) rendered by
//! plotters to PNG and SVG, with the DejaVu font embedded in the binary, so that reports render on
//! a bare server or in CI (no system font is looked up).

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::ReportError;

/// Size of every figure, pixels (PNG) or user units (SVG).
pub const FIGURE_SIZE: (u32, u32) = (1024, 640);

/// The most points a series is drawn with; longer series are decimated keeping each bucket's
/// minimum and maximum, so that spikes survive.
pub const MAX_POINTS_PER_SERIES: usize = 4000;

/// Colours of the series, in order.
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
    RGBColor(127, 127, 127),
];

/// How an axis maps and labels its values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    /// Values as they are.
    Linear,
    /// Values are `log10` of the quantity; labels show the quantity.
    Log10,
    /// Values are `-log10(1 - p)` of a quantile `p`; labels show the percentile (90%, 99%, ...).
    Percentile,
}

impl Axis {
    fn label(self, v: f64) -> String {
        match self {
            Axis::Linear => {
                let a = v.abs();
                if a != 0.0 && !(1e-3..1e5).contains(&a) {
                    format!("{v:.1e}")
                } else if a >= 100.0 {
                    format!("{v:.0}")
                } else {
                    let text = format!("{v:.3}");
                    text.trim_end_matches('0').trim_end_matches('.').to_owned()
                }
            }
            Axis::Log10 => {
                let value = 10f64.powf(v);
                if (v - v.round()).abs() > 0.05 {
                    String::new()
                } else if value >= 1e5 {
                    format!("1e{}", v.round())
                } else if value >= 1.0 {
                    format!("{value:.0}")
                } else {
                    format!("{value}")
                }
            }
            Axis::Percentile => {
                if (v - v.round()).abs() > 0.05 {
                    return String::new();
                }
                let nines = v.round() as i32;
                if nines <= 0 {
                    "0%".into()
                } else {
                    let p = 100.0 * (1.0 - 10f64.powi(-nines));
                    format!("{p:.*}%", (nines - 2).max(0) as usize)
                }
            }
        }
    }
}

/// One line of a panel.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// `(x, y)` in axis units (already transformed for log axes).
    pub points: Vec<(f64, f64)>,
    /// Colour.
    pub color: RGBColor,
    /// Line width, px.
    pub width: u32,
    /// Drawn as separate dots (a scatter), not joined (and not decimated).
    pub dots: bool,
}

impl Series {
    /// A series in the palette's `index`th colour, 2 px wide.
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>, index: usize) -> Self {
        Self {
            name: name.into(),
            points,
            color: PALETTE[index % PALETTE.len()],
            width: 2,
            dots: false,
        }
    }

    /// A scatter of dots in the palette's `index`th colour.
    pub fn dots(name: impl Into<String>, points: Vec<(f64, f64)>, index: usize) -> Self {
        Self {
            dots: true,
            width: 4,
            ..Self::new(name, points, index)
        }
    }
}

/// A vertical line across a panel (an event on a timeline).
#[derive(Debug, Clone)]
pub struct VerticalLine {
    /// Position, x axis units.
    pub x: f64,
    /// Colour.
    pub color: RGBColor,
}

/// A marked point (the start pose).
#[derive(Debug, Clone)]
pub struct PointMark {
    /// Position.
    pub at: (f64, f64),
    /// Legend text.
    pub name: String,
    /// Colour.
    pub color: RGBColor,
}

/// One chart.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Caption.
    pub title: String,
    /// Axis descriptions, with units.
    pub x_label: String,
    /// Axis descriptions, with units.
    pub y_label: String,
    /// How the axes map.
    pub x_axis: Axis,
    /// How the axes map.
    pub y_axis: Axis,
    /// Lines.
    pub series: Vec<Series>,
    /// Vertical lines (not in the legend; the caller names their colours in the text).
    pub vertical_lines: Vec<VerticalLine>,
    /// Marked points.
    pub points: Vec<PointMark>,
    /// Same scale on both axes (the path in the plane).
    pub equal_aspect: bool,
    /// Where the legend goes.
    pub legend_upper_left: bool,
}

impl Panel {
    /// A panel with linear axes and no series yet.
    pub fn new(title: &str, x_label: &str, y_label: &str) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            x_axis: Axis::Linear,
            y_axis: Axis::Linear,
            series: Vec::new(),
            vertical_lines: Vec::new(),
            points: Vec::new(),
            equal_aspect: false,
            legend_upper_left: false,
        }
    }

    fn bounds(&self) -> Option<(f64, f64, f64, f64)> {
        let mut b = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        let all = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .chain(self.points.iter().map(|p| p.at));
        for (x, y) in all.filter(|(x, y)| x.is_finite() && y.is_finite()) {
            b = (b.0.min(x), b.1.max(x), b.2.min(y), b.3.max(y));
        }
        if !b.0.is_finite() {
            return None;
        }
        let widen = |lo: f64, hi: f64| {
            let span = hi - lo;
            if span <= f64::EPSILON * hi.abs().max(1.0) {
                (lo - 0.5, hi + 0.5)
            } else {
                (lo - 0.04 * span, hi + 0.04 * span)
            }
        };
        // Log axes span whole decades, so that their labels fall on powers of ten.
        let span = |axis: Axis, lo: f64, hi: f64| match axis {
            Axis::Log10 => (lo.floor(), hi.ceil().max(lo.floor() + 1.0)),
            _ => widen(lo, hi),
        };
        let (mut x0, mut x1) = span(self.x_axis, b.0, b.1);
        let (mut y0, mut y1) = span(self.y_axis, b.2, b.3);
        if self.equal_aspect {
            let (w, h) = (x1 - x0, y1 - y0);
            let ratio = f64::from(FIGURE_SIZE.0 - 100) / f64::from(FIGURE_SIZE.1 - 100);
            if w / h < ratio {
                let grow = (h * ratio - w) / 2.0;
                x0 -= grow;
                x1 += grow;
            } else {
                let grow = (w / ratio - h) / 2.0;
                y0 -= grow;
                y1 += grow;
            }
        }
        Some((x0, x1, y0, y1))
    }
}

/// A figure: panels stacked vertically, written as `<name>.png` and `<name>.svg`.
#[derive(Debug, Clone)]
pub struct Figure {
    /// File stem.
    pub name: String,
    /// Panels, top to bottom.
    pub panels: Vec<Panel>,
}

/// Keeps at most `max` points: per bucket, the first point, the minimum and the maximum, in
/// order of x.
pub fn decimate(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    if points.len() <= max || max < 3 {
        return points.to_vec();
    }
    let buckets = max / 3;
    let size = points.len().div_ceil(buckets);
    let mut out = Vec::with_capacity(max);
    for chunk in points.chunks(size) {
        let mut lo = chunk[0];
        let mut hi = chunk[0];
        for &p in chunk {
            if p.1 < lo.1 {
                lo = p;
            }
            if p.1 > hi.1 {
                hi = p;
            }
        }
        let mut three = [chunk[0], lo, hi];
        three.sort_by(|a, b| a.0.total_cmp(&b.0));
        for p in three {
            if out.last() != Some(&p) {
                out.push(p);
            }
        }
    }
    out
}

fn register_font() -> Result<(), ReportError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .is_ok()
            && plotters::style::register_font("sans-serif", FontStyle::Bold, dejavu::sans::bold())
                .is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(ReportError::Draw {
            figure: "font".into(),
            message: "the embedded DejaVu font could not be registered".into(),
        })
    }
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
) -> Result<(), String> {
    let Some((x0, x1, y0, y1)) = panel.bounds() else {
        area.titled(&format!("{}: no data", panel.title), ("sans-serif", 20))
            .map_err(|e| e.to_string())?;
        return Ok(());
    };
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(78)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| e.to_string())?;
    let (xa, ya) = (panel.x_axis, panel.y_axis);
    let x_format = move |v: &f64| xa.label(*v);
    let y_format = move |v: &f64| ya.label(*v);
    let x_labels = if xa == Axis::Linear {
        10
    } else {
        ((x1 - x0).ceil() as usize + 1).clamp(2, 12)
    };
    let y_labels = if ya == Axis::Linear {
        8
    } else {
        ((y1 - y0).ceil() as usize + 1).clamp(2, 12)
    };
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .x_labels(x_labels)
        .y_labels(y_labels)
        .x_label_formatter(&x_format)
        .y_label_formatter(&y_format)
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 15))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(|e| e.to_string())?;
    for line in &panel.vertical_lines {
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(line.x, y0), (line.x, y1)],
                line.color.stroke_width(2),
            )))
            .map_err(|e| e.to_string())?;
    }
    for series in &panel.series {
        let color = series.color;
        if series.dots {
            let radius = series.width;
            chart
                .draw_series(
                    series
                        .points
                        .iter()
                        .filter(|(x, y)| x.is_finite() && y.is_finite())
                        .map(|p| Circle::new(*p, radius, color.filled())),
                )
                .map_err(|e| e.to_string())?
                .label(series.name.as_str())
                .legend(move |(x, y)| Circle::new((x + 11, y), 5, color.filled()));
            continue;
        }
        let points = decimate(&series.points, MAX_POINTS_PER_SERIES);
        chart
            .draw_series(LineSeries::new(points, color.stroke_width(series.width)))
            .map_err(|e| e.to_string())?
            .label(series.name.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(3))
            });
    }
    for point in &panel.points {
        let color = point.color;
        chart
            .draw_series(std::iter::once(Circle::new(point.at, 6, color.filled())))
            .map_err(|e| e.to_string())?
            .label(point.name.as_str())
            .legend(move |(x, y)| Circle::new((x + 11, y), 5, color.filled()));
    }
    if !panel.series.is_empty() || !panel.points.is_empty() {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .position(if panel.legend_upper_left {
                SeriesLabelPosition::UpperLeft
            } else {
                SeriesLabelPosition::UpperRight
            })
            .draw()
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn draw_figure<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    figure: &Figure,
) -> Result<(), String> {
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let areas = root.split_evenly((figure.panels.len().max(1), 1));
    for (area, panel) in areas.iter().zip(&figure.panels) {
        draw_panel(area, panel)?;
    }
    root.present().map_err(|e| e.to_string())
}

/// Renders the figure to `<dir>/<name>.png` and `<dir>/<name>.svg`; returns the two file names.
/// `dir` is made (or checked) as a directory of ours that nobody else may write
/// ([`wmr_rundir::private_dir::prepare_private_dir`]); both figures are drawn in memory and
/// each file is written new and renamed over the old ([`wmr_rundir::private_dir::replace_file`]),
/// never through a link planted there.
pub fn render(figure: &Figure, dir: &Path) -> Result<[String; 2], ReportError> {
    register_font()?;
    wmr_rundir::private_dir::prepare_private_dir(dir)?;
    let size = figure_size(figure.panels.len());
    let png = format!("{}.png", figure.name);
    let svg = format!("{}.svg", figure.name);
    let fail = |message: String| ReportError::Draw {
        figure: figure.name.clone(),
        message,
    };
    let mut pixels = vec![0u8; size.0 as usize * size.1 as usize * 3];
    draw_figure(
        BitMapBackend::with_buffer(&mut pixels, size).into_drawing_area(),
        figure,
    )
    .map_err(fail)?;
    let mut png_bytes = Vec::new();
    {
        use image::ImageEncoder;
        image::codecs::png::PngEncoder::new(&mut png_bytes)
            .write_image(&pixels, size.0, size.1, image::ColorType::Rgb8)
            .map_err(|e| fail(format!("encoding the PNG: {e}")))?;
    }
    let mut svg_text = String::new();
    draw_figure(
        SVGBackend::with_string(&mut svg_text, size).into_drawing_area(),
        figure,
    )
    .map_err(fail)?;
    for (name, bytes) in [(&png, png_bytes.as_slice()), (&svg, svg_text.as_bytes())] {
        let path = dir.join(name);
        wmr_rundir::private_dir::replace_file(&path, bytes)
            .map_err(|source| ReportError::Write { path, source })?;
    }
    verify_figures(dir, &[(&figure.name, figure.panels.len())])?;
    Ok([png, svg])
}

/// Reads a rendered figure back and returns its size: a PNG is decoded completely, an SVG must
/// be one `<svg width=".." height="..">` element closed at its end.
pub fn read_back(path: &Path) -> Result<(u32, u32), ReportError> {
    let bad = |message: String| ReportError::Format {
        path: path.to_owned(),
        message,
    };
    if path.extension().is_some_and(|e| e == "png") {
        let image = image::open(path).map_err(|e| bad(e.to_string()))?;
        return Ok((image.width(), image.height()));
    }
    let text = std::fs::read_to_string(path).map_err(|source| ReportError::Read {
        path: path.to_owned(),
        source,
    })?;
    let root = text
        .strip_prefix("<svg ")
        .and_then(|rest| rest.split('>').next())
        .ok_or_else(|| bad("does not start with an <svg> element".into()))?;
    if !text.trim_end().ends_with("</svg>") {
        return Err(bad("the <svg> element is not closed".into()));
    }
    let attribute = |name: &str| -> Result<u32, ReportError> {
        root.split_whitespace()
            .find_map(|a| a.strip_prefix(&format!("{name}=\"")))
            .and_then(|v| v.trim_end_matches('"').parse().ok())
            .ok_or_else(|| bad(format!("the <svg> element has no numeric {name}")))
    };
    Ok((attribute("width")?, attribute("height")?))
}

/// Checks that `<dir>/<name>.png` and `<dir>/<name>.svg` exist, read back, and have the size of a
/// figure of `panels` panels, for each `(name, panels)`; the error names the first that does not.
pub fn verify_figures(dir: &Path, figures: &[(&str, usize)]) -> Result<(), ReportError> {
    for (name, panels) in figures {
        for ext in ["png", "svg"] {
            let path = dir.join(format!("{name}.{ext}"));
            let size = read_back(&path)?;
            if size != figure_size(*panels) {
                return Err(ReportError::Format {
                    path,
                    message: format!("is {size:?}, expected {:?}", figure_size(*panels)),
                });
            }
        }
    }
    Ok(())
}

/// Pixel size of a rendered figure with `panels` panels.
pub fn figure_size(panels: usize) -> (u32, u32) {
    if panels > 1 {
        (
            FIGURE_SIZE.0,
            FIGURE_SIZE.1 / 2 * panels as u32 + FIGURE_SIZE.1 / 2,
        )
    } else {
        FIGURE_SIZE
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_keeps_spikes_and_order() {
        let mut points: Vec<(f64, f64)> = (0..100_000).map(|i| (i as f64, 0.0)).collect();
        points[54_321].1 = 9.0;
        points[77_777].1 = -3.0;
        let out = decimate(&points, 3000);
        assert!(out.len() <= 3000);
        assert!(out.iter().any(|p| p.1 == 9.0) && out.iter().any(|p| p.1 == -3.0));
        assert!(out.windows(2).all(|w| w[0].0 <= w[1].0));
    }

    #[test]
    fn percentile_and_log_labels() {
        assert_eq!(Axis::Percentile.label(0.0), "0%");
        assert_eq!(Axis::Percentile.label(1.0), "90%");
        assert_eq!(Axis::Percentile.label(2.0), "99%");
        assert_eq!(Axis::Percentile.label(3.0), "99.9%");
        assert_eq!(Axis::Percentile.label(4.0), "99.99%");
        assert_eq!(Axis::Percentile.label(2.5), "");
        assert_eq!(Axis::Log10.label(2.0), "100");
        assert_eq!(Axis::Log10.label(-1.0), "0.1");
        assert_eq!(Axis::Log10.label(9.0), "1e9");
    }
}
