//! Figures (plotters): the PNG plots of the evaluation suites and training curves, and
//! [`render`]'s picture of a recording.
//!
//! Text is drawn with DejaVu Sans embedded in the binary (`assets/DejaVuSans.ttf`, Bitstream
//! Vera licence in `assets/DejaVuSans-LICENSE.txt`), so plots need no system fonts.

use crate::error::{err, fail, Context, Error, Result};
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

pub mod render;

const FONT: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");
pub const FAMILY: &str = "sans-serif";
type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

pub fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font is a fixed, known-good file compiled in; failing to parse it is a bug.
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT)
            .unwrap_or_else(|_| panic!("embedded DejaVuSans.ttf does not parse"));
    });
}

/// Colour of series `k` (the same policy gets the same colour in every plot of a run; the
/// same flock in every `render`): Okabe–Ito, told apart with colour-blindness too, cycled past
/// eight.
pub fn colour(k: usize) -> RGBColor {
    const C: [RGBColor; 8] = [
        RGBColor(0, 114, 178),
        RGBColor(213, 94, 0),
        RGBColor(0, 158, 115),
        RGBColor(204, 121, 167),
        RGBColor(230, 159, 0),
        RGBColor(86, 180, 233),
        RGBColor(120, 120, 20),
        RGBColor(60, 60, 60),
    ];
    C[k % C.len()]
}

/// The error of drawing figure `path` (any plotters backend's error).
fn plot_err<E: std::error::Error + Send + Sync + 'static>(
    path: &Path,
) -> impl Fn(E) -> Error + Copy + '_ {
    move |e| Error::Figure {
        path: path.to_path_buf(),
        source: Box::new(e),
    }
}

/// A canvas of `w`×`h` pixels split into `rows` panels, drawn by `draw` and saved as PNG.
/// Make sure `path` (named `what` in the message) can be written before drawing into it: its
/// directory is created and the file opened, so a bad path is one line naming it and the OS's
/// reason, not a drawing backend's error chain.
pub fn writable(path: &Path, what: &str) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| {
            err!(
                "{what} {}: cannot create {}: {e}",
                path.display(),
                dir.display()
            )
        })?;
    }
    std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .map_err(|e| err!("{what} {}: cannot write: {e}", path.display()))?;
    Ok(())
}

fn canvas(
    path: &Path,
    (w, h): (u32, u32),
    rows: usize,
    draw: impl FnOnce(&[Area]) -> Result<()>,
) -> Result<()> {
    register_font();
    writable(path, "plot")?;
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    let err = plot_err(path);
    root.fill(&WHITE).map_err(&err)?;
    draw(&root.split_evenly((rows, 1)))?;
    root.present().map_err(err)
}

/// One panel of grouped bars: `values[g][s]` is (mean, std) of series `s` in group `g`.
pub struct BarPanel<'a> {
    pub title: &'a str,
    pub y_label: &'a str,
    pub values: Vec<Vec<(f64, f64)>>,
}

/// Grouped bar charts with ±std whiskers, one panel per metric, stacked vertically.
pub fn grouped_bars(
    path: &Path,
    x_label: &str,
    groups: &[String],
    series: &[String],
    panels: &[BarPanel],
) -> Result<()> {
    if groups.is_empty() || series.is_empty() {
        fail!("plot {}: nothing to plot", path.display());
    }
    let height = 380 * panels.len() as u32;
    canvas(path, (1400, height), panels.len(), |areas| {
        for (k, (area, p)) in areas.iter().zip(panels).enumerate() {
            bar_panel(path, area, x_label, groups, series, p, k == 0)?;
        }
        Ok(())
    })
}

