//! The losses of a step: behaviour cloning over action bins (hard or Gaussian-smoothed
//! targets) and the track-prediction auxiliary loss, each masked to the samples it counts.

use burn::tensor::activation::{log_softmax, softmax};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::config::{Conditioning, ModelConfig, TrainConfig};
use crate::data::Batch;
use crate::model::{CondTensor, Logits, Trainee};

/// The tensors of a batch on `device`.
pub struct BatchTensors {
    /// G: samples an episode (see [`Batch`]).
    pub group: usize,
    /// `[E, k + G - 1, 3, H, W]`: each episode's robot frames.
    pub history: Tensor<5>,
    /// The conditioning input, one an episode.
    pub cond: CondTensor,
    /// `[B, h, D]`.
    pub actions: Tensor<3, Int>,
    /// `[B, h]`.
    pub gripper: Tensor<2, Int>,
    /// `[B, h]`.
    pub terminate: Tensor<2, Int>,
    /// `[B, h]`.
    pub step_mask: Tensor<2>,
    /// `[B, Q, 1]` the frames tau_g's query points were chosen in (0 the first, 1 the last).
    pub g_times: Tensor<3>,
    /// Track targets: points, tracks, visibility, for g and r.
    pub g: (Tensor<3>, Tensor<4>, Tensor<3>),
    /// Same for the robot video.
    pub r: (Tensor<3>, Tensor<4>, Tensor<3>),
    /// This batch's share of a larger batch's losses it is a part of: its sums of the
    /// behaviour-cloning, tau_g and tau_r weights over the whole batch's (see
    /// [`Batch::loss_weights`]); 1 for a whole batch. The losses, means over this part, are
    /// scaled by them, so the parts' losses add up to the whole's.
    pub share: [f32; 3],
}

fn floats<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

fn ints<const D: usize>(v: Vec<i64>, shape: [usize; D], device: &Device) -> Tensor<D, Int> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

impl BatchTensors {
    /// Lays `b` out as tensors (a copy of its data: [`BatchTensors::from_batch`] moves it).
    pub fn new(b: &Batch, m: &ModelConfig, conditioning: Conditioning, dims: usize, device: &Device) -> Self {
        Self::from_batch(b.clone(), m, conditioning, dims, device)
    }

    /// Lays `b` out as tensors, its arrays moved into them rather than copied.
    pub fn from_batch(b: Batch, m: &ModelConfig, conditioning: Conditioning, dims: usize, device: &Device) -> Self {
        let (n, s, h, q) = (b.size, m.image, m.chunk, m.track_points);
        let (group, e) = (b.samples_an_episode(), b.episode_count());
        let cond = match conditioning {
            Conditioning::Language => CondTensor::Words(ints(b.text, [e, m.text_tokens], device)),
            _ => CondTensor::Images(floats(b.cond_images, [e, b.cond_frames, 3, s, s], device)),
        };
        let (tg, tr) = (m.video_frames, m.history + m.chunk);
        BatchTensors {
            group,
            history: floats(b.history, [e, m.history + group - 1, 3, s, s], device),
            cond,
            actions: ints(b.actions, [n, h, dims], device),
            gripper: ints(b.gripper, [n, h], device),
            terminate: ints(b.terminate, [n, h], device),
            step_mask: floats(b.step_mask, [n, h], device),
            g_times: floats(b.g_times, [n, q, 1], device),
            g: (
                floats(b.g_points, [n, q, 2], device),
                floats(b.g_tracks, [n, q, tg, 2], device),
                floats(b.g_visible, [n, q, tg], device),
            ),
            r: (
                floats(b.r_points, [n, q, 2], device),
                floats(b.r_tracks, [n, q, tr, 2], device),
                floats(b.r_visible, [n, q, tr], device),
            ),
            share: [1.0; 3],
        }
    }

    /// As [`BatchTensors::from_batch`] for `part`, a part of a batch whose
    /// [`Batch::loss_weights`] are `whole`.
    pub fn part(part: Batch, whole: [f32; 3], m: &ModelConfig, c: Conditioning, dims: usize, device: &Device) -> Self {
        let mine = part.loss_weights();
        // A loss is its weighted sum over its weights' sum clamped at 1 (see the masked losses).
        let share = std::array::from_fn(|i| mine[i].max(1.0) / whole[i].max(1.0));
        BatchTensors { share, ..Self::from_batch(part, m, c, dims, device) }
    }
}

/// `loss` scaled by `share` (nothing done at 1, so a whole batch computes what it always did).
fn scaled(loss: Tensor<1>, share: f32) -> Tensor<1> {
    if share == 1.0 { loss } else { loss.mul_scalar(share) }
}

/// Mean cross-entropy of `logits [M, C]` against `targets [M]`, weighted by `weights [M]`
/// (a weight of 0 masks the row out).
pub fn masked_cross_entropy(logits: Tensor<2>, targets: Tensor<1, Int>, weights: Tensor<1>) -> Tensor<1> {
    let [m, _] = logits.dims();
    let picked: Tensor<1> = log_softmax(logits, 1).gather(1, targets.reshape([m, 1])).reshape([m]);
    (picked * weights.clone()).sum().neg() / weights.sum().clamp_min(1.0)
}

