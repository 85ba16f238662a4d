//! `murmur launch --top` under a pseudo-terminal, as a person runs it: the dashboard's step
//! counter moves while the run goes, the run keeps `murmur run`'s trajectory, and `q` ends it
//! at a step boundary with its report. The pty is the kernel's (posix_openpt), the screen is
//! rebuilt from what the dashboard writes by a small terminal model below (ratatui sends only
//! the cells that changed, so the counter's digits arrive one by one).
#![cfg(feature = "top")]

mod common;
use common::{assert_left_nothing, hash_of, murmur, run_id, Guard};
use std::ffi::CStr;
use std::io::{Read, Write};
use std::os::fd::{FromRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const ROWS: u16 = 40;
const COLS: u16 = 110;

/// A new pty of ROWS × COLS: (master, slave).
fn open_pty() -> (OwnedFd, OwnedFd) {
    // SAFETY: plain libc calls on fds this function owns; ptsname_r writes into `name`.
    unsafe {
        let m = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC);
        assert!(m >= 0, "posix_openpt: {}", std::io::Error::last_os_error());
        let master = OwnedFd::from_raw_fd(m);
        assert_eq!(libc::grantpt(m), 0);
        assert_eq!(libc::unlockpt(m), 0);
        let mut name = [0 as libc::c_char; 128];
        assert_eq!(libc::ptsname_r(m, name.as_mut_ptr(), name.len()), 0);
        let s = libc::open(
            name.as_ptr(),
            libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC,
        );
        assert!(
            s >= 0,
            "{:?}: {}",
            CStr::from_ptr(name.as_ptr()),
            std::io::Error::last_os_error()
        );
        let slave = OwnedFd::from_raw_fd(s);
        let ws = libc::winsize {
            ws_row: ROWS,
            ws_col: COLS,
            ws_xpixel: 0,
            ws_ypixel: 0,
        };
        assert_eq!(libc::ioctl(s, libc::TIOCSWINSZ, &ws), 0);
        (master, slave)
    }
}

/// Just enough of a terminal to read the dashboard: cursor positioning, clearing, printing.
struct Screen {
    cells: Vec<Vec<char>>,
    row: usize,
    col: usize,
    pending: Vec<u8>,
    esc: Option<String>,
}

impl Screen {
    fn new() -> Self {
        Screen {
            cells: vec![vec![' '; COLS as usize]; ROWS as usize],
            row: 0,
            col: 0,
            pending: Vec::new(),
            esc: None,
        }
    }

    fn feed(&mut self, bytes: &[u8]) {
        self.pending.extend_from_slice(bytes);
        let valid = match std::str::from_utf8(&self.pending) {
            Ok(s) => s.len(),
            Err(e) => e.valid_up_to(),
        };
        let text = String::from_utf8(self.pending.drain(..valid).collect()).unwrap();
        for c in text.chars() {
            self.char(c);
        }
    }

    fn char(&mut self, c: char) {
        if let Some(seq) = self.esc.as_mut() {
            seq.push(c);
            let s = seq.clone();
            if s == "[" {
                return;
            }
            if let Some(body) = s.strip_prefix('[') {
                if ('@'..='~').contains(&c) {
                    self.esc = None;
                    self.csi(&body[..body.len() - 1], c);
                }
            } else {
                self.esc = None; // a two-character escape
            }
            return;
        }
        match c {
            '\x1b' => self.esc = Some(String::new()),
            '\r' => self.col = 0,
            '\n' => {
                if self.row + 1 < self.cells.len() {
                    self.row += 1;
                } else {
                    self.cells.remove(0);
                    self.cells.push(vec![' '; COLS as usize]);
                }
            }
            '\x08' => self.col = self.col.saturating_sub(1),
            c if c.is_control() => {}
            c => {
                if self.col < COLS as usize {
                    self.cells[self.row][self.col] = c;
                }
                self.col += 1;
            }
        }
    }

    fn csi(&mut self, params: &str, command: char) {
        let nums: Vec<usize> = params
            .trim_start_matches('?')
            .split(';')
            .map(|p| p.parse().unwrap_or(0))
            .collect();
        let at = |k: usize| nums.get(k).copied().filter(|&n| n > 0).unwrap_or(1);
        match command {
            'H' | 'f' => {
                self.row = (at(0) - 1).min(ROWS as usize - 1);
                self.col = (at(1) - 1).min(COLS as usize - 1);
            }
            'J' if params == "2" => self.clear(),
            'K' => {
                for c in &mut self.cells[self.row][self.col.min(COLS as usize)..] {
                    *c = ' ';
                }
            }
            // The alternate screen, entered or left: a clean page either way.
            'h' | 'l' if params == "?1049" => self.clear(),
            _ => {}
        }
    }

    fn clear(&mut self) {
        for r in &mut self.cells {
            r.fill(' ');
        }
    }