fn bar_panel(
    path: &Path,
    area: &Area,
    x_label: &str,
    groups: &[String],
    series: &[String],
    p: &BarPanel,
    legend: bool,
) -> Result<()> {
    let err = plot_err(path);
    let top = p
        .values
        .iter()
        .flatten()
        .map(|(m, s)| m + s.max(0.0))
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    // Head room above the bars for the legend (one row per series) in the panel that has it.
    let room = if legend {
        1.3 + 0.08 * series.len() as f64
    } else {
        1.15
    };
    let y_max = if top > 0.0 { top * room } else { 1.0 };
    let n = groups.len();
    let mut chart = ChartBuilder::on(area)
        .caption(p.title, (FAMILY, 22))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.5..n as f64 - 0.5, 0.0..y_max)
        .map_err(&err)?;
    let label = |x: &f64| {
        let g = x.round();
        if (x - g).abs() < 1e-6 && g >= 0.0 && (g as usize) < n {
            groups[g as usize].clone()
        } else {
            String::new()
        }
    };
    chart
        .configure_mesh()
        .disable_x_mesh()
        .light_line_style(RGBColor(240, 240, 240))
        .x_labels(n + 1)
        .x_label_formatter(&label)
        .x_desc(x_label)
        .y_desc(p.y_label)
        .label_style((FAMILY, 15))
        .draw()
        .map_err(&err)?;
    let width = 0.8 / series.len() as f64;
    for (s, name) in series.iter().enumerate() {
        let c = colour(s);
        let x0 = |g: usize| g as f64 - 0.4 + s as f64 * width;
        let bars = (0..n).filter_map(|g| {
            let (m, _) = p.values[g][s];
            m.is_finite()
                .then(|| Rectangle::new([(x0(g), 0.0), (x0(g) + width * 0.9, m)], c.filled()))
        });
        let drawn = chart.draw_series(bars).map_err(&err)?;
        if legend {
            drawn
                .label(name.as_str())
                .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], c.filled()));
        }
        let whiskers = (0..n).filter_map(|g| {
            let (m, sd) = p.values[g][s];
            let xc = x0(g) + width * 0.45;
            (m.is_finite() && sd.is_finite() && sd > 0.0).then(|| {
                PathElement::new(
                    vec![(xc, (m - sd).max(0.0)), (xc, m + sd)],
                    BLACK.stroke_width(1),
                )
            })
        });
        chart.draw_series(whiskers).map_err(&err)?;
    }
    if legend {
        legend_box(&mut chart).map_err(&err)?;
    }
    Ok(())
}

/// The legend box of every chart (upper right, translucent, framed), on any backend.
pub fn legend_box<'a, DB, X, Y>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>>
where
    DB: DrawingBackend + 'a,
    X: Ranged,
    Y: Ranged,
{
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FAMILY, 15))
        .draw()
}

/// One line of a line chart.
pub struct Line {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// (low, high) at each point, drawn as a translucent band (empty: none).
    pub band: Vec<(f64, f64)>,
}

/// One panel of a line chart.
pub struct LinePanel<'a> {
    pub title: &'a str,
    pub y_label: &'a str,
    pub log_y: bool,
    pub lines: Vec<Line>,
}

/// Line charts with markers, one panel per entry, stacked vertically, sharing `x_label`.
pub fn line_panels(path: &Path, x_label: &str, panels: &[LinePanel]) -> Result<()> {
    let height = 360 * panels.len() as u32;
    canvas(path, (1000, height.max(500)), panels.len(), |areas| {
        for (area, p) in areas.iter().zip(panels) {
            line_panel(path, area, x_label, p)?;
        }
        Ok(())
    })
}

