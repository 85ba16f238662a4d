//! QMIX's replay buffer: the last `capacity` episodes, whole, as the collector packed them
//! ([`Episode`]: every robot's observation, the neighbours' keys, the actions, the rewards,
//! and the observation after the last step). A transition is one step t of one episode —
//! all of its robots at once, since the mixer needs the joint step — and is sampled
//! uniformly over every buffered step.
//!
//! The buffer is part of a checkpoint (`replay.bin`), so a resumed QMIX run continues bit
//! for bit. The file: magic `MMREPLAY`, version (u32), capacity and episode count (u64),
//! then per episode its robot and step counts and its arrays, each as a u64 length and
//! little-endian values, and last the FNV-1a 64 of every byte before it. Reading checks
//! the checksum and that every length and index is consistent, so a damaged file is an
//! error, never a panic or a wrong transition.

use crate::experience::Episode;
use crate::nn::io::{fnv1a_bytes, FNV_START};
use crate::nn::{Batch, N_NBR, N_OWN};
use murmur_world::N_ACTIONS;
use std::collections::VecDeque;
use std::io::Write;
use std::path::Path;

const MAGIC: &[u8; 8] = b"MMREPLAY";
const VERSION: u32 = 1;

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Replay {
    pub capacity: usize,
    /// Oldest first.
    pub episodes: VecDeque<Episode>,
}

impl Replay {
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            episodes: VecDeque::with_capacity(capacity),
        }
    }

    /// Add an episode (only what learning reads is kept), dropping the oldest when full.
    pub fn push(&mut self, ep: &Episode) {
        if self.episodes.len() == self.capacity {
            self.episodes.pop_front();
        }
        self.episodes.push_back(Episode {
            robots: ep.robots,
            steps: ep.steps,
            own: ep.own.clone(),
            nbr: ep.nbr.clone(),
            key_rows: ep.key_rows.clone(),
            offsets: ep.offsets.clone(),
            dists: ep.dists.clone(),
            actions: ep.actions.clone(),
            logp: ep.logp.clone(),
            rewards: ep.rewards.clone(),
            active: ep.active.clone(),
            last: ep.last.clone(),
            ..Default::default()
        });
    }

    /// Buffered transitions (joint steps).
    pub fn transitions(&self) -> usize {
        self.episodes.iter().map(|e| e.steps).sum()
    }

    /// Transition k (0..transitions()) as (episode index, step).
    pub fn locate(&self, mut k: usize) -> (usize, usize) {
        for (e, ep) in self.episodes.iter().enumerate() {
            if k < ep.steps {
                return (e, k);
            }
            k -= ep.steps;
        }
        panic!("transition index out of range");
    }

    /// Write the buffer to `path`.
    pub fn save(&self, path: &Path) -> Result<(), crate::Error> {
        let mut b = Vec::new();
        b.extend_from_slice(MAGIC);
        b.extend_from_slice(&VERSION.to_le_bytes());
        put_u64(&mut b, self.capacity as u64);
        put_u64(&mut b, self.episodes.len() as u64);
        for ep in &self.episodes {
            put_u64(&mut b, ep.robots as u64);
            put_u64(&mut b, ep.steps as u64);
            put_f32s(&mut b, &ep.own);
            put_f32s(&mut b, &ep.nbr);
            put_u32s(&mut b, &ep.key_rows);
            put_u32s(&mut b, &ep.offsets);
            put_f32s(&mut b, &ep.dists);
            put_bytes(&mut b, &ep.actions);
            put_f32s(&mut b, &ep.logp);
            put_f32s(&mut b, &ep.rewards);
            let active: Vec<u8> = ep.active.iter().map(|&a| u8::from(a)).collect();
            put_bytes(&mut b, &active);
            put_f32s(&mut b, &ep.last.own);
            put_f32s(&mut b, &ep.last.nbr);
            put_f32s(&mut b, &ep.last.keys);
            put_u32s(&mut b, &ep.last.offsets);
        }
        let h = fnv1a_bytes(FNV_START, &b);
        b.extend_from_slice(&h.to_le_bytes());
        let err =
            |e: std::io::Error| crate::Error::io(format!("replay buffer `{}`", path.display()), e);
        let mut f = std::fs::File::create(path).map_err(err)?;
        f.write_all(&b).and_then(|_| f.sync_all()).map_err(err)
    }

    /// Read what [`Self::save`] wrote.
    pub fn load(path: &Path) -> Result<Self, crate::Error> {
        let err =
            |m: String| crate::Error::Invalid(format!("replay buffer `{}`: {m}", path.display()));
        let buf = std::fs::read(path).map_err(|e| {
            crate::Error::io(
                format!("replay buffer `{}`: cannot read", path.display()),
                e,
            )
        })?;
        if buf.len() < MAGIC.len() + 4 + 16 + 8 || &buf[..8] != MAGIC {
            return Err(err("not a murmur replay buffer".into()));
        }
        let (body, sum) = buf.split_at(buf.len() - 8);
        let want = u64::from_le_bytes(sum.try_into().expect("8 bytes"));
        if fnv1a_bytes(FNV_START, body) != want {
            return Err(err("checksum mismatch (truncated or corrupt)".into()));
        }
        let mut r = Reader { b: body, at: 8 };
        let version = u32::from_le_bytes(r.take(4)?.try_into().expect("4 bytes"));
        if version != VERSION {
            return Err(err(format!(
                "version {version} (this build reads {VERSION})"
            )));
        }
        let capacity = r.u64()? as usize;
        let count = r.u64()? as usize;
        if count > capacity {
            return Err(err(format!("{count} episodes in a buffer of {capacity}")));
        }
        let mut episodes = VecDeque::with_capacity(capacity);
        for k in 0..count {
            let ep = read_episode(&mut r).map_err(|m| err(format!("episode {k}: {m}")))?;
            episodes.push_back(ep);
        }
        if r.at != body.len() {
            return Err(err("trailing bytes".into()));
        }
        Ok(Self { capacity, episodes })
    }
}

