//! Recordings from the library side: the `murmur-record` crate (format, writer, reader,
//! replay's [`verify()`] and [`stats()`], the view channels), re-exported; [`create`], which
//! opens a recording of a resolved run (`--record FILE`); [`export`] (`murmur export`); the
//! live view ([`start_live`], `--live ADDR`) and [`Watch`], the world node's sink of both.

use crate::error::{fail, Result, Setting};
use crate::spec::Resolved;
pub use murmur_record::*;
use murmur_runtime::msg::{Command, FrameHeader};
use murmur_runtime::sink::StepSink;
use murmur_runtime::status::StatusWriter;
use murmur_runtime::transport::WorldPort;
use murmur_world::{StateView, World};
use std::path::Path;

/// Says what a build without the live view does with `--live`.
pub const NO_LIVE: &str =
    "--live: this murmur was built without the live view (cargo build --release --features live)";

/// The live view of a run (`--live`): the Foxglove WebSocket server of `murmur-record`.
#[cfg(feature = "live")]
pub type Live = murmur_record::live::LiveView;

/// The live view of a run: none in a build without the `live` feature.
#[cfg(not(feature = "live"))]
pub enum Live {}

#[cfg(not(feature = "live"))]
impl Live {
    pub fn addr(&self) -> std::net::SocketAddr {
        match *self {}
    }
    pub fn frame(&mut self, _: &FrameHeader, _: &StateView) {
        match *self {}
    }
}

/// `--live ADDR` names an address this build can serve on (before a run starts anything).
pub fn check_live(addr: Option<&str>) -> Result<()> {
    let Some(addr) = addr else { return Ok(()) };
    #[cfg(feature = "live")]
    {
        murmur_record::live::parse_addr(addr)
            .map_err(|e| crate::Error::setting(Setting::Live, format!("{}: {}", e.addr, e.what)))?;
        Ok(())
    }
    #[cfg(not(feature = "live"))]
    {
        let _ = addr;
        fail!("{NO_LIVE}")
    }
}

/// `--view-lidar ROBOT` names a robot of a run of `robots` robots, and a view that draws
/// its rays: a recording with the scene channels (`record`: the recording's view, if the
/// run records) or the live view.
pub fn check_view_lidar(
    lidar: Option<usize>,
    robots: usize,
    record: Option<ViewMode>,
    live: bool,
) -> Result<()> {
    let Some(i) = lidar else { return Ok(()) };
    if i >= robots {
        return Err(crate::Error::setting(
            Setting::ViewLidar,
            format!(
                "robot {i} does not exist (the run has {robots} robots, ids 0..{})",
                robots - 1
            ),
        ));
    }
    if record != Some(ViewMode::Scene) && !live {
        return Err(crate::Error::setting(
            Setting::ViewLidar,
            format!(
                "robot {i}'s rays are drawn in the view channels: give --record FILE (with \
                 --record-view scene) or --live"
            ),
        ));
    }
    Ok(())
}

/// The log target of the line that says where the live view is served (shown by default).
pub const LIVE_LOG: &str = "murmur::live";

/// Serve the live view of the run on `world` on `addr` (if given), with robot `lidar`'s
/// LiDAR rays, and say where on stderr.
pub fn start_live(addr: Option<&str>, world: &World, lidar: Option<usize>) -> Result<Option<Live>> {
    let Some(addr) = addr else { return Ok(None) };
    #[cfg(feature = "live")]
    {
        let scene = ViewScene::from_world(world).with_lidar(lidar);
        let live = murmur_record::live::LiveView::start(addr, scene)
            .map_err(|e| crate::Error::setting(Setting::Live, format!("{}: {}", e.addr, e.what)))?;
        // A log line, not a print: under `launch --top` the dashboard owns the terminal and
        // shows the address itself. The CLI's default filter lets this target through.
        tracing::info!(
            target: LIVE_LOG,
            "live view on ws://{} (Foxglove: Open connection, Foxglove WebSocket)",
            live.addr()
        );
        Ok(Some(live))
    }
    #[cfg(not(feature = "live"))]
    {
        let _ = (addr, world, lidar);
        fail!("{NO_LIVE}")
    }
}

/// What the world node tells: the recording, the live view and a monitor's status board,
/// any of them (or none, as `()`).
pub struct Watch<'a> {
    pub rec: Option<&'a mut Recorder>,
    pub live: Option<&'a mut Live>,
    pub status: Option<&'a mut StatusWriter>,
}