fn line_panel(path: &Path, area: &Area, x_label: &str, p: &LinePanel) -> Result<()> {
    let pts = || p.lines.iter().flat_map(|l| &l.points);
    let finite = |v: &f64| v.is_finite() && (!p.log_y || *v > 0.0);
    let xs: Vec<f64> = pts().map(|q| q.0).filter(|v| v.is_finite()).collect();
    let band = p
        .lines
        .iter()
        .flat_map(|l| &l.band)
        .flat_map(|b| [b.0, b.1]);
    let ys: Vec<f64> = pts().map(|q| q.1).chain(band).filter(finite).collect();
    if xs.is_empty() || ys.is_empty() {
        fail!("plot {}: panel `{}` has no data", path.display(), p.title);
    }
    let (x0, x1) = span(&xs, 0.05);
    let (lo, hi) = ys
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &y| {
            (a.min(y), b.max(y))
        });
    let mut chart = ChartBuilder::on(area);
    chart
        .caption(p.title, (FAMILY, 22))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(70);
    if p.log_y {
        let range = (lo / 2.0)..(hi * 4.0);
        draw_lines(path, &mut chart, x0..x1, range.log_scale(), x_label, p)
    } else {
        let (y0, y1) = span(&ys, 0.08);
        // Room above the data for the legend.
        draw_lines(
            path,
            &mut chart,
            x0..x1,
            y0..y1 + (y1 - y0) * 0.25,
            x_label,
            p,
        )
    }
}

/// [min, max] of `v`, widened by `pad` of its width (or ±1 if it is a single value).
fn span(v: &[f64], pad: f64) -> (f64, f64) {
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let w = hi - lo;
    if w > 0.0 {
        (lo - pad * w, hi + pad * w)
    } else {
        (lo - 1.0, hi + 1.0)
    }
}

fn draw_lines<Y>(
    path: &Path,
    builder: &mut ChartBuilder<BitMapBackend>,
    x: std::ops::Range<f64>,
    y: Y,
    x_label: &str,
    p: &LinePanel,
) -> Result<()>
where
    Y: AsRangedCoord<Value = f64>,
    Y::CoordDescType: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let err = plot_err(path);
    let mut chart = builder
        .build_cartesian_2d::<RangedCoordf64, Y::CoordDescType>(x.into(), y.into())
        .map_err(&err)?;
    let x_fmt = |x: &f64| {
        if (x - x.round()).abs() < 1e-9 {
            format!("{x:.0}")
        } else {
            format!("{x:.2}")
        }
    };
    chart
        .configure_mesh()
        .x_label_formatter(&x_fmt)
        .light_line_style(RGBColor(240, 240, 240))
        .x_desc(x_label)
        .y_desc(p.y_label)
        .label_style((FAMILY, 15))
        .draw()
        .map_err(&err)?;
    for (k, l) in p.lines.iter().enumerate() {
        let c = colour(k);
        let ok = |x: f64, y: f64| x.is_finite() && y.is_finite() && (!p.log_y || y > 0.0);
        let upper = l.points.iter().zip(&l.band).map(|(q, b)| (q.0, b.1));
        let lower = l.points.iter().zip(&l.band).map(|(q, b)| (q.0, b.0)).rev();
        let outline: Vec<(f64, f64)> = upper.chain(lower).filter(|&(x, y)| ok(x, y)).collect();
        if outline.len() > 2 {
            chart
                .draw_series(std::iter::once(Polygon::new(outline, c.mix(0.18).filled())))
                .map_err(&err)?;
        }
        let pts: Vec<(f64, f64)> = l
            .points
            .iter()
            .copied()
            .filter(|q| q.0.is_finite() && q.1.is_finite() && (!p.log_y || q.1 > 0.0))
            .collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
            .map_err(&err)?
            .label(l.label.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        if pts.len() <= 40 {
            chart
                .draw_series(pts.iter().map(|&q| Circle::new(q, 4, c.filled())))
                .map_err(&err)?;
        }
    }
    legend_box(&mut chart).map_err(&err)
}

/// A training curve (`curve.csv` of `murmur train`, columns `CURVE_HEADER`).
pub struct Curve {
    pub label: String,
    pub episode: Vec<f64>,
    pub world_steps: Vec<f64>,
    pub mean_reward: Vec<f64>,
    pub mean_local_reward: Vec<f64>,
    pub global_reward: Vec<f64>,
    pub success_rate: Vec<f64>,
    pub order: Vec<f64>,
    pub tracking: Vec<f64>,
    pub wall_s: Vec<f64>,
}

