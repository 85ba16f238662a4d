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

/// A segment mapped read-only (page-aligned); unmapped when dropped.
pub struct Segment {
    ptr: *mut libc::c_void,
    len: usize,
    inode: u64,
}

// SAFETY: the mapping is read-only and lives as long as the Segment; reading it from any
// thread is sound.
unsafe impl Send for Segment {}
unsafe impl Sync for Segment {}

impl std::fmt::Debug for Segment {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Segment")
            .field("len", &self.len)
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
        // SAFETY: a private read-only shared mapping of an open file of `len` bytes; the
        // file stays mapped after `file` closes.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                bytes.len(),
                libc::PROT_READ,
                libc::MAP_SHARED,
                std::os::fd::AsRawFd::as_raw_fd(&file),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(crate::Error::io(
                format!("{shown}: cannot map it"),
                std::io::Error::last_os_error(),
            ));
        }
        let seg = Segment {
            ptr,
            len: bytes.len(),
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
        // SAFETY: `ptr` maps `len` readable bytes until drop.
        unsafe { std::slice::from_raw_parts(self.ptr as *const u8, self.len) }
    }

    /// The segment file's inode (processes that share a segment see the same one).
    pub fn inode(&self) -> u64 {
        self.inode
    }
}

impl Drop for Segment {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly the mapping made in open_or_create.
        unsafe {
            libc::munmap(self.ptr, self.len);
        }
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