impl StepSink for Watch<'_> {
    fn frame(
        &mut self,
        header: &FrameHeader,
        view: &StateView,
    ) -> std::result::Result<(), murmur_runtime::Error> {
        if let Some(l) = self.live.as_deref_mut() {
            l.frame(header, view);
        }
        if let Some(s) = self.status.as_deref_mut() {
            s.frame(header, view)?;
        }
        match self.rec.as_deref_mut() {
            Some(r) => StepSink::frame(r, header, view),
            None => Ok(()),
        }
    }
    fn command(&mut self, cmd: &Command, received_ns: u64) {
        if let Some(s) = self.status.as_deref_mut() {
            s.command(cmd, received_ns);
        }
        if let Some(r) = self.rec.as_deref_mut() {
            StepSink::command(r, cmd, received_ns);
        }
    }
    fn end_step(
        &mut self,
        port: &mut dyn WorldPort,
    ) -> std::result::Result<(), murmur_runtime::Error> {
        if let Some(s) = self.status.as_deref_mut() {
            s.end_step(port)?;
        }
        match self.rec.as_deref_mut() {
            Some(r) => StepSink::end_step(r, port),
            None => Ok(()),
        }
    }
    fn restarted(
        &mut self,
        port: &mut dyn WorldPort,
    ) -> std::result::Result<(), murmur_runtime::Error> {
        match self.rec.as_deref_mut() {
            Some(r) => r.restarted(port),
            None => Ok(()),
        }
    }
}

/// What [`export`] wrote.
#[derive(Clone, Debug)]
pub struct Exported {
    pub steps: u64,
    /// How the input ends (a damaged input is exported up to its last good step).
    pub ending: Option<Ending>,
    /// One line on how the input ends.
    pub ending_message: String,
}

/// `murmur export INPUT --out OUTPUT`: a copy of the recording `input` with the view
/// channels ([`ViewMode::Scene`], with robot `lidar`'s LiDAR rays if given); murmur's own
/// channels are copied message for message. A
/// recording from before the clock offset ([`Meta::clock_offset_ns`]) gets one that puts its
/// last step at the file's modification time.
pub fn export(input: &Path, output: &Path, lidar: Option<usize>) -> Result<Exported> {
    if murmur_world::limits::same_file(output, input) {
        fail!(
            "--out {}: is the recording being exported; it would be overwritten",
            output.display()
        );
    }
    let (mut reader, scenario) = open(input)?;
    let world = scenario.build(reader.meta().scenario.seed)?;
    if let Some(i) = lidar.filter(|&i| i >= world.len()) {
        return Err(crate::Error::setting(
            Setting::ViewLidar,
            format!(
                "robot {i} does not exist (the recording has {} robots, ids 0..{})",
                world.len(),
                world.len() - 1
            ),
        ));
    }
    let mut meta = reader.meta().clone();
    if meta.clock_offset_ns.is_none() {
        // A first pass for the last frame's stamp.
        let mut last = None;
        while let Some(s) = reader.next_step() {
            last = Some(s.header.stamp_ns);
        }
        let modified = std::fs::metadata(input)
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map(|d| d.as_nanos() as u64);
        meta.clock_offset_ns = Some(match (modified, last) {
            (Some(wall), Some(mono)) => wall.saturating_sub(mono),
            _ => writer::clock_offset_now(),
        });
        reader = open(input)?.0;
    }
    let scene = ViewScene::from_world(&world).with_lidar(lidar);
    let mut rec = Recorder::create(output, &meta, Some(scene))?;
    while let Some(s) = reader.next_step() {
        rec.frame_words(&s.header, &s.words);
        for c in &s.commands {
            rec.command(&c.msg, c.log_time);
        }
        for d in &s.dists {
            rec.dist(&d.msg, d.log_time);
        }
        rec.end_step()?;
    }
    let steps = rec.finish()?;
    if steps == 0 {
        let _ = std::fs::remove_file(output);
        fail!("{}", reader.ending_message());
    }
    Ok(Exported {
        steps,
        ending: reader.ending().cloned(),
        ending_message: reader.ending_message(),
    })
}

/// Open a recording of `run` on `world` (before its first step), with the view channels
/// `view` says (and robot `lidar`'s LiDAR rays in them).
#[allow(clippy::too_many_arguments)]
pub fn create(
    path: &Path,
    run: &Resolved,
    mode: RunMode,
    transport: Transport,
    world: &World,
    planned_steps: u64,
    rates: Option<(f64, f64)>,
    view: ViewMode,
    lidar: Option<usize>,
) -> Result<Recorder> {
    run.check_output(Setting::Record, path)?;
    let spec = &run.spec;
    let mut meta = Meta::new(
        env!("CARGO_PKG_VERSION"),
        mode,
        transport,
        run.config_hash(),
        world.len(),
        world.num_flocks(),
        planned_steps,
        ScenarioMeta {
            scenario: spec.scenario.clone(),
            robots: spec.robots,
            obstacles: spec.obstacles,
            seed: spec.seed,
            steps: spec.steps,
            policy: spec.policy.clone(),
            faults: spec.faults.values(),
        },
        Some(run.scenario.clone()),
    );
    if let Some((rate, control)) = rates {
        meta.rate_hz = Some(rate);
        meta.control_hz = Some(control);
    }
    let view = match view {
        ViewMode::None => None,
        ViewMode::Scene => Some(ViewScene::from_world(world).with_lidar(lidar)),
    };
    Ok(Recorder::create(path, &meta, view)?)
}
