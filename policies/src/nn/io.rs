//! Weights files: safetensors with a metadata header that names the observation/action
//! layout and the network's shape.
//!
//! Metadata of an actor file (all values are strings, as safetensors requires):
//!
//! | key | example |
//! |-----|---------|
//! | `format` | `murmur-weights-v1` |
//! | `net` | `actor` (or `critic`) |
//! | `obs_layout` | [`OBS_LAYOUT_DESCRIPTION`] (starts with `murmur-v2`) |
//! | `n_actions`, `n_sectors`, `n_own`, `n_nbr` | `130`, `32`, `59`, `4` |
//! | `variant` | `ppo-aa` or `ppo` (actor only) |
//! | `nbr_embed`, `value_dim` (actor), `own_embed`, `hidden` | `64`, `64`, `64`, `128,128` |
//! | `state_embed` (centralized critic only), `copies` (critic, absent = 1) | `64`, `50` |
//! | `scale_pos`, `scale_d_in`, `scale_v_max`, `scale_d_o_max` | the [`FeatureScales`] |
//! | `lidar_margin` (absent in older files: 0) | `0`, `0.06`: [`FeatureScales::lidar_margin`] |
//! | `checksum` | FNV-1a 64 of every tensor's little-endian bytes, in layout order |
//!
//! Tensors are F32, named as the layers register them (`nbr_embed.weight` `[64, 4]`,
//! `attn.query.weight` `[130, 64]`, `head.2.bias` `[130]`, ...); a critic file with several
//! copies (`ippo`) names copy k's tensors `{k}.nbr_embed.weight`, ... Other keys (training
//! counters, `algorithm`) are metadata the loader keeps and does not check.
//!
//! Files of the previous layout `murmur-v1` (`n_own` 39, no other-flock slots) still load:
//! their `own_embed.weight` `[rows, 39]` gains zero columns for the slots
//! ([`super::features::upgrade_v1_rows`]), which computes the same function (the checksum is
//! checked on the file as written).
//!
//! Loading never panics: an unreadable, truncated or corrupt file, a missing or mismatching
//! metadata field, a missing/extra/misshapen tensor, a non-finite value or a checksum
//! mismatch is an `Err` that names the file and the field.

use super::features::{
    upgrade_v1_rows, FeatureScales, N_NBR, N_OWN, N_OWN_V1, OBS_LAYOUT, OBS_LAYOUT_DESCRIPTION,
    OBS_LAYOUT_V1_DESCRIPTION,
};
use super::net::{ActorConfig, ActorNet, CriticConfig, CriticNet, Variant};
use super::param::{ParamLayout, ParamSpec};
use murmur_world::{N_ACTIONS, N_SECTORS};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Largest weights file read (bytes): the default networks take 0.4 MB, the largest sizes a
/// config allows a few tens.
pub const MAX_WEIGHTS_BYTES: u64 = 256 << 20;

/// `format` of every murmur weights file.
pub const FORMAT: &str = "murmur-weights-v1";

/// Metadata of a tensor file.
pub type Meta = BTreeMap<String, String>;

