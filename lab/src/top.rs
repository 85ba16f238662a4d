//! A terminal dashboard of a live launch (`murmur launch --top`, feature `top`), after the manner of `dora
//! top`. It draws a [`Monitor`] (the world's status board, the launcher's restarts, the
//! children's log) with ratatui on its own thread, about 10 times a second: step counter and
//! steps/s, per-stage latency percentiles of the latest samples, failed and restarted robots,
//! the slowest agents and the last log lines. The world never waits for it.
//!
//! The terminal is restored when the dashboard closes, on an error and on a panic (ratatui's
//! panic hook). `q`, Esc and Ctrl-C (the terminal is in raw mode, so Ctrl-C is a key here, not
//! a signal) cancel the run: it ends at its next step boundary with its report, as on SIGINT.

use crate::error::{fail, Context, Result};
use crate::monitor::{Monitor, Phase, Snapshot, Stage};
use crate::Cancel;
use murmur_runtime::kind::RunMode;
use murmur_runtime::status::RING;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Cell, Gauge, Paragraph, Row, Table};
use ratatui::{DefaultTerminal, Frame};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How often the dashboard draws (it also wakes for a key).
const REFRESH: Duration = Duration::from_millis(100);
/// The agents the table lists.
const SLOWEST: usize = 8;
/// steps/s is measured over about this long.
const RATE_WINDOW: Duration = Duration::from_secs(1);

/// A dashboard on the terminal (see the module's documentation); [`Dashboard::close`]
/// restores the terminal, and so does dropping it.
pub struct Dashboard {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<std::io::Result<()>>>,
}

impl Dashboard {
    /// Take over the terminal and draw `monitor` until closed; the quit keys cancel `cancel`.
    /// `title` says what runs.
    pub fn start(monitor: Monitor, cancel: Cancel, title: String) -> Result<Self> {
        let terminal = match ratatui::try_init() {
            Ok(t) => t,
            Err(e) => {
                ratatui::restore();
                return Err(e).context("--top: cannot take over the terminal");
            }
        };
        let stop = Arc::new(AtomicBool::new(false));
        let thread = std::thread::Builder::new()
            .name("murmur-top".into())
            .spawn({
                let stop = stop.clone();
                move || draw_until(terminal, &monitor, &cancel, &stop, &title)
            });
        let thread = match thread {
            Ok(t) => t,
            Err(e) => {
                ratatui::restore();
                return Err(e).context("--top: cannot start the dashboard's thread");
            }
        };
        Ok(Dashboard {
            stop,
            thread: Some(thread),
        })
    }

    /// Stop drawing and give the terminal back.
    pub fn close(mut self) -> Result<()> {
        self.shut()
    }

    fn shut(&mut self) -> Result<()> {
        self.stop.store(true, Ordering::SeqCst);
        let drawn = self.thread.take().map(|t| t.join());
        ratatui::restore();
        match drawn {
            Some(Ok(Err(e))) => Err(e).context("--top: the dashboard failed"),
            Some(Err(_)) => fail!("--top: the dashboard's thread panicked"),
            _ => Ok(()),
        }
    }
}

impl Drop for Dashboard {
    fn drop(&mut self) {
        if self.thread.is_some() {
            let _ = self.shut();
        }
    }
}

/// Steps per second over the last [`RATE_WINDOW`].
#[derive(Default)]
struct Rate(VecDeque<(Instant, u64)>);

impl Rate {
    fn push(&mut self, at: Instant, steps: u64) -> Option<f64> {
        self.0.push_back((at, steps));
        while self.0.len() > 2 && at - self.0[1].0 >= RATE_WINDOW {
            self.0.pop_front();
        }
        let (t0, s0) = *self.0.front()?;
        let dt = (at - t0).as_secs_f64();
        (dt >= 0.2).then(|| steps.saturating_sub(s0) as f64 / dt)
    }
}

