//! Checkpoints: one file holding what was trained (configuration, variant, action space,
//! vocabulary, data identity, loss history) and the burnpack records of the policy, the track
//! heads and the optimizer. Written to a temporary name, synced and renamed, so a file with
//! the final name is always whole.
//!
//! Layout: `G2ACKPT\0`, format version (u32 LE), then four length-prefixed (u64 LE) parts:
//! metadata JSON, policy record, track-head record (empty without the track loss), optimizer
//! record. Inference reads the first two and skips the rest.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::{MixtureComponent, TrainerConfig, Variant};
use crate::error::TrainError;

const MAGIC: &[u8; 8] = b"G2ACKPT\0";
/// Checkpoint format version.
pub const CHECKPOINT_VERSION: u32 = 1;

/// One point of the loss curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossPoint {
    /// Step.
    pub step: u64,
    /// Behaviour-cloning loss.
    pub bc: f32,
    /// Track loss (0 without it).
    pub track: f32,
    /// Learning rate of the step.
    pub lr: f64,
    /// The L2 norm of all the step's gradients together, before any clipping (absent in
    /// checkpoints made before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_norm: Option<f32>,
}

/// What a checkpoint holds besides the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Checkpoint format version.
    pub format_version: u32,
    /// Version of the trainer that wrote it.
    pub trainer_version: String,
    /// The configuration.
    pub config: TrainerConfig,
    /// Hash of its model sizes.
    pub model_hash: String,
    /// The variant's name (`gen2act`, `rt1`, ...).
    pub variant_name: String,
    /// The variant.
    pub variant: Variant,
    /// The co-training mixture (empty: all demos uniformly).
    pub mixture: Vec<MixtureComponent>,
    /// Steps done.
    pub step: u64,
    /// Steps planned.
    pub steps: u64,
    /// The action space the heads predict.
    pub action_space: protocol::ActionSpace,
    /// The language encoder's words.
    pub vocabulary: Vec<String>,
    /// The training data's identity.
    pub data: String,
    /// A loss point per step so far.
    pub history: Vec<LossPoint>,
}

/// A checkpoint read from disk.
#[derive(Debug)]
pub struct Checkpoint {
    /// Its metadata.
    pub meta: CheckpointMeta,
    /// Policy record (burnpack bytes).
    pub policy: Vec<u8>,
    /// Track-head record (empty without the track loss).
    pub tracks: Vec<u8>,
    /// Optimizer record (empty when not read).
    pub optimizer: Vec<u8>,
}

impl Checkpoint {
    /// Writes it to `path` atomically.
    pub fn write(&self, path: &Path) -> Result<(), TrainError> {
        let io = |what: &str| {
            let what = what.to_string();
            let path = path.to_path_buf();
            move |cause| TrainError::Io { what: what.clone(), path: path.clone(), cause }
        };
        let meta = serde_json::to_vec(&self.meta)
            .map_err(|e| TrainError::Checkpoint { path: path.into(), message: e.to_string() })?;
        let tmp = path.with_extension("partial");
        let mut f = std::fs::File::create(&tmp).map_err(io("creating checkpoint"))?;
        let mut buf =
            Vec::with_capacity(32 + meta.len() + self.policy.len() + self.tracks.len() + self.optimizer.len());
        buf.extend_from_slice(MAGIC);
        buf.extend_from_slice(&CHECKPOINT_VERSION.to_le_bytes());
        for part in [&meta[..], &self.policy, &self.tracks, &self.optimizer] {
            buf.extend_from_slice(&(part.len() as u64).to_le_bytes());
            buf.extend_from_slice(part);
        }
        f.write_all(&buf).map_err(io("writing checkpoint"))?;
        f.sync_all().map_err(io("syncing checkpoint"))?;
        drop(f);
        std::fs::rename(&tmp, path).map_err(io("renaming checkpoint"))?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
            && let Ok(d) = std::fs::File::open(dir)
        {
            let _ = d.sync_all();
        }
        Ok(())
    }

    /// Reads a checkpoint; with `with_training_state` off, the track heads and the optimizer
    /// are skipped (inference).
    pub fn read(path: &Path, with_training_state: bool) -> Result<Self, TrainError> {
        let bytes = std::fs::read(path).map_err(|cause| TrainError::Io {
            what: "reading checkpoint".into(),
            path: path.into(),
            cause,
        })?;
        let bad = |message: String| TrainError::Checkpoint { path: PathBuf::from(path), message };
        if bytes.len() < 12 || &bytes[..8] != MAGIC {
            return Err(bad("not a gen2act checkpoint (no G2ACKPT header)".into()));
        }
        let version = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
        if version != CHECKPOINT_VERSION {
            return Err(bad(format!(
                "checkpoint format {version} is not {CHECKPOINT_VERSION}; retrain it with this version of g2a"
            )));
        }
        let mut at = 12usize;
        let mut parts: Vec<Vec<u8>> = Vec::with_capacity(4);
        for (i, name) in ["metadata", "policy", "track heads", "optimizer"].iter().enumerate() {
            let len_bytes = bytes.get(at..at + 8).ok_or_else(|| bad(format!("cut short before its {name}")))?;
            let len = u64::from_le_bytes(len_bytes.try_into().unwrap_or([0; 8])) as usize;
            at += 8;
            let part = bytes.get(at..at.saturating_add(len)).ok_or_else(|| bad(format!("cut short in its {name}")))?;
            at += len;
            parts.push(if i < 2 || with_training_state { part.to_vec() } else { Vec::new() });
        }
        let optimizer = parts.pop().unwrap_or_default();
        let tracks = parts.pop().unwrap_or_default();
        let policy = parts.pop().unwrap_or_default();
        let meta_bytes = parts.pop().unwrap_or_default();
        let meta: CheckpointMeta =
            serde_json::from_slice(&meta_bytes).map_err(|e| bad(format!("its metadata does not parse: {e}")))?;
        if meta.format_version != CHECKPOINT_VERSION {
            return Err(bad(format!("metadata format {} is not {CHECKPOINT_VERSION}", meta.format_version)));
        }
        if meta.model_hash != meta.config.model_hash() {
            return Err(bad("its model hash does not match its own configuration; the file is damaged".into()));
        }
        Ok(Checkpoint { meta, policy, tracks, optimizer })
    }

    /// Checks that this checkpoint can continue a run of `config` and `variant_name`.
    pub fn check_resumable(&self, path: &Path, config: &TrainerConfig, variant_name: &str) -> Result<(), TrainError> {
        let bad = |message: String| TrainError::Checkpoint { path: PathBuf::from(path), message };
        if self.meta.model_hash != config.model_hash() || self.meta.config.name != config.name {
            return Err(bad(format!(
                "it was trained with configuration `{}` (model {}), not `{}` (model {}); resume with the same configuration",
                self.meta.config.name,
                self.meta.model_hash,
                config.name,
                config.model_hash()
            )));
        }
        if self.meta.config.train != config.train {
            return Err(bad(format!(
                "its training settings differ from configuration `{}`'s; resume with the same settings",
                config.name
            )));
        }
        if self.meta.variant_name != variant_name {
            return Err(bad(format!("it is a `{}` policy, not `{variant_name}`", self.meta.variant_name)));
        }
        if self.optimizer.is_empty() {
            return Err(bad("it holds no optimizer state".into()));
        }
        Ok(())
    }
}