/// A tensor file read into memory: metadata and named f32 tensors.
#[derive(Clone, Debug, Default)]
pub struct TensorFile {
    pub metadata: Meta,
    pub tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

/// FNV-1a, 64 bit, over the little-endian bytes of `values`, continuing from `h`.
pub fn fnv1a(h: u64, values: &[f32]) -> u64 {
    values
        .iter()
        .fold(h, |h, v| fnv1a_bytes(h, &v.to_le_bytes()))
}

/// FNV-1a, 64 bit, over `bytes`, continuing from `h`.
pub fn fnv1a_bytes(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// A weights file that cannot be read, checked or written: the file, and what is wrong with
/// it as the source (printed as one chain: ``weights file `F`: not a valid safetensors file
/// (truncated or corrupt?): header too small``).
#[derive(Debug, thiserror::Error)]
#[error("weights file `{}`", path.display())]
pub struct WeightsError {
    pub path: PathBuf,
    #[source]
    pub problem: WeightsProblem,
}

/// What is wrong with a weights file.
#[derive(Debug, thiserror::Error)]
pub enum WeightsProblem {
    /// Not a regular file, too large or unreadable.
    #[error(transparent)]
    Read(#[from] murmur_world::ReadError),
    #[error("cannot write")]
    Write(#[source] std::io::Error),
    /// Not safetensors, or cut off.
    #[error("not a valid safetensors file (truncated or corrupt?)")]
    Format(#[source] safetensors::SafeTensorError),
    /// A metadata field, a tensor, a value or the checksum does not fit this build (the text
    /// names it).
    #[error("{0}")]
    Invalid(String),
}

impl WeightsError {
    fn invalid(path: &Path, message: String) -> Self {
        WeightsError {
            path: path.to_path_buf(),
            problem: WeightsProblem::Invalid(message),
        }
    }

    /// The error and its sources on one line ([`crate::one_line`]).
    pub fn one_line(&self) -> String {
        crate::one_line(self)
    }
}

/// FNV-1a offset basis.
pub const FNV_START: u64 = 0xcbf2_9ce4_8422_2325;

/// Write named f32 tensors and metadata to `path` (through a temporary file and a rename, so
/// a reader never sees half a file).
pub fn write_tensors(
    path: &Path,
    tensors: &[(String, Vec<usize>, &[f32])],
    metadata: &Meta,
) -> Result<(), WeightsError> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, d)| d.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            TensorView::new(Dtype::F32, shape.clone(), b)
                .map(|v| (name.clone(), v))
                .map_err(|e| WeightsError::invalid(path, format!("tensor `{name}`: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let meta: std::collections::HashMap<String, String> = metadata
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let buf = safetensors::serialize(views, Some(meta)).map_err(|e| WeightsError {
        path: path.to_path_buf(),
        problem: WeightsProblem::Format(e),
    })?;
    let buf = sorted_header(buf).map_err(|e| WeightsError::invalid(path, e))?;
    let tmp = path.with_extension("safetensors.tmp");
    std::fs::write(&tmp, &buf)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| WeightsError {
            path: path.to_path_buf(),
            problem: WeightsProblem::Write(e),
        })
}

/// `buf` (a serialized safetensors file) with its JSON header's keys in sorted order, so that
/// the same tensors and metadata always give the same bytes: safetensors takes the metadata as
/// a std `HashMap` and writes it in that map's (per-process random) order. The tensor data and
/// the offsets into it are unchanged; the header is padded with spaces to 8 bytes as
/// safetensors pads it.
fn sorted_header(buf: Vec<u8>) -> Result<Vec<u8>, String> {
    let bad = |e: &dyn std::fmt::Display| format!("re-reading the written header: {e}");
    let n = buf
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .filter(|&n| n <= buf.len() - 8)
        .ok_or_else(|| bad(&"header length out of range"))?;
    let mut header: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(&buf[8..8 + n]).map_err(|e| bad(&e))?;
    if let Some(m) = header.get_mut("__metadata__") {
        let sorted: BTreeMap<String, String> =
            serde_json::from_value(m.take()).map_err(|e| bad(&e))?;
        *m = serde_json::to_value(sorted).map_err(|e| bad(&e))?;
    }
    let mut text = serde_json::to_vec(&header).map_err(|e| bad(&e))?;
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + buf.len() - 8 - n);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&buf[8 + n..]);
    Ok(out)
}

/// Read every tensor (F32 only) and the metadata of `path`.
pub fn read_tensors(path: &Path) -> Result<TensorFile, WeightsError> {
    let buf =
        murmur_world::limits::read_bounded(path, MAX_WEIGHTS_BYTES).map_err(|e| WeightsError {
            path: path.to_path_buf(),
            problem: WeightsProblem::Read(e),
        })?;
    read_tensors_from(path, &buf)
}

/// Parse the bytes of a weights file; `path` only names it in errors.
pub fn read_tensors_from(path: &Path, buf: &[u8]) -> Result<TensorFile, WeightsError> {
    let err = |m: String| WeightsError::invalid(path, m);
    let format = |e| WeightsError {
        path: path.to_path_buf(),
        problem: WeightsProblem::Format(e),
    };
    let st = SafeTensors::deserialize(buf).map_err(format)?;
    let (_, header) = SafeTensors::read_metadata(buf).map_err(format)?;
    let metadata: Meta = header
        .metadata()
        .as_ref()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default();
    let mut tensors = HashMap::new();
    for (name, view) in st.iter() {
        if view.dtype() != Dtype::F32 {
            return Err(err(format!(
                "tensor `{name}` has dtype {:?}, expected F32",
                view.dtype()
            )));
        }
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        tensors.insert(name.to_string(), (view.shape().to_vec(), data));
    }
    Ok(TensorFile { metadata, tensors })
}

/// The metadata fields every weights file shares.
fn common_meta(net: &str, scales: &FeatureScales, hidden: &[usize]) -> Meta {
    let mut m = Meta::new();
    let mut put = |k: &str, v: String| {
        m.insert(k.to_string(), v);
    };
    put("format", FORMAT.into());
    put("net", net.into());
    put("obs_layout", OBS_LAYOUT_DESCRIPTION.into());
    put("n_actions", N_ACTIONS.to_string());
    put("n_sectors", N_SECTORS.to_string());
    put("n_own", N_OWN.to_string());
    put("n_nbr", N_NBR.to_string());
    put("scale_pos", scales.pos.to_string());
    put("scale_d_in", scales.d_in.to_string());
    put("scale_v_max", scales.v_max.to_string());
    put("scale_d_o_max", scales.d_o_max.to_string());
    put("lidar_margin", scales.lidar_margin.to_string());
    put(
        "hidden",
        hidden
            .iter()
            .map(|h| h.to_string())
            .collect::<Vec<_>>()
            .join(","),
    );
    m
}

/// The one tensor whose shape depends on the observation layout (actor and critic alike).
const OWN_WEIGHT: &str = "own_embed.weight";

/// The observation layout a weights file was written for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileLayout {
    /// `murmur-v1`: no other-flock slots (loaded with zero weights on them).
    V1,
    /// `murmur-v2`: this build's.
    V2,
}

impl FileLayout {
    /// The shape `spec`'s tensor has in a file of this layout.
    fn file_shape(self, spec: &ParamSpec) -> Vec<usize> {
        match self {
            FileLayout::V1 if spec.name == OWN_WEIGHT => vec![spec.shape[0], N_OWN_V1],
            _ => spec.shape.clone(),
        }
    }

    /// A flat vector of a `layout` network as a file of this layout stores it (tensors in
    /// layout order), in this build's layout. Also used for optimiser moments.
    pub fn upgrade(self, layout: &ParamLayout, flat: &[f32]) -> Result<Vec<f32>, WeightsProblem> {
        let want: usize = layout
            .specs()
            .iter()
            .map(|s| self.file_shape(s).iter().product::<usize>())
            .sum();
        if flat.len() != want {
            return Err(WeightsProblem::Invalid(format!(
                "{} values, expected {want}",
                flat.len()
            )));
        }
        let mut out = Vec::with_capacity(layout.len());
        let mut at = 0;
        for spec in layout.specs() {
            let n: usize = self.file_shape(spec).iter().product();
            let t = &flat[at..at + n];
            at += n;
            if n == spec.len() {
                out.extend_from_slice(t);
            } else {
                out.extend(upgrade_v1_rows(t));
            }
        }
        Ok(out)
    }
}

/// Reads and checks metadata fields of one file.
struct MetaReader<'a> {
    path: &'a Path,
    meta: &'a Meta,
}

impl MetaReader<'_> {
    fn err(&self, m: String) -> WeightsError {
        WeightsError::invalid(self.path, m)
    }
    fn get(&self, key: &str) -> Result<&str, WeightsError> {
        self.meta
            .get(key)
            .map(|s| s.as_str())
            .ok_or_else(|| self.err(format!("metadata field `{key}` is missing")))
    }
    fn expect(&self, key: &str, want: &str) -> Result<(), WeightsError> {
        let got = self.get(key)?;
        if got == want {
            Ok(())
        } else {
            Err(self.err(format!(
                "metadata field `{key}` is `{got}` but this build expects `{want}`"
            )))
        }
    }
    fn usize(&self, key: &str) -> Result<usize, WeightsError> {
        let s = self.get(key)?;
        s.parse()
            .map_err(|_| self.err(format!("metadata field `{key}` = `{s}` is not a count")))
    }
    fn opt_usize(&self, key: &str) -> Result<Option<usize>, WeightsError> {
        match self.meta.contains_key(key) {
            true => self.usize(key).map(Some),
            false => Ok(None),
        }
    }
    fn f32(&self, key: &str) -> Result<f32, WeightsError> {
        let s = self.get(key)?;
        s.parse()
            .map_err(|_| self.err(format!("metadata field `{key}` = `{s}` is not a number")))
    }
    fn opt_f32(&self, key: &str) -> Result<Option<f32>, WeightsError> {
        match self.meta.contains_key(key) {
            true => self.f32(key).map(Some),
            false => Ok(None),
        }
    }
    fn list(&self, key: &str) -> Result<Vec<usize>, WeightsError> {
        let s = self.get(key)?;
        if s.is_empty() {
            return Ok(Vec::new());
        }
        s.split(',')
            .map(|x| x.trim().parse())
            .collect::<Result<_, _>>()
            .map_err(|_| {
                self.err(format!(
                    "metadata field `{key}` = `{s}` is not a comma-separated list of counts"
                ))
            })
    }

