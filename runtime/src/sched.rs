//! Scheduling of the world's thread (`--rt`, `--cpu`): the clock of a real-time run, or the
//! step of a lock-step one, must not wait behind a machine full of agents.
//!
//! [`raise`] asks for SCHED_FIFO (with every page of the process locked in memory, so the
//! tick never waits on a page fault) and, where the kernel refuses it, for the lowest nice
//! level it grants; it says in one line which it got. Only the calling thread is raised
//! (Linux's scheduling policy is per thread): a recording's writer thread and the agents
//! stay at normal priority, so a busy agent can never starve the machine, and the kernel's
//! real-time throttling (`/proc/sys/kernel/sched_rt_runtime_us`) keeps 5 % of each second
//! for everyone else even if the world spun. Dropping the returned [`Raised`] puts the
//! thread back as it was, so a library caller's thread does not stay real-time.

use serde::{Deserialize, Serialize};
use std::fmt;

/// SCHED_FIFO priority of a raised world: above the default of threaded IRQ handlers (50)
/// is not needed, and below them keeps the machine's interrupts first.
pub const FIFO_PRIORITY: i32 = 40;

/// What [`raise`] obtained.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Priority {
    /// SCHED_FIFO at `priority`; `locked`: mlockall succeeded.
    Fifo { priority: i32, locked: bool },
    /// The default scheduler at this nice level (negative: raised).
    Nice { nice: i32 },
}

impl fmt::Display for Priority {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Priority::Fifo { priority, locked } => write!(
                f,
                "SCHED_FIFO priority {priority}{}",
                if *locked {
                    ", memory locked"
                } else {
                    ", memory not locked (mlockall refused)"
                }
            ),
            Priority::Nice { nice } => write!(f, "nice {nice}"),
        }
    }
}

/// The calling thread raised by [`raise`]; dropping it restores the thread's policy and
/// nice level, and unlocks memory it locked.
#[derive(Debug)]
pub struct Raised {
    pub priority: Priority,
    /// A line for the user when the thread got less than SCHED_FIFO with locked memory.
    pub warning: Option<String>,
    old_policy: libc::c_int,
    old_priority: libc::c_int,
    old_nice: libc::c_int,
    locked: bool,
    /// Scheduling is per thread: the guard stays on the thread it raised.
    _thread_bound: std::marker::PhantomData<*const ()>,
}

fn tid() -> libc::id_t {
    // SAFETY: gettid has no preconditions.
    unsafe { libc::gettid() as libc::id_t }
}

fn nice_of_thread() -> libc::c_int {
    // SAFETY: plain getpriority on this thread's id; errno is reset before, as the call
    // may legitimately return -1.
    unsafe {
        *libc::__errno_location() = 0;
        libc::getpriority(libc::PRIO_PROCESS, tid())
    }
}

fn set_nice(nice: libc::c_int) -> bool {
    // SAFETY: setpriority on this thread's id (Linux: PRIO_PROCESS with a tid is per thread).
    unsafe { libc::setpriority(libc::PRIO_PROCESS, tid(), nice) == 0 }
}

/// Raise the calling thread: SCHED_FIFO at [`FIFO_PRIORITY`] with the process's memory
/// locked, else the lowest nice level the kernel grants (from −20 up), else as it is.
pub fn raise() -> Raised {
    // SAFETY: sched_getscheduler/sched_getparam/sched_setscheduler/mlockall on the calling
    // thread (pid 0) with valid, local structs.
    unsafe {
        let old_policy = libc::sched_getscheduler(0);
        let mut old_param = libc::sched_param { sched_priority: 0 };
        libc::sched_getparam(0, &mut old_param);
        let old_nice = nice_of_thread();
        let mut r = Raised {
            priority: Priority::Nice { nice: old_nice },
            warning: None,
            old_policy,
            old_priority: old_param.sched_priority,
            old_nice,
            locked: false,
            _thread_bound: std::marker::PhantomData,
        };
        let param = libc::sched_param {
            sched_priority: FIFO_PRIORITY,
        };
        if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 {
            r.locked = libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) == 0;
            r.priority = Priority::Fifo {
                priority: FIFO_PRIORITY,
                locked: r.locked,
            };
            if !r.locked {
                r.warning = Some(format!(
                    "--rt: the world runs at {} (memory stays pageable: mlockall needs \
                     CAP_IPC_LOCK or a larger RLIMIT_MEMLOCK)",
                    r.priority
                ));
            }
            return r;
        }
        let fifo_error = std::io::Error::last_os_error();
        if let Some(nice) = (-20..old_nice).find(|&n| set_nice(n)) {
            r.priority = Priority::Nice { nice };
        }
        r.warning = Some(format!(
            "--rt: SCHED_FIFO refused ({fifo_error}; it needs CAP_SYS_NICE or an RLIMIT_RTPRIO), \
             the world runs at {}",
            r.priority
        ));
        r
    }
}