fn draw_until(
    mut terminal: DefaultTerminal,
    monitor: &Monitor,
    cancel: &Cancel,
    stop: &AtomicBool,
    title: &str,
) -> std::io::Result<()> {
    let mut rate = Rate::default();
    let mut quit = false;
    while !stop.load(Ordering::SeqCst) {
        let now = Instant::now();
        let snap = monitor.snapshot(SLOWEST);
        let per_s = snap
            .as_ref()
            .filter(|s| s.phase == Phase::Running)
            .and_then(|s| rate.push(now, s.steps));
        let view = View {
            title,
            snap: snap.as_ref(),
            per_s,
            restarts: restarts(monitor),
            logs: monitor.recent_logs(50),
            quit: quit || cancel.is_cancelled(),
        };
        terminal.draw(|f| view.draw(f))?;
        let until = now + REFRESH;
        while let Some(left) = until.checked_duration_since(Instant::now()) {
            if stop.load(Ordering::SeqCst) || !event::poll(left)? {
                break;
            }
            if let Event::Key(k) = event::read()? {
                let ctrl_c =
                    k.code == KeyCode::Char('c') && k.modifiers.contains(KeyModifiers::CONTROL);
                if k.kind == KeyEventKind::Press
                    && (ctrl_c || matches!(k.code, KeyCode::Char('q') | KeyCode::Esc))
                {
                    cancel.cancel();
                    quit = true;
                    break;
                }
            }
        }
    }
    Ok(())
}

/// Restarted robots with how often, in robot order.
fn restarts(monitor: &Monitor) -> Vec<(u32, usize)> {
    let mut by: Vec<(u32, usize)> = Vec::new();
    for r in monitor.restarts() {
        match by.iter_mut().find(|(i, _)| *i == r.robot) {
            Some((_, k)) => *k += 1,
            None => by.push((r.robot, 1)),
        }
    }
    by.sort_unstable();
    by
}

/// One screen's worth.
struct View<'a> {
    title: &'a str,
    snap: Option<&'a Snapshot>,
    per_s: Option<f64>,
    restarts: Vec<(u32, usize)>,
    logs: Vec<String>,
    quit: bool,
}

fn bold() -> Style {
    Style::default().add_modifier(Modifier::BOLD)
}

fn list(ids: impl Iterator<Item = String>) -> String {
    let v: Vec<String> = ids.collect();
    if v.is_empty() {
        "none".into()
    } else if v.len() > 24 {
        format!("{} … ({} in all)", v[..24].join(", "), v.len())
    } else {
        v.join(", ")
    }
}