    fn text(&self) -> String {
        let rows: Vec<String> = self.cells.iter().map(|r| r.iter().collect()).collect();
        rows.join("\n")
    }
}

/// A counter the dashboard showed: (K, N) of `step K / N` (or `tick K / N`).
type Counter = (u64, u64);

/// The dashboard's counter on `screen`.
fn counter(screen: &str, unit: &str) -> Option<Counter> {
    let pat = format!("{unit} ");
    screen.match_indices(&pat).find_map(|(i, _)| {
        let rest = &screen[i + pat.len()..];
        let (k, rest) = rest.split_once(" / ")?;
        let n: String = rest.chars().take_while(char::is_ascii_digit).collect();
        Some((k.parse().ok()?, n.parse().ok()?))
    })
}

/// `murmur launch --top ARGS` on a pty, killed if the test fails.
struct Dashboard {
    child: Child,
    master: std::fs::File,
    chunks: mpsc::Receiver<Vec<u8>>,
    screen: Screen,
    /// Everything it wrote, as text.
    raw: String,
    /// Every counter value it showed, in order, without repeats.
    shown: Vec<Counter>,
    /// The last screen that showed a counter.
    last: String,
}

impl Drop for Dashboard {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Dashboard {
    fn start(args: &[&str]) -> Self {
        let (master, slave) = open_pty();
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_murmur"));
        cmd.arg("launch")
            .arg("--top")
            .args(args)
            .env("TERM", "xterm-256color")
            .stdin(Stdio::from(slave.try_clone().unwrap()))
            .stdout(Stdio::from(slave.try_clone().unwrap()))
            .stderr(Stdio::from(slave));
        // SAFETY: only async-signal-safe calls between fork and exec: a session of its own
        // with the pty as its controlling terminal, and default signal dispositions.
        unsafe {
            cmd.pre_exec(|| {
                if libc::setsid() < 0 || libc::ioctl(0, libc::TIOCSCTTY, 0) < 0 {
                    return Err(std::io::Error::last_os_error());
                }
                for sig in [libc::SIGHUP, libc::SIGINT, libc::SIGQUIT, libc::SIGTERM] {
                    libc::signal(sig, libc::SIG_DFL);
                }
                Ok(())
            });
        }
        let child = cmd.spawn().expect("murmur starts");
        drop(cmd); // the slave's copies: the master reads EOF (EIO) once murmur is gone
        let master = std::fs::File::from(master);
        let mut reader = master.try_clone().unwrap();
        let (tx, chunks) = mpsc::channel();
        std::thread::spawn(move || {
            let mut buf = [0u8; 8192];
            while let Ok(n) = reader.read(&mut buf) {
                if n == 0 || tx.send(buf[..n].to_vec()).is_err() {
                    break;
                }
            }
        });
        Dashboard {
            child,
            master,
            chunks,
            screen: Screen::new(),
            raw: String::new(),
            shown: Vec::new(),
            last: String::new(),
        }
    }