impl Drop for Raised {
    fn drop(&mut self) {
        // SAFETY: the guard is !Send, so this is the thread it raised: restore that thread's
        // saved policy; munlockall undoes our mlockall.
        unsafe {
            if self.locked {
                libc::munlockall();
            }
            if matches!(self.priority, Priority::Fifo { .. }) {
                let param = libc::sched_param {
                    sched_priority: self.old_priority,
                };
                libc::sched_setscheduler(0, self.old_policy, &param);
            }
        }
        if nice_of_thread() != self.old_nice {
            set_nice(self.old_nice);
        }
    }
}

/// The calling thread pinned by [`pin`]; dropping it gives the thread back the CPUs it had.
pub struct Pinned {
    old: libc::cpu_set_t,
    _thread_bound: std::marker::PhantomData<*const ()>,
}

impl fmt::Debug for Pinned {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Pinned")
    }
}

impl Drop for Pinned {
    fn drop(&mut self) {
        // SAFETY: the guard is !Send: this is the pinned thread; `old` is its saved set.
        unsafe {
            libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &self.old);
        }
    }
}

/// Pin the calling thread to CPU `cpu` (0-based, of the CPUs this process may use).
pub fn pin(cpu: usize) -> Result<Pinned, crate::Error> {
    let usable = usable_cpus();
    let Some(&id) = usable.get(cpu) else {
        return Err(crate::Error::Config(format!(
            "--cpu {cpu}: this process may use {} CPU(s) (0..{})",
            usable.len(),
            usable.len().saturating_sub(1)
        )));
    };
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET and sched_setaffinity on the
    // calling thread (pid 0) with its size.
    unsafe {
        let size = std::mem::size_of::<libc::cpu_set_t>();
        let mut old: libc::cpu_set_t = std::mem::zeroed();
        libc::sched_getaffinity(0, size, &mut old);
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(id, &mut set);
        if libc::sched_setaffinity(0, size, &set) != 0 {
            return Err(crate::Error::io(
                format!("--cpu {cpu}: cannot pin the world to CPU {id}"),
                std::io::Error::last_os_error(),
            ));
        }
        Ok(Pinned {
            old,
            _thread_bound: std::marker::PhantomData,
        })
    }
}

/// The CPU ids this process may run on, ascending.
pub fn usable_cpus() -> Vec<usize> {
    // SAFETY: sched_getaffinity of this thread into a zeroed, correctly sized set.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return vec![0];
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_raised_thread_is_put_back_when_the_guard_drops() {
        // Whatever this machine grants, dropping the guard restores the thread.
        let before = (unsafe { libc::sched_getscheduler(0) }, nice_of_thread());
        let r = raise();
        match r.priority {
            Priority::Fifo { priority, .. } => {
                assert_eq!(priority, FIFO_PRIORITY);
                assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_FIFO);
            }
            Priority::Nice { nice } => {
                assert!(
                    r.warning.is_some(),
                    "a thread without SCHED_FIFO is told so"
                );
                assert_eq!(nice_of_thread(), nice);
            }
        }
        drop(r);
        assert_eq!(
            (unsafe { libc::sched_getscheduler(0) }, nice_of_thread()),
            before
        );
    }

    #[test]
    fn pinning_names_the_cpu_it_cannot_have() {
        let n = usable_cpus().len();
        assert!(n >= 1);
        let e = pin(n + 3).unwrap_err().to_string();
        assert!(e.starts_with(&format!("--cpu {}", n + 3)), "{e}");
        // A scratch thread (not the test harness's): pinned to the first usable CPU, then
        // given its CPUs back.
        std::thread::spawn(move || {
            let p = pin(0).unwrap();
            assert_eq!(usable_cpus().len(), 1);
            drop(p);
            assert_eq!(usable_cpus().len(), n);
        })
        .join()
        .unwrap();
    }
}
