//! A training run's checkpoint metadata: everything exact resume needs. Servers read
//! the same `meta.json` as [`crate::nets::ServedMeta`].

use super::config::Config;
use serde::{Deserialize, Serialize};

pub use crate::ckpt::FORMAT;

/// A training run's checkpoint.
pub type RunCheckpoint = crate::ckpt::Checkpoint<Meta>;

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
