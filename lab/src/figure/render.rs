//! One picture of a recorded run, like the paper's "cluster crossing" figure: the obstacles
//! (rebuilt from the recorded scenario and seed), every robot's trajectory — in its own colour
//! with one flock, in its flock's colour with several (two flocks of 100 crossing stay
//! readable) — with its start (hollow) and end (filled) position, the onset of each robot's
//! first collision (red cross) and failure (black square), each flock's target path (black
//! line) and the arena walls (grey).

use super::{legend_box, plot_err, register_font, writable, FAMILY};
use crate::error::{fail, Result};
use crate::recording;
use murmur_world::observation::{STATUS_COLLIDED, STATUS_FAILED};
use murmur_world::obstacle::Boundary;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// What [`render`] drew.
#[derive(Clone, Debug)]
pub struct Rendered {
    pub robots: usize,
    pub steps: usize,
    /// The recording ends in a corrupt chunk: what its reader said (the steps before it
    /// were drawn).
    pub warning: Option<String>,
}

/// What the picture shows, in metres.
struct Scene {
    warning: Option<String>,
    title: String,
    obstacles: Vec<Vec<(f64, f64)>>,
    walls: Vec<[(f64, f64); 2]>,
    /// Per robot, its positions step by step.
    paths: Vec<Vec<(f64, f64)>>,
    /// Per robot, its flock.
    flock: Vec<u16>,
    /// Per flock, its target's positions step by step.
    targets: Vec<Vec<(f64, f64)>>,
    collisions: Vec<(f64, f64)>,
    failures: Vec<(f64, f64)>,
}

impl Scene {
    fn bounds(&self) -> (f64, f64, f64, f64) {
        let pts = self
            .paths
            .iter()
            .chain(&self.targets)
            .chain(&self.obstacles)
            .flatten()
            .chain(self.walls.iter().flatten());
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in pts.filter(|(x, y)| x.is_finite() && y.is_finite()) {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
        if x0 > x1 {
            return (-1.0, 1.0, -1.0, 1.0);
        }
        let pad = 0.5 + 0.03 * (x1 - x0).max(y1 - y0);
        (x0 - pad, x1 + pad, y0 - pad, y1 + pad)
    }
}

/// Draw the recording `file` to `out` (`.png` or `.svg`), `width` pixels wide (200..=8000;
/// the height follows the scene's aspect ratio). A recording that ends in a corrupt chunk is
/// drawn up to it ([`Rendered::warning`]).
pub fn render(file: &Path, out: &Path, width: u32) -> Result<Rendered> {
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    if !matches!(ext.as_deref(), Some("png" | "svg")) {
        fail!(
            "--out {}: the picture must end in .png or .svg",
            out.display()
        );
    }
    if !(200..=8000).contains(&width) {
        fail!("--width must be in 200..=8000 pixels, got {width}");
    }
    let scene = load(file)?;
    let (x0, x1, y0, y1) = scene.bounds();
    // Equal scales on both axes: the height follows from the data's aspect ratio.
    let plot_w = width.saturating_sub(110) as f64;
    let h = ((plot_w * (y1 - y0) / (x1 - x0)) as u32 + 120).clamp(300, 3 * width);
    let size = (width, h);
    if murmur_world::limits::same_file(out, file) {
        fail!(
            "--out {}: is the recording being drawn; it would be overwritten",
            out.display()
        );
    }
    writable(out, "--out")?;
    register_font();
    if ext.as_deref() == Some("png") {
        draw(
            BitMapBackend::new(out, size).into_drawing_area(),
            &scene,
            out,
        )
    } else {
        draw(SVGBackend::new(out, size).into_drawing_area(), &scene, out)
    }?;
    Ok(Rendered {
        robots: scene.paths.len(),
        steps: scene.paths.first().map_or(0, |p| p.len()),
        warning: scene.warning,
    })
}

/// Read the recording and rebuild its scene.
fn load(file: &Path) -> Result<Scene> {
    let (mut reader, scenario) = recording::open(file)?;
    let world = scenario.build(reader.meta().scenario.seed)?;
    let n = reader.meta().robots;
    let mut obstacles: Vec<Vec<(f64, f64)>> = Vec::new();
    for o in &world.scene().obstacles {
        obstacles.push(match &o.boundary {
            Boundary::Circle { center, radius } => (0..48)
                .map(|k| {
                    let t = k as f64 / 48.0 * std::f64::consts::TAU;
                    (
                        center.x as f64 + *radius as f64 * t.cos(),
                        center.y as f64 + *radius as f64 * t.sin(),
                    )
                })
                .collect(),
            Boundary::Polygon { vertices, .. } => {
                vertices.iter().map(|v| (v.x as f64, v.y as f64)).collect()
            }
        });
    }
    let walls = world
        .scene()
        .walls
        .iter()
        .map(|[a, b]| [(a.x as f64, a.y as f64), (b.x as f64, b.y as f64)])
        .collect();
    let mut scene = Scene {
        warning: None,
        title: String::new(),
        obstacles,
        walls,
        paths: vec![Vec::new(); n],
        flock: world.flocks().to_vec(),
        targets: vec![Vec::new(); world.num_flocks()],
        collisions: Vec::new(),
        failures: Vec::new(),
    };
    let mut prev_status = vec![0u8; n];
    let mut first_step = None;
    while let Some(s) = reader.next_step() {
        first_step.get_or_insert(s.header.step);
        let v = s.view();
        for (i, prev) in prev_status.iter_mut().enumerate().take(v.p.len()) {
            let p = (v.p[i].x as f64, v.p[i].y as f64);
            scene.paths[i].push(p);
            let onset = |bit: u8| v.status[i] & bit != 0 && *prev & bit == 0;
            if onset(STATUS_COLLIDED) {
                scene.collisions.push(p);
            }
            if onset(STATUS_FAILED) {
                scene.failures.push(p);
            }
            *prev = v.status[i];
        }
        for (f, t) in v.targets.iter().enumerate().take(scene.targets.len()) {
            scene.targets[f].push((t.p.x as f64, t.p.y as f64));
        }
    }
    if reader.steps() == 0 {
        fail!("{}", reader.ending_message());
    }
    if let Some(recording::Ending::Corrupt { .. }) = reader.ending() {
        scene.warning = Some(format!(
            "{} (drawing the steps before it)",
            reader.ending_message()
        ));
    }
    let m = reader.meta();
    scene.title = format!(
        "{} — {} robots, policy {}, seed {}, steps {}–{} ({}), {} collided",
        m.scenario.scenario,
        n,
        m.scenario.policy,
        m.scenario.seed,
        first_step.unwrap_or(0),
        reader.last_step().unwrap_or(0),
        recording::how(m.mode, m.transport),
        scene.collisions.len()
    );
    Ok(scene)
}

impl Scene {
    fn flocks(&self) -> usize {
        self.targets.len()
    }

