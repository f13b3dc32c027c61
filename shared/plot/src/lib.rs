//! Line charts as PNG files, for benchmark tables and accuracy curves: axes with ticks and
//! labels, one polyline per series, horizontal reference lines, a legend. Self-contained (a
//! built-in bitmap font), so a chart renders on any machine without font files.
//!
//! # Layout
//! - [`Chart`], [`Series`], [`HLine`]: what to draw; [`Chart::save_png`] renders and writes it
//!   atomically (temporary file, rename).
//! - `font`: the 5×7 glyphs.

mod font;

use std::path::Path;

use image::{Rgb, RgbImage};

/// A chart could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Nothing to draw.
    #[error("chart `{0}` has no finite points")]
    Empty(String),
    /// Encoding or writing failed.
    #[error("writing chart {path}: {detail}")]
    Write {
        /// Output file.
        path: std::path::PathBuf,
        /// Why.
        detail: String,
    },
}

/// One curve.
#[derive(Clone, Debug)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// (x, y) points, drawn in order.
    pub points: Vec<(f64, f64)>,
}

/// A horizontal reference line (a limit, a baseline).
#[derive(Clone, Debug)]
pub struct HLine {
    /// Legend text.
    pub name: String,
    /// Its y.
    pub y: f64,
}

/// A line chart.
#[derive(Clone, Debug, Default)]
pub struct Chart {
    /// Title above the plot.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// Curves.
    pub series: Vec<Series>,
    /// Reference lines.
    pub hlines: Vec<HLine>,
    /// Start the y axis at zero.
    pub y_from_zero: bool,
    /// Only whole-number ticks on the x axis (counts of workers, ...).
    pub integer_x: bool,
}

const W: u32 = 800;
const H: u32 = 500;
const LEFT: i64 = 80;
const RIGHT: i64 = 40;
const TOP: i64 = 40;
const BOTTOM: i64 = 60;
const SCALE: i64 = 2;
const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [23, 190, 207],
];

/// "Nice" tick values covering [lo, hi].
fn ticks(lo: f64, hi: f64, integer: bool) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = if integer { (span / 5.0).max(1.0) } else { span / 5.0 };
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0].iter().map(|m| m * mag).find(|s| *s >= raw).unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + step * 1e-9 {
        out.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        t += step;
    }
    out
}

fn label(v: f64) -> String {
    if v.abs() >= 1000.0 || v.fract().abs() < 1e-9 {
        format!("{v:.0}")
    } else if v.abs() >= 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < W && (y as u32) < H {
            self.img.put_pixel(x as u32, y as u32, Rgb(c));
        }
    }

    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3], thick: i64) {
        let n = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
        for k in 0..=n {
            let x = x0 + (x1 - x0) * k / n;
            let y = y0 + (y1 - y0) * k / n;
            for dx in 0..thick {
                for dy in 0..thick {
                    self.put(x + dx - thick / 2, y + dy - thick / 2, c);
                }
            }
        }
    }

    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        for (i, ch) in s.chars().enumerate() {
            let g = font::glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        for dx in 0..SCALE {
                            for dy in 0..SCALE {
                                self.put(x + (i as i64 * 6 + col) * SCALE + dx, y + row as i64 * SCALE + dy, c);
                            }
                        }
                    }
                }
            }
        }
    }

    fn text_width(s: &str) -> i64 {
        s.chars().count() as i64 * 6 * SCALE
    }
}