/// Gaussian soft targets over `bins` classes, one row per target: row i is proportional to
/// exp(-(c - targets[i])^2 / (2 sigma^2)) over the bin indices c, cut at the range's ends and
/// renormalised. `sigma` is in bins and must be positive.
pub fn gaussian_targets(targets: Tensor<1, Int>, bins: usize, sigma: f64) -> Tensor<2> {
    let [m] = targets.dims();
    let device = targets.device();
    let centres: Tensor<2> = Tensor::<1, Int>::arange(0..bins as i64, &device).float().reshape([1, bins]);
    let offset = centres.expand([m, bins]) - targets.float().reshape([m, 1]).expand([m, bins]);
    softmax(offset.powi_scalar(2).mul_scalar(-0.5 / (sigma * sigma)), 1)
}

/// Mean KL divergence from the target distributions `q [M, C]` (rows summing to 1) to
/// softmax(`logits [M, C]`), weighted by `weights [M]`: the cross-entropy less the targets'
/// own entropy, so it is 0 when the prediction matches the targets, and equal to
/// [`masked_cross_entropy`] for one-hot targets.
pub fn masked_soft_cross_entropy(logits: Tensor<2>, q: Tensor<2>, weights: Tensor<1>) -> Tensor<1> {
    let [m, _] = logits.dims();
    let gap = q.clone().clamp_min(1e-12).log() - log_softmax(logits, 1);
    let kl: Tensor<1> = (q * gap).sum_dim(1).reshape([m]);
    (kl * weights.clone()).sum() / weights.sum().clamp_min(1.0)
}

/// Mean squared distance between predicted and target tracks over the visible points, in
/// patch units (a point one patch off costs 1).
pub fn masked_track_loss(pred: Tensor<4>, target: Tensor<4>, visible: Tensor<3>, patches: f32) -> Tensor<1> {
    let [b, q, t, _] = pred.dims();
    let d2: Tensor<3> = (pred - target).mul_scalar(patches).powf_scalar(2.0).sum_dim(3).reshape([b, q, t]);
    (d2 * visible.clone()).sum() / visible.sum().clamp_min(1.0)
}

/// The behaviour-cloning loss of `logits` against the batch: action dimensions' mean
/// cross-entropy (against Gaussian soft targets `label_sigma` bins wide when that is
/// positive, as a KL divergence) plus the gripper's and terminate's, over the chunk steps
/// inside the episode.
pub fn bc_loss(logits: &Logits, b: &BatchTensors, label_sigma: f64) -> Tensor<1> {
    let [n, h, dims, bins] = logits.action.dims();
    let mask = b.step_mask.clone();
    let action_w: Tensor<1> = mask.clone().unsqueeze_dim::<3>(2).repeat_dim(2, dims).reshape([n * h * dims]);
    let step_w: Tensor<1> = mask.reshape([n * h]);
    let action_logits = logits.action.clone().reshape([n * h * dims, bins]);
    let action_targets = b.actions.clone().reshape([n * h * dims]);
    let actions = if label_sigma > 0.0 {
        masked_soft_cross_entropy(action_logits, gaussian_targets(action_targets, bins, label_sigma), action_w)
    } else {
        masked_cross_entropy(action_logits, action_targets, action_w)
    };
    let gripper = masked_cross_entropy(
        logits.gripper.clone().reshape([n * h, 2]),
        b.gripper.clone().reshape([n * h]),
        step_w.clone(),
    );
    let terminate = masked_cross_entropy(
        logits.terminate.clone().reshape([n * h, 2]),
        b.terminate.clone().reshape([n * h]),
        step_w,
    );
    actions + gripper + terminate
}

/// Losses of one forward pass.
pub struct Losses {
    /// bc + track_weight * track.
    pub total: Tensor<1>,
    /// Behaviour cloning.
    pub bc: Tensor<1>,
    /// Track prediction (absent without track heads).
    pub track: Option<Tensor<1>>,
}

/// The forward pass of training.
pub fn forward_losses(t: &Trainee, b: &BatchTensors, m: &ModelConfig, train: &TrainConfig) -> Losses {
    let cond = t.net.condition(b.cond.clone()).per_sample(b.group);
    let (z_r, oldest) = t.net.episode_histories(b.history.clone(), b.group);
    let logits = t.net.act(&cond, z_r.clone());
    let bc = scaled(bc_loss(&logits, b, train.label_sigma), b.share[0]);
    let patches = (m.image / m.patch) as f32;
    let track = match (&t.tracks, &cond.first) {
        (Some(heads), Some(first)) => {
            let pg = heads.psi_g.forward(b.g.0.clone(), Some(b.g_times.clone()), first.clone(), cond.z.clone());
            let pr = heads.psi_r.forward(b.r.0.clone(), None, oldest, z_r);
            Some(
                scaled(masked_track_loss(pg, b.g.1.clone(), b.g.2.clone(), patches), b.share[1])
                    + scaled(masked_track_loss(pr, b.r.1.clone(), b.r.2.clone(), patches), b.share[2]),
            )
        }
        _ => None,
    };
    let total = match &track {
        Some(tr) => bc.clone() + tr.clone().mul_scalar(train.track_weight),
        None => bc.clone(),
    };
    Losses { total, bc, track }
}
