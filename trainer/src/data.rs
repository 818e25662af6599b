//! Training data in memory, and the batches built from it.
//!
//! A [`Demo`] is one robot demonstration with its human video and both track sets, its
//! images already at the model's size. The caller (the worker, or the local CLI) decodes the
//! MCAP artifacts into demos; this module samples (demo, step) pairs from a co-training
//! [`Mixture`], augments them, and lays them out as flat arrays, in parallel (rayon) and
//! ahead of the optimizer. Every random choice is a function of (seed, step, sample index),
//! so a batch is the same whether it is built first, after a resume, or on another machine.

use serde::{Deserialize, Serialize};

use crate::config::{Conditioning, MixtureComponent, ModelConfig, ShiftScope, TrainConfig};
use crate::error::TrainError;
use protocol::rng::SimRng as Rng;

mod augment;
use augment::{Aug, Photometric};

/// An RGB image, rows top to bottom.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `width * height * 3` bytes.
    pub rgb: Vec<u8>,
}

impl Image {
    /// Resizes an RGB buffer to `size x size` by area averaging (box filter), the way a
    /// camera's sensor would bin pixels. Upscaling samples the nearest pixel.
    pub fn resized(width: usize, height: usize, rgb: &[u8], size: usize) -> Result<Image, TrainError> {
        if rgb.len() != width * height * 3 || width == 0 || height == 0 {
            return Err(TrainError::Data(format!("an image of {width}x{height} has {} bytes", rgb.len())));
        }
        let mut out = vec![0u8; size * size * 3];
        for oy in 0..size {
            let (y0, y1) = span(oy, size, height);
            for ox in 0..size {
                let (x0, x1) = span(ox, size, width);
                let mut acc = [0u32; 3];
                for y in y0..y1 {
                    for x in x0..x1 {
                        let i = (y * width + x) * 3;
                        for c in 0..3 {
                            acc[c] += u32::from(rgb[i + c]);
                        }
                    }
                }
                let n = ((y1 - y0) * (x1 - x0)) as u32;
                for c in 0..3 {
                    out[(oy * size + ox) * 3 + c] = ((acc[c] + n / 2) / n) as u8;
                }
            }
        }
        Ok(Image { width: size, height: size, rgb: out })
    }
}

fn span(o: usize, out: usize, input: usize) -> (usize, usize) {
    let a = o * input / out;
    let b = ((o + 1) * input).div_ceil(out).max(a + 1);
    (a, b.min(input))
}

/// Point tracks: positions normalised to [0, 1] by the image size, with visibility.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackSet {
    /// Frames.
    pub frames: usize,
    /// Points.
    pub points: usize,
    /// `frames * points` positions, row-major by frame.
    pub xy: Vec<[f32; 2]>,
    /// Same layout.
    pub visible: Vec<bool>,
    /// The frame each point was queried in, where its track passes through the query point; empty
    /// when every point was queried in the first frame (the paper's queries).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub query_frames: Vec<usize>,
}

impl TrackSet {
    fn at(&self, t: usize, n: usize) -> ([f32; 2], bool) {
        let t = t.min(self.frames.saturating_sub(1));
        let i = t * self.points + n;
        (self.xy[i], self.visible[i])
    }

    /// The frame point `n` was queried in.
    pub fn query_frame(&self, n: usize) -> usize {
        self.query_frames.get(n).copied().unwrap_or(0).min(self.frames.saturating_sub(1))
    }
}

/// One robot demonstration with its human video and tracks.
#[derive(Debug, Clone, PartialEq)]
pub struct Demo {
    /// Which mixture component it belongs to (its operator: `expert`, `teleop`).
    pub source: String,
    /// The language instruction.
    pub instruction: String,
    /// Observation frames: one before each action and one after the last.
    pub frames: Vec<Image>,
    /// Action tokens, one row per step, in the action space's dimension order.
    pub actions: Vec<Vec<u32>>,
    /// Gripper command per step.
    pub gripper: Vec<bool>,
    /// Terminate flag per step.
    pub terminate: Vec<bool>,
    /// The human video.
    pub video: Vec<Image>,
    /// Tracks on the human video, from query points of its first frame.
    pub tau_g: TrackSet,
    /// Tracks on the robot video (`frames` long).
    pub tau_r: TrackSet,
}

