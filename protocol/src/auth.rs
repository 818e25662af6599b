//! Proofs a call carries: the cluster [`Token`] that clients and workers know, and the
//! [`LeaseSecret`] that only the worker holding a lease learns (in its lease reply). Both
//! print redacted and compare in constant time: a caller learns nothing from how long a
//! refusal took, and a log line never holds one.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Equality that takes the same time wherever the values differ and whatever their lengths:
/// both sides are hashed first, and BLAKE3's hashes compare in constant time.
fn same(a: &str, b: &str) -> bool {
    blake3::hash(a.as_bytes()) == blake3::hash(b.as_bytes())
}

/// A secret's `Debug` (redacted) and `PartialEq` (in constant time).
macro_rules! secret {
    ($t:ident) => {
        impl fmt::Debug for $t {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                let shown = if self.0.is_empty() { "none" } else { "<redacted>" };
                write!(f, "{}({shown})", stringify!($t))
            }
        }

        impl PartialEq for $t {
            fn eq(&self, other: &Self) -> bool {
                same(&self.0, &other.0)
            }
        }
    };
}

secret!(Token);
secret!(LeaseSecret);

/// The cluster's shared secret, as clients and workers present it.
#[derive(Clone, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Token(String);

impl Token {
    /// Wraps a token's text.
    pub fn new(text: impl Into<String>) -> Self {
        Token(text.into())
    }

    /// Whether this is `expected`, compared in constant time; an empty token is never right.
    pub fn matches(&self, expected: &Token) -> bool {
        !expected.0.is_empty() & same(&self.0, &expected.0)
    }

    /// Whether it is empty (a call made without one).
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Its length in characters (for the check that a cluster's token is long enough).
    pub fn len(&self) -> usize {
        self.0.chars().count()
    }
}

/// A lease's secret: what proves that a heartbeat, checkpoint, upload or report comes from
/// the worker the lease was granted to (the task and attempt alone are public: every worker
/// publishes them in its status). 32 lowercase hex digits.
#[derive(Clone, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct LeaseSecret(String);

impl LeaseSecret {
    /// The secret made of `hash`'s first 16 bytes.
    pub fn from_hash(hash: &blake3::Hash) -> Self {
        let mut hex = hash.to_hex().to_string();
        hex.truncate(32);
        LeaseSecret(hex)
    }

    /// Whether this is `expected`, compared in constant time; an empty secret is never right.
    pub fn matches(&self, expected: &LeaseSecret) -> bool {
        !expected.0.is_empty() & same(&self.0, &expected.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_match_only_themselves_and_never_print() {
        let right = Token::new("right-token-1234");
        assert!(Token::new("right-token-1234").matches(&right));
        assert!(!Token::new("right-token-123").matches(&right), "a prefix");
        assert!(!Token::new("right-token-12345").matches(&right), "an extension");
        assert!(!Token::default().matches(&right));
        assert!(!Token::default().matches(&Token::default()), "an empty expected token admits nobody");
        let shown = format!("{right:?} {:?}", LeaseSecret::from_hash(&blake3::hash(b"x")));
        assert!(!shown.contains("right") && shown.contains("redacted"), "{shown}");
        let s = LeaseSecret::from_hash(&blake3::hash(b"lease"));
        assert!(s.matches(&s.clone()) && !LeaseSecret::default().matches(&LeaseSecret::default()));
        assert!(!LeaseSecret::from_hash(&blake3::hash(b"other")).matches(&s));
    }
}
