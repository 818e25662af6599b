//! End-effector actions and their per-dimension uniform binning (RT-1's tokenizer).
//!
//! An [`Action`] is a continuous end-effector delta (in the order of
//! [`ActionSpace::dims`]), a gripper command and a terminate flag. The tokenizer maps each
//! continuous dimension to one of `bins` uniform bins over explicit bounds, clipping values
//! outside them. Decoding returns the bin centre, so the round-trip error of an in-bounds
//! value is at most half a bin width: `(high - low) / (2 * bins)`.

use serde::{Deserialize, Serialize};

/// One continuous action dimension with its bounds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionDim {
    /// Name of the dimension (for example `dx`), used in recordings and reports.
    pub name: String,
    /// Lower bound, in the dimension's unit (metres or radians per control step).
    pub low: f64,
    /// Upper bound; strictly greater than `low`.
    pub high: f64,
}

/// The action space of a task suite: its continuous dimensions, in tokenizer order, and the
/// number of bins per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionSpace {
    /// Continuous dimensions, in the order the tokenizer emits them.
    pub dims: Vec<ActionDim>,
    /// Uniform bins per continuous dimension (RT-1 and the paper use 256).
    pub bins: u32,
}

/// A single end-effector action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Action {
    /// Continuous deltas in the order of [`ActionSpace::dims`].
    pub delta: Vec<f64>,
    /// `true` closes the gripper, `false` opens it.
    pub gripper_closed: bool,
    /// `true` ends the episode after this step.
    pub terminate: bool,
}

/// Errors from building an action space or tokenizing an action.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ActionError {
    /// The space has no continuous dimensions.
    #[error("the action space has no dimensions; list at least one under `dims`")]
    NoDims,
    /// A dimension's bounds are empty, reversed or not finite.
    #[error("action dimension `{name}` has bounds [{low}, {high}]; `low` must be finite and below `high`")]
    BadBounds {
        /// The dimension.
        name: String,
        /// Its lower bound.
        low: f64,
        /// Its upper bound.
        high: f64,
    },
    /// Fewer than two bins, or more than a `u16` token can hold.
    #[error("the action space asks for {0} bins; use between 2 and 65536")]
    BadBins(u32),
    /// Two dimensions share a name.
    #[error("action dimension `{0}` is listed twice")]
    DuplicateDim(String),
    /// An action or token vector of the wrong length.
    #[error("expected {expected} action values, got {got}")]
    WrongLength {
        /// The space's dimension count.
        expected: usize,
        /// What was given.
        got: usize,
    },
    /// A continuous value that is NaN or infinite.
    #[error("action dimension `{name}` is not finite ({value})")]
    NotFinite {
        /// The dimension.
        name: String,
        /// The value.
        value: f64,
    },
    /// A token at or past the bin count.
    #[error("token {token} of dimension `{name}` is out of range; bins are 0..{bins}")]
    TokenOutOfRange {
        /// The dimension.
        name: String,
        /// The token.
        token: u32,
        /// The bin count.
        bins: u32,
    },
}

impl ActionSpace {
    /// Checks the space: at least one dimension, unique names, finite increasing bounds,
    /// 2..=65536 bins.
    pub fn validate(&self) -> Result<(), ActionError> {
        if self.dims.is_empty() {
            return Err(ActionError::NoDims);
        }
        if !(2..=65536).contains(&self.bins) {
            return Err(ActionError::BadBins(self.bins));
        }
        for (i, d) in self.dims.iter().enumerate() {
            if !(d.low.is_finite() && d.high.is_finite() && d.low < d.high) {
                return Err(ActionError::BadBounds { name: d.name.clone(), low: d.low, high: d.high });
            }
            if self.dims[..i].iter().any(|o| o.name == d.name) {
                return Err(ActionError::DuplicateDim(d.name.clone()));
            }
        }
        Ok(())
    }

    /// Width of one bin of dimension `i`.
    pub fn bin_width(&self, i: usize) -> Option<f64> {
        self.dims.get(i).map(|d| (d.high - d.low) / f64::from(self.bins))
    }