    /// Check the layout fields shared by every file and read the feature scales.
    fn common(&self, net: &str) -> Result<(FeatureScales, FileLayout), WeightsError> {
        self.expect("format", FORMAT)?;
        self.expect("net", net)?;
        let layout = self.get("obs_layout")?;
        let (file_layout, n_own) = if layout == OBS_LAYOUT_DESCRIPTION {
            (FileLayout::V2, N_OWN)
        } else if layout == OBS_LAYOUT_V1_DESCRIPTION {
            (FileLayout::V1, N_OWN_V1)
        } else {
            return Err(self.err(format!(
                "metadata field `obs_layout` is `{layout}` but this build reads `{OBS_LAYOUT}` \
                 (`{OBS_LAYOUT_DESCRIPTION}`) and murmur-v1"
            )));
        };
        self.expect("n_actions", &N_ACTIONS.to_string())?;
        self.expect("n_sectors", &N_SECTORS.to_string())?;
        self.expect("n_own", &n_own.to_string())?;
        self.expect("n_nbr", &N_NBR.to_string())?;
        let scales = FeatureScales {
            pos: self.f32("scale_pos")?,
            d_in: self.f32("scale_d_in")?,
            v_max: self.f32("scale_v_max")?,
            d_o_max: self.f32("scale_d_o_max")?,
            lidar_margin: self.opt_f32("lidar_margin")?.unwrap_or(0.0),
        };
        scales.validate().map_err(|e| self.err(e.to_string()))?;
        Ok((scales, file_layout))
    }
}

