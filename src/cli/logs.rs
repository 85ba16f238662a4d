//! Where the CLI's log lines go: stderr, or a [`Monitor`]'s log while a dashboard owns the
//! terminal (`launch --top`), which prints them after it closes.

use murmur::Monitor;
use std::io::Write;
use std::sync::Mutex;
use tracing_subscriber::fmt::MakeWriter;

static CAPTURE: Mutex<Option<Monitor>> = Mutex::new(None);

/// Send this process's log lines to `monitor` from now on (None: to stderr again).
#[cfg(feature = "top")]
pub fn capture(monitor: Option<Monitor>) {
    *CAPTURE.lock().unwrap_or_else(|e| e.into_inner()) = monitor;
}

/// The log subscriber's writer (see the module's documentation).
pub struct Logs;

impl<'a> MakeWriter<'a> for Logs {
    type Writer = LogWriter;
    fn make_writer(&'a self) -> LogWriter {
        match CAPTURE.lock().unwrap_or_else(|e| e.into_inner()).clone() {
            Some(m) => LogWriter::Monitor(m, Vec::new()),
            None => LogWriter::Stderr(std::io::stderr()),
        }
    }
}

/// One log event's writer.
pub enum LogWriter {
    Stderr(std::io::Stderr),
    /// The event's bytes, handed to the monitor line by line when it is written.
    Monitor(Monitor, Vec<u8>),
}

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            LogWriter::Stderr(e) => e.write(buf),
            LogWriter::Monitor(_, b) => {
                b.extend_from_slice(buf);
                Ok(buf.len())
            }
        }
    }
    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            LogWriter::Stderr(e) => e.flush(),
            LogWriter::Monitor(..) => Ok(()),
        }
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        if let LogWriter::Monitor(m, b) = self {
            for line in String::from_utf8_lossy(b).lines() {
                if !line.trim().is_empty() {
                    m.log(line);
                }
            }
        }
    }
}