impl Curve {
    /// Reads the columns it plots by name; errors name the file and the column or line.
    pub fn load(label: &str, path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
        let col = |name: &str| {
            header
                .iter()
                .position(|h| h.trim() == name)
                .ok_or_else(|| err!("{}: no column `{name}` in the header", path.display()))
        };
        let cols = [
            col("episode")?,
            col("world_steps")?,
            col("mean_reward")?,
            col("mean_local_reward")?,
            col("global_reward")?,
            col("success_rate")?,
            col("order")?,
            col("tracking")?,
            col("wall_s")?,
        ];
        let mut v: [Vec<f64>; 9] = Default::default();
        for (i, line) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let fields: Vec<&str> = line.split(',').collect();
            for (k, &c) in cols.iter().enumerate() {
                let x = fields.get(c).and_then(|f| f.trim().parse::<f64>().ok());
                let x = x.ok_or_else(|| {
                    err!(
                        "{}: line {}: `{}` is not a number",
                        path.display(),
                        i + 2,
                        header[c]
                    )
                })?;
                v[k].push(x);
            }
        }
        if v[0].is_empty() {
            fail!("{}: no rows", path.display());
        }
        let [episode, world_steps, mean_reward, mean_local_reward, global_reward, success_rate, order, tracking, wall_s] =
            v;
        Ok(Curve {
            label: label.to_string(),
            episode,
            world_steps,
            mean_reward,
            mean_local_reward,
            global_reward,
            success_rate,
            order,
            tracking,
            wall_s,
        })
    }
}

/// Moving mean over `w` samples (trailing window).
pub fn smooth(x: &[f64], y: &[f64], w: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(y.len());
    let mut sum = 0.0;
    for i in 0..y.len() {
        sum += y[i];
        if i >= w {
            sum -= y[i - w];
        }
        out.push((x[i], sum / (i + 1).min(w) as f64));
    }
    out
}

/// Learning curves: mean reward, Φs, Φo and Φt against episodes, one line per curve,
/// each a trailing moving mean over 1/50 of the run's episodes.
pub fn learning_curves(path: &Path, curves: &[Curve]) -> Result<()> {
    let n = curves.iter().map(|c| c.episode.len()).max().unwrap_or(0);
    let w = (n / 50).max(1);
    type Column = fn(&Curve) -> &Vec<f64>;
    const PANELS: [(&str, &str, Column); 4] = [
        ("mean reward", "reward", |c| &c.mean_reward),
        ("success rate Φs", "Φs", |c| &c.success_rate),
        ("order Φo", "Φo", |c| &c.order),
        ("tracking distance Φt", "Φt (m)", |c| &c.tracking),
    ];
    let lines = |f: Column| -> Vec<Line> {
        curves
            .iter()
            .map(|c| Line {
                label: c.label.clone(),
                points: smooth(&c.episode, f(c), w),
                band: Vec::new(),
            })
            .collect()
    };
    let x_label = format!(
        "episode (moving mean over {w} episode{})",
        if w == 1 { "" } else { "s" }
    );
    line_panels(
        path,
        &x_label,
        &PANELS.map(|(title, y_label, f)| LinePanel {
            title,
            y_label,
            log_y: false,
            lines: lines(f),
        }),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smooth_is_a_trailing_mean() {
        let x = [0.0, 1.0, 2.0, 3.0];
        let y = [1.0, 3.0, 5.0, 7.0];
        let s: Vec<f64> = smooth(&x, &y, 2).into_iter().map(|p| p.1).collect();
        assert_eq!(s, vec![1.0, 2.0, 4.0, 6.0]);
    }

    #[test]
    fn span_pads_and_handles_a_single_value() {
        assert_eq!(span(&[2.0], 0.1), (1.0, 3.0));
        assert_eq!(span(&[0.0, 10.0], 0.1), (-1.0, 11.0));
    }
}