/// Tensors of `params` by the names of `layout`.
fn named<'a>(layout: &ParamLayout, params: &'a [f32]) -> Vec<(String, Vec<usize>, &'a [f32])> {
    layout
        .specs()
        .iter()
        .map(|s| (s.name.clone(), s.shape.clone(), &params[s.range()]))
        .collect()
}

fn checksum(layout: &ParamLayout, params: &[f32]) -> String {
    let h = layout
        .specs()
        .iter()
        .fold(FNV_START, |h, s| fnv1a(h, &params[s.range()]));
    format!("{h:016x}")
}

/// Fill a flat parameter vector from the file's tensors, checking names, shapes, values and
/// the checksum, and bring it to this build's layout.
fn params_from(
    path: &Path,
    file: &TensorFile,
    layout: &ParamLayout,
    file_layout: FileLayout,
) -> Result<Vec<f32>, WeightsError> {
    let err = |m: String| WeightsError::invalid(path, m);
    let mut p = Vec::with_capacity(layout.len());
    for spec in layout.specs() {
        let (shape, data) = file
            .tensors
            .get(&spec.name)
            .ok_or_else(|| err(format!("tensor `{}` is missing", spec.name)))?;
        let want = file_layout.file_shape(spec);
        if *shape != want {
            return Err(err(format!(
                "tensor `{}` has shape {shape:?} but the metadata's sizes give {want:?}",
                spec.name
            )));
        }
        if let Some(k) = data.iter().position(|v| !v.is_finite()) {
            return Err(err(format!(
                "tensor `{}` element {k} is {}",
                spec.name, data[k]
            )));
        }
        p.extend_from_slice(data);
    }
    if let Some(extra) = file
        .tensors
        .keys()
        .filter(|k| layout.get(k).is_none())
        .min()
    {
        return Err(err(format!(
            "unexpected tensor `{extra}` (not part of the network the metadata describes)"
        )));
    }
    let want = format!("{:016x}", fnv1a(FNV_START, &p));
    match file.metadata.get("checksum") {
        Some(c) if *c == want => file_layout
            .upgrade(layout, &p)
            .map_err(|problem| WeightsError {
                path: path.to_path_buf(),
                problem,
            }),
        Some(c) => Err(err(format!(
            "metadata field `checksum` is {c} but the tensors hash to {want} (corrupt file)"
        ))),
        None => Err(err("metadata field `checksum` is missing".into())),
    }
}

/// Save an actor: its weights, shape, variant and feature scales. `extra` metadata (e.g.
/// training counters) is added under its own keys.
pub fn save_actor(
    path: &Path,
    net: &ActorNet,
    params: &[f32],
    scales: &FeatureScales,
    extra: &Meta,
) -> Result<(), WeightsError> {
    let mut m = extra.clone();
    m.extend(common_meta("actor", scales, &net.cfg.hidden));
    m.insert("variant".into(), net.cfg.variant.name().into());
    m.insert("nbr_embed".into(), net.cfg.nbr_embed.to_string());
    m.insert("value_dim".into(), net.cfg.value_dim.to_string());
    m.insert("own_embed".into(), net.cfg.own_embed.to_string());
    m.insert("checksum".into(), checksum(&net.layout, params));
    write_tensors(path, &named(&net.layout, params), &m)
}

/// A loaded actor.
#[derive(Clone, Debug)]
pub struct LoadedActor {
    pub net: ActorNet,
    /// In this build's layout (upgraded from `file_layout`).
    pub params: Vec<f32>,
    pub scales: FeatureScales,
    pub file_layout: FileLayout,
    pub metadata: Meta,
}

