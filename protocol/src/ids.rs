//! Identifiers: artifact ids (BLAKE3 of the bytes), task ids, task keys.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Whether `c` may stand in a name that becomes part of a key or a file name (pipeline
/// names, upload tags, preview files, certificate names): an ASCII letter or digit, `-`, `_`.
pub fn is_name_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '-' || c == '_'
}

/// Content address of an artifact: the BLAKE3 hash of its bytes, as 64 lowercase hex digits.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct ArtifactId(String);

impl ArtifactId {
    /// The id of `bytes`.
    pub fn of(bytes: &[u8]) -> Self {
        Self::from_hash(blake3::hash(bytes))
    }

    /// The id of bytes whose BLAKE3 hash is `hash` (a file hashed as it streams by).
    pub fn from_hash(hash: blake3::Hash) -> Self {
        ArtifactId(hash.to_hex().to_string())
    }

    /// The hex digits.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for ArtifactId {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        if s.len() == 64 && s.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b)) {
            Ok(ArtifactId(s))
        } else {
            Err(format!("`{s}` is not an artifact id (64 lowercase hex digits of a BLAKE3 hash)"))
        }
    }
}

impl From<ArtifactId> for String {
    fn from(a: ArtifactId) -> String {
        a.0
    }
}

impl fmt::Display for ArtifactId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A task: one shard of one stage of one pipeline revision.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct TaskId {
    /// Pipeline name.
    pub pipeline: String,
    /// Pipeline revision (grows when a changed spec is resubmitted).
    pub revision: u32,
    /// Stage name.
    pub stage: String,
    /// Shard index within the stage.
    pub shard: u32,
}

impl fmt::Display for TaskId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}@{}/{}/{}", self.pipeline, self.revision, self.stage, self.shard)
    }
}

impl std::str::FromStr for TaskId {
    type Err = String;

    /// Parses `pipeline@revision/stage/shard`, the form `g2a status` prints.
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("task id `{s}` is not of the form pipeline@revision/stage/shard (as `g2a status` prints)");
        let (pipeline, rest) = s.split_once('@').ok_or_else(bad)?;
        let mut parts = rest.splitn(3, '/');
        let (Some(rev), Some(stage), Some(shard)) = (parts.next(), parts.next(), parts.next()) else {
            return Err(bad());
        };
        Ok(TaskId {
            pipeline: pipeline.to_string(),
            revision: rev.parse().map_err(|_| bad())?,
            stage: stage.to_string(),
            shard: shard.parse().map_err(|_| bad())?,
        })
    }
}

/// The cache identity of a task: hash of its stage spec, shard, input artifacts and the
/// executor's version. Equal keys mean equal effects.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct TaskKey(pub String);

impl TaskKey {
    /// Hashes the parts that decide a task's outputs.
    pub fn new(stage_spec_json: &str, shard: u32, shards: u32, inputs: &[ArtifactId], executor_version: &str) -> Self {
        let mut h = blake3::Hasher::new();
        for part in [stage_spec_json.as_bytes(), executor_version.as_bytes()] {
            h.update(&(part.len() as u64).to_le_bytes());
            h.update(part);
        }
        h.update(&shard.to_le_bytes());
        h.update(&shards.to_le_bytes());
        let mut sorted: Vec<&ArtifactId> = inputs.iter().collect();
        sorted.sort();
        for a in sorted {
            h.update(a.as_str().as_bytes());
        }
        TaskKey(h.finalize().to_hex().to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn artifact_ids_are_content_addresses_and_parse_strictly() {
        let a = ArtifactId::of(b"hello");
        assert_eq!(a, ArtifactId::of(b"hello"));
        assert_ne!(a, ArtifactId::of(b"hellp"));
        assert!(ArtifactId::try_from(a.to_string()).is_ok());
        assert!(ArtifactId::try_from("ABC".to_string()).is_err());
        assert!(ArtifactId::try_from("g".repeat(64)).is_err());
    }

    #[test]
    fn task_ids_round_trip_through_their_display_form() {
        let id = TaskId { pipeline: "p-1".into(), revision: 3, stage: "gen".into(), shard: 7 };
        assert_eq!(id.to_string().parse::<TaskId>(), Ok(id));
        assert!("p/1/x".parse::<TaskId>().is_err());
        assert!("p@x/s/1".parse::<TaskId>().is_err());
    }

    #[test]
    fn task_keys_change_with_every_part_and_not_with_input_order() {
        let (x, y) = (ArtifactId::of(b"x"), ArtifactId::of(b"y"));
        let k = TaskKey::new("{}", 0, 2, &[x.clone(), y.clone()], "v1");
        assert_eq!(k, TaskKey::new("{}", 0, 2, &[y.clone(), x.clone()], "v1"));
        assert_ne!(k, TaskKey::new("{\"a\":1}", 0, 2, &[x.clone(), y.clone()], "v1"));
        assert_ne!(k, TaskKey::new("{}", 1, 2, &[x.clone(), y.clone()], "v1"));
        assert_ne!(k, TaskKey::new("{}", 0, 2, std::slice::from_ref(&x), "v1"));
        assert_ne!(k, TaskKey::new("{}", 0, 2, &[x, y], "v2"));
    }
}