    /// Dimension `d`'s value `bin` bins above its low bound: bin t's centre is at `t + 0.5`,
    /// and a fractional position between centres is, for example, a probability-weighted mean
    /// of the bins.
    pub fn value_at(&self, d: &ActionDim, bin: f64) -> f64 {
        d.low + bin * ((d.high - d.low) / f64::from(self.bins))
    }

    /// Clips each value of `delta` to its dimension's bounds.
    pub fn clip(&self, delta: &[f64]) -> Result<Vec<f64>, ActionError> {
        self.check_len(delta.len())?;
        self.dims
            .iter()
            .zip(delta)
            .map(|(d, &v)| {
                if v.is_finite() {
                    Ok(v.clamp(d.low, d.high))
                } else {
                    Err(ActionError::NotFinite { name: d.name.clone(), value: v })
                }
            })
            .collect()
    }

    /// Maps continuous values to bins, clipping out-of-range values to the end bins.
    pub fn encode(&self, delta: &[f64]) -> Result<Vec<u32>, ActionError> {
        let clipped = self.clip(delta)?;
        let top = self.bins - 1;
        Ok(self
            .dims
            .iter()
            .zip(clipped)
            .map(|(d, v)| {
                let unit = (v - d.low) / (d.high - d.low);
                // `as` saturates; the `min` puts `high` itself into the last bin.
                ((unit * f64::from(self.bins)).floor() as u32).min(top)
            })
            .collect())
    }

    /// Maps bins back to the centres of their intervals.
    pub fn decode(&self, tokens: &[u32]) -> Result<Vec<f64>, ActionError> {
        self.check_len(tokens.len())?;
        self.dims
            .iter()
            .zip(tokens)
            .map(|(d, &t)| {
                if t >= self.bins {
                    return Err(ActionError::TokenOutOfRange { name: d.name.clone(), token: t, bins: self.bins });
                }
                Ok(self.value_at(d, f64::from(t) + 0.5))
            })
            .collect()
    }

    fn check_len(&self, got: usize) -> Result<(), ActionError> {
        if got == self.dims.len() { Ok(()) } else { Err(ActionError::WrongLength { expected: self.dims.len(), got }) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn space() -> ActionSpace {
        ActionSpace {
            dims: vec![
                ActionDim { name: "dx".into(), low: -0.05, high: 0.05 },
                ActionDim { name: "dyaw".into(), low: -0.4, high: 0.4 },
            ],
            bins: 256,
        }
    }

    #[test]
    fn round_trip_error_is_at_most_half_a_bin() {
        let s = space();
        s.validate().expect("valid space");
        for i in 0..=1000 {
            let u = f64::from(i) / 1000.0;
            let v = vec![-0.05 + 0.1 * u, -0.4 + 0.8 * u];
            let back = s.decode(&s.encode(&v).expect("encode")).expect("decode");
            for (k, (a, b)) in v.iter().zip(&back).enumerate() {
                let half = s.bin_width(k).expect("dim") / 2.0;
                assert!((a - b).abs() <= half + 1e-12, "dim {k}: {a} -> {b}");
            }
        }
    }

    #[test]
    fn out_of_range_values_clip_to_end_bins() {
        let s = space();
        assert_eq!(s.encode(&[1.0, -9.0]).expect("encode"), vec![255, 0]);
        assert_eq!(s.encode(&[0.05, 0.4]).expect("encode"), vec![255, 255]);
        assert_eq!(s.encode(&[-0.05, -0.4]).expect("encode"), vec![0, 0]);
    }

    #[test]
    fn bad_input_is_named() {
        let s = space();
        assert_eq!(s.encode(&[0.0]), Err(ActionError::WrongLength { expected: 2, got: 1 }));
        assert!(matches!(s.encode(&[f64::NAN, 0.0]), Err(ActionError::NotFinite { .. })));
        assert!(matches!(s.decode(&[256, 0]), Err(ActionError::TokenOutOfRange { .. })));
        let mut bad = space();
        bad.dims[1].high = -1.0;
        assert!(matches!(bad.validate(), Err(ActionError::BadBounds { .. })));
        bad = space();
        bad.bins = 1;
        assert_eq!(bad.validate(), Err(ActionError::BadBins(1)));
    }
}