/// Load and check an actor file.
pub fn load_actor(path: &Path) -> Result<LoadedActor, WeightsError> {
    load_actor_from(path, read_tensors(path)?)
}

/// Check an actor from bytes already in memory (e.g. weights embedded in the binary).
pub fn load_actor_bytes(path: &Path, bytes: &[u8]) -> Result<LoadedActor, WeightsError> {
    load_actor_from(path, read_tensors_from(path, bytes)?)
}

fn load_actor_from(path: &Path, file: TensorFile) -> Result<LoadedActor, WeightsError> {
    let r = MetaReader {
        path,
        meta: &file.metadata,
    };
    let (scales, file_layout) = r.common("actor")?;
    let v = r.get("variant")?;
    let variant = Variant::parse(v).ok_or_else(|| {
        r.err(format!(
            "metadata field `variant` is `{v}` (known: ppo-aa, ppo)"
        ))
    })?;
    let cfg = ActorConfig {
        variant,
        nbr_embed: r.usize("nbr_embed")?,
        value_dim: r.usize("value_dim")?,
        own_embed: r.usize("own_embed")?,
        hidden: r.list("hidden")?,
    };
    let net = ActorNet::new(&cfg).map_err(|e| r.err(format!("metadata: {e}")))?;
    let params = params_from(path, &file, &net.layout, file_layout)?;
    Ok(LoadedActor {
        net,
        params,
        scales,
        file_layout,
        metadata: file.metadata,
    })
}

/// Most independent critics one file may hold (`ippo`'s per-robot critics).
pub const MAX_COPIES: usize = 1024;

/// Save a critic: `copies` independent parameter sets of `net` back to back (`ippo`'s
/// per-robot critics; 1 otherwise), tensors named `{k}.{name}` when there are several.
/// Metadata `copies` (absent: 1) and, for a centralized critic, `state_embed`.
pub fn save_critic(
    path: &Path,
    net: &CriticNet,
    copies: usize,
    params: &[f32],
    scales: &FeatureScales,
    extra: &Meta,
) -> Result<(), WeightsError> {
    let mut m = extra.clone();
    m.extend(common_meta("critic", scales, &net.cfg.hidden));
    m.insert("nbr_embed".into(), net.cfg.nbr_embed.to_string());
    m.insert("own_embed".into(), net.cfg.own_embed.to_string());
    if let Some(w) = net.cfg.state_embed {
        m.insert("state_embed".into(), w.to_string());
    }
    if copies != 1 {
        m.insert("copies".into(), copies.to_string());
    }
    let layout = net.layout.repeated(copies);
    m.insert("checksum".into(), checksum(&layout, params));
    write_tensors(path, &named(&layout, params), &m)
}

/// A loaded critic.
#[derive(Clone, Debug)]
pub struct LoadedCritic {
    pub net: CriticNet,
    /// Independent parameter sets of `net` in `params`.
    pub copies: usize,
    /// In this build's layout (upgraded from `file_layout`).
    pub params: Vec<f32>,
    pub scales: FeatureScales,
    pub file_layout: FileLayout,
    pub metadata: Meta,
}

/// Load and check a critic file.
pub fn load_critic(path: &Path) -> Result<LoadedCritic, WeightsError> {
    let file = read_tensors(path)?;
    let r = MetaReader {
        path,
        meta: &file.metadata,
    };
    let (scales, file_layout) = r.common("critic")?;
    let cfg = CriticConfig {
        nbr_embed: r.usize("nbr_embed")?,
        own_embed: r.usize("own_embed")?,
        hidden: r.list("hidden")?,
        state_embed: r.opt_usize("state_embed")?,
    };
    let copies = r.opt_usize("copies")?.unwrap_or(1);
    if !(1..=MAX_COPIES).contains(&copies) {
        return Err(r.err(format!(
            "metadata field `copies` must be in 1..={MAX_COPIES}, got {copies}"
        )));
    }
    let net = CriticNet::new(&cfg).map_err(|e| r.err(format!("metadata: {e}")))?;
    let params = params_from(path, &file, &net.layout.repeated(copies), file_layout)?;
    Ok(LoadedCritic {
        net,
        copies,
        params,
        scales,
        file_layout,
        metadata: file.metadata,
    })
}

/// Save the parameters of a network that only training reads (QMIX's mixer, target
/// networks): metadata `net` = `net` and the layout fields, tensors by `layout`'s names.
pub fn save_params(
    path: &Path,
    net: &str,
    layout: &ParamLayout,
    params: &[f32],
    scales: &FeatureScales,
    extra: &Meta,
) -> Result<(), WeightsError> {
    let mut m = extra.clone();
    m.extend(common_meta(net, scales, &[]));
    m.insert("checksum".into(), checksum(layout, params));
    write_tensors(path, &named(layout, params), &m)
}

