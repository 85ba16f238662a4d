//! Futex doorbells: the iceoryx2 transport's wake-ups, in one shared-memory page per run.
//!
//! iceoryx2 0.10's inter-process event is a Unix datagram per listener: waking N agents costs
//! the world N `sendto`s (≈ 10 µs each on a 2-core VM), and every timed wait sets a socket
//! timeout and toggles `O_NONBLOCK`. A lock-step step needs neither per-listener delivery nor
//! event ids — only "a new frame is there" and "the commands you wait for are there" — so
//! both are a futex word in a page that every process of the run maps
//! (`/dev/shm/murmur_<run>_doorbells`, removed with the run's other files):
//!
//! - **frame bell** (world → all agents): the world bumps the sequence word and, if anyone
//!   sleeps on it, wakes them all with one `FUTEX_WAKE`.
//! - **command bell** (agents → world): every command bumps a counter; the world, before it
//!   sleeps, says at which count it wants to be woken (when all the commands it still waits
//!   for have come), so a step costs it one wake-up instead of N.
//!
//! Ringing never blocks and costs an atomic add (plus the wake-up syscall only when someone
//! sleeps). Waiting is "check, announce, check again, sleep on the word's old value": a ring
//! between the last check and the sleep changes the word, so the kernel does not let the
//! waiter sleep (the classic futex protocol, all atomics sequentially consistent).
//! The data itself never goes through here: frames and commands stay in iceoryx2's shared
//! memory; a waiter re-checks its subscriber after every wake-up, so a spurious or early
//! wake-up is harmless.

use std::fs::OpenOptions;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering::SeqCst};
use std::time::Duration;

/// One sequence word and its sleepers, alone in a cache line.
#[repr(C, align(64))]
struct Bell {
    seq: AtomicU32,
    /// How many processes sleep (or are about to sleep) on `seq`.
    waiters: AtomicU32,
    /// Command bell only: wake the world once `seq` reaches this.
    wake_at: AtomicU32,
}

#[repr(C)]
struct Page {
    frame: Bell,
    cmd: Bell,
}

const PAGE: usize = 4096;
const _: () = assert!(std::mem::size_of::<Page>() <= PAGE);

/// The path of run `run_id`'s doorbell page (under the run's iceoryx2 prefix, so the run's
/// clean-up and stale-run detection see it).
pub fn path(run_id: &str) -> PathBuf {
    PathBuf::from(format!("/dev/shm/{}doorbells", crate::runs::prefix(run_id)))
}

/// A process's mapping of its run's doorbell page.
pub struct Doorbells {
    /// PAGE bytes, only accessed through atomics.
    page: crate::shared::Mapping,
}

impl Doorbells {
    /// Map run `run_id`'s page, creating it if this process comes first (world or agent:
    /// either may start first). A new page is all zeros, a valid initial state.
    pub fn open(run_id: &str) -> Result<Self, crate::Error> {
        let path = path(run_id);
        let e = |what: &str, err: std::io::Error| {
            crate::Error::io(format!("doorbells {}: {what}", path.display()), err)
        };
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|err| e("open", err))?;
        // Both sides may size it at once; growing to the same size twice is harmless.
        if file.metadata().map_err(|err| e("stat", err))?.len() < PAGE as u64 {
            file.set_len(PAGE as u64).map_err(|err| e("resize", err))?;
        }
        let page =
            crate::shared::Mapping::new(Some(&file), PAGE, true).map_err(|err| e("mmap", err))?;
        Ok(Self { page })
    }

    fn page(&self) -> &Page {
        // SAFETY: PAGE bytes (at least a Page) mapped in `open` until drop, page-aligned; all
        // zeros is a valid Page (atomics).
        unsafe { &*(self.page.as_ptr() as *const Page) }
    }

    /// World: a new frame is there; wake every agent that sleeps.
    pub fn ring_frame(&self) {
        let b = &self.page().frame;
        b.seq.fetch_add(1, SeqCst);
        if b.waiters.load(SeqCst) > 0 {
            futex_wake(&b.seq, i32::MAX);
        }
    }

    /// Agent: sleep until the world rings, `ready()` is true, or `timeout` passed.
    pub fn wait_frame(
        &self,
        timeout: Duration,
        ready: &mut dyn FnMut() -> Result<bool, crate::Error>,
    ) -> Result<(), crate::Error> {
        let b = &self.page().frame;
        let seen = b.seq.load(SeqCst);
        if ready()? {
            return Ok(());
        }
        b.waiters.fetch_add(1, SeqCst);
        let r = if ready()? {
            Ok(())
        } else {
            futex_wait(&b.seq, seen, timeout)
        };
        b.waiters.fetch_sub(1, SeqCst);
        r
    }

    /// Agent: a command is there; wake the world if it waits for no more than this one.
    pub fn ring_cmd(&self) {
        let b = &self.page().cmd;
        let now = b.seq.fetch_add(1, SeqCst).wrapping_add(1);
        if b.waiters.load(SeqCst) > 0 && reached(now, b.wake_at.load(SeqCst)) {
            futex_wake(&b.seq, 1);
        }
    }

    /// World: sleep until `pending` more commands have been sent, `ready()` is true, or
    /// `timeout` passed. `ready()` must tell whether a command is already queued.
    pub fn wait_cmds(
        &self,
        pending: usize,
        timeout: Duration,
        ready: &mut dyn FnMut() -> Result<bool, crate::Error>,
    ) -> Result<(), crate::Error> {
        let b = &self.page().cmd;
        let start = b.seq.load(SeqCst);
        if ready()? {
            return Ok(());
        }
        let target = start.wrapping_add(pending.clamp(1, u32::MAX as usize / 2) as u32);
        b.wake_at.store(target, SeqCst);
        b.waiters.store(1, SeqCst);
        // A command sent after `start` was read is counted in `seq`: if enough came while we
        // announced ourselves, their senders may have seen no waiter, so do not sleep.
        let now = b.seq.load(SeqCst);
        let r = if reached(now, target) || ready()? {
            Ok(())
        } else {
            futex_wait(&b.seq, now, timeout)
        };
        b.waiters.store(0, SeqCst);
        r
    }
}

