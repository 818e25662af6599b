//! Inference: a checkpoint's policy on the inference backend (no autodiff, no track heads),
//! acting on one environment or on many at once.

use std::path::Path;
use std::sync::Mutex;

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use protocol::Action;

use crate::checkpoint::{Checkpoint, CheckpointMeta};
use crate::config::Conditioning;
use crate::data::{Image, encode_words, history_indices, images_to_floats, sample_indices};
use crate::error::TrainError;
use crate::model::{CondTensor, Condition, PolicyNet};
use crate::train::{inference_device, load_module, thread_pool};

/// A loaded policy.
#[derive(Debug)]
pub struct Policy {
    net: PolicyNet,
    meta: CheckpointMeta,
    device: Device,
    /// Where its tensor operations run: one thread unless [`Policy::set_threads`] says more,
    /// since a batch-1 step's products are too small to split (docs/training_speed.md) and
    /// the global pool is shared with whatever else the process runs.
    pool: rayon::ThreadPool,
}

pub use protocol::stage::Decode;

/// The encoded conditioning of one environment (a video, goal image or instruction), computed
/// once per episode, and the ViT tokens of the robot frames the environment's last step read.
/// chi encodes each frame on its own (no product mixes two frames' tokens, and
/// [`crate::model::MAX_DOT`] keeps a frame's bits independent of the frames encoded beside
/// it), so a frame already in the previous step's history is not encoded again: a rollout's
/// step encodes its one new frame instead of all k. A clone starts with no frames kept.
#[derive(Debug)]
pub struct EnvCondition {
    cond: Condition,
    frames: Mutex<Vec<KeptFrame>>,
}

impl Clone for EnvCondition {
    fn clone(&self) -> Self {
        EnvCondition::new(self.cond.clone())
    }
}

impl EnvCondition {
    fn new(cond: Condition) -> Self {
        EnvCondition { cond, frames: Mutex::new(Vec::new()) }
    }
}

/// One robot frame's tokens `[P, d]`, with the pixels they were computed from.
#[derive(Debug)]
struct KeptFrame {
    hash: u64,
    rgb: Vec<u8>,
    tokens: Tensor<2>,
}

/// Where a history frame's tokens come from.
#[derive(Clone, Copy)]
enum Slot {
    /// The environment's kept frame of this index.
    Kept(usize),
    /// The batch's new frame of this index.
    New(usize),
}

/// A history frame of one environment: its index in the frames given, its pixels' hash, and
/// where its tokens come from.
type HistoryFrame = (usize, u64, Slot);

fn pixels_hash(rgb: &[u8]) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    rgb.hash(&mut h);
    h.finish()
}

impl Policy {
    /// Loads the policy of a checkpoint onto the CPU inference backend.
    pub fn load(path: &Path) -> Result<Self, TrainError> {
        Self::load_on(path, inference_device()?)
    }

    /// Loads it onto `device`.
    pub fn load_on(path: &Path, device: Device) -> Result<Self, TrainError> {
        let ck = Checkpoint::read(path, false)?;
        let meta = ck.meta;
        let m = &meta.config.model;
        let net = PolicyNet::new(
            m,
            meta.variant.conditioning,
            meta.action_space.dims.len(),
            meta.action_space.bins as usize,
            meta.vocabulary.len(),
            &device,
        );
        let net = load_module(net, &ck.policy, path, "policy weights")?;
        Ok(Policy { net, meta, device, pool: thread_pool(1, "policy")? })
    }

    /// What it was trained as.
    pub fn meta(&self) -> &CheckpointMeta {
        &self.meta
    }

    /// Parameters of the inference network.
    pub fn num_params(&self) -> usize {
        self.net.num_params()
    }

    fn check_images(&self, images: &[Image], what: &str) -> Result<(), TrainError> {
        let s = self.meta.config.model.image;
        if images.is_empty() {
            return Err(TrainError::Data(format!("{what}: no frames")));
        }
        if let Some(bad) = images.iter().find(|i| i.width != s || i.height != s || i.rgb.len() != s * s * 3) {
            return Err(TrainError::Data(format!(
                "{what}: a frame is {}x{}; the policy reads {s}x{s} (resize with Image::resized)",
                bad.width, bad.height
            )));
        }
        Ok(())
    }