/// The training data: demos, the action space they are tokenized in, and the word
/// vocabulary of the language baseline.
#[derive(Debug, Clone)]
pub struct TrainSet {
    /// Demos.
    pub demos: Vec<Demo>,
    /// The action space of the tokens.
    pub action_space: protocol::ActionSpace,
    /// Words the language encoder knows (others read as unknown).
    pub vocabulary: Vec<String>,
    /// What the data is, for the checkpoint's record (a manifest id or path).
    pub identity: String,
}

/// Index 0 pads, 1 is an unknown word; the vocabulary's words follow.
pub(crate) const PAD: i64 = 0;
pub(crate) const UNK: i64 = 1;

/// The words of an instruction, lower case, punctuation dropped.
pub fn words(text: &str) -> impl Iterator<Item = String> + '_ {
    text.split(|c: char| !c.is_alphanumeric()).filter(|w| !w.is_empty()).map(str::to_lowercase)
}

/// Word ids of `text`, padded or cut to `len`.
pub fn encode_words(vocabulary: &[String], text: &str, len: usize) -> Vec<i64> {
    let mut ids: Vec<i64> =
        words(text).map(|w| vocabulary.iter().position(|v| *v == w).map_or(UNK, |i| i as i64 + 2)).take(len).collect();
    ids.resize(len, PAD);
    ids
}

/// The mixture resolved against the demos: for each component, its weight and demo indices.
#[derive(Debug, Clone)]
pub struct Mixture {
    parts: Vec<(f64, Vec<usize>)>,
}

impl Mixture {
    /// Resolves `components` (all demos uniformly when empty). An empty component, a
    /// non-positive weight or no demos at all is an error.
    pub fn new(demos: &[Demo], components: &[MixtureComponent]) -> Result<Self, TrainError> {
        if demos.is_empty() {
            return Err(TrainError::Data("the dataset has no demos; check the manifest and its stage".into()));
        }
        if components.is_empty() {
            return Ok(Mixture { parts: vec![(1.0, (0..demos.len()).collect())] });
        }
        let mut parts = Vec::new();
        for c in components {
            if !(c.weight.is_finite() && c.weight > 0.0) {
                return Err(TrainError::Data(format!(
                    "mixture component `{}` has weight {}; weights must be positive",
                    c.source, c.weight
                )));
            }
            let idx: Vec<usize> = (0..demos.len()).filter(|&i| demos[i].source == c.source).collect();
            if idx.is_empty() {
                let mut have: Vec<&str> = demos.iter().map(|d| d.source.as_str()).collect();
                have.sort_unstable();
                have.dedup();
                return Err(TrainError::Data(format!(
                    "mixture component `{}` matches no demo; the dataset's sources are {}",
                    c.source,
                    have.join(", ")
                )));
            }
            parts.push((c.weight, idx));
        }
        Ok(Mixture { parts })
    }

    fn draw(&self, rng: &mut Rng) -> usize {
        let total: f64 = self.parts.iter().map(|p| p.0).sum();
        let mut u = rng.unit() * total;
        for (w, idx) in &self.parts {
            if u < *w {
                return idx[rng.index(idx.len())];
            }
            u -= w;
        }
        let last = &self.parts[self.parts.len() - 1].1;
        last[rng.index(last.len())]
    }
}

/// A batch laid out for the model: images as `[frames, 3, H, W]` floats in [-0.5, 0.5].
///
/// Its `B` samples come in `E = B / G` episodes of `G = group` consecutive steps each (sample
/// `i` is step `i % G` of episode `i / G`). The images are stored once an episode: its
/// conditioning, and the robot frames that its samples' histories span, so that sample `s`'s
/// `k` frames of history are frames `s .. s + k` of its episode's. With `G = 1` that is
/// the plain layout of one history and one conditioning a sample.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Batch {
    /// Samples.
    pub size: usize,
    /// G: samples an episode.
    pub group: usize,
    /// `[E, k + G - 1, 3, H, W]`: each episode's robot frames, oldest first.
    pub history: Vec<f32>,
    /// Conditioning images: `[E, T, 3, H, W]` (video: T = video_frames; goal: T = 1); empty
    /// for language.
    pub cond_images: Vec<f32>,
    /// Frames an episode in `cond_images`.
    pub cond_frames: usize,
    /// `[E, text_tokens]` word ids (language conditioning only).
    pub text: Vec<i64>,
    /// `[B, h, D]` action tokens.
    pub actions: Vec<i64>,
    /// `[B, h]` gripper (1 = closed).
    pub gripper: Vec<i64>,
    /// `[B, h]` terminate.
    pub terminate: Vec<i64>,
    /// `[B, h]` 1 where the chunk step is inside the episode.
    pub step_mask: Vec<f32>,
    /// `[B, Q, 2]` query points on the generated video, each in its own frame.
    pub g_points: Vec<f32>,
    /// `[B, Q]` the frames they are in, 0 the first and 1 the last.
    pub g_times: Vec<f32>,
    /// `[B, Q, T, 2]` their tracks at the sampled video frames.
    pub g_tracks: Vec<f32>,
    /// `[B, Q, T]` visibility.
    pub g_visible: Vec<f32>,
    /// `[B, Q, 2]` query points at the oldest history frame.
    pub r_points: Vec<f32>,
    /// `[B, Q, k + h, 2]` their tracks from the oldest history frame on.
    pub r_tracks: Vec<f32>,
    /// `[B, Q, k + h]` visibility.
    pub r_visible: Vec<f32>,
}

