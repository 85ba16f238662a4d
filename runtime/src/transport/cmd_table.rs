//! The command table: every robot's newest command in one shared-memory file per run, so the
//! world takes a step's N commands with N plain loads instead of N iceoryx2 `receive()`s that
//! each scan every publisher's connection (O(N²) per step; `cargo bench -p murmur-runtime
//! --bench command_drain`).
//!
//! `/dev/shm/murmur_<run>_commands` (under the run's iceoryx2 prefix, so the run's clean-up
//! and stale-run detection see it): a 64-byte head (`magic`, robot count) and then one
//! 64-byte slot per robot, `{u64 seq; Command (56 bytes)}`, each written by its robot's agent
//! only (a seqlock: `seq` odd while the command is being written, even once it is whole) and
//! read by the world, which takes a slot whenever its even `seq` differs from the last one it
//! took. A slot holds only the newest command: lock-step sends one per frame and the world
//! publishes the next frame only after it has taken them all; real time wants the newest.
//!
//! murmur's world makes the table (afresh) before it takes any hello; an agent opens it after
//! its first frame — so never a stale file of an earlier run of the id — and from then on
//! writes its commands there instead of publishing them on `cmd`. A world that does not make
//! it (the Python bridge, docs/protocol.md) leaves its agents on `cmd`, which murmur's world
//! still drains too (hellos, and agents of other implementations).

use crate::msg::Command;
use crate::shared::Mapping;
use std::path::PathBuf;
use std::sync::atomic::{fence, AtomicU64, Ordering::*};

const MAGIC: u64 = u64::from_le_bytes(*b"murmcmd1");
const WORDS: usize = std::mem::size_of::<Command>() / 8;
const _: () = assert!(std::mem::size_of::<Command>() == WORDS * 8);

#[repr(C, align(64))]
struct Head {
    magic: AtomicU64,
    robots: AtomicU64,
}

/// One robot's newest command, alone in its cache line.
#[repr(C, align(64))]
struct Slot {
    seq: AtomicU64,
    words: [AtomicU64; WORDS],
}

const _: () = assert!(std::mem::size_of::<Slot>() == 64 && std::mem::size_of::<Head>() == 64);

fn size_for(robots: usize) -> usize {
    std::mem::size_of::<Head>() + robots * std::mem::size_of::<Slot>()
}

/// The path of run `run_id`'s command table.
pub fn path(run_id: &str) -> PathBuf {
    PathBuf::from(format!("/dev/shm/{}commands", crate::runs::prefix(run_id)))
}

/// A process's mapping of its run's command table.
pub struct CommandTable {
    /// Only accessed through atomics.
    map: Mapping,
    robots: usize,
}

impl CommandTable {
    /// World: make run `run_id`'s table for `robots` robots, replacing one an earlier run of
    /// the id left (an agent opens the table only after this world's first frame).
    pub fn create(run_id: &str, robots: usize) -> Result<Self, crate::Error> {
        let what = format!("command table of {robots} robots");
        let map = Mapping::create_file(&path(run_id), size_for(robots), &what)?;
        let t = CommandTable { map, robots };
        t.head().robots.store(robots as u64, Relaxed);
        t.head().magic.store(MAGIC, Release);
        Ok(t)
    }

    /// Agent: map run `run_id`'s table, or `None` if its world made none.
    pub fn open(run_id: &str, robots: usize) -> Result<Option<Self>, crate::Error> {
        let at = path(run_id);
        let what = format!("command table of {robots} robots");
        let Some(map) = Mapping::open_file(&at, size_for(robots), &what)? else {
            return Ok(None);
        };
        let t = CommandTable { map, robots };
        if t.head().magic.load(Acquire) != MAGIC || t.head().robots.load(Relaxed) != robots as u64 {
            return Err(crate::Error::Protocol(format!(
                "{}: not a {what}",
                at.display()
            )));
        }
        Ok(Some(t))
    }

    fn head(&self) -> &Head {
        // SAFETY: the mapping is page-aligned, at least a Head long, and all-zero bytes are
        // a valid Head (atomics).
        unsafe { &*(self.map.as_ptr() as *const Head) }
    }

