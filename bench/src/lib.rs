//! The benchmarks behind `g2a bench`: the simulator's figures ([`sim`]: physics, rendering,
//! recorded episodes, generated videos, tracks, the demonstrators' success), training and
//! inference against the host's sgemm measured in the same run ([`train`], [`sgemm`]), and
//! the follow benchmark ([`follow`]). They live here, not in the libraries they time, so that
//! production code carries none of them; every figure they print is a measurement of the
//! libraries' public API.

pub mod follow;
pub mod sgemm;
pub mod sim;
pub mod train;