fn put_u64(b: &mut Vec<u8>, v: u64) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_f32s(b: &mut Vec<u8>, v: &[f32]) {
    put_u64(b, v.len() as u64);
    v.iter().for_each(|x| b.extend_from_slice(&x.to_le_bytes()));
}
fn put_u32s(b: &mut Vec<u8>, v: &[u32]) {
    put_u64(b, v.len() as u64);
    v.iter().for_each(|x| b.extend_from_slice(&x.to_le_bytes()));
}
fn put_bytes(b: &mut Vec<u8>, v: &[u8]) {
    put_u64(b, v.len() as u64);
    b.extend_from_slice(v);
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], crate::Error> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.b.len())
            .ok_or("truncated")?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u64(&mut self) -> Result<u64, crate::Error> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn len(&mut self, what: &str, want: Option<usize>) -> Result<usize, crate::Error> {
        let n = self.u64()? as usize;
        match want {
            Some(w) if w != n => Err(crate::error::invalid!(
                "`{what}` has {n} values, expected {w}"
            )),
            _ => Ok(n),
        }
    }
    fn f32s(&mut self, what: &str, want: Option<usize>) -> Result<Vec<f32>, crate::Error> {
        let n = self.len(what, want)?;
        let raw = self.take(n.checked_mul(4).ok_or("length overflow")?)?;
        Ok(raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }
    fn u32s(&mut self, what: &str, want: Option<usize>) -> Result<Vec<u32>, crate::Error> {
        let n = self.len(what, want)?;
        let raw = self.take(n.checked_mul(4).ok_or("length overflow")?)?;
        Ok(raw
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }
    fn bytes(&mut self, what: &str, want: Option<usize>) -> Result<Vec<u8>, crate::Error> {
        let n = self.len(what, want)?;
        Ok(self.take(n)?.to_vec())
    }
}

/// Offsets that start at 0, never decrease and end at `rows`.
fn check_offsets(what: &str, o: &[u32], rows: usize) -> Result<(), crate::Error> {
    let ok = o.first() == Some(&0)
        && o.windows(2).all(|w| w[0] <= w[1])
        && o.last().map(|&x| x as usize) == Some(rows);
    if ok {
        Ok(())
    } else {
        Err(crate::error::invalid!(
            "`{what}` are not offsets into {rows} rows"
        ))
    }
}

fn read_episode(r: &mut Reader) -> Result<Episode, crate::Error> {
    let robots = r.u64()? as usize;
    let steps = r.u64()? as usize;
    let samples = robots
        .checked_mul(steps)
        .filter(|&s| robots > 0 && s < u32::MAX as usize)
        .ok_or("bad robot or step count")?;
    let own = r.f32s("own", Some(samples * N_OWN))?;
    let nbr = r.f32s("nbr", None)?;
    if nbr.len() % N_NBR != 0 {
        return Err("`nbr` is not whole rows".into());
    }
    let rows = nbr.len() / N_NBR;
    let key_rows = r.u32s("key_rows", Some(rows))?;
    let offsets = r.u32s("offsets", Some(samples + 1))?;
    check_offsets("offsets", &offsets, rows)?;
    let dists = r.f32s("dists", Some(samples * N_ACTIONS))?;
    if key_rows.iter().any(|&k| k as usize >= samples) {
        return Err("`key_rows` point outside the key table".into());
    }
    let actions = r.bytes("actions", Some(samples))?;
    if actions.iter().any(|&a| a as usize >= N_ACTIONS) {
        return Err("an action is out of range".into());
    }
    let logp = r.f32s("logp", Some(samples))?;
    let rewards = r.f32s("rewards", Some(samples))?;
    let active = r.bytes("active", Some(samples))?;
    let last_own = r.f32s("last.own", Some(robots * N_OWN))?;
    let last_nbr = r.f32s("last.nbr", None)?;
    if last_nbr.len() % N_NBR != 0 {
        return Err("`last.nbr` is not whole rows".into());
    }
    let last_rows = last_nbr.len() / N_NBR;
    let last_keys = r.f32s("last.keys", Some(last_rows * N_ACTIONS))?;
    let last_offsets = r.u32s("last.offsets", Some(robots + 1))?;
    check_offsets("last.offsets", &last_offsets, last_rows)?;
    Ok(Episode {
        robots,
        steps,
        own,
        nbr,
        key_rows,
        offsets,
        dists,
        actions,
        logp,
        rewards,
        active: active.into_iter().map(|a| a != 0).collect(),
        last: Batch {
            own: last_own,
            nbr: last_nbr,
            keys: last_keys,
            offsets: last_offsets,
            ..Default::default()
        },
        ..Default::default()
    })
}