    /// Encodes one environment's conditioning: the video (Gen2Act, Vid2Robot), its last frame
    /// (RT1-GC), or the instruction (RT1); the others are ignored.
    fn condition_here(&self, video: &[Image], instruction: &str) -> Result<EnvCondition, TrainError> {
        let m = &self.meta.config.model;
        let s = m.image;
        let input = match self.meta.variant.conditioning {
            Conditioning::Video => {
                self.check_images(video, "the conditioning video")?;
                let picked: Vec<&Image> =
                    sample_indices(video.len(), m.video_frames).iter().map(|&i| &video[i]).collect();
                let mut v = Vec::new();
                images_to_floats(&picked, &mut v);
                CondTensor::Images(Tensor::from_data(TensorData::new(v, [1, m.video_frames, 3, s, s]), &self.device))
            }
            Conditioning::Goal => {
                self.check_images(video, "the conditioning video")?;
                let mut v = Vec::new();
                images_to_floats(&[&video[video.len() - 1]], &mut v);
                CondTensor::Images(Tensor::from_data(TensorData::new(v, [1, 1, 3, s, s]), &self.device))
            }
            Conditioning::Language => {
                let ids = encode_words(&self.meta.vocabulary, instruction, m.text_tokens);
                CondTensor::Words(Tensor::<2, Int>::from_data(TensorData::new(ids, [1, m.text_tokens]), &self.device))
            }
        };
        Ok(EnvCondition::new(self.net.condition(input)))
    }

    /// One action chunk (h actions) per environment: `envs[i]` is environment i's robot
    /// frames so far (the last k are used; fewer repeat the first) and its conditioning.
    pub fn act(&self, envs: &[(&[Image], &EnvCondition)]) -> Result<Vec<Vec<Action>>, TrainError> {
        self.act_decoded(envs, Decode::Mode)
    }

    /// [`Policy::act`], the action dimensions read as `decode` says (the gripper and
    /// terminate flags are always the more likely of their two values).
    fn act_decoded_here(
        &self,
        envs: &[(&[Image], &EnvCondition)],
        decode: Decode,
    ) -> Result<Vec<Vec<Action>>, TrainError> {
        if envs.is_empty() {
            return Ok(Vec::new());
        }
        let b = envs.len();
        let logits = self.forward(envs)?;
        let space = &self.meta.action_space;
        let [_, h, dims, bins] = logits.action.dims();
        let means = match decode {
            Decode::Mode => None,
            Decode::Mean => Some(
                burn::tensor::activation::softmax(logits.action.clone(), 3)
                    .into_data()
                    .convert::<f32>()
                    .try_into_vec::<f32>()
                    .map_err(|e| TrainError::Data(format!("reading the action probabilities: {e:?}")))?,
            ),
        };
        let tokens = logits.action.argmax(3).into_data();
        let gripper = logits.gripper.argmax(2).into_data();
        let terminate = logits.terminate.argmax(2).into_data();
        let as_ints = |d: TensorData| -> Result<Vec<i64>, TrainError> {
            d.convert::<i64>()
                .try_into_vec::<i64>()
                .map_err(|e| TrainError::Data(format!("reading the action tokens: {e:?}")))
        };
        let (tokens, gripper, terminate) = (as_ints(tokens)?, as_ints(gripper)?, as_ints(terminate)?);
        let mut out = Vec::with_capacity(b);
        for e in 0..b {
            let mut chunk = Vec::with_capacity(h);
            for c in 0..h {
                let row: Vec<u32> = (0..dims).map(|d| tokens[(e * h + c) * dims + d] as u32).collect();
                let mut delta = space.decode(&row).map_err(|e| TrainError::Data(format!("decoding an action: {e}")))?;
                if let Some(p) = &means {
                    for (d, (value, dim)) in delta.iter_mut().zip(&space.dims).enumerate() {
                        let probs = &p[((e * h + c) * dims + d) * bins..][..bins];
                        let bin: f64 = probs.iter().enumerate().map(|(t, &q)| f64::from(q) * (t as f64 + 0.5)).sum();
                        *value = space.value_at(dim, bin);
                    }
                }
                chunk.push(Action {
                    delta,
                    gripper_closed: gripper[e * h + c] == 1,
                    terminate: terminate[e * h + c] == 1,
                });
            }
            out.push(chunk);
        }
        Ok(out)
    }

