//! How much memory a training needs, estimated before it starts, so that a batch that cannot
//! fit is refused with the sizes that would, instead of the kernel killing the process.
//!
//! The estimate counts what a step holds at its peak: the parameters with their gradients and
//! AdamW's two moments, the batches built ahead, and the activations that burn's autodiff keeps
//! for the backward pass. Those are counted per transformer stack from its token count, width
//! and heads (`ACT_*` floats a token and layer, set against measured peaks; see
//! docs/training_speed.md), so the figure is an estimate, not a bound: 0.8 to 1.4 times the
//! peaks measured at `tiny`'s sizes, within 5% of two measured at `paper`'s.

use crate::config::{Conditioning, ModelConfig, TrainerConfig, Variant};
use crate::error::TrainError;

/// Floats a token and layer kept for the backward pass, per unit of the width.
const ACT_WIDTH: f64 = 16.0;
/// The same, per unit of the feed-forward's hidden width.
const ACT_HIDDEN: f64 = 3.0;
/// Floats a head and layer kept per attention score (scores, softmax, its gradient's inputs).
const ACT_SCORES: f64 = 4.0;
/// What the process holds besides the training: code, the demos, the allocator's slack.
const BASE_BYTES: f64 = 160.0 * 1024.0 * 1024.0;

/// Activation floats of `layers` pre-norm transformer layers over `q` query tokens that attend
/// to `kv` tokens (`q == kv` for self-attention).
fn stack(m: &ModelConfig, q: usize, kv: usize, heads: usize, layers: usize) -> f64 {
    let d = m.width as f64;
    let per_layer = ACT_WIDTH * d * (q + kv) as f64 / 2.0
        + ACT_HIDDEN * (m.mlp_ratio as f64 * d) * q as f64
        + ACT_SCORES * (heads * q * kv) as f64;
    layers as f64 * per_layer
}

/// Parameters of `layers` transformer layers.
fn stack_params(m: &ModelConfig, layers: usize) -> f64 {
    let d = m.width as f64;
    layers as f64 * (4.0 + 2.0 * m.mlp_ratio as f64) * d * d
}

/// The estimated parameter count of a variant (the track heads included where it trains them).
pub fn parameters(m: &ModelConfig, variant: Variant) -> f64 {
    let d = m.width as f64;
    let stem: f64 = m.keypoint_layers().iter().map(|&(_, inputs, outputs)| (inputs * outputs) as f64).sum();
    let vit = stack_params(m, m.vit_layers) + 3.0 * (m.patch * m.patch) as f64 * d + stem;
    let resampler = stack_params(m, m.resampler_layers);
    let resamplers = match variant.conditioning {
        Conditioning::Language => resampler + stack_params(m, 1),
        _ => 2.0 * resampler,
    };
    let policy = stack_params(m, m.policy_layers) + d * 256.0 * 8.0;
    let tracks = if variant.track_loss { 2.0 * stack_params(m, m.track_layers) } else { 0.0 };
    vit + resamplers + policy + tracks
}

/// Activation floats of one training sample.
fn activations(m: &ModelConfig, variant: Variant, group: usize) -> f64 {
    let p = m.frame_tokens();
    let g = group as f64;
    let cond_frames = m.cond_frames(variant.conditioning);
    // The keypoint stem keeps each layer's output and its GELU's.
    let stem: f64 = m.keypoint_layers().iter().map(|&(at, _, outputs)| 2.0 * (at * outputs) as f64).sum();
    let vit = m.frames_per_sample(variant.conditioning, group) * (stack(m, p, p, m.vit_heads, m.vit_layers) + stem);
    let resample = |frames: usize| stack(m, m.latents, frames * p + m.latents, m.resampler_heads, m.resampler_layers);
    let cond = match variant.conditioning {
        Conditioning::Language => stack(m, m.text_tokens, m.text_tokens, m.policy_heads, 1),
        _ => resample(cond_frames),
    } / g;
    let s = m.latents * 2 + m.chunk;
    let policy = stack(m, s, s, m.policy_heads, m.policy_layers);
    let t = m.track_points + p + m.latents;
    let tracks = if variant.track_loss { 2.0 * stack(m, t, t, m.track_heads, m.track_layers) } else { 0.0 };
    vit + resample(m.history) + cond + policy + tracks
}

