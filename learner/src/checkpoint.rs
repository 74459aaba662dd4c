//! Checkpoints on disk: one file per checkpoint, `checkpoints/checkpoint-KKKKKK.safetensors`
//! (K: kept episodes), in the safetensors format, so Python reads it with
//! `safetensors.numpy.load_file`. The tensors are the networks, the optimizers' moments and the
//! buffers; everything else (counters, RNG states, the config, the evaluation history) is one
//! JSON document in the header's metadata under `state`, next to `format` and a `sha256` of the
//! state and every tensor's bytes (in name order). A file is written under a temporary name,
//! synced, renamed into place and its folder synced, so a power cut leaves the old checkpoint or
//! the new one, never a torn one; the last two are kept.

use std::collections::{BTreeMap, HashMap};
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use sha2::{Digest, Sha256};

/// The checkpoint format this build writes and reads.
pub const FORMAT: u32 = 1;

/// Checkpoints kept in a run directory.
const KEEP: usize = 2;

/// Where a run directory keeps its checkpoints.
pub fn folder(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints")
}

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a readable safetensors file: {reason}")]
    Format { path: PathBuf, reason: String },
    #[error("{path}: checksum mismatch (the file is torn or was changed)")]
    Checksum { path: PathBuf },
    #[error("{path}: format {found}, this build reads format {FORMAT}")]
    Version { path: PathBuf, found: String },
    #[error("checkpoint field {field}: {reason}")]
    Field { field: String, reason: String },
}

impl CheckpointError {
    pub fn field(field: impl Into<String>, reason: impl Into<String>) -> Self {
        CheckpointError::Field { field: field.into(), reason: reason.into() }
    }
}

/// A tensor's element type and bytes (little-endian), with its shape.
#[derive(Debug, Clone, PartialEq)]
struct Entry {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

/// The named tensors of a checkpoint.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tensors {
    entries: BTreeMap<String, Entry>,
}

impl Tensors {
    pub fn put_f32(&mut self, name: impl Into<String>, shape: &[usize], values: &[f32]) {
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.entries.insert(name.into(), Entry { dtype: Dtype::F32, shape: shape.to_vec(), bytes });
    }

    pub fn put_f64(&mut self, name: impl Into<String>, shape: &[usize], values: &[f64]) {
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.entries.insert(name.into(), Entry { dtype: Dtype::F64, shape: shape.to_vec(), bytes });
    }

    fn entry(&self, name: &str, dtype: Dtype) -> Result<&Entry, CheckpointError> {
        let e = self.entries.get(name).ok_or_else(|| CheckpointError::field(name, "missing"))?;
        if e.dtype != dtype {
            return Err(CheckpointError::field(name, format!("{:?}, expected {dtype:?}", e.dtype)));
        }
        Ok(e)
    }

    /// The f32 tensor `name`: its shape and values.
    pub fn f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>), CheckpointError> {
        let e = self.entry(name, Dtype::F32)?;
        Ok((e.shape.clone(), e.bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()))
    }

    /// The f32 tensor `name`, which must hold `len` values.
    pub fn f32_len(&self, name: &str, len: usize) -> Result<Vec<f32>, CheckpointError> {
        let (_, v) = self.f32(name)?;
        if v.len() != len {
            return Err(CheckpointError::field(name, format!("{} values, expected {len}", v.len())));
        }
        Ok(v)
    }

    /// The f64 tensor `name`: its shape and values.
    pub fn f64(&self, name: &str) -> Result<(Vec<usize>, Vec<f64>), CheckpointError> {
        let e = self.entry(name, Dtype::F64)?;
        Ok((e.shape.clone(), e.bytes.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes"))).collect()))
    }

    /// The names under `prefix`, in order.
    pub fn names_under<'a>(&'a self, prefix: &'a str) -> impl Iterator<Item = &'a str> + 'a {
        self.entries.range(prefix.to_owned()..).map(|(k, _)| k.as_str()).take_while(move |k| k.starts_with(prefix))
    }

    /// Total bytes of tensor data.
    pub fn bytes(&self) -> usize {
        self.entries.values().map(|e| e.bytes.len()).sum()
    }
}

/// One checkpoint: its tensors and its state document.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    pub tensors: Tensors,
    pub state: serde_json::Value,
}

fn checksum(state: &str, tensors: &Tensors) -> String {
    let mut h = Sha256::new();
    h.update(state.as_bytes());
    for (name, e) in &tensors.entries {
        h.update(name.as_bytes());
        h.update(&e.bytes);
    }
    format!("{:x}", h.finalize())
}