/// Load what [`save_params`] wrote for a `net` of `layout` (every tensor's name and shape
/// must match): the parameters and the file's feature scales.
pub fn load_params(
    path: &Path,
    net: &str,
    layout: &ParamLayout,
) -> Result<(Vec<f32>, FeatureScales), WeightsError> {
    let file = read_tensors(path)?;
    let r = MetaReader {
        path,
        meta: &file.metadata,
    };
    let (scales, file_layout) = r.common(net)?;
    Ok((params_from(path, &file, layout, file_layout)?, scales))
}

#[cfg(test)]
mod tests {
    use super::*;
    use murmur_world::WorldParams;

    use crate::scratch::{tmp, Tmp};

    use crate::nn::testutil::small_actor_cfg as small_cfg;

    fn saved(name: &str) -> (Tmp, ActorNet, Vec<f32>) {
        let net = ActorNet::new(&small_cfg()).unwrap();
        let p = net.init(5);
        let path = tmp(name);
        let scales = FeatureScales::from_params(&WorldParams::default());
        let mut extra = Meta::new();
        extra.insert("episodes".into(), "12".into());
        save_actor(&path, &net, &p, &scales, &extra).unwrap();
        (path, net, p)
    }

    #[test]
    fn actor_round_trips_bit_exactly() {
        let (path, net, p) = saved("roundtrip.safetensors");
        let l = load_actor(&path).unwrap();
        assert_eq!(l.net, net);
        assert_eq!(l.params, p);
        assert_eq!(
            l.scales,
            FeatureScales::from_params(&WorldParams::default())
        );
        assert_eq!(l.metadata["episodes"], "12");
        assert_eq!(l.metadata["n_actions"], "130");
        assert!(l.metadata["obs_layout"].starts_with("murmur-v2 "));
    }

    /// Write `params` of `net` as a `murmur-v1` file would hold them: the own-feature
    /// weight without the other-flock columns, v1 metadata, the checksum of what is written.
    fn write_v1(path: &Path, net: &ActorNet, params: &[f32]) {
        let scales = FeatureScales::from_params(&WorldParams::default());
        let mut tensors = Vec::new();
        for spec in net.layout.specs() {
            let t = &params[spec.range()];
            if spec.name == OWN_WEIGHT {
                let rows: Vec<f32> = t
                    .chunks_exact(N_OWN)
                    .flat_map(|r| r[..N_OWN_V1].to_vec())
                    .collect();
                tensors.push((spec.name.clone(), vec![spec.shape[0], N_OWN_V1], rows));
            } else {
                tensors.push((spec.name.clone(), spec.shape.clone(), t.to_vec()));
            }
        }
        let flat: Vec<f32> = tensors.iter().flat_map(|t| t.2.clone()).collect();
        let mut m = common_meta("actor", &scales, &net.cfg.hidden);
        m.insert("obs_layout".into(), OBS_LAYOUT_V1_DESCRIPTION.into());
        m.insert("n_own".into(), N_OWN_V1.to_string());
        m.insert("variant".into(), net.cfg.variant.name().into());
        m.insert("nbr_embed".into(), net.cfg.nbr_embed.to_string());
        m.insert("value_dim".into(), net.cfg.value_dim.to_string());
        m.insert("own_embed".into(), net.cfg.own_embed.to_string());
        m.insert(
            "checksum".into(),
            format!("{:016x}", fnv1a(FNV_START, &flat)),
        );
        let named: Vec<(String, Vec<usize>, &[f32])> = tensors
            .iter()
            .map(|(n, s, d)| (n.clone(), s.clone(), d.as_slice()))
            .collect();
        write_tensors(path, &named, &m).unwrap();
    }

