//! Checkpoints: one directory holding safetensors weights per net, the optimiser state,
//! JSON metadata (versions, config, step, RNG state), and for training runs the env state
//! and the replay buffer in compact form. Written to a temporary directory and renamed
//! into place, so a crash never leaves a half-written checkpoint.

use crate::learn::config::Config;
use candle_core::Tensor;
use serde::{Deserialize, Serialize};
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

/// The metadata of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Meta {
    /// [`FORMAT`].
    pub format: u32,
    /// gats version that wrote it.
    pub gats_version: String,
    /// The run's configuration.
    pub config: Config,
    /// Number of actions of the nets.
    pub num_actions: usize,
    /// Agent steps done.
    pub step: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Model (GDM/RP/Q′) updates done.
    pub model_updates: u64,
    /// Return and length of the episode in progress.
    pub episode_return: f64,
    /// Length of the episode in progress.
    pub episode_len: u64,
    /// The trainer's RNG, exactly (hex of its MessagePack form: JSON numbers would lose
    /// the 128-bit state).
    #[serde(with = "rng_hex")]
    pub rng: rand_pcg::Pcg64,
    /// Optimiser step counts, in order.
    pub optim_steps: Vec<u64>,
    /// Wall seconds of training so far (all sittings).
    pub wall_s: f64,
    /// Fidelity figures, once `gats-train eval` has run on it.
    #[serde(default)]
    pub fidelity: Option<serde_json::Value>,
}

mod rng_hex {
    use serde::{de::Error, Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(rng: &rand_pcg::Pcg64, s: S) -> Result<S::Ok, S::Error> {
        let bytes = rmp_serde::to_vec(rng).map_err(serde::ser::Error::custom)?;
        s.serialize_str(&bytes.iter().map(|b| format!("{b:02x}")).collect::<String>())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<rand_pcg::Pcg64, D::Error> {
        let hex = String::deserialize(d)?;
        let bytes = (0..hex.len())
            .step_by(2)
            .map(|i| {
                hex.get(i..i + 2)
                    .and_then(|h| u8::from_str_radix(h, 16).ok())
            })
            .collect::<Option<Vec<u8>>>()
            .ok_or_else(|| D::Error::custom("rng is not hex"))?;
        rmp_serde::from_slice(&bytes).map_err(D::Error::custom)
    }
}

/// Contents of a checkpoint: named tensor groups (file stem → tensors), blobs, metadata.
pub struct Checkpoint {
    /// Metadata.
    pub meta: Meta,
    /// `<stem>.safetensors` contents.
    pub tensors: HashMap<String, HashMap<String, Tensor>>,
    /// Other files (env state, replay), by file name.
    pub blobs: HashMap<String, Vec<u8>>,
}

/// The checkpoint directory inside a run directory.
pub fn dir_of(run: &Path) -> PathBuf {
    run.join("ckpt")
}

impl Checkpoint {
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
    pub fn load(dir: &Path, stems: &[&str], blobs: &[&str]) -> Result<Checkpoint, CkptError> {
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
        let meta: Meta = serde_json::from_slice(&bytes)
            .map_err(|e| invalid(&p, format!("not gats metadata: {e}")))?;
        if meta.format != FORMAT {
            return Err(invalid(
                &p,
                format!(
                    "checkpoint format {} (this gats reads {FORMAT})",
                    meta.format
                ),
            ));
        }
        let mut tensors = HashMap::new();
        for stem in stems {
            let p = dir.join(format!("{stem}.safetensors"));
            if !p.exists() {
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
    for (name, var) in data.iter() {
        let t = tensors
            .get(name)
            .ok_or_else(|| invalid(&path, format!("lacks {name}")))?;
        if t.dims() != var.dims() {
            return Err(invalid(
                &path,
                format!(
                    "{name} has shape {:?}, the net wants {:?}",
                    t.dims(),
                    var.dims()
                ),
            ));
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[derive(Serialize, Deserialize)]
    struct R {
        #[serde(with = "rng_hex")]
        rng: rand_pcg::Pcg64,
    }

    #[test]
    fn rng_state_survives_json_exactly() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        for _ in 0..13 {
            rng.gen::<u64>();
        }
        let json = serde_json::to_string(&R { rng: rng.clone() }).unwrap();
        let mut back: R = serde_json::from_str(&json).unwrap();
        let a: Vec<u64> = (0..5).map(|_| rng.gen()).collect();
        let b: Vec<u64> = (0..5).map(|_| back.rng.gen()).collect();
        assert_eq!(a, b);
    }
}
