//! Line charts as PNG files (benchmark tables, accuracy curves), drawn with `plotters` on its
//! bitmap backend. The font (DejaVu Sans) is compiled in from the `dejavu` crate, so a chart
//! renders the same on any machine, with no system font library. The PNG is encoded with the
//! workspace's `image` and written atomically (temporary file, fsync, rename).

use std::path::Path;
use std::sync::Once;

use anyhow::{ensure, Context, Result};
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

/// Width and height of every chart, pixels.
pub const SIZE: (u32, u32) = (1000, 620);
const FONT: &str = "sans-serif";
/// Width of the legend column, pixels.
const LEGEND_W: u32 = 250;

/// Band colours, apart from the curves' (drawn at a fifth of their strength).
const BAND_COLOURS: [RGBColor; 2] = [RGBColor(0, 150, 70), RGBColor(200, 150, 0)];
/// Longest legend line, characters; longer entries wrap.
const LEGEND_CHARS: usize = 28;

/// How a legend entry is drawn.
#[derive(Clone, Copy)]
enum Key {
    Band(RGBColor),
    Line(ShapeStyle, bool),
}
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// One curve, optionally with marked points (the thresholds a table reports).
#[derive(Clone, Debug, Default)]
pub struct Curve {
    /// Legend text.
    pub name: String,
    /// (x, y) points, drawn in order.
    pub points: Vec<(f64, f64)>,
    /// Points drawn as dots on the curve.
    pub marks: Vec<(f64, f64)>,
    /// Grey and dashed: a reference (an upper bound), not a result.
    pub reference: bool,
    /// Black and thicker: the summary curve (a mean) among the others.
    pub bold: bool,
}

/// A horizontal band from `lo` to `hi` (the spread of repeated limit runs), shaded.
#[derive(Clone, Debug)]
pub struct Band {
    /// Legend text.
    pub name: String,
    /// Lower edge.
    pub lo: f64,
    /// Upper edge.
    pub hi: f64,
}

/// A horizontal reference line.
#[derive(Clone, Debug)]
pub struct HLine {
    /// Legend text.
    pub name: String,
    /// Its y.
    pub y: f64,
}

/// A line chart.
#[derive(Clone, Debug, Default)]
pub struct LineChart {
    /// Title above the plot.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// Curves.
    pub curves: Vec<Curve>,
    /// Shaded horizontal bands.
    pub bands: Vec<Band>,
    /// Reference lines.
    pub hlines: Vec<HLine>,
    /// Fixed y range (e.g. 0-100 %); otherwise from zero to the data's top plus a margin.
    pub y_range: Option<(f64, f64)>,
    /// Only whole-number ticks on the x axis (counts of workers, ...).
    pub integer_x: bool,
}

fn register_fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TTF compiled into the binary; failure here is a build defect.
        for (style, bytes) in [(FontStyle::Normal, dejavu::sans::regular()), (FontStyle::Bold, dejavu::sans::bold())] {
            register_font(FONT, style, bytes).unwrap_or_else(|_| panic!("the compiled-in DejaVu font does not parse"));
        }
    });
}

impl LineChart {
    /// The x and y ranges that hold every point, band and line.
    fn ranges(&self) -> Result<((f64, f64), (f64, f64))> {
        let xs: Vec<f64> =
            self.curves.iter().flat_map(|c| c.points.iter().map(|p| p.0)).filter(|x| x.is_finite()).collect();
        ensure!(!xs.is_empty(), "chart `{}` has no finite points", self.title);
        let (mut x0, mut x1) = xs.iter().fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
        if x1 - x0 < 1e-9 {
            (x0, x1) = (x0 - 1.0, x1 + 1.0);
        }
        if self.integer_x {
            (x0, x1) = (x0 - 0.25, x1 + 0.25);
        }
        let y = match self.y_range {
            Some(r) => r,
            None => {
                let ys = self.curves.iter().flat_map(|c| c.points.iter().map(|p| p.1));
                let top = ys
                    .chain(self.bands.iter().map(|b| b.hi))
                    .chain(self.hlines.iter().map(|h| h.y))
                    .filter(|y| y.is_finite())
                    .fold(0.0, f64::max);
                (0.0, if top > 0.0 { top * 1.1 } else { 1.0 })
            }
        };
        Ok(((x0, x1), y))
    }