impl Batch {
    /// G, at least 1 (a default batch has no samples and no group).
    pub fn samples_an_episode(&self) -> usize {
        self.group.max(1)
    }

    /// E: its episodes.
    pub fn episode_count(&self) -> usize {
        self.size / self.samples_an_episode()
    }

    /// Episodes `episodes` of the batch (its samples `episodes.start * G .. episodes.end * G`),
    /// as a batch of their own.
    pub fn episodes(&self, episodes: std::ops::Range<usize>) -> Batch {
        let g = self.samples_an_episode();
        let all = self.episode_count().max(1);
        // Every array holds the same number of entries an episode.
        fn take<T: Clone>(v: &[T], all: usize, episodes: &std::ops::Range<usize>) -> Vec<T> {
            let per = v.len() / all;
            v[per * episodes.start..per * episodes.end].to_vec()
        }
        let mut out = Batch { size: episodes.len() * g, group: g, cond_frames: self.cond_frames, ..Batch::default() };
        let ((floats, ids), (out_floats, out_ids)) = (self.arrays(), out.arrays_mut());
        for (from, to) in floats.into_iter().zip(out_floats) {
            *to = take(from, all, &episodes);
        }
        for (from, to) in ids.into_iter().zip(out_ids) {
            *to = take(from, all, &episodes);
        }
        out
    }

    /// Every array that holds its samples' or episodes' entries one after the other: the
    /// floats, then the ids, in one order.
    fn arrays(&self) -> ([&Vec<f32>; 10], [&Vec<i64>; 4]) {
        (
            [
                &self.history,
                &self.cond_images,
                &self.step_mask,
                &self.g_points,
                &self.g_times,
                &self.g_tracks,
                &self.g_visible,
                &self.r_points,
                &self.r_tracks,
                &self.r_visible,
            ],
            [&self.text, &self.actions, &self.gripper, &self.terminate],
        )
    }

    /// [`Batch::arrays`], to write.
    fn arrays_mut(&mut self) -> ([&mut Vec<f32>; 10], [&mut Vec<i64>; 4]) {
        (
            [
                &mut self.history,
                &mut self.cond_images,
                &mut self.step_mask,
                &mut self.g_points,
                &mut self.g_times,
                &mut self.g_tracks,
                &mut self.g_visible,
                &mut self.r_points,
                &mut self.r_tracks,
                &mut self.r_visible,
            ],
            [&mut self.text, &mut self.actions, &mut self.gripper, &mut self.terminate],
        )
    }

    /// The sums the losses are normalised by: the chunk steps inside their episodes, and the
    /// visible points of tau_g's and tau_r's targets.
    pub fn loss_weights(&self) -> [f32; 3] {
        let sum = |v: &[f32]| v.iter().sum::<f32>();
        [sum(&self.step_mask), sum(&self.g_visible), sum(&self.r_visible)]
    }

    /// The same samples laid out one an episode (`group` 1): each with its own copy of its
    /// episode's conditioning and its own `k` robot frames. What a batch of `group` G is the
    /// shorthand of; `k` is the model's `history`.
    pub fn ungrouped(&self, k: usize) -> Batch {
        let g = self.samples_an_episode();
        if g == 1 || self.size == 0 {
            return Batch { group: 1, ..self.clone() };
        }
        let episodes = self.episode_count();
        let frame = self.history.len() / (episodes * (k + g - 1));
        let (cond, text) = (self.cond_images.len() / episodes, self.text.len() / episodes);
        let mut out =
            Batch { group: 1, history: Vec::new(), cond_images: Vec::new(), text: Vec::new(), ..self.clone() };
        for e in 0..episodes {
            for s in 0..g {
                let at = (e * (k + g - 1) + s) * frame;
                out.history.extend_from_slice(&self.history[at..at + k * frame]);
                out.cond_images.extend_from_slice(&self.cond_images[e * cond..(e + 1) * cond]);
                out.text.extend_from_slice(&self.text[e * text..(e + 1) * text]);
            }
        }
        out
    }
}