    /// Robot i's colour: a hue of its own with one flock, its flock's colour with several.
    fn colour(&self, i: usize) -> RGBColor {
        if self.flocks() > 1 {
            return super::colour(self.flock[i] as usize);
        }
        let n = self.paths.len().max(1) as f64;
        let (r, g, b) = HSLColor(0.9 * i as f64 / n, 0.8, 0.42).rgb();
        RGBColor(r, g, b)
    }
}

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, s: &Scene, out: &Path) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = plot_err::<DrawingAreaErrorKind<DB::ErrorType>>(out);
    root.fill(&WHITE).map_err(err)?;
    let (x0, x1, y0, y1) = s.bounds();
    let mut chart = ChartBuilder::on(&root)
        .caption(&s.title, (FAMILY, 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .light_line_style(RGBColor(240, 240, 240))
        .x_desc("x (m)")
        .y_desc("y (m)")
        .label_style((FAMILY, 14))
        .draw()
        .map_err(err)?;
    let grey = RGBColor(150, 150, 150);
    chart
        .draw_series(
            s.obstacles
                .iter()
                .map(|o| Polygon::new(o.clone(), grey.mix(0.6).filled())),
        )
        .map_err(err)?;
    let wall = RGBColor(110, 110, 110).stroke_width(5);
    let walls = chart
        .draw_series(s.walls.iter().map(|w| PathElement::new(w.to_vec(), wall)))
        .map_err(err)?;
    if !s.walls.is_empty() {
        walls
            .label("arena wall")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], wall));
    }
    let mut labelled = vec![false; s.flocks()];
    for (i, p) in s.paths.iter().enumerate() {
        let c = s.colour(i);
        let series = chart
            .draw_series(LineSeries::new(p.iter().copied(), c.stroke_width(2)))
            .map_err(err)?;
        let f = s.flock[i] as usize;
        if s.flocks() > 1 && !std::mem::replace(&mut labelled[f], true) {
            series.label(format!("flock {f}")).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3))
            });
        }
    }
    for (f, t) in s.targets.iter().enumerate() {
        let series = chart
            .draw_series(LineSeries::new(t.iter().copied(), BLACK.stroke_width(2)))
            .map_err(err)?;
        if f == 0 {
            series.label("target path").legend(|(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(2))
            });
        }
    }
    let ends = |first: bool| {
        s.paths.iter().enumerate().filter_map(move |(i, p)| {
            let q = if first { p.first() } else { p.last() }?;
            let c = s.colour(i);
            Some(if first {
                Circle::new(*q, 5, c.stroke_width(2))
            } else {
                Circle::new(*q, 5, c.filled())
            })
        })
    };
    chart
        .draw_series(ends(true))
        .map_err(err)?
        .label("start")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK.stroke_width(2)));
    chart
        .draw_series(ends(false))
        .map_err(err)?
        .label("end")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK.filled()));
    chart
        .draw_series(
            s.collisions
                .iter()
                .map(|&p| Cross::new(p, 7, RED.stroke_width(3))),
        )
        .map_err(err)?
        .label("collision")
        .legend(|(x, y)| Cross::new((x + 10, y), 7, RED.stroke_width(3)));
    if !s.failures.is_empty() {
        chart
            .draw_series(
                s.failures.iter().map(|&p| {
                    EmptyElement::at(p) + Rectangle::new([(-6, -6), (6, 6)], BLACK.filled())
                }),
            )
            .map_err(err)?
            .label("agent failed")
            .legend(|(x, y)| Rectangle::new([(x + 4, y - 6), (x + 16, y + 6)], BLACK.filled()));
    }
    legend_box(&mut chart).map_err(err)?;
    root.present().map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(flock: Vec<u16>, flocks: usize) -> Scene {
        Scene {
            warning: None,
            title: String::new(),
            obstacles: Vec::new(),
            walls: Vec::new(),
            paths: vec![Vec::new(); flock.len()],
            flock,
            targets: vec![Vec::new(); flocks],
            collisions: Vec::new(),
            failures: Vec::new(),
        }
    }

    #[test]
    fn robots_take_their_flocks_colour_when_there_are_several() {
        let s = scene(vec![0, 0, 1, 1, 0], 2);
        assert_eq!(s.colour(0), s.colour(1));
        assert_eq!(s.colour(0), s.colour(4));
        assert_eq!(s.colour(2), s.colour(3));
        assert_ne!(s.colour(0), s.colour(2));
        // One flock: a colour per robot.
        let s = scene(vec![0; 4], 1);
        assert_ne!(s.colour(0), s.colour(1));
        assert_ne!(s.colour(1), s.colour(3));
    }
}