/// The estimated peak resident bytes of training `config`'s `variant`.
pub fn training_bytes(config: &TrainerConfig, variant: Variant) -> f64 {
    let (m, t) = (&config.model, &config.train);
    let image = (3 * m.image * m.image) as f64;
    let frames = m.frames_per_sample(variant.conditioning, t.episode_samples);
    // Weights, gradients and AdamW's two moments, and while the optimizer steps, the new
    // weights and moments beside some of the old (6 floats a parameter fits the `paper` peaks
    // measured on 2026-12-23 within 5%).
    let params = 6.0 * 4.0 * parameters(m, variant);
    // The batches queued ahead, the one being used, and its tensors.
    let batches = (t.prefetch + 2) as f64 * t.batch as f64 * frames * image * 4.0;
    let acts = t.batch as f64 * activations(m, variant, t.episode_samples) * 4.0;
    BASE_BYTES + params + batches + acts
}

/// The host's available memory, bytes (Linux's `MemAvailable`; `None` elsewhere).
pub fn available_bytes() -> Option<f64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kb: f64 = info
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024.0)
}

/// Refuses a training whose estimate exceeds `available` bytes, naming the largest batch (of
/// whole episodes) that fits and the other ways down.
pub fn check_fits(config: &TrainerConfig, variant: Variant, available: f64) -> Result<(), TrainError> {
    let need = training_bytes(config, variant);
    if need <= available {
        return Ok(());
    }
    let g = config.train.episode_samples;
    let fits = |batch: usize| {
        let mut c = config.clone();
        c.train.batch = batch;
        training_bytes(&c, variant) <= available
    };
    // The estimate grows with the batch: the most episodes that fit, by bisection.
    let (mut lo, mut hi) = (0, config.train.batch / g);
    while lo < hi {
        let mid = (lo + hi).div_ceil(2);
        if fits(mid * g) { lo = mid } else { hi = mid - 1 }
    }
    let largest = (lo > 0).then_some(lo * g);
    let gib = |b: f64| b / f64::from(1u32 << 30);
    Err(TrainError::Memory {
        config: config.name.clone(),
        batch: config.train.batch,
        need_gib: gib(need),
        available_gib: gib(available),
        advice: match largest {
            Some(b) => format!("train.batch={b} is the largest that fits"),
            None => "no batch of whole episodes fits".into(),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const GIB: f64 = (1u64 << 30) as f64;

    #[test]
    fn a_batch_that_cannot_fit_is_refused_naming_the_largest_that_does() {
        let paper = TrainerConfig::named_or_file("paper").expect("paper");
        let v = Variant::named("gen2act").expect("gen2act");
        let err = check_fits(&paper, v, 16.0 * GIB).expect_err("paper at batch 32 in 16 GiB");
        let TrainError::Memory { batch, ref advice, need_gib, .. } = err else { panic!("{err}") };
        assert_eq!(batch, 32);
        assert!(need_gib > 16.0, "{need_gib}");
        let largest: usize = advice
            .strip_prefix("train.batch=")
            .and_then(|a| a.split_whitespace().next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("{advice}"));
        let at = |b: usize| {
            let mut c = paper.clone();
            c.train.batch = b;
            training_bytes(&c, v)
        };
        assert!(at(largest) <= 16.0 * GIB && at(largest + 1) > 16.0 * GIB, "{largest}");
        assert!(err.to_string().contains("train.episode_samples"), "{err}");
        // Encoding each episode's images once for 4 steps fits more samples.
        let mut grouped = paper.clone();
        grouped.train.episode_samples = 4;
        grouped.train.batch = 4 * largest;
        assert!(training_bytes(&grouped, v) < at(4 * largest));
    }

    #[test]
    fn tiny_fits_in_two_gib_and_its_estimate_grows_with_the_batch() {
        let mut tiny = TrainerConfig::named_or_file("tiny").expect("tiny");
        let v = Variant::named("gen2act").expect("gen2act");
        let eight = training_bytes(&tiny, v);
        assert!(eight < 2.0 * GIB, "{eight}");
        check_fits(&tiny, v, 2.0 * GIB).expect("tiny fits");
        tiny.train.batch = 16;
        assert!(training_bytes(&tiny, v) > eight);
        // RT1 encodes no video.
        assert!(training_bytes(&tiny, Variant::named("rt1").expect("rt1")) < training_bytes(&tiny, v));
    }
}