    #[test]
    fn v1_files_load_with_zero_weights_on_the_other_flock_slots() {
        let net = ActorNet::new(&small_cfg()).unwrap();
        let mut p = net.init(5);
        // What a v1 network is in this layout: zero weights on the slots.
        let own = net.layout.get(OWN_WEIGHT).unwrap().range();
        for row in p[own.clone()].chunks_exact_mut(N_OWN) {
            row[N_OWN_V1..].fill(0.0);
        }
        let path = tmp("v1.safetensors");
        write_v1(&path, &net, &p);
        let l = load_actor(&path).unwrap();
        assert_eq!(l.file_layout, FileLayout::V1);
        assert_eq!(l.params, p);
        // Damage is still found: the checksum covers the file as written.
        let mut bytes = std::fs::read(&path).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        let e = load_actor_bytes(&path, &bytes).unwrap_err().one_line();
        assert!(e.contains("checksum"), "{e}");
        // Optimiser moments (flat, in file layout) upgrade the same way.
        let flat: Vec<f32> = (0..net.layout.len() - (N_OWN - N_OWN_V1) * small_cfg().own_embed)
            .map(|k| k as f32 + 1.0)
            .collect();
        let up = FileLayout::V1.upgrade(&net.layout, &flat).unwrap();
        assert_eq!(up.len(), net.layout.len());
        assert!(up[own.clone()]
            .chunks_exact(N_OWN)
            .all(|r| r[N_OWN_V1..].iter().all(|&x| x == 0.0) && r[0] != 0.0));
        assert_eq!(up.iter().filter(|&&x| x != 0.0).count(), flat.len());
        assert!(FileLayout::V1.upgrade(&net.layout, &flat[1..]).is_err());
    }

    #[test]
    fn the_same_weights_always_give_the_same_bytes() {
        // The metadata passes through a std HashMap (random order per map); writing the same
        // actor several times must still give one file, byte for byte.
        let (path, net, p) = saved("bytes.safetensors");
        let first = std::fs::read(&path).unwrap();
        let scales = FeatureScales::from_params(&WorldParams::default());
        let mut extra = Meta::new();
        extra.insert("episodes".into(), "12".into());
        for k in 0..4 {
            let again = tmp(&format!("bytes-again-{k}.safetensors"));
            save_actor(&again, &net, &p, &scales, &extra).unwrap();
            assert_eq!(std::fs::read(&again).unwrap(), first, "write {k}");
        }
        assert_eq!(first.len() % 8, 0, "header padded to 8 bytes");
        assert_eq!(load_actor(&path).unwrap().params, p);
    }

    #[test]
    fn devices_and_fifos_are_not_read() {
        let e = load_actor(Path::new("/dev/zero")).unwrap_err().one_line();
        assert!(
            e.contains("/dev/zero") && e.contains("not a regular file"),
            "{e}"
        );
    }

    #[test]
    fn critic_round_trips_and_is_not_an_actor() {
        let net = CriticNet::new(&CriticConfig {
            nbr_embed: 4,
            own_embed: 5,
            hidden: vec![6, 3],
            state_embed: None,
        })
        .unwrap();
        let p = net.init(9);
        let path = tmp("critic.safetensors");
        let scales = FeatureScales::from_params(&WorldParams::default());
        save_critic(&path, &net, 1, &p, &scales, &Meta::new()).unwrap();
        let l = load_critic(&path).unwrap();
        assert_eq!((&l.net, &l.params, l.copies), (&net, &p, 1));
        assert!(!l.metadata.contains_key("copies") && !l.metadata.contains_key("state_embed"));
        let e = load_actor(&path).unwrap_err().one_line();
        assert!(
            e.contains("`net`") && e.contains("critic.safetensors"),
            "{e}"
        );
        // A centralized critic, and three independent copies of one.
        let central = CriticNet::new(&CriticConfig {
            state_embed: Some(3),
            ..net.cfg.clone()
        })
        .unwrap();
        let p3: Vec<f32> = (0..3).flat_map(|k| central.init(k)).collect();
        let path3 = tmp("critic3.safetensors");
        save_critic(&path3, &central, 3, &p3, &scales, &Meta::new()).unwrap();
        let l = load_critic(&path3).unwrap();
        assert_eq!((&l.net, &l.params, l.copies), (&central, &p3, 3));
        assert_eq!(l.metadata["copies"], "3");
        // One copy fewer in the metadata: the tensors of copy 2 are unexpected.
        let dst = tmp("critic3-bad.safetensors");
        with_meta(&path3, &dst, "copies", "2");
        let e = load_critic(&dst).unwrap_err().one_line();
        assert!(e.contains("unexpected tensor `2."), "{e}");
        with_meta(&path3, &dst, "copies", "0");
        assert!(load_critic(&dst)
            .unwrap_err()
            .one_line()
            .contains("`copies`"));
    }

    /// Rewrite a saved file with one metadata field changed (checksum kept valid).
    fn with_meta(src: &Path, dst: &Path, key: &str, value: &str) {
        let f = read_tensors(src).unwrap();
        let mut m = f.metadata.clone();
        m.insert(key.into(), value.into());
        let mut names: Vec<_> = f.tensors.keys().cloned().collect();
        names.sort();
        let t: Vec<(String, Vec<usize>, &[f32])> = names
            .iter()
            .map(|n| (n.clone(), f.tensors[n].0.clone(), f.tensors[n].1.as_slice()))
            .collect();
        write_tensors(dst, &t, &m).unwrap();
    }