impl View<'_> {
    fn draw(&self, f: &mut Frame) {
        let [head, gauge, latency, robots, slowest, logs] = Layout::vertical([
            Constraint::Length(3),
            Constraint::Length(1),
            Constraint::Length(7),
            Constraint::Length(4),
            Constraint::Length(SLOWEST as u16 + 3),
            Constraint::Min(3),
        ])
        .areas(f.area());
        let keys = if self.quit {
            " stopping at the next step boundary… "
        } else {
            " q: quit (ends the run) "
        };
        let block = Block::bordered()
            .title(Line::from(format!(" {} ", self.title)).style(bold()))
            .title(Line::from(keys).right_aligned());
        let Some(s) = self.snap else {
            f.render_widget(Paragraph::new("starting the run…").block(block), head);
            return;
        };
        let unit = match s.mode {
            RunMode::Realtime => "tick",
            _ => "step",
        };
        let planned = if s.planned > 0 {
            s.planned.to_string()
        } else {
            "?".into()
        };
        let state = match s.phase {
            Phase::Starting => "waiting for the agents".to_string(),
            Phase::Running => format!("running {:.1} s", s.running_s),
            Phase::Ended => format!("ended after {:.1} s", s.running_s),
        };
        let rate = self.per_s.map_or_else(|| "-".into(), |r| format!("{r:.0}"));
        // The live view's bound address (a requested port 0 is the one the system chose).
        let live = s
            .live
            .map_or_else(String::new, |addr| format!("   live ws://{addr}"));
        let line = Line::from(vec![
            Span::styled(format!("{unit} {} / {planned}", s.steps), bold()),
            Span::raw(format!(
                "   {rate} {unit}s/s   {state}   {} commands{live}",
                s.commands
            )),
        ]);
        f.render_widget(Paragraph::new(line).block(block), head);
        let ratio = if s.planned > 0 {
            (s.steps as f64 / s.planned as f64).clamp(0.0, 1.0)
        } else {
            0.0
        };
        f.render_widget(
            Gauge::default()
                .ratio(ratio)
                .gauge_style(Style::default().fg(Color::Cyan)),
            gauge,
        );
        let header = Row::new(["stage", "p50", "p90", "p99", "max", "samples"]).style(bold());
        let rows = Stage::ALL.iter().map(|&st| {
            let p = s.stages[st as usize];
            let us = |x: f64| {
                if p.count == 0 {
                    "-".to_string()
                } else {
                    format!("{x:.1}")
                }
            };
            Row::new([
                Cell::from(st.name(s.mode)),
                Cell::from(us(p.p50)),
                Cell::from(us(p.p90)),
                Cell::from(us(p.p99)),
                Cell::from(us(p.max)),
                Cell::from(p.count.to_string()),
            ])
        });
        let widths = [Constraint::Length(10), Constraint::Length(10)];
        let widths = [
            widths[0], widths[1], widths[1], widths[1], widths[1], widths[1],
        ];
        f.render_widget(
            Table::new(rows, widths).header(header).block(
                Block::bordered()
                    .title(format!(" latency (µs), latest ≤{RING} samples per stage ")),
            ),
            latency,
        );
        let failed = Line::from(vec![
            Span::raw("failed now  "),
            Span::styled(
                list(s.failed.iter().map(u32::to_string)),
                if s.failed.is_empty() {
                    Style::default()
                } else {
                    Style::default().fg(Color::Red).add_modifier(Modifier::BOLD)
                },
            ),
            Span::raw(format!("   (of {} robots)", s.robots)),
        ]);
        let restarted = Line::from(format!(
            "restarted   {}",
            list(self.restarts.iter().map(|(i, k)| if *k > 1 {
                format!("{i} ×{k}")
            } else {
                i.to_string()
            }))
        ));
        f.render_widget(
            Paragraph::new(vec![failed, restarted]).block(Block::bordered().title(" robots ")),
            robots,
        );
        let header = Row::new(["robot", "round trip µs", "decide µs", ""]).style(bold());
        let rows = s.slowest.iter().map(|a| {
            let row = Row::new([
                Cell::from(a.robot.to_string()),
                Cell::from(format!("{:.1}", a.reply_us)),
                Cell::from(format!("{:.1}", a.decide_us)),
                Cell::from(if a.failed { "failed" } else { "" }),
            ]);
            if a.failed {
                row.style(Style::default().fg(Color::Red))
            } else {
                row
            }
        });
        let widths = [
            Constraint::Length(7),
            Constraint::Length(15),
            Constraint::Length(11),
            Constraint::Length(8),
        ];
        f.render_widget(
            Table::new(rows, widths).header(header).block(
                Block::bordered().title(" slowest agents (frame sent → command in, smoothed) "),
            ),
            slowest,
        );
        let room = logs.height.saturating_sub(2) as usize;
        let lines: Vec<Line> = self.logs[self.logs.len().saturating_sub(room)..]
            .iter()
            .map(|l| Line::from(plain(l)))
            .collect();
        f.render_widget(
            Paragraph::new(lines).block(Block::bordered().title(" log ")),
            logs,
        );
    }
}

/// `s` without its terminal escape sequences (log lines carry colours).
fn plain(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\x1b' {
            // CSI: ESC [ parameters … final byte in @..~.
            if chars.next() == Some('[') {
                for c in chars.by_ref() {
                    if ('@'..='~').contains(&c) {
                        break;
                    }
                }
            }
        } else if !c.is_control() || c == '\t' {
            out.push(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_lines_lose_their_colours() {
        assert_eq!(
            plain("\x1b[2m2026\x1b[0m \x1b[33m WARN\x1b[0m agent exited\r"),
            "2026  WARN agent exited"
        );
    }

    #[test]
    fn the_rate_is_over_the_last_second() {
        let mut r = Rate::default();
        let t = Instant::now();
        let at = |k: u64| t + Duration::from_millis(100 * k);
        assert_eq!(r.push(at(0), 0), None);
        assert_eq!(r.push(at(1), 100), None);
        // 1000 steps/s for 3 s …
        for k in 2..=30 {
            let x = r.push(at(k), 100 * k).unwrap();
            assert!((x - 1000.0).abs() < 1e-6, "{x}");
        }
        // … then 100: a second later the rate says so.
        let mut x = 0.0;
        for k in 31..=45 {
            x = r.push(at(k), 3000 + 10 * (k - 30)).unwrap();
        }
        assert!((x - 100.0).abs() < 1e-6, "{x}");
    }
}
