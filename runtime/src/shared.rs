//! Read-only bytes every process of a run maps from one file in `/dev/shm`
//! (`murmur-shared-<run>.<name>`), so N agent processes hold one copy of what they all read
//! (a learned policy's prepared weights) in the page cache and the CPU caches instead of N.
//!
//! The first process to ask writes the bytes to a private temporary file and `link`s it to
//! the segment's name, which fails if the name exists: a segment is never replaced or seen
//! half-written, and racing processes all end up on the first one's file. A later process
//! maps that file and checks it holds exactly its own bytes (names carry a content hash, so
//! a difference means a corrupt or foreign file: an error, never a silently different
//! policy). The run's [`crate::runs::cleanup`] removes the segment.

use std::io::Write;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::MetadataExt;
use std::path::PathBuf;

/// The path of run `run`'s segment `name`.
pub fn path(run: &str, name: &str) -> PathBuf {
    PathBuf::from("/dev/shm").join(format!("{}{name}", prefix(run)))
}

/// What every segment file of run `run` starts with (run ids have no '.').
pub fn prefix(run: &str) -> String {
    format!("murmur-shared-{run}.")
}

/// FNV-1a 64 of `bytes`, for a segment's name.
pub fn content_hash(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// A shared memory mapping of `len` bytes (page-aligned): of a file, or anonymous and
/// zero-filled; unmapped when dropped. The one place the runtime calls `mmap` (the doorbell
/// page, the status board and the read-only segments all hold one); what is read or written
/// through [`Mapping::as_ptr`] and how is its owner's to justify.
pub(crate) struct Mapping {
    ptr: std::ptr::NonNull<u8>,
    len: usize,
}

// SAFETY: a Mapping only hands out a raw pointer; every dereference is its owner's `unsafe`
// (through atomics, or of read-only bytes), so moving or sharing the handle itself is sound.
unsafe impl Send for Mapping {}
unsafe impl Sync for Mapping {}

impl Mapping {
    /// Map `len` bytes of `file` from its start (it must be that long), or `len` anonymous
    /// zero bytes; writable or read-only. The mapping outlives `file`'s descriptor.
    pub(crate) fn new(
        file: Option<&std::fs::File>,
        len: usize,
        writable: bool,
    ) -> std::io::Result<Self> {
        let (flags, fd) = match file {
            Some(f) => (libc::MAP_SHARED, std::os::fd::AsRawFd::as_raw_fd(f)),
            None => (libc::MAP_SHARED | libc::MAP_ANONYMOUS, -1),
        };
        let prot = if writable {
            libc::PROT_READ | libc::PROT_WRITE
        } else {
            libc::PROT_READ
        };
        // SAFETY: a fresh mapping chosen by the kernel (no address hint), of an open
        // descriptor or anonymous; nothing else refers to it yet.
        let ptr = unsafe { libc::mmap(std::ptr::null_mut(), len, prot, flags, fd, 0) };
        if ptr == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        let ptr = std::ptr::NonNull::new(ptr as *mut u8)
            .ok_or_else(|| std::io::Error::other("mmap returned address 0"))?;
        Ok(Mapping { ptr, len })
    }

    /// Make the file `at` afresh (removing one a stale run of the id left), `len` zero bytes
    /// long, and map it writable; `what` ("status board of 3 robots") names it in errors.
    pub(crate) fn create_file(
        at: &std::path::Path,
        len: usize,
        what: &str,
    ) -> Result<Self, crate::Error> {
        let shown = at.display();
        let _ = std::fs::remove_file(at);
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(at)
            .map_err(|e| crate::Error::io(format!("{shown}: cannot create the {what}"), e))?;
        file.set_len(len as u64)
            .map_err(|e| crate::Error::io(format!("{shown}: cannot size the {what}"), e))?;
        Self::new(Some(&file), len, true)
            .map_err(|e| crate::Error::io(format!("{shown}: cannot map the {what}"), e))
    }

    /// Map the existing file `at` writable, which must be exactly `len` bytes long (else a
    /// protocol error naming `what`), or `None` if there is no such file.
    pub(crate) fn open_file(
        at: &std::path::Path,
        len: usize,
        what: &str,
    ) -> Result<Option<Self>, crate::Error> {
        let shown = at.display();
        let file = match std::fs::OpenOptions::new().read(true).write(true).open(at) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => {
                return Err(crate::Error::io(
                    format!("{shown}: cannot open the {what}"),
                    e,
                ))
            }
        };
        let actual = file
            .metadata()
            .map_err(|e| crate::Error::io(format!("{shown}: cannot open the {what}"), e))?
            .len();
        if actual != len as u64 {
            return Err(crate::Error::Protocol(format!(
                "{shown}: {actual} bytes where a {what} has {len}"
            )));
        }
        Self::new(Some(&file), len, true)
            .map(Some)
            .map_err(|e| crate::Error::io(format!("{shown}: cannot map the {what}"), e))
    }

    /// The first mapped byte (page-aligned).
    pub(crate) fn as_ptr(&self) -> *mut u8 {
        self.ptr.as_ptr()
    }

    pub(crate) fn len(&self) -> usize {
        self.len
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly the mapping made in `new`; its owner holds no reference
        // into it past its own drop.
        unsafe {
            libc::munmap(self.ptr.as_ptr() as *mut libc::c_void, self.len);
        }
    }
}