impl Checkpoint {
    /// The file's bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>, String> {
        let state = self.state.to_string();
        let mut meta = HashMap::new();
        meta.insert("format".to_owned(), FORMAT.to_string());
        meta.insert("sha256".to_owned(), checksum(&state, &self.tensors));
        meta.insert("state".to_owned(), state);
        let views = self
            .tensors
            .entries
            .iter()
            .map(|(k, e)| TensorView::new(e.dtype, e.shape.clone(), &e.bytes).map(|v| (k.clone(), v)).map_err(|err| format!("tensor {k}: {err}")))
            .collect::<Result<Vec<_>, String>>()?;
        safetensors::serialize(views, Some(meta)).map_err(|e| e.to_string())
    }

    /// Reads a checkpoint from `bytes` (of the file `path`), checking its format and checksum.
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Checkpoint, CheckpointError> {
        let format_error = |reason: String| CheckpointError::Format { path: path.to_owned(), reason };
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| format_error(e.to_string()))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| format_error(e.to_string()))?;
        let info = meta.metadata().clone().unwrap_or_default();
        let found = info.get("format").cloned().unwrap_or_else(|| "none".into());
        if found != FORMAT.to_string() {
            return Err(CheckpointError::Version { path: path.to_owned(), found });
        }
        let state_text = info.get("state").ok_or_else(|| format_error("no state in the metadata".into()))?;
        let mut tensors = Tensors::default();
        for (name, view) in st.iter() {
            tensors.entries.insert(name.to_owned(), Entry { dtype: view.dtype(), shape: view.shape().to_vec(), bytes: view.data().to_vec() });
        }
        if info.get("sha256").map(String::as_str) != Some(checksum(state_text, &tensors).as_str()) {
            return Err(CheckpointError::Checksum { path: path.to_owned() });
        }
        let state = serde_json::from_str(state_text).map_err(|e| format_error(format!("state: {e}")))?;
        Ok(Checkpoint { tensors, state })
    }

    /// Writes this checkpoint as number `index` into `folder` (made if missing), atomically,
    /// then deletes all but the newest [`KEEP`]. Returns the file's path and size.
    pub fn write(&self, folder: &Path, index: u64) -> Result<(PathBuf, u64), CheckpointError> {
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| CheckpointError::Io { path, source }
        };
        fs::create_dir_all(folder).map_err(io(folder))?;
        let path = folder.join(format!("checkpoint-{index:06}.safetensors"));
        let tmp = folder.join(format!(".checkpoint-{index:06}.safetensors.tmp"));
        let bytes = self.to_bytes().map_err(|reason| CheckpointError::Format { path: path.clone(), reason })?;
        {
            let mut f = File::create(&tmp).map_err(io(&tmp))?;
            f.write_all(&bytes).map_err(io(&tmp))?;
            f.sync_all().map_err(io(&tmp))?;
        }
        fs::rename(&tmp, &path).map_err(io(&path))?;
        File::open(folder).and_then(|d| d.sync_all()).map_err(io(folder))?;
        for (_, old) in list(folder).into_iter().rev().skip(KEEP) {
            let _ = fs::remove_file(old);
        }
        Ok((path, bytes.len() as u64))
    }
}