/// Indices of `count` frames spread evenly over `len`, the first and the last included.
pub fn sample_indices(len: usize, count: usize) -> Vec<usize> {
    if len == 0 {
        return vec![0; count];
    }
    (0..count).map(|j| if count == 1 { len - 1 } else { (j * (len - 1) + (count - 1) / 2) / (count - 1) }).collect()
}

/// Indices of the `k` frames of history ending at `t` (the first frame repeats before the
/// episode starts).
pub fn history_indices(t: usize, k: usize) -> Vec<usize> {
    (0..k).map(|j| (t + j + 1).saturating_sub(k)).collect()
}

/// Checks that every demo fits the model: images at its size, actions in the space, tracks
/// that cover their videos.
pub fn check(set: &TrainSet, model: &ModelConfig) -> Result<(), TrainError> {
    let dims = set.action_space.dims.len();
    for (i, d) in set.demos.iter().enumerate() {
        let bad = |m: String| TrainError::Data(format!("demo {i} ({}): {m}", d.instruction));
        if d.actions.is_empty() || d.frames.len() != d.actions.len() + 1 {
            return Err(bad(format!("{} frames for {} actions", d.frames.len(), d.actions.len())));
        }
        if d.gripper.len() != d.actions.len() || d.terminate.len() != d.actions.len() {
            return Err(bad("gripper and terminate flags do not match the actions".into()));
        }
        if d.video.is_empty() {
            return Err(bad("no human video".into()));
        }
        for img in d.frames.iter().chain(&d.video) {
            if img.width != model.image || img.height != model.image || img.rgb.len() != model.image * model.image * 3 {
                return Err(bad(format!(
                    "an image is {}x{}, the model reads {}x{}",
                    img.width, img.height, model.image, model.image
                )));
            }
        }
        for a in &d.actions {
            if a.len() != dims || a.iter().any(|&t| t >= set.action_space.bins) {
                return Err(bad(format!("an action {a:?} is not {dims} tokens below {}", set.action_space.bins)));
            }
        }
        for (name, tr, frames) in [("tau_g", &d.tau_g, d.video.len()), ("tau_r", &d.tau_r, d.frames.len())] {
            if tr.frames != frames
                || tr.points == 0
                || tr.xy.len() != tr.frames * tr.points
                || tr.visible.len() != tr.xy.len()
            {
                return Err(bad(format!(
                    "{name} has {} frames x {} points for a {frames}-frame video",
                    tr.frames, tr.points
                )));
            }
        }
    }
    Ok(())
}

/// Builds the batch of `step`: `batch / episode_samples` episodes drawn from the mixture,
/// `episode_samples` consecutive steps of each (see [`TrainConfig::episode_samples`]), in
/// parallel.
pub fn build_batch(
    set: &TrainSet,
    mixture: &Mixture,
    model: &ModelConfig,
    train: &TrainConfig,
    conditioning: Conditioning,
    step: u64,
) -> Batch {
    use rayon::prelude::*;
    let g = train.episode_samples.max(1);
    let parts: Vec<Batch> = (0..train.batch / g)
        .into_par_iter()
        .map(|i| {
            let mut rng = sample_rng(train.seed, step, i as u64);
            let d = &set.demos[mixture.draw(&mut rng)];
            // The first of `g` consecutive steps, so early that only the last of them is the
            // episode's first step: every step of the episode is then in `g` of the equally
            // likely starts. Steps outside the episode are masked out.
            // With `early_share`, that share of them from the episode's first steps only
            // (no draw for it when it is 0, or past `early_until`, so the draws stay those of
            // before).
            let on = train.early_share > 0.0 && (train.early_until == 0 || step < train.early_until);
            let early = on && rng.chance(train.early_share);
            let span = if early { train.early_steps.min(d.actions.len()) } else { d.actions.len() };
            let first = rng.index(span + g - 1) as i64 - (g as i64 - 1);
            episode_samples(set, d, first, g, model, train, conditioning, &mut rng, true)
        })
        .collect();
    concat(parts)
}