/// A segment mapped read-only (page-aligned); unmapped when dropped.
pub struct Segment {
    map: Mapping,
    inode: u64,
}

impl std::fmt::Debug for Segment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Segment")
            .field("len", &self.map.len())
            .field("inode", &self.inode)
            .finish()
    }
}

impl Segment {
    /// Run `run`'s segment `name` holding `bytes`: mapped from the file another process
    /// made, or made here.
    pub fn open_or_create(run: &str, name: &str, bytes: &[u8]) -> Result<Self, crate::Error> {
        if bytes.is_empty() {
            return Err(crate::Error::Config(format!(
                "shared segment {name}: nothing to share"
            )));
        }
        let at = path(run, name);
        let shown = at.display().to_string();
        let file = match std::fs::File::open(&at) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                let tmp =
                    at.with_file_name(format!("{}{name}.{}.tmp", prefix(run), std::process::id()));
                let written = std::fs::File::create(&tmp)
                    .and_then(|mut f| f.write_all(bytes))
                    .and_then(|()| match std::fs::hard_link(&tmp, &at) {
                        // Another process was first: its file is the segment.
                        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(()),
                        other => other,
                    });
                let _ = std::fs::remove_file(&tmp);
                written.map_err(|e| {
                    crate::Error::io(format!("{shown}: cannot write the shared segment"), e)
                })?;
                std::fs::File::open(&at).map_err(|e| crate::Error::io(&shown, e))?
            }
            Err(e) => return Err(crate::Error::io(&shown, e)),
        };
        let meta = file.metadata().map_err(|e| crate::Error::io(&shown, e))?;
        if meta.len() != bytes.len() as u64 {
            return Err(crate::error::failed!(
                "{shown}: {} bytes where {} were expected (not this run's segment)",
                meta.len(),
                bytes.len()
            ));
        }
        let map = Mapping::new(Some(&file), bytes.len(), false)
            .map_err(|e| crate::Error::io(format!("{shown}: cannot map it"), e))?;
        let seg = Segment {
            map,
            inode: meta.ino(),
        };
        if seg.bytes() != bytes {
            return Err(crate::error::failed!(
                "{shown}: its bytes differ from this process's (a corrupt or foreign file)"
            ));
        }
        Ok(seg)
    }

    /// The mapped bytes (page-aligned).
    pub fn bytes(&self) -> &[u8] {
        // SAFETY: the mapping holds `len` read-only bytes until drop, and no process writes
        // a segment after it is linked into place.
        unsafe { std::slice::from_raw_parts(self.map.as_ptr(), self.map.len()) }
    }

    /// The segment file's inode (processes that share a segment see the same one).
    pub fn inode(&self) -> u64 {
        self.inode
    }
}

/// Remove every segment file of run `run` (mapped ones stay readable until unmapped).
pub fn remove_all(run: &str) {
    let prefix = prefix(run);
    for e in std::fs::read_dir("/dev/shm")
        .into_iter()
        .flatten()
        .flatten()
    {
        if e.file_name().as_bytes().starts_with(prefix.as_bytes()) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run() -> String {
        format!("shared-test-{}", std::process::id())
    }

    #[test]
    fn processes_asking_for_one_segment_share_one_file() {
        let run = run();
        let bytes: Vec<u8> = (0..10_000u32).flat_map(|i| i.to_le_bytes()).collect();
        let name = format!("w{:016x}", content_hash(&bytes));
        let a = Segment::open_or_create(&run, &name, &bytes).unwrap();
        let b = Segment::open_or_create(&run, &name, &bytes).unwrap();
        assert_eq!(a.inode(), b.inode());
        assert_eq!(a.bytes(), &bytes[..]);
        assert_eq!(a.bytes().as_ptr() as usize % 4096, 0, "page-aligned");
        // Other bytes under the same name are refused, never mapped as if they were ours.
        let mut other = bytes.clone();
        other[7] ^= 1;
        let e = Segment::open_or_create(&run, &name, &other)
            .unwrap_err()
            .to_string();
        assert!(e.contains("differ"), "{e}");
        let e = Segment::open_or_create(&run, &name, &bytes[..40])
            .unwrap_err()
            .to_string();
        assert!(e.contains("40 were expected"), "{e}");
        remove_all(&run);
        assert!(!path(&run, &name).exists());
        // Still mapped and readable after the file is gone.
        assert_eq!(b.bytes()[4..8], 1u32.to_le_bytes());
    }
}
