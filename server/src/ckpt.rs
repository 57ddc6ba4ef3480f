//! Checkpoints: one directory holding safetensors weights per net, the optimiser state,
//! JSON metadata (versions, config, step, RNG state), and for training runs the env state
//! and the replay buffer in compact form. Written to a temporary directory and renamed
//! into place, so a crash never leaves a half-written checkpoint.
//!
//! The metadata's type is the reader's: a training run reads everything resume needs
//! (`learn::Meta`), a server only what serving needs (`nets::ServedMeta`), from the same
//! `meta.json`. Every kind has the field `format` ([`FORMAT`]).

use candle_core::Tensor;
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Format version of the checkpoint directory.
pub const FORMAT: u32 = 1;

/// Why a checkpoint cannot be read or written.
#[derive(Debug, thiserror::Error)]
pub enum CkptError {
    /// File system.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// Missing, truncated or inconsistent content.
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CkptError + '_ {
    move |source| CkptError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn invalid(path: &Path, message: impl Into<String>) -> CkptError {
    CkptError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Contents of a checkpoint: named tensor groups (file stem → tensors), blobs, metadata.
pub struct Checkpoint<M> {
    /// Metadata.
    pub meta: M,
    /// `<stem>.safetensors` contents.
    pub tensors: HashMap<String, HashMap<String, Tensor>>,
    /// Other files (env state, replay), by file name.
    pub blobs: HashMap<String, Vec<u8>>,
}

/// The checkpoint directory inside a run directory.
pub fn dir_of(run: &Path) -> PathBuf {
    run.join("ckpt")
}

impl<M: Serialize + DeserializeOwned> Checkpoint<M> {
    /// Writes atomically to `<run>/ckpt`.
    pub fn save(&self, run: &Path) -> Result<(), CkptError> {
        std::fs::create_dir_all(run).map_err(io(run))?;
        let tmp = run.join(format!("ckpt.tmp-{}", std::process::id()));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        for (stem, tensors) in &self.tensors {
            let p = tmp.join(format!("{stem}.safetensors"));
            candle_core::safetensors::save(tensors, &p).map_err(|e| invalid(&p, e.to_string()))?;
        }
        for (name, bytes) in &self.blobs {
            let p = tmp.join(name);
            std::fs::write(&p, bytes).map_err(io(&p))?;
        }
        let p = tmp.join("meta.json");
        let json = serde_json::to_vec_pretty(&self.meta).map_err(|e| invalid(&p, e.to_string()))?;
        std::fs::write(&p, json).map_err(io(&p))?;
        let dst = dir_of(run);
        let old = run.join("ckpt.old");
        if dst.exists() {
            if old.exists() {
                std::fs::remove_dir_all(&old).map_err(io(&old))?;
            }
            std::fs::rename(&dst, &old).map_err(io(&dst))?;
        }
        std::fs::rename(&tmp, &dst).map_err(io(&tmp))?;
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        }
        Ok(())
    }

    /// Reads `dir` (a checkpoint directory, or a run directory holding `ckpt/`). With
    /// `blobs`, also the named blob files (a missing one is an error).
    pub fn load(dir: &Path, stems: &[&str], blobs: &[&str]) -> Result<Checkpoint<M>, CkptError> {
        Self::load_with(dir, stems, &[], blobs)
    }

    /// [`Checkpoint::load`], and the tensor files of `optional` that are there.
    pub fn load_with(
        dir: &Path,
        stems: &[&str],
        optional: &[&str],
        blobs: &[&str],
    ) -> Result<Checkpoint<M>, CkptError> {
        let mut dir = dir.to_path_buf();
        if !dir.join("meta.json").exists() {
            for candidate in [dir_of(&dir), dir.join("ckpt.old")] {
                if candidate.join("meta.json").exists() {
                    dir = candidate;
                    break;
                }
            }
        }
        let p = dir.join("meta.json");
        let bytes = std::fs::read(&p).map_err(io(&p))?;
        let json: serde_json::Value =
            serde_json::from_slice(&bytes).map_err(|e| invalid(&p, format!("not JSON: {e}")))?;
        match json.get("format").and_then(serde_json::Value::as_u64) {
            Some(f) if f == u64::from(FORMAT) => {}
            Some(f) => {
                return Err(invalid(
                    &p,
                    format!("checkpoint format {f} (this gats reads {FORMAT})"),
                ))
            }
            None => return Err(invalid(&p, "not gats metadata: no format")),
        }
        let meta: M = serde_json::from_value(json)
            .map_err(|e| invalid(&p, format!("not gats metadata: {e}")))?;
        let mut tensors = HashMap::new();
        for (i, stem) in stems.iter().chain(optional).enumerate() {
            let p = dir.join(format!("{stem}.safetensors"));
            if !p.exists() {
                if i >= stems.len() {
                    continue;
                }
                return Err(invalid(&p, "missing"));
            }
            let t = candle_core::safetensors::load(&p, &candle_core::Device::Cpu)
                .map_err(|e| invalid(&p, format!("unreadable or truncated: {e}")))?;
            tensors.insert(stem.to_string(), t);
        }
        let mut out = HashMap::new();
        for name in blobs {
            let p = dir.join(name);
            out.insert(name.to_string(), std::fs::read(&p).map_err(io(&p))?);
        }
        Ok(Checkpoint {
            meta,
            tensors,
            blobs: out,
        })
    }
}

/// Whether `tensors` holds every variable of `vars` at its shape (what [`load_into`]
/// needs).
pub fn fits(vars: &candle_nn::VarMap, tensors: &HashMap<String, Tensor>) -> bool {
    vars.data()
        .lock()
        .is_ok_and(|data| mismatch(&data, tensors).is_none())
}

/// The first variable of `vars` that `tensors` lacks or holds at another shape, said.
fn mismatch(
    vars: &HashMap<String, candle_core::Var>,
    tensors: &HashMap<String, Tensor>,
) -> Option<String> {
    vars.iter().find_map(|(name, var)| match tensors.get(name) {
        None => Some(format!("lacks {name}")),
        Some(t) if t.dims() != var.dims() => Some(format!(
            "{name} has shape {:?}, the net wants {:?}",
            t.dims(),
            var.dims()
        )),
        Some(_) => None,
    })
}

/// Copies named tensors into a var map's variables, checking names and shapes.
pub fn load_into(
    vars: &candle_nn::VarMap,
    tensors: &HashMap<String, Tensor>,
    what: &str,
) -> Result<(), CkptError> {
    let path = PathBuf::from(format!("{what}.safetensors"));
    let data = vars
        .data()
        .lock()
        .map_err(|_| invalid(&path, "var map poisoned"))?;
    if let Some(why) = mismatch(&data, tensors) {
        return Err(invalid(&path, why));
    }
    for (name, var) in data.iter() {
        let t = &tensors[name];
        // Exports store f16: widened (or narrowed) to the net's own dtype.
        var.set(
            &t.to_dtype(var.dtype())
                .and_then(|t| t.to_device(var.device()))
                .map_err(|e| invalid(&path, e.to_string()))?,
        )
        .map_err(|e| invalid(&path, e.to_string()))?;
    }
    if tensors.len() != data.len() {
        return Err(invalid(
            &path,
            format!("has {} tensors, the net {}", tensors.len(), data.len()),
        ));
    }
    Ok(())
}

/// A var map's variables as named tensors.
pub fn tensors_of(vars: &candle_nn::VarMap) -> HashMap<String, Tensor> {
    let data = vars.data().lock().unwrap_or_else(|p| p.into_inner());
    data.iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect()
}