impl Chart {
    /// Renders the chart.
    pub fn render(&self) -> Result<RgbImage, PlotError> {
        let pts: Vec<(f64, f64)> = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        if pts.is_empty() {
            return Err(PlotError::Empty(self.title.clone()));
        }
        let (mut x0, mut x1) = pts.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let ys = pts.iter().map(|p| p.1).chain(self.hlines.iter().map(|h| h.y));
        let (mut y0, mut y1) = ys.fold((f64::MAX, f64::MIN), |(a, b), y| (a.min(y), b.max(y)));
        if self.y_from_zero {
            y0 = y0.min(0.0);
        }
        if x1 - x0 < 1e-12 {
            (x0, x1) = (x0 - 1.0, x1 + 1.0);
        }
        if y1 - y0 < 1e-12 {
            (y0, y1) = (y0 - 1.0, y1 + 1.0);
        }
        // Headroom for the legend in the top-right corner.
        let entries = (self.series.len() + self.hlines.len()) as f64;
        y1 += (y1 - y0) * (0.05 + 0.07 * entries);
        let mut cv = Canvas { img: RgbImage::from_pixel(W, H, Rgb([255, 255, 255])) };
        let (pw, ph) = (W as i64 - LEFT - RIGHT, H as i64 - TOP - BOTTOM);
        let px = |x: f64| LEFT + ((x - x0) / (x1 - x0) * pw as f64).round() as i64;
        let py = |y: f64| TOP + ph - ((y - y0) / (y1 - y0) * ph as f64).round() as i64;
        let (grid, ink) = ([225, 225, 225], [40, 40, 40]);
        for t in ticks(y0, y1, false) {
            cv.line((LEFT, py(t)), (LEFT + pw, py(t)), grid, 1);
            let l = label(t);
            cv.text(LEFT - 6 - Canvas::text_width(&l), py(t) - 7, &l, ink);
        }
        for t in ticks(x0, x1, self.integer_x) {
            cv.line((px(t), TOP), (px(t), TOP + ph), grid, 1);
            let l = label(t);
            cv.text(px(t) - Canvas::text_width(&l) / 2, TOP + ph + 8, &l, ink);
        }
        cv.line((LEFT, TOP), (LEFT, TOP + ph), ink, 1);
        cv.line((LEFT, TOP + ph), (LEFT + pw, TOP + ph), ink, 1);
        cv.text(LEFT, 10, &self.title, ink);
        cv.text(LEFT + pw / 2 - Canvas::text_width(&self.x_label) / 2, H as i64 - 24, &self.x_label, ink);
        cv.text(4, TOP - 16, &self.y_label, ink);
        let mut legend_y = TOP + 8;
        let mut legend = |cv: &mut Canvas, name: &str, c: [u8; 3], dashed: bool| {
            let x = LEFT + pw - 16 - Canvas::text_width(name) - 30;
            for k in 0..24 {
                if !dashed || (k / 4) % 2 == 0 {
                    cv.line((x + k, legend_y + 7), (x + k, legend_y + 7), c, 3);
                }
            }
            cv.text(x + 30, legend_y, name, c);
            legend_y += 20;
        };
        for (i, h) in self.hlines.iter().enumerate() {
            let c = PALETTE[(self.series.len() + i) % PALETTE.len()];
            let y = py(h.y);
            let mut x = LEFT;
            while x < LEFT + pw {
                cv.line((x, y), ((x + 8).min(LEFT + pw), y), c, 2);
                x += 14;
            }
            legend(&mut cv, &h.name, c, true);
        }
        for (i, s) in self.series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            let p: Vec<(i64, i64)> =
                s.points.iter().filter(|(x, y)| x.is_finite() && y.is_finite()).map(|&(x, y)| (px(x), py(y))).collect();
            for w in p.windows(2) {
                cv.line(w[0], w[1], c, 3);
            }
            for &q in &p {
                for d in -3..=3 {
                    cv.line((q.0 - 3, q.1 + d), (q.0 + 3, q.1 + d), c, 1);
                }
            }
            legend(&mut cv, &s.name, c, false);
        }
        Ok(cv.img)
    }

    /// Renders and writes the chart as PNG at `path` (atomically).
    pub fn save_png(&self, path: &Path) -> Result<(), PlotError> {
        let img = self.render()?;
        let fail = |detail: String| PlotError::Write { path: path.to_path_buf(), detail };
        let tmp = path.with_extension("png.tmp");
        img.save_with_format(&tmp, image::ImageFormat::Png).map_err(|e| fail(e.to_string()))?;
        std::fs::rename(&tmp, path).map_err(|e| fail(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(ticks(0.0, 100.0, false), vec![0.0, 20.0, 40.0, 60.0, 80.0, 100.0]);
        assert_eq!(ticks(1.0, 2.0, true), vec![1.0, 2.0]);
        let t = ticks(3.2, 9.7, false);
        assert!(t[0] >= 3.2 && *t.last().unwrap() <= 9.7 && t.len() >= 3, "{t:?}");
        assert_eq!(label(2.5), "2.50");
        assert_eq!(label(1500.0), "1500");
    }

    #[test]
    fn a_chart_draws_its_series_and_is_written() {
        let chart = Chart {
            title: "tuples/s".into(),
            x_label: "workers".into(),
            y_label: "tuples/s".into(),
            series: vec![Series { name: "pipeline".into(), points: vec![(1.0, 50.0), (2.0, 90.0)] }],
            hlines: vec![HLine { name: "limit".into(), y: 100.0 }],
            y_from_zero: true,
            integer_x: true,
        };
        let img = chart.render().unwrap();
        let blue = img.pixels().filter(|p| p.0 == PALETTE[0]).count();
        assert!(blue > 100, "the series is drawn ({blue} px)");
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("c.png");
        chart.save_png(&p).unwrap();
        assert_eq!(image::open(&p).unwrap().width(), W);
        let empty = Chart { series: vec![], ..chart };
        assert!(matches!(empty.render(), Err(PlotError::Empty(_))));
    }
}