    fn slot(&self, robot: usize) -> &Slot {
        assert!(robot < self.robots, "robot {robot} of {}", self.robots);
        // SAFETY: `size_for` bytes are mapped: the head, then `robots` slots of 64 bytes
        // (64-aligned); zero bytes are a valid Slot (atomics).
        unsafe {
            &*(self
                .map
                .as_ptr()
                .add(std::mem::size_of::<Head>() + robot * std::mem::size_of::<Slot>())
                as *const Slot)
        }
    }

    pub fn robots(&self) -> usize {
        self.robots
    }

    /// Agent: `cmd` is robot `cmd.robot`'s newest command (which must be in the table).
    pub fn write(&self, cmd: &Command) {
        let s = self.slot(cmd.robot as usize);
        // Odd while writing; a writer that died mid-write left it odd already.
        let begin = s.seq.load(Relaxed) | 1;
        s.seq.store(begin, Relaxed);
        fence(Release);
        let words: [u64; WORDS] = bytemuck::cast(*cmd);
        for (w, v) in s.words.iter().zip(words) {
            w.store(v, Relaxed);
        }
        s.seq.store(begin + 1, Release);
    }

    /// World: robot `robot`'s command if it is whole and not the one taken last (`taken`:
    /// that one's `seq`, updated here).
    pub fn take(&self, robot: usize, taken: &mut u64) -> Option<Command> {
        let s = self.slot(robot);
        let before = s.seq.load(Acquire);
        if before == *taken || !before.is_multiple_of(2) {
            return None;
        }
        let mut words = [0u64; WORDS];
        for (v, w) in words.iter_mut().zip(&s.words) {
            *v = w.load(Relaxed);
        }
        fence(Acquire);
        if s.seq.load(Relaxed) != before {
            // Rewritten while read: the newer one is there at the next look.
            return None;
        }
        *taken = before;
        Some(bytemuck::cast(words))
    }

    /// World: does any robot have a command not taken yet (`taken` per robot)?
    pub fn any_new(&self, taken: &[u64]) -> bool {
        taken.iter().enumerate().any(|(i, &t)| {
            let seq = self.slot(i).seq.load(Acquire);
            seq != t && seq.is_multiple_of(2)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command(robot: u32, step: u64) -> Command {
        Command {
            version: 1,
            robot,
            step,
            accel: [0.5, -0.25],
            frame_stamp_ns: 7,
            recv_ns: 8,
            decided_ns: 9,
            sent_ns: 10 + step,
        }
    }

    #[test]
    fn the_world_takes_each_newest_command_once() {
        let run = format!("cmd-table-test-{}", std::process::id());
        assert!(
            CommandTable::open(&run, 3).unwrap().is_none(),
            "no table yet"
        );
        let world = CommandTable::create(&run, 3).unwrap();
        let agent = CommandTable::open(&run, 3).unwrap().unwrap();
        let e = CommandTable::open(&run, 4).err().unwrap().to_string();
        assert!(e.contains("bytes"), "{e}");
        let mut taken = vec![0u64; 3];
        assert!(!world.any_new(&taken));
        agent.write(&command(2, 0));
        assert!(world.any_new(&taken));
        assert_eq!(world.take(0, &mut taken[0]), None);
        assert_eq!(world.take(2, &mut taken[2]), Some(command(2, 0)));
        assert_eq!(world.take(2, &mut taken[2]), None, "taken once");
        assert!(!world.any_new(&taken));
        // Two writes before the world looks: it takes the newest.
        agent.write(&command(1, 4));
        agent.write(&command(1, 5));
        assert_eq!(world.take(1, &mut taken[1]), Some(command(1, 5)));
        // A writer that died mid-write left its slot odd (not whole: not taken); the robot's
        // next agent writes over it.
        agent.slot(0).seq.fetch_add(1, SeqCst);
        assert!(!world.any_new(&taken));
        assert_eq!(world.take(0, &mut taken[0]), None);
        agent.write(&command(0, 9));
        assert_eq!(world.take(0, &mut taken[0]), Some(command(0, 9)));
        // A new world of the id makes a fresh table.
        drop((world, agent));
        let again = CommandTable::create(&run, 3).unwrap();
        assert!(!again.any_new(&[0; 3]));
        let _ = std::fs::remove_file(path(&run));
    }
}
