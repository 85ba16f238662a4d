//! The sizes a world accepts, one definition for scenarios, obstacles, targets and arenas.
//!
//! Positions are f32: at 10 km from the origin one ulp is about 1 mm, a hundredth of what a
//! robot at v_max moves in one step, so coordinates up to [`MAX_COORD`] integrate faithfully;
//! far beyond, steps round away and large draws overflow (an obstacle box of ±3e38 m makes a
//! random draw's range infinite). Finite but absurd values are refused here, with the field's
//! name, before anything is built.

use crate::error::{invalid, Invalid, ReadError};
use glam::Vec2;

/// Largest |x| or |y| of any position, and largest length (m).
pub const MAX_COORD: f32 = 1.0e4;
/// Largest speed of a target or an initial velocity (m/s).
pub const MAX_SPEED: f32 = 100.0;

/// A point with both coordinates finite and within ±[`MAX_COORD`].
pub fn point(field: &str, v: [f32; 2]) -> Result<Vec2, Invalid> {
    let p = Vec2::from(v);
    if p.is_finite() && p.abs().max_element() <= MAX_COORD {
        Ok(p)
    } else {
        Err(invalid!(
            "{field} must be finite and within ±{MAX_COORD} m, got {v:?}"
        ))
    }
}

/// A length in [0, [`MAX_COORD`]] (m).
pub fn length(field: &str, v: f32) -> Result<(), Invalid> {
    if v.is_finite() && (0.0..=MAX_COORD).contains(&v) {
        Ok(())
    } else {
        Err(invalid!("{field} must be in [0, {MAX_COORD}] m, got {v:?}"))
    }
}

/// A speed in [0, [`MAX_SPEED`]] (m/s).
pub fn speed(field: &str, v: f32) -> Result<(), Invalid> {
    if v.is_finite() && (0.0..=MAX_SPEED).contains(&v) {
        Ok(())
    } else {
        Err(invalid!(
            "{field} must be in [0, {MAX_SPEED}] m/s, got {v:?}"
        ))
    }
}

/// Largest scenario file (bytes): the biggest shipped one is 2 KB.
pub const MAX_SCENARIO_BYTES: u64 = 4 << 20;

/// Read an input file whole, refusing what is not a regular file (a FIFO would block, a
/// device like /dev/zero never ends) or is larger than `max_bytes`; the message says which.
pub fn read_bounded(path: &std::path::Path, max_bytes: u64) -> Result<Vec<u8>, ReadError> {
    use std::io::Read;
    let meta = std::fs::metadata(path).map_err(ReadError::Io)?;
    if !meta.is_file() {
        return Err(ReadError::NotAFile);
    }
    if meta.len() > max_bytes {
        return Err(ReadError::TooLarge {
            len: meta.len(),
            max: max_bytes,
        });
    }
    let mut f = std::fs::File::open(path).map_err(ReadError::Io)?;
    let mut buf = Vec::with_capacity(meta.len() as usize);
    // The file may grow between the check and the read: read one byte past the bound at most.
    f.by_ref()
        .take(max_bytes + 1)
        .read_to_end(&mut buf)
        .map_err(ReadError::Io)?;
    if buf.len() as u64 > max_bytes {
        return Err(ReadError::Grew { max: max_bytes });
    }
    Ok(buf)
}

/// [`read_bounded`] as UTF-8 text.
pub fn read_bounded_text(path: &std::path::Path, max_bytes: u64) -> Result<String, ReadError> {
    String::from_utf8(read_bounded(path, max_bytes)?).map_err(|e| ReadError::NotUtf8 {
        valid_up_to: e.utf8_error().valid_up_to(),
    })
}

/// Whether `a` and `b` name the same existing file (the same inode: through another
/// spelling, a symlink or a hard link); false when either does not exist.
pub fn same_file(a: &std::path::Path, b: &std::path::Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
        _ => false,
    }
}