/// The samples at steps `first .. first + count` of demo `d`, sharing the demo's images: the
/// conditioning once, and the robot frames from the oldest frame of the first step's history
/// to the last step's (`history + count - 1` frames, indices clamped to the episode), all
/// augmented alike. A step outside the episode is a sample whose losses are masked out. With
/// `augment` off the images are the plain observation (as at inference).
#[allow(clippy::too_many_arguments)]
fn episode_samples(
    set: &TrainSet,
    d: &Demo,
    first: i64,
    count: usize,
    m: &ModelConfig,
    train: &TrainConfig,
    conditioning: Conditioning,
    rng: &mut Rng,
    augment: bool,
) -> Batch {
    let photometric = Photometric::of(train);
    let (robot_aug, video_aug) = if augment {
        let robot = Aug::draw(rng, train.augment_shift, photometric);
        // The video's offset is drawn either way, so that the other draws stay those of before.
        let mut video = Aug::draw(rng, train.augment_shift, photometric);
        if train.shift_scope == ShiftScope::Shared {
            (video.dx, video.dy) = (robot.dx, robot.dy);
        }
        (robot, video)
    } else {
        (Aug::NONE, Aug::NONE)
    };
    let frames = m.history + count - 1;
    let mut history = Vec::with_capacity(frames * 3 * m.image * m.image);
    let last_frame = d.frames.len() as i64 - 1;
    for u in 0..frames {
        let j = (first - m.history as i64 + 1 + u as i64).clamp(0, last_frame);
        robot_aug.write(&d.frames[j as usize], &mut history);
    }
    let vid_idx = sample_indices(d.video.len(), m.video_frames);
    let (mut cond_images, mut text) = (Vec::new(), Vec::new());
    let cond_frames = match conditioning {
        Conditioning::Video => {
            for &j in &vid_idx {
                video_aug.write(&d.video[j], &mut cond_images);
            }
            m.video_frames
        }
        Conditioning::Goal => {
            video_aug.write(&d.video[d.video.len() - 1], &mut cond_images);
            1
        }
        Conditioning::Language => {
            text = encode_words(&set.vocabulary, &d.instruction, m.text_tokens);
            0
        }
    };
    let mut out = Batch { size: 0, group: count, history, cond_images, cond_frames, text, ..Batch::default() };
    let augs = Augs { robot: robot_aug, video: video_aug };
    for s in 0..count as i64 {
        targets(d, first + s, m, &augs, &vid_idx, rng, &mut out);
    }
    out
}

/// The augmentations of one episode's samples.
struct Augs {
    robot: Aug,
    video: Aug,
}

/// Appends to `out` the targets of the sample at step `t` of `d` (masked out when `t` is not
/// a step of the episode): actions, flags, and the track points it draws.
fn targets(d: &Demo, t: i64, m: &ModelConfig, augs: &Augs, vid_idx: &[usize], rng: &mut Rng, out: &mut Batch) {
    let last = d.actions.len() - 1;
    let inside = (0..=last as i64).contains(&t);
    let t = t.clamp(0, last as i64) as usize;
    let live = if inside { 1.0 } else { 0.0 };
    out.size += 1;
    for c in 0..m.chunk {
        let s = (t + c).min(last);
        out.actions.extend(d.actions[s].iter().map(|&a| i64::from(a)));
        out.gripper.push(i64::from(d.gripper[s]));
        out.terminate.push(i64::from(d.terminate[s]));
        out.step_mask.push(if t + c <= last { live } else { 0.0 });
    }
    // The track targets: a random subset of the query points (with repeats when there are few).
    let q = m.track_points;
    let pick_g: Vec<usize> = (0..q).map(|_| rng.index(d.tau_g.points)).collect();
    let pick_r: Vec<usize> = (0..q).map(|_| rng.index(d.tau_r.points)).collect();
    let last_frame = d.tau_g.frames.saturating_sub(1).max(1) as f32;
    for &n in &pick_g {
        let s = d.tau_g.query_frame(n);
        let (p, _) = d.tau_g.at(s, n);
        out.g_points.extend(augs.video.point(p, m.image));
        out.g_times.push(s as f32 / last_frame);
        for &j in vid_idx {
            let (p, v) = d.tau_g.at(j, n);
            out.g_tracks.extend(augs.video.point(p, m.image));
            out.g_visible.push(if v { live } else { 0.0 });
        }
    }
    let start = history_indices(t, m.history)[0];
    for &n in &pick_r {
        let (p, _) = d.tau_r.at(start, n);
        out.r_points.extend(augs.robot.point(p, m.image));
        for j in 0..m.history + m.chunk {
            let f = start + j;
            let (p, v) = d.tau_r.at(f, n);
            out.r_tracks.extend(augs.robot.point(p, m.image));
            out.r_visible.push(if v && f < d.tau_r.frames { live } else { 0.0 });
        }
    }
}