    /// Draws the chart into an RGB buffer of [`SIZE`].
    pub fn render(&self) -> Result<image::RgbImage> {
        register_fonts();
        let ((x0, x1), (y0, y1)) = self.ranges()?;
        let (w, h) = SIZE;
        let mut buf = vec![0u8; (w * h * 3) as usize];
        {
            let e = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("drawing chart `{}`: {e}", self.title);
            let root = BitMapBackend::with_buffer(&mut buf, SIZE).into_drawing_area();
            root.fill(&WHITE).map_err(e)?;
            let root = root.titled(&self.title, (FONT, 24)).map_err(e)?;
            // The legend gets its own column on the right, so it never hides a curve.
            let (plot, legend_area) = root.split_horizontally(w - LEGEND_W);
            let mut chart = ChartBuilder::on(&plot)
                .margin(15)
                .x_label_area_size(55)
                .y_label_area_size(75)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(e)?;
            let integer_x = self.integer_x;
            chart
                .configure_mesh()
                .x_desc(&self.x_label)
                .y_desc(&self.y_label)
                .axis_desc_style((FONT, 18))
                .label_style((FONT, 15))
                // Major grid lines only: minor ones add little and double the PNG's size.
                .light_line_style(WHITE)
                .bold_line_style(RGBColor(225, 225, 225))
                .x_labels(if integer_x { 2 * ((x1 - x0).round() as usize + 1).clamp(2, 12) } else { 11 })
                // Counts label only their whole-number ticks.
                .x_label_formatter(&|x| match integer_x {
                    true if (x - x.round()).abs() < 1e-6 => format!("{}", x.round()),
                    true => String::new(),
                    false => trim(*x),
                })
                .y_label_formatter(&|y| trim(*y))
                .draw()
                .map_err(e)?;
            let mut legend: Vec<(&str, Key)> = Vec::new();
            for (i, b) in self.bands.iter().enumerate() {
                let c = BAND_COLOURS[i % BAND_COLOURS.len()];
                chart
                    .draw_series(std::iter::once(Rectangle::new([(x0, b.lo), (x1, b.hi)], c.mix(0.18).filled())))
                    .map_err(e)?;
                legend.push((&b.name, Key::Band(c)));
            }
            for h in &self.hlines {
                chart
                    .draw_series(DashedLineSeries::new([(x0, h.y), (x1, h.y)], 8, 5, BLACK.stroke_width(2)))
                    .map_err(e)?;
                legend.push((&h.name, Key::Line(BLACK.stroke_width(2), true)));
            }
            let mut colour = 0;
            for c in &self.curves {
                let pts: Vec<(f64, f64)> =
                    c.points.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
                let style = if c.reference {
                    RGBColor(90, 90, 90).stroke_width(2)
                } else if c.bold {
                    BLACK.stroke_width(4)
                } else {
                    colour += 1;
                    PALETTE[(colour - 1) % PALETTE.len()].stroke_width(3)
                };
                if c.reference {
                    chart.draw_series(DashedLineSeries::new(pts, 10, 6, style)).map_err(e)?;
                } else {
                    chart.draw_series(LineSeries::new(pts, style)).map_err(e)?;
                }
                chart
                    .draw_series(c.marks.iter().map(|&(x, y)| Circle::new((x, y), 5, style.color.filled())))
                    .map_err(e)?;
                legend.push((&c.name, Key::Line(style, c.reference)));
            }
            let mut y = 40;
            for (name, key) in &legend {
                match *key {
                    Key::Band(c) => legend_area.draw(&Rectangle::new([(8, y - 7), (36, y + 7)], c.mix(0.35).filled())),
                    Key::Line(style, true) => legend_area
                        .draw(&PathElement::new([(8, y), (18, y)], style))
                        .and_then(|_| legend_area.draw(&PathElement::new([(26, y), (36, y)], style))),
                    Key::Line(style, false) => legend_area.draw(&PathElement::new([(8, y), (36, y)], style)),
                }
                .map_err(e)?;
                for line in wrap(name, LEGEND_CHARS) {
                    legend_area.draw(&Text::new(line, (44, y - 8), (FONT, 15))).map_err(e)?;
                    y += 19;
                }
                y += 8;
            }
            root.present().map_err(e)?;
        }
        image::RgbImage::from_raw(w, h, buf).context("chart buffer has the wrong size")
    }