    fn forward(&self, envs: &[(&[Image], &EnvCondition)]) -> Result<crate::model::Logits, TrainError> {
        let m = &self.meta.config.model;
        let s = m.image;
        for (frames, _) in envs {
            self.check_images(frames, "the robot history")?;
        }
        // Each environment's k frames: tokens it kept from its last step (taken out of it
        // until this call puts back what it read), or a frame to encode now (each distinct new
        // frame of the batch once). An environment that comes twice in a batch finds nothing
        // kept the second time, and encodes its frames again.
        let mut fresh: Vec<(u64, &Image)> = Vec::new();
        let mut rows: Vec<(Vec<KeptFrame>, Vec<HistoryFrame>)> = Vec::with_capacity(envs.len());
        for (frames, env) in envs {
            let kept = std::mem::take(&mut *env.frames.lock().unwrap_or_else(std::sync::PoisonError::into_inner));
            let row = history_indices(frames.len() - 1, m.history)
                .into_iter()
                .map(|i| {
                    let img = &frames[i];
                    let hash = pixels_hash(&img.rgb);
                    let slot = match kept.iter().position(|k| k.hash == hash && k.rgb == img.rgb) {
                        Some(j) => Slot::Kept(j),
                        None => Slot::New(match fresh.iter().position(|(h, f)| *h == hash && f.rgb == img.rgb) {
                            Some(j) => j,
                            None => {
                                fresh.push((hash, img));
                                fresh.len() - 1
                            }
                        }),
                    };
                    (i, hash, slot)
                })
                .collect();
            rows.push((kept, row));
        }
        let encoded: Vec<Tensor<2>> = if fresh.is_empty() {
            Vec::new()
        } else {
            let mut pixels = Vec::with_capacity(fresh.len() * 3 * s * s);
            images_to_floats(&fresh.iter().map(|(_, f)| *f).collect::<Vec<_>>(), &mut pixels);
            let x = Tensor::from_data(TensorData::new(pixels, [1, fresh.len(), 3, s, s]), &self.device);
            let tokens = self.net.encode_frames(x);
            let [_, n, p, d] = tokens.dims();
            let tokens: Tensor<3> = tokens.reshape([n, p, d]);
            (0..n).map(|j| tokens.clone().narrow(0, j, 1).reshape([p, d])).collect()
        };
        // The history's tokens; each environment then keeps the distinct frames it read: the
        // kept ones moved back, the new ones with a copy of their pixels.
        let mut history = Vec::with_capacity(envs.len() * m.history);
        for ((frames, env), (kept, row)) in envs.iter().zip(rows) {
            let mut read = vec![false; kept.len()];
            let mut next: Vec<KeptFrame> = Vec::with_capacity(m.history);
            for (i, hash, slot) in row {
                match slot {
                    Slot::Kept(j) => {
                        history.push(kept[j].tokens.clone());
                        read[j] = true;
                    }
                    Slot::New(j) => {
                        history.push(encoded[j].clone());
                        let rgb = &frames[i].rgb;
                        if !next.iter().any(|k| k.hash == hash && &k.rgb == rgb) {
                            next.push(KeptFrame { hash, rgb: rgb.clone(), tokens: encoded[j].clone() });
                        }
                    }
                }
            }
            next.extend(kept.into_iter().zip(read).filter_map(|(k, read)| read.then_some(k)));
            *env.frames.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = next;
        }
        let [p, d] = history[0].dims();
        let tokens: Tensor<4> = Tensor::stack::<3>(history, 0).reshape([envs.len(), m.history, p, d]);
        let z = Tensor::cat(envs.iter().map(|(_, c)| c.cond.z.clone()).collect(), 0);
        let z_r = self.net.resample_history(tokens);
        Ok(self.net.act(&Condition { z, first: None }, z_r))
    }

    /// The action logits `[B, h, D, bins]`, flattened (tests compare them across loads).
    fn logits_here(&self, envs: &[(&[Image], &EnvCondition)]) -> Result<Vec<f32>, TrainError> {
        if envs.is_empty() {
            return Ok(Vec::new());
        }
        let l = self.forward(envs)?;
        l.action.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| TrainError::Data(format!("{e:?}")))
    }

    /// Runs its tensor operations on `threads` threads from now on (1 when loaded).
    pub fn set_threads(&mut self, threads: usize) -> Result<(), TrainError> {
        self.pool = thread_pool(threads.max(1), "policy")?;
        Ok(())
    }

    /// Encodes one episode's conditioning (its video, or its instruction), once per episode.
    pub fn condition(&self, video: &[Image], instruction: &str) -> Result<EnvCondition, TrainError> {
        self.pool.install(|| self.condition_here(video, instruction))
    }

    /// The next action chunk of each environment, decoded as `decode` says.
    pub fn act_decoded(
        &self,
        envs: &[(&[Image], &EnvCondition)],
        decode: Decode,
    ) -> Result<Vec<Vec<Action>>, TrainError> {
        self.pool.install(|| self.act_decoded_here(envs, decode))
    }

    /// The action logits `[B, h, D, bins]`, flattened (tests compare them across loads).
    pub fn logits(&self, envs: &[(&[Image], &EnvCondition)]) -> Result<Vec<f32>, TrainError> {
        self.pool.install(|| self.logits_here(envs))
    }
}