fn concat(parts: Vec<Batch>) -> Batch {
    let mut out = Batch::default();
    for b in parts {
        out.size += b.size;
        out.group = b.group;
        out.cond_frames = b.cond_frames;
        let ((floats, ids), (out_floats, out_ids)) = (b.arrays(), out.arrays_mut());
        for (from, to) in floats.into_iter().zip(out_floats) {
            to.extend_from_slice(from);
        }
        for (from, to) in ids.into_iter().zip(out_ids) {
            to.extend_from_slice(from);
        }
    }
    out
}

/// The generator of sample `i` of step `step`: independent of the order samples are built in.
fn sample_rng(seed: u64, step: u64, i: u64) -> Rng {
    Rng::new(seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ i.wrapping_mul(0xD1B5_4A32_D192_ED03), "train-sample")
}

/// Writes images as CHW floats in [-0.5, 0.5], as the model reads them (no augmentation).
pub fn images_to_floats(images: &[&Image], out: &mut Vec<f32>) {
    for img in images {
        Aug::NONE.write(img, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient_image(size: usize) -> Image {
        let rgb =
            (0..size * size).flat_map(|i| [(i * 7 % 256) as u8, (i * 3 % 256) as u8, (255 - i % 256) as u8]).collect();
        Image { width: size, height: size, rgb }
    }

    #[test]
    fn colour_jitter_off_draws_and_writes_what_it_always_did() {
        let p = Photometric { brightness: 0.1, contrast: 0.0, saturation: 0.0, color: 0.0 };
        let (mut a, mut b) = (Rng::new(7, "t"), Rng::new(7, "t"));
        let aug = Aug::draw(&mut a, 3, p);
        // The draws before colour jitter existed: two shifts and a gain, nothing else.
        let _ = (b.index(7), b.index(7), b.unit());
        assert_eq!(a.unit(), b.unit(), "jitter off must not consume the sample's random numbers");
        assert_eq!((aug.channel, aug.contrast, aug.saturation), ([1.0; 3], 1.0, 1.0));
        let img = gradient_image(8);
        let mut out = Vec::new();
        aug.write(&img, &mut out);
        // The formula of the brightness-only augmentation, channel-major.
        let mut expected = Vec::new();
        for c in 0..3 {
            for y in 0..8i64 {
                for x in 0..8i64 {
                    let (sx, sy) = ((x - aug.dx).clamp(0, 7), (y - aug.dy).clamp(0, 7));
                    let v = f32::from(img.rgb[((sy * 8 + sx) * 3 + c) as usize]) / 255.0;
                    expected.push((v * aug.gain).min(1.0) - 0.5);
                }
            }
        }
        assert_eq!(out, expected);
    }

    #[test]
    fn colour_jitter_changes_colours_within_range_and_keeps_grey_grey() {
        let p = Photometric { brightness: 0.3, contrast: 0.4, saturation: 0.5, color: 0.2 };
        let img = gradient_image(8);
        let grey = Image { width: 8, height: 8, rgb: (0..64).flat_map(|i| [i as u8 * 3; 3]).collect() };
        let mut changed = 0;
        for seed in 0..20 {
            let aug = Aug::draw(&mut Rng::new(seed, "t"), 0, p);
            for (name, f, share) in [("contrast", aug.contrast, 0.4), ("saturation", aug.saturation, 0.5)] {
                assert!((f - 1.0).abs() <= share + 1e-6, "{name} factor {f}");
            }
            assert!(aug.channel.iter().all(|g| (g - 1.0).abs() <= 0.2 + 1e-6), "{:?}", aug.channel);
            let (mut out, mut plain) = (Vec::new(), Vec::new());
            aug.write(&img, &mut out);
            Aug::NONE.write(&img, &mut plain);
            assert!(out.iter().all(|v| (-0.5..=0.5).contains(v)));
            if out.iter().zip(&plain).any(|(a, b)| (a - b).abs() > 0.02) {
                changed += 1;
            }
            // Without a colour cast, saturation and contrast leave a grey image grey.
            let no_cast = Aug { channel: [1.0; 3], ..aug };
            let mut g = Vec::new();
            no_cast.write(&grey, &mut g);
            for i in 0..64 {
                assert!((g[i] - g[64 + i]).abs() < 1e-5 && (g[i] - g[128 + i]).abs() < 1e-5, "pixel {i}");
            }
        }
        assert!(changed >= 18, "only {changed} of 20 draws changed the image");
    }

    /// `early_share` of the samples come from the first `early_steps` steps until
    /// `early_until`, and with the share at 0 (or past `early_until`) the batches are the bits
    /// of before.
    #[test]
    fn early_steps_draw_their_share_of_the_samples_until_early_until_and_off_changes_nothing() {
        let mut c = crate::TrainerConfig::named_or_file("tiny").expect("tiny");
        c.model.image = 16;
        c.model.patch = 8;
        let mut set = crate::synthetic::demos(1, c.model.image, 12, 3);
        let d = &mut set.demos[0];
        let dims = d.actions[0].len();
        // Each step's action says which step it is.
        d.actions = (0..d.actions.len() as u32).map(|t| vec![t; dims]).collect();
        let steps = d.actions.len();
        let mixture = Mixture::new(&set.demos, &[]).expect("mixture");
        let drawn = |train: &TrainConfig| -> Vec<i64> {
            (0..40)
                .flat_map(|step| {
                    let b = build_batch(&set, &mixture, &c.model, train, Conditioning::Video, step);
                    b.actions.chunks(dims).map(|a| a[0]).collect::<Vec<_>>()
                })
                .collect()
        };
        let plain = drawn(&c.train);
        let mut off = c.train.clone();
        off.early_steps = 3;
        assert_eq!(drawn(&off), plain, "early_steps alone draws nothing more");
        let mut all_early = off.clone();
        all_early.early_share = 1.0;
        let early = drawn(&all_early);
        assert!(early.iter().all(|&t| t < 3) && (0..3).all(|t| early.contains(&t)), "{early:?}");
        let mut half = off;
        half.early_share = 0.5;
        let mixed = drawn(&half);
        let share = mixed.iter().filter(|&&t| t < 3).count() as f64 / mixed.len() as f64;
        // Half from the first 3 steps, half from all `steps`: 0.5 + 0.5 * 3 / steps of them early.
        let want = 0.5 + 0.5 * 3.0 / steps as f64;
        assert!((share - want).abs() < 0.1, "{share} of the samples early, against {want}");
        assert!(mixed.iter().any(|&t| t >= 3), "the rest of the steps still drawn");
        // A curriculum: the first steps only until step 20, then every step as without it.
        let mut until = all_early;
        until.early_until = 20;
        let curriculum = drawn(&until);
        let per_step = c.train.batch;
        assert!(curriculum[..20 * per_step].iter().all(|&t| t < 3), "{curriculum:?}");
        assert_eq!(curriculum[20 * per_step..], plain[20 * per_step..], "past early_until the draws of before");
        assert_eq!(curriculum[..20 * per_step], early[..20 * per_step]);
    }

    #[test]
    fn video_samples_keep_first_and_last() {
        let idx = sample_indices(40, 16);
        assert_eq!((idx[0], idx[15]), (0, 39));
        assert!(idx.windows(2).all(|w| w[0] <= w[1]));
        assert_eq!(sample_indices(5, 16).len(), 16);
        assert_eq!(history_indices(2, 4), vec![0, 0, 1, 2]);
        assert_eq!(history_indices(10, 3), vec![8, 9, 10]);
    }

    #[test]
    fn resize_averages_areas() {
        let rgb: Vec<u8> = (0..4 * 4).flat_map(|i| [if i % 2 == 0 { 0 } else { 200 }, 10, 20]).collect();
        let img = Image::resized(4, 4, &rgb, 2).expect("resize");
        assert_eq!(&img.rgb[..3], &[100, 10, 20]);
    }

    #[test]
    fn a_query_in_a_later_frame_is_the_tracks_point_there_with_its_time() {
        let c = crate::TrainerConfig::named_or_file("tiny").expect("tiny");
        let mut set = crate::synthetic::demos(1, c.model.image, 6, 3);
        let at_step_2 = |set: &TrainSet| {
            episode_samples(
                set,
                &set.demos[0],
                2,
                1,
                &c.model,
                &c.train,
                Conditioning::Video,
                &mut Rng::new(1, "t"),
                false,
            )
        };
        let first = at_step_2(&set);
        assert!(first.g_times.iter().all(|&t| t == 0.0), "first-frame queries have time 0");
        // Query the one tracked point in frame 3 of the video instead.
        let d = &mut set.demos[0];
        let frames = d.tau_g.frames;
        d.tau_g.query_frames = vec![3];
        let (at3, _) = d.tau_g.at(3, 0);
        let later = at_step_2(&set);
        let q = c.model.track_points;
        assert_eq!(later.g_times, vec![3.0 / (frames - 1) as f32; q]);
        assert_eq!(&later.g_points[..2], &at3[..], "the query point is the track's position in its frame");
        // What is predicted does not change: the same track at the same sampled frames.
        assert_eq!(later.g_tracks, first.g_tracks);
        assert_ne!(first.g_points, later.g_points, "the point moves between frames 0 and 3");
    }

    #[test]
    fn a_shared_shift_moves_the_video_and_the_robot_frames_alike_and_draws_nothing_else() {
        let mut c = crate::TrainerConfig::named_or_file("tiny").expect("tiny");
        c.train.brightness = 0.0;
        let mut set = crate::synthetic::demos(1, c.model.image, 6, 3);
        // A video whose frames are the robot's: the same pixels, before augmentation.
        set.demos[0].video = set.demos[0].frames.clone();
        let frame = 3 * c.model.image * c.model.image;
        let draw = |scope: ShiftScope, seed: u64| {
            let mut train = c.train.clone();
            train.shift_scope = scope;
            let d = &set.demos[0];
            episode_samples(&set, d, 0, 1, &c.model, &train, Conditioning::Video, &mut Rng::new(seed, "t"), true)
        };
        let mut apart = 0;
        for seed in 0..8 {
            let (own, shared) = (draw(ShiftScope::Stream, seed), draw(ShiftScope::Shared, seed));
            assert_eq!(shared.cond_images[..frame], shared.history[..frame], "seed {seed}: one offset for both");
            assert_eq!(own.history, shared.history, "seed {seed}: the robot's frames are drawn as before");
            assert_eq!((own.r_tracks, own.actions), (shared.r_tracks, shared.actions), "seed {seed}");
            if own.cond_images[..frame] != own.history[..frame] {
                apart += 1;
            }
        }
        assert!(apart >= 6, "per stream, the video's offset is its own ({apart} of 8 apart)");
    }

    #[test]
    fn an_episodes_samples_are_its_consecutive_steps_sharing_its_images_and_steps_outside_are_masked() {
        let c = crate::TrainerConfig::named_or_file("tiny").expect("tiny");
        let (m, train) = (&c.model, c.train.clone());
        let set = crate::synthetic::demos(1, m.image, 6, 3);
        let d = &set.demos[0];
        let last = d.actions.len() as i64 - 1;
        let (frame, q, h, dims) = (3 * m.image * m.image, m.track_points, m.chunk, set.action_space.dims.len());
        for (first, count) in [(0, 4), (-3, 4), (last - 1, 4), (2, 1)] {
            let b =
                episode_samples(&set, d, first, count, m, &train, Conditioning::Video, &mut Rng::new(5, "t"), false);
            assert_eq!((b.size, b.group), (count, count));
            assert_eq!(b.history.len(), (m.history + count - 1) * frame, "the history's frames once");
            assert_eq!(b.cond_images.len(), m.video_frames * frame, "the video once");
            let one = b.ungrouped(m.history);
            for s in 0..count {
                let t = first + s as i64;
                let inside = (0..=last).contains(&t);
                let mask = &b.step_mask[s * h..(s + 1) * h];
                if !inside {
                    let g = &b.g_visible[s * q * m.video_frames..(s + 1) * q * m.video_frames];
                    let r = &b.r_visible[s * q * (m.history + h)..(s + 1) * q * (m.history + h)];
                    assert!(mask.iter().chain(g).chain(r).all(|&w| w == 0.0), "step {t} is outside: masked");
                    continue;
                }
                let alone =
                    episode_samples(&set, d, t, 1, m, &train, Conditioning::Video, &mut Rng::new(5, "t"), false);
                let hist = &one.history[s * m.history * frame..(s + 1) * m.history * frame];
                assert!(hist == alone.history, "first {first}, sample {s}: the history of step {t}");
                let video = &one.cond_images[s * m.video_frames * frame..(s + 1) * m.video_frames * frame];
                assert!(video == alone.cond_images, "first {first}, sample {s}: the episode's video");
                assert_eq!(b.actions[s * h * dims..][..h * dims], alone.actions[..], "first {first}, sample {s}");
                assert_eq!(mask, &alone.step_mask[..], "first {first}, sample {s}");
            }
        }
    }

    #[test]
    fn words_map_to_ids_with_unknowns_and_padding() {
        let vocab: Vec<String> = ["open", "the", "drawer"].iter().map(|s| s.to_string()).collect();
        assert_eq!(encode_words(&vocab, "Open the red drawer.", 6), vec![2, 3, UNK, 4, PAD, PAD]);
    }
}