    /// Renders and writes the chart as a PNG at `path`, atomically.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        let img = self.render()?;
        let mut png = Vec::new();
        let encoder = image::codecs::png::PngEncoder::new_with_quality(
            &mut png,
            image::codecs::png::CompressionType::Best,
            image::codecs::png::FilterType::Adaptive,
        );
        img.write_with_encoder(encoder).with_context(|| format!("encoding chart {}", path.display()))?;
        quarry_store::writer::write_atomic(path, &png).with_context(|| format!("writing chart {}", path.display()))?;
        Ok(())
    }
}

/// `text` in lines of at most `width` characters, broken at spaces.
fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut lines: Vec<String> = Vec::new();
    for word in text.split(' ') {
        match lines.last_mut() {
            Some(l) if l.chars().count() + 1 + word.chars().count() <= width => {
                l.push(' ');
                l.push_str(word);
            }
            _ => lines.push(word.to_string()),
        }
    }
    lines
}

/// A tick label without trailing zeros: 10, 2.5, 0.25.
fn trim(v: f64) -> String {
    let s = format!("{v:.2}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart() -> LineChart {
        LineChart {
            title: "trained: % of queries whose top-1 reference lies within d".into(),
            x_label: "distance threshold d (m)".into(),
            y_label: "% of queries".into(),
            curves: vec![
                Curve {
                    name: "night".into(),
                    points: (0..=50).map(|i| (i as f64 * 0.5, 100.0 * (i as f64 / 50.0).sqrt())).collect(),
                    marks: vec![(5.0, 44.7), (10.0, 63.2)],
                    ..Default::default()
                },
                Curve {
                    name: "upper bound".into(),
                    points: vec![(0.0, 90.0), (25.0, 100.0)],
                    reference: true,
                    ..Default::default()
                },
            ],
            bands: vec![Band { name: "limit range".into(), lo: 20.0, hi: 30.0 }],
            hlines: vec![HLine { name: "baseline".into(), y: 50.0 }],
            y_range: Some((0.0, 100.0)),
            integer_x: false,
        }
    }

    #[test]
    fn a_chart_is_written_as_a_png_with_its_curves_in_colour() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.png");
        chart().save_png(&path).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), SIZE);
        let blue = img.pixels().filter(|p| p.0 == [31, 119, 180]).count();
        let non_white = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(blue > 500, "the curve drew only {blue} pixels");
        let share = non_white as f64 / (SIZE.0 * SIZE.1) as f64;
        assert!((0.03..0.5).contains(&share), "{:.1}% of the pixels are not white", 100.0 * share);
        // Text is drawn: the title's row band at the top holds dark anti-aliased pixels.
        let title_ink = (5..45)
            .flat_map(|y| (0..SIZE.0).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0[0] < 100)
            .count();
        assert!(title_ink > 300, "title drew {title_ink} dark pixels");
    }

    #[test]
    fn a_chart_without_points_is_an_error() {
        let empty = LineChart { title: "nothing".into(), ..Default::default() };
        assert!(empty.render().unwrap_err().to_string().contains("no finite points"));
    }

    #[test]
    fn legend_text_wraps_at_spaces() {
        assert_eq!(wrap("limit: decode-only, min-max of 4 runs", 20), vec!["limit: decode-only,", "min-max of 4 runs"]);
        assert_eq!(wrap("short", 20), vec!["short"]);
    }

    #[test]
    fn tick_labels_drop_trailing_zeros() {
        assert_eq!((trim(10.0), trim(2.5), trim(0.25)), ("10".into(), "2.5".into(), "0.25".into()));
    }
}