    #[test]
    fn the_obstacle_margin_is_kept_with_the_weights_and_absent_means_zero() {
        let (path, net, p) = saved("margin-src.safetensors");
        let dst = tmp("margin-006.safetensors");
        let scales = FeatureScales {
            lidar_margin: 0.06,
            ..FeatureScales::from_params(&WorldParams::default())
        };
        save_actor(&dst, &net, &p, &scales, &Meta::new()).unwrap();
        let l = load_actor(&dst).unwrap();
        assert_eq!((l.scales, l.params), (scales, p));
        // Files written before the field existed read as margin 0.
        let f = read_tensors(&path).unwrap();
        let mut m = f.metadata.clone();
        assert_eq!(m.remove("lidar_margin").as_deref(), Some("0"));
        let old = tmp("margin-absent.safetensors");
        let names: Vec<(String, Vec<usize>, &[f32])> = f
            .tensors
            .iter()
            .map(|(n, (s, d))| (n.clone(), s.clone(), d.as_slice()))
            .collect();
        write_tensors(&old, &names, &m).unwrap();
        let l = load_actor(&old).unwrap();
        assert_eq!(l.scales.lidar_margin, 0.0);
        assert!(!l.metadata.contains_key("lidar_margin"));
    }

    #[test]
    fn layout_and_shape_mismatches_are_clear_errors() {
        let (path, _, _) = saved("mismatch-src.safetensors");
        let cases = [
            ("n_actions", "128", "`n_actions` is `128`"),
            ("n_sectors", "16", "`n_sectors`"),
            ("obs_layout", "murmur-v0 something", "`obs_layout`"),
            ("variant", "sac", "`variant`"),
            ("hidden", "9,9", "shape"),
            ("nbr_embed", "9", "shape"),
            ("value_dim", "x", "`value_dim`"),
            ("scale_d_in", "-1", "scale_d_in"),
            ("lidar_margin", "x", "`lidar_margin` = `x` is not a number"),
            ("lidar_margin", "-0.01", "lidar_margin must be"),
            ("lidar_margin", "2", "lidar_margin must be"),
            ("format", "other", "`format`"),
        ];
        for (key, value, want) in cases {
            let dst = tmp(&format!("mismatch-{key}.safetensors"));
            with_meta(&path, &dst, key, value);
            let e = load_actor(&dst).unwrap_err().one_line();
            assert!(
                e.contains(want) && e.contains(&format!("mismatch-{key}.safetensors")),
                "{key}: {e}"
            );
        }
        // Switching the variant drops the query layer: an unexpected tensor.
        let dst = tmp("mismatch-variant-ppo.safetensors");
        with_meta(&path, &dst, "variant", "ppo");
        let e = load_actor(&dst).unwrap_err().one_line();
        assert!(e.contains("unexpected tensor `attn.query.bias`"), "{e}");
    }

    #[test]
    fn truncated_and_corrupt_files_are_errors_not_panics() {
        let (path, _, _) = saved("corrupt-src.safetensors");
        let bytes = std::fs::read(&path).unwrap();
        let dst = tmp("corrupt.safetensors");
        // Every truncation length near the start, then a spread over the whole file.
        let lens: Vec<usize> = (0..64)
            .chain((64..bytes.len()).step_by(97))
            .chain([bytes.len() - 1])
            .collect();
        for n in lens {
            std::fs::write(&dst, &bytes[..n]).unwrap();
            let e = load_actor(&dst).unwrap_err().one_line();
            assert!(e.contains("corrupt.safetensors"), "len {n}: {e}");
        }
        // Flip one byte anywhere: header or data. Either the header no longer parses or
        // checks out, or the checksum catches the changed weights.
        let mut rng_state = 99u64;
        for _ in 0..300 {
            rng_state = rng_state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let k = (rng_state >> 33) as usize % bytes.len();
            let mut b = bytes.clone();
            b[k] ^= 0x5a;
            std::fs::write(&dst, &b).unwrap();
            if let Ok(l) = load_actor(&dst) {
                // Only a flip that changes nothing the loader reads (header padding, say)
                // can load, and then it loads the same network.
                let orig = load_actor(&path).unwrap();
                assert_eq!(
                    l.params, orig.params,
                    "flip at byte {k} loaded other weights"
                );
            }
        }
        let e = load_actor(&tmp("does-not-exist.safetensors"))
            .unwrap_err()
            .one_line();
        assert!(e.contains("does-not-exist.safetensors") && e.contains("cannot read"));
        std::fs::write(&dst, b"not a weights file at all").unwrap();
        assert!(load_actor(&dst)
            .unwrap_err()
            .one_line()
            .contains("not a valid safetensors"));
    }
}