/// Has the wrapping counter `now` reached `target` (within half the counter's range)?
fn reached(now: u32, target: u32) -> bool {
    (now.wrapping_sub(target) as i32) >= 0
}

/// Sleep while `word` holds `expected`, at most `timeout`. A changed word, a wake-up, a
/// signal and the timeout all return Ok: the caller re-checks what it waits for.
fn futex_wait(word: &AtomicU32, expected: u32, timeout: Duration) -> Result<(), crate::Error> {
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i64::MAX as u64 / 2) as libc::time_t,
        tv_nsec: timeout.subsec_nanos() as libc::c_long,
    };
    // SAFETY: `word` is a valid, aligned u32 in a shared mapping; a relative timeout. Not
    // FUTEX_PRIVATE: the word is shared between processes.
    let r = unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAIT,
            expected,
            &ts as *const libc::timespec,
            std::ptr::null::<u32>(),
            0u32,
        )
    };
    if r == -1 {
        let e = std::io::Error::last_os_error();
        match e.raw_os_error() {
            Some(libc::EAGAIN) | Some(libc::EINTR) | Some(libc::ETIMEDOUT) => {}
            _ => return Err(crate::Error::io("futex wait", e)),
        }
    }
    Ok(())
}

fn futex_wake(word: &AtomicU32, n: i32) {
    // SAFETY: `word` is a valid, aligned u32 in a shared mapping. A failed wake-up leaves
    // the sleeper to its timeout, never to a hang; it cannot fail for a valid address.
    unsafe {
        libc::syscall(
            libc::SYS_futex,
            word.as_ptr(),
            libc::FUTEX_WAKE,
            n,
            std::ptr::null::<libc::timespec>(),
            std::ptr::null::<u32>(),
            0u32,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::time::Instant;

    fn run_id(tag: &str) -> String {
        format!("bell-{tag}-{}-x", std::process::id())
    }

    struct Remove(String);
    impl Drop for Remove {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(path(&self.0));
        }
    }

    #[test]
    fn counters_wrap() {
        assert!(reached(5, 5));
        assert!(reached(6, 5));
        assert!(!reached(4, 5));
        assert!(reached(2, u32::MAX - 1));
        assert!(!reached(u32::MAX - 1, 2));
    }

    #[test]
    fn a_ring_wakes_every_sleeping_agent_and_nothing_is_lost() {
        let id = run_id("frame");
        let _rm = Remove(id.clone());
        let world = Doorbells::open(&id).unwrap();
        // Each agent waits for frame k; "ready" reads a shared frame counter the world
        // bumps before ringing, as a subscriber sees the sample before the ring.
        let frames = Arc::new(AtomicU32::new(0));
        let agents: Vec<_> = (0..4)
            .map(|_| {
                let (id, frames) = (id.clone(), frames.clone());
                std::thread::spawn(move || {
                    let bells = Doorbells::open(&id).unwrap();
                    for k in 1..=200u32 {
                        while frames.load(SeqCst) < k {
                            bells
                                .wait_frame(Duration::from_secs(10), &mut || {
                                    Ok(frames.load(SeqCst) >= k)
                                })
                                .unwrap();
                        }
                    }
                })
            })
            .collect();
        let t = Instant::now();
        for _ in 0..200 {
            frames.fetch_add(1, SeqCst);
            world.ring_frame();
            std::thread::yield_now();
        }
        for a in agents {
            a.join().unwrap();
        }
        // 200 rounds with a lost wake-up would cost a 10 s timeout.
        assert!(t.elapsed() < Duration::from_secs(10));
    }

    #[test]
    fn the_world_is_woken_when_its_commands_are_in() {
        let id = run_id("cmd");
        let _rm = Remove(id.clone());
        let world = Doorbells::open(&id).unwrap();
        let sent = Arc::new(AtomicU32::new(0));
        let n = 3u32;
        let agents: Vec<_> = (0..n)
            .map(|_| {
                let (id, sent) = (id.clone(), sent.clone());
                std::thread::spawn(move || {
                    let bells = Doorbells::open(&id).unwrap();
                    for _ in 0..100 {
                        sent.fetch_add(1, SeqCst);
                        bells.ring_cmd();
                        std::thread::yield_now();
                    }
                })
            })
            .collect();
        let mut got = 0;
        while got < n * 100 {
            let now = sent.load(SeqCst);
            if now > got {
                got = now;
                continue;
            }
            let pending = (n * 100 - got) as usize;
            world
                .wait_cmds(pending.min(5), Duration::from_secs(10), &mut || {
                    Ok(sent.load(SeqCst) > got)
                })
                .unwrap();
        }
        for a in agents {
            a.join().unwrap();
        }
    }

    #[test]
    fn waiting_times_out() {
        let id = run_id("timeout");
        let _rm = Remove(id.clone());
        let bells = Doorbells::open(&id).unwrap();
        let t = Instant::now();
        bells
            .wait_cmds(1, Duration::from_millis(20), &mut || Ok(false))
            .unwrap();
        bells
            .wait_frame(Duration::from_millis(20), &mut || Ok(false))
            .unwrap();
        assert!(t.elapsed() >= Duration::from_millis(40));
    }
}