    /// Read what it draws until `done` says so or it closes the pty; panics after `limit`.
    /// The screen is read between two frames (a frame may come in several writes, and a
    /// half-drawn counter could show digits of two frames): when 15 ms pass without output.
    fn watch(&mut self, unit: &str, limit: Duration, done: &mut dyn FnMut(&[Counter]) -> bool) {
        let until = Instant::now() + limit;
        while !done(&self.shown) {
            let left = until.saturating_duration_since(Instant::now());
            let mut open = match self.chunks.recv_timeout(left) {
                Ok(bytes) => {
                    self.take(&bytes);
                    true
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => false,
                Err(mpsc::RecvTimeoutError::Timeout) => panic!(
                    "not done within {limit:?}; counters {:?}; screen:\n{}",
                    self.shown,
                    self.screen.text()
                ),
            };
            while open {
                match self.chunks.recv_timeout(Duration::from_millis(15)) {
                    Ok(bytes) => self.take(&bytes),
                    Err(mpsc::RecvTimeoutError::Timeout) => break,
                    Err(mpsc::RecvTimeoutError::Disconnected) => open = false,
                }
            }
            let text = self.screen.text();
            if let Some(c) = counter(&text, unit) {
                if self.shown.last() != Some(&c) {
                    self.shown.push(c);
                }
                self.last = text;
            }
            if !open {
                return;
            }
        }
    }

    fn take(&mut self, bytes: &[u8]) {
        self.raw.push_str(&String::from_utf8_lossy(bytes));
        self.screen.feed(bytes);
    }

    /// Wait for it to end; its exit code and the report it printed after the dashboard.
    fn finish(&mut self, unit: &str) -> (Option<i32>, serde_json::Value) {
        self.watch(unit, Duration::from_secs(120), &mut |_| false);
        let status = self.child.wait().unwrap();
        let line = self
            .raw
            .lines()
            .rev()
            .find(|l| l.contains("\"trajectory_hash\""))
            .unwrap_or_else(|| panic!("no report in:\n{}", self.raw));
        let json = &line[line.find('{').unwrap()..];
        let v = serde_json::from_str(json.trim()).unwrap_or_else(|e| panic!("{e}: {json}"));
        (status.code(), v)
    }
}

/// 4 robots, lock-step, [`STEPS`] steps.
const FLAGS: [&str; 6] = ["--robots", "4", "--obstacles", "3", "--seed", "7"];
/// 16000 steps: the dashboard (redrawn every 100 ms) showed 5–7 counters in three runs on the
/// 2-core VM; 4000 steps took 0.4 s on an idle machine and left it one.
const STEPS: u64 = 16000;

#[test]
fn the_dashboard_shows_the_step_counter_moving_and_the_run_keeps_its_trajectory() {
    let steps = STEPS.to_string();
    let flags = [&FLAGS[..], &["--steps", &steps]].concat();
    let reference = hash_of(&murmur(&[&["run", "--json"][..], &flags].concat()));
    let run = run_id("top");
    let _guard = Guard(run.clone());
    // With the live view on a port the system chooses, the dashboard shows the one it chose.
    let live: &[&str] = if cfg!(feature = "live") {
        &["--live", "127.0.0.1:0"]
    } else {
        &[]
    };
    let mut d = Dashboard::start(&[&["--json", "--run", &run][..], live, &flags].concat());
    let (code, v) = d.finish("step");
    assert_eq!(code, Some(0), "{}", d.raw);
    assert_eq!(
        v["trajectory_hash"].as_str(),
        Some(reference.as_str()),
        "{v}"
    );
    assert_eq!(v["steps"], STEPS);
    if cfg!(feature = "live") {
        let shown = d.last.split("live ws://127.0.0.1:").nth(1);
        let port: String = shown
            .unwrap_or_default()
            .chars()
            .take_while(char::is_ascii_digit)
            .collect();
        assert!(
            port.parse::<u16>().is_ok_and(|p| p != 0),
            "the bound live port is not shown:\n{}",
            d.last
        );
    }
    // The counter went up screen after screen, and was seen between the start and the end.
    let shown = &d.shown;
    assert!(
        shown.windows(2).all(|w| w[0].0 < w[1].0),
        "the counter never went down: {shown:?}"
    );
    assert!(
        shown.iter().all(|&(_, n)| n == STEPS),
        "planned steps: {shown:?}"
    );
    let moving: Vec<u64> = shown
        .iter()
        .map(|&(k, _)| k)
        .filter(|&k| k > 0 && k < STEPS)
        .collect();
    // Two screens mid-run with different counters (`shown` has no repeats): it moved.
    assert!(
        moving.len() >= 2,
        "the counter should move while the run goes: {shown:?}"
    );
    // The rest of the last screen: the stages, the robots and the slowest agents.
    let screen = d.last.as_str();
    for what in [
        "steps/s",
        "to_agent",
        "decide",
        "to_world",
        "failed now  none",
        "slowest agents",
    ] {
        assert!(screen.contains(what), "`{what}` not shown:\n{screen}");
    }
    assert_left_nothing(&run, "launch --top");
}

#[test]
fn q_ends_the_run_at_a_step_boundary_with_its_report_and_the_terminal_restored() {
    // Lock-step over threads (the world a thread of the launcher), and real time over
    // iceoryx2 (whose counter counts ticks).
    for (unit, extra) in [
        ("step", &["--transport", "threads"][..]),
        ("tick", &["--mode", "realtime"][..]),
    ] {
        let run = run_id(&format!("top-q-{unit}"));
        let _guard = Guard(run.clone());
        let flags = [
            &["--json", "--run", &run, "--robots", "3", "--obstacles", "2"][..],
            &["--steps", "100000"],
            extra,
        ]
        .concat();
        let mut d = Dashboard::start(&flags);
        d.watch(unit, Duration::from_secs(60), &mut |shown| {
            shown.iter().any(|&(k, _)| k > 0)
        });
        d.master.write_all(b"q").unwrap();
        let (code, v) = d.finish(unit);
        assert_eq!(code, Some(1), "{unit}: {}", d.raw);
        assert_eq!(v["interrupted"], true, "{unit}: {v}");
        assert!(v["steps"].as_u64().unwrap() < 100_000, "{unit}: {v}");
        // Raw mode and the alternate screen are left before the report is printed.
        let left = d
            .raw
            .rfind("\x1b[?1049l")
            .expect("the alternate screen is left");
        assert!(d.raw[left..].contains("trajectory_hash"), "{unit}");
        assert!(d.raw.contains("ended early"), "{unit}: {}", d.raw);
        assert_left_nothing(&run, unit);
    }
}