/// Writes checkpoints on a thread of its own, one at a time, so the training thread pays only
/// for the snapshot: [`Writer::submit`] waits only while the previous one is still being
/// written.
#[derive(Debug)]
pub struct Writer {
    folder: PathBuf,
    tx: Option<std::sync::mpsc::SyncSender<(Checkpoint, u64)>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Writer {
    pub fn new(folder: PathBuf) -> Writer {
        let (tx, rx) = std::sync::mpsc::sync_channel::<(Checkpoint, u64)>(0);
        let into = folder.clone();
        // Its logs belong to the run that made it.
        let span = tracing::Span::current();
        let thread = std::thread::Builder::new()
            .name("checkpoint".into())
            .spawn(move || {
                let _run = span.entered();
                let folder = into;
                for (c, index) in rx {
                    let t0 = std::time::Instant::now();
                    match c.write(&folder, index) {
                        Ok((path, bytes)) => tracing::info!("checkpoint {}: {:.1} MB in {:.0} ms", path.display(), bytes as f64 / 1e6, 1e3 * t0.elapsed().as_secs_f64()),
                        Err(e) => tracing::error!("checkpoint {index} not written: {e}"),
                    }
                }
            })
            .ok();
        Writer { folder, tx: thread.as_ref().map(|_| tx), thread }
    }

    /// Hands checkpoint `index` to the writing thread.
    pub fn submit(&self, c: Checkpoint, index: u64) {
        let unsent = match &self.tx {
            Some(tx) => tx.send((c, index)).err().map(|e| e.0.0),
            None => Some(c),
        };
        // No thread (it could not start, or stopped): written here.
        if let Some(c) = unsent
            && let Err(e) = c.write(&self.folder, index)
        {
            tracing::error!("checkpoint {index} not written: {e}");
        }
    }

    /// Waits until every submitted checkpoint is written.
    pub fn finish(mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The checkpoint files in `folder`, oldest first, with their numbers.
pub fn list(folder: &Path) -> Vec<(u64, PathBuf)> {
    let mut found: Vec<(u64, PathBuf)> = fs::read_dir(folder)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let k = name.strip_prefix("checkpoint-")?.strip_suffix(".safetensors")?.parse().ok()?;
            Some((k, e.path()))
        })
        .collect();
    found.sort();
    found
}

/// The newest checkpoint in `folder` that reads back whole, and why each newer one did not
/// (torn, changed, another format).
pub fn newest(folder: &Path) -> (Option<(PathBuf, Checkpoint)>, Vec<CheckpointError>) {
    let mut skipped = Vec::new();
    for (_, path) in list(folder).into_iter().rev() {
        let read = fs::read(&path).map_err(|source| CheckpointError::Io { path: path.clone(), source }).and_then(|b| Checkpoint::from_bytes(&path, &b));
        match read {
            Ok(c) => return (Some((path, c)), skipped),
            Err(e) => skipped.push(e),
        }
    }
    (None, skipped)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Checkpoint {
        let mut tensors = Tensors::default();
        tensors.put_f32("actor/0/weight", &[2, 3], &[1.0, -2.5, 3.0, f32::MIN_POSITIVE, 0.0, -0.0]);
        tensors.put_f64("d_e/episodes/0", &[4], &[0.1, 0.2, 0.3, 1e-300]);
        Checkpoint { tensors, state: serde_json::json!({"kept": 50, "rng": {"word_pos": "123456789012345678901234567890"}}) }
    }

    #[test]
    fn a_checkpoint_reads_back_exactly() {
        let c = sample();
        let bytes = c.to_bytes().expect("bytes");
        assert_eq!(Checkpoint::from_bytes(Path::new("x"), &bytes).expect("read"), c);
    }

    #[test]
    fn truncated_or_flipped_files_are_refused() {
        let bytes = sample().to_bytes().expect("bytes");
        for cut in [0, 7, 8, bytes.len() / 2, bytes.len() - 1] {
            assert!(Checkpoint::from_bytes(Path::new("x"), &bytes[..cut]).is_err(), "cut at {cut}");
        }
        // Every byte flipped in turn: never read back as a different checkpoint.
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x01;
            if let Ok(c) = Checkpoint::from_bytes(Path::new("x"), &b) {
                // A flip in the header's padding or the JSON's whitespace may leave it valid,
                // but then it is the same checkpoint.
                assert_eq!(c, sample(), "byte {i}");
            }
        }
    }

    #[test]
    fn the_newest_valid_checkpoint_is_found_and_two_are_kept() {
        let dir = tempfile::tempdir().expect("tmp");
        let folder = dir.path().join("checkpoints");
        let mut c = sample();
        for k in [50u64, 100, 150] {
            c.state["kept"] = k.into();
            c.write(&folder, k).expect("write");
        }
        assert_eq!(list(&folder).iter().map(|(k, _)| *k).collect::<Vec<_>>(), [100, 150]);
        let (found, skipped) = newest(&folder);
        assert_eq!(found.expect("one").1.state["kept"], 150);
        assert!(skipped.is_empty());
        // The newest torn: the one before it is used, and the torn one is reported.
        let newest_path = folder.join("checkpoint-000150.safetensors");
        let len = fs::metadata(&newest_path).expect("meta").len();
        File::options().write(true).open(&newest_path).and_then(|f| f.set_len(len - 10)).expect("truncate");
        let (found, skipped) = newest(&folder);
        assert_eq!(found.expect("one").1.state["kept"], 100);
        assert_eq!(skipped.len(), 1);
        assert!(skipped[0].to_string().contains("checkpoint-000150"), "{}", skipped[0]);
    }
}
