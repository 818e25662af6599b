//! The coordinator's side of the calls' proofs ([`protocol::auth`]): the lease key that
//! every lease's secret is derived from, and what each call must show.
//!
//! A lease's secret is a keyed BLAKE3 hash of (worker, task, attempt) under a key only the
//! coordinator knows, so checking one needs no lookup and no lock, and a restarted
//! coordinator (which keeps its key in its store) still knows its workers' leases. The
//! attempt is part of it: a fenced attempt's secret proves nothing about the next one.

use protocol::{LeaseSecret, TaskId};

/// The key lease secrets are derived from. Printed redacted.
#[derive(Clone)]
pub struct LeaseKey([u8; 32]);

impl std::fmt::Debug for LeaseKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("LeaseKey(<redacted>)")
    }
}

impl LeaseKey {
    /// A key of these bytes.
    pub fn from_bytes(bytes: [u8; 32]) -> Self {
        LeaseKey(bytes)
    }

    /// A fresh key from the operating system's random source.
    pub fn random() -> Result<Self, String> {
        let mut bytes = [0u8; 32];
        getrandom::fill(&mut bytes).map_err(|e| format!("the system's random source failed: {e}"))?;
        Ok(LeaseKey(bytes))
    }

    /// Its bytes, to keep in the store.
    pub fn bytes(&self) -> &[u8; 32] {
        &self.0
    }

    /// The secret of `worker`'s lease on `attempt` of `task`.
    pub fn secret(&self, worker: &str, task: &TaskId, attempt: u32) -> LeaseSecret {
        let mut h = blake3::Hasher::new_keyed(&self.0);
        // Each part with its length: no two different triples hash the same bytes.
        for part in [worker.as_bytes(), task.to_string().as_bytes()] {
            h.update(&(part.len() as u64).to_le_bytes());
            h.update(part);
        }
        h.update(&attempt.to_le_bytes());
        LeaseSecret::from_hash(&h.finalize())
    }

    /// Whether `given` is the secret of that lease (compared in constant time).
    pub fn verify(&self, worker: &str, task: &TaskId, attempt: u32, given: &LeaseSecret) -> bool {
        given.matches(&self.secret(worker, task, attempt))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_secret_belongs_to_one_worker_task_and_attempt_under_one_key() {
        let key = LeaseKey::from_bytes([7; 32]);
        let task = TaskId { pipeline: "p".into(), revision: 1, stage: "s".into(), shard: 0 };
        let s = key.secret("w1", &task, 2);
        assert!(key.verify("w1", &task, 2, &s));
        assert!(!key.verify("w2", &task, 2, &s), "another worker");
        assert!(!key.verify("w1", &task, 3, &s), "the next attempt");
        assert!(!key.verify("w1", &TaskId { shard: 1, ..task.clone() }, 2, &s), "another task");
        assert!(!LeaseKey::from_bytes([8; 32]).verify("w1", &task, 2, &s), "another coordinator's key");
        assert!(!key.verify("w1", &task, 2, &LeaseSecret::default()));
        assert_ne!(LeaseKey::random().expect("random").bytes(), LeaseKey::random().expect("random").bytes());
    }
}
