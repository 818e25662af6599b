//! The networks: the ViT encoder chi, the Perceiver-Resamplers Phi_g and Phi_r, the small
//! word encoder of the language baseline, the policy transformer with its action heads, and
//! the training-only track-prediction transformers psi_g and psi_r.
//!
//! Shapes (B batch, T conditioning frames, k history frames, P patches, N latents, d width,
//! h chunk, D action dimensions, Q query points):
//!
//! - chi: `[B, 3, H, W]` -> `[B, P, d]` (patch embedding, position embedding, pre-norm
//!   transformer blocks, final norm).
//! - Phi: `[B, T, P, d]` -> `[B, N, d]`: learned latents read the frames' tokens (plus a
//!   per-frame time embedding) through gated cross-attention (keys and values are the tokens
//!   and the latents themselves, as in Flamingo's resampler), then a gated feed-forward; the
//!   gates are `tanh` of learned scalars.
//! - policy: `[z_c, z_r, h readout tokens]` -> per readout token, `D x 256` action logits,
//!   gripper and terminate logits.
//! - psi: `[query embeddings, frame tokens, z]` -> per query point, its positions over the
//!   predicted frames (as offsets from the query position). psi_g's query embedding adds
//!   fixed sine features of the frame the point was queried in ([`time_features`]), zero
//!   for the first frame.

use burn::module::{Module, Param};
use burn::nn::attention::{MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::transformer::{TransformerEncoder, TransformerEncoderConfig};
use burn::nn::{Embedding, EmbeddingConfig, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::config::{Conditioning, ModelConfig};
use crate::fused;

fn normal<const D: usize>(shape: [usize; D], device: &Device) -> Param<Tensor<D>> {
    Initializer::Normal { mean: 0.0, std: 0.02 }.init(shape, device)
}

fn constant(value: f64, device: &Device) -> Param<Tensor<1>> {
    Initializer::Constant { value }.init([1], device)
}

fn blocks(width: usize, heads: usize, layers: usize, ratio: usize, device: &Device) -> TransformerEncoder {
    TransformerEncoderConfig::new(width, width * ratio, heads, layers)
        .with_dropout(0.0)
        .with_norm_first(true)
        .with_layer_norm_eps(fused::LAYER_NORM_EPS)
        .init(device)
}

/// A layer norm of `width` features, with the epsilon [`fused::layer_norm`] assumes.
fn layer_norm(width: usize, device: &Device) -> LayerNorm {
    LayerNormConfig::new(width).with_epsilon(fused::LAYER_NORM_EPS).init(device)
}

/// burn's pre-norm transformer blocks (`norm_first`, no dropout, no masks), their attention,
/// layer norms and GELU through [`fused`]: the same computation as `TransformerEncoder::forward`.
fn encode(blocks: &TransformerEncoder, mut x: Tensor<3>) -> Tensor<3> {
    for layer in &blocks.layers {
        let normed = fused::layer_norm(&layer.norm_2, x.clone());
        x = x + attend(&layer.mha, normed.clone(), normed);
        let normed = fused::layer_norm(&layer.norm_1, x.clone());
        x = x + dense(&layer.pwff.linear_outer, fused::gelu(dense(&layer.pwff.linear_inner, normed)));
    }
    x
}

/// `linear.forward(x)` with `x`'s leading dimensions folded into one `[B n, in] x [in, out]`
/// product. burn keeps a `[B, n, in]` input whose `n` fills its tiles (the ViT's 16 tokens a
/// frame) as B small products, each reading the whole weight, forward and backward.
fn dense(linear: &Linear, x: Tensor<3>) -> Tensor<3> {
    let [b, n, d] = x.dims();
    let y = linear.forward(x.reshape([b * n, d]));
    let out = y.dims()[1];
    y.reshape([b, n, out])
}

/// `MultiHeadAttention::forward`'s context (queries from `q`, keys and values from `kv`),
/// its attention through [`fused::attention`].
fn attend(mha: &MultiHeadAttention, q: Tensor<3>, kv: Tensor<3>) -> Tensor<3> {
    let (k, v) = (dense(&mha.key, kv.clone()), dense(&mha.value, kv));
    dense(&mha.output, fused::attention(dense(&mha.query, q), k, v, mha.n_heads))
}

/// The ViT frame encoder chi.
#[derive(Module, Debug)]
pub struct Vit {
    patch_embed: Linear,
    pos: Param<Tensor<2>>,
    /// The spatial-softmax keypoint token, with `model.keypoints`.
    keypoints: Option<Keypoints>,
    blocks: TransformerEncoder,
    norm: LayerNorm,
    patch: usize,
}

/// Spatial-softmax keypoints (Levine et al. 2016; robomimic's visual core): each frame cut
/// into cells of [`KEYPOINT_CELL`] pixels a side, a small per-cell network (a 1x1-convolution
/// stack over the cells, `3 c c -> 32 -> 32 -> K`, GELU between) giving K feature maps on the
/// `H/c x W/c` grid, a softmax over each map's positions, and each map's expected position in
/// [-1, 1]: `[B, 2K]` coordinates, embedded as one token. The cells do not overlap, so every
/// layer is one matrix product over all cells of all frames (burn's overlapping convolutions
/// were tried first; the two were not timed side by side).
#[derive(Module, Debug)]
pub struct Keypoints {
    layers: Vec<Linear>,
    embed: Linear,
    /// Added to the token: its place among the patch tokens, as `pos` is theirs.
    pos: Param<Tensor<2>>,
}

/// The keypoint stem's cell, pixels a side.
pub const KEYPOINT_CELL: usize = 4;

/// The keypoint stem's hidden features a cell.
pub const KEYPOINT_HIDDEN: usize = 32;

impl Keypoints {
    fn new(m: &ModelConfig, device: &Device) -> Self {
        Keypoints {
            layers: m
                .keypoint_layers()
                .into_iter()
                .map(|(_, inputs, outputs)| LinearConfig::new(inputs, outputs).init(device))
                .collect(),
            embed: LinearConfig::new(2 * m.keypoints, m.width).init(device),
            pos: normal([1, m.width], device),
        }
    }

    /// `[B, 3, H, W]` -> the keypoint token `[B, 1, d]`.
    fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        let [b, _, h, w] = x.dims();
        let (gh, gw) = (h / KEYPOINT_CELL, w / KEYPOINT_CELL);
        let last = self.layers.len() - 1;
        let maps = self.layers.iter().enumerate().fold(fused::patches(x, KEYPOINT_CELL), |x, (i, layer)| {
            let y = dense(layer, x);
            if i < last { fused::gelu(y) } else { y }
        });
        let k = maps.dims()[2];
        let maps: Tensor<4> = maps.swap_dims(1, 2).reshape([b, k, gh, gw]);
        let token = self.embed.forward(spatial_softmax(maps)) + self.pos.val();
        token.unsqueeze_dim::<3>(1)
    }
}

impl Vit {
    fn new(m: &ModelConfig, device: &Device) -> Self {
        let (p, n) = (m.patch, m.patches());
        Vit {
            patch_embed: LinearConfig::new(3 * p * p, m.width).init(device),
            pos: normal([n, m.width], device),
            keypoints: (m.keypoints > 0).then(|| Keypoints::new(m, device)),
            blocks: blocks(m.width, m.vit_heads, m.vit_layers, m.mlp_ratio, device),
            norm: layer_norm(m.width, device),
            patch: p,
        }
    }

    /// `[B, 3, H, W]` -> `[B, P, d]`, or `[B, P + 1, d]` with keypoints (their token last).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        // The keypoint stem reads the frames too; without it they are not kept past the patches.
        let keypoint = self.keypoints.as_ref().map(|kp| kp.forward(x.clone()));
        let tokens = self.embed(fused::patches(x, self.patch)) + self.pos.val().unsqueeze::<3>();
        let tokens = match keypoint {
            Some(k) => Tensor::cat(vec![tokens, k], 1),
            None => tokens,
        };
        fused::layer_norm(&self.norm, encode(&self.blocks, tokens))
    }

    /// The patch embedding, `[B, P, 3 p p]` -> `[B, P, d]`, as a sum of products over at most
    /// [`MAX_DOT`] inputs each, in a fixed order: so a frame's tokens are the same bits
    /// whatever the number of frames encoded with it (see [`MAX_DOT`]).
    fn embed(&self, x: Tensor<3>) -> Tensor<3> {
        let w = self.patch_embed.weight.val();
        let [k, d] = w.dims();
        let parts = k.div_ceil(MAX_DOT);
        let step = k.div_ceil(parts);
        let [b, n, _] = x.dims();
        let x: Tensor<2> = x.reshape([b * n, k]);
        let mut y: Option<Tensor<2>> = None;
        for start in (0..k).step_by(step) {
            let len = step.min(k - start);
            let part = x.clone().narrow(1, start, len).matmul(w.clone().narrow(0, start, len));
            y = Some(match y {
                Some(sum) => sum + part,
                None => part,
            });
        }
        let y = y.expect("a patch has pixels");
        let y = match &self.patch_embed.bias {
            Some(bias) => y + bias.val().unsqueeze::<2>(),
            None => y,
        };
        y.reshape([b, n, d])
    }
}

/// Each of `[B, K, H, W]` maps' expected position under the softmax over its H W positions:
/// `[B, 2K]`, the K x coordinates then the K y coordinates, in [-1, 1] from the left (top)
/// edge to the right (bottom) one, a position at its pixel's centre.
pub fn spatial_softmax(maps: Tensor<4>) -> Tensor<2> {
    let [b, k, h, w] = maps.dims();
    let p: Tensor<3> = softmax(maps.reshape([b * k, h * w]), 1).reshape([b * k, h, w]);
    let device = p.device();
    let centres = |n: usize| -> Tensor<2> {
        let at: Vec<f32> = (0..n).map(|i| (2 * i + 1) as f32 / n as f32 - 1.0).collect();
        Tensor::from_data(TensorData::new(at, [1, n]), &device)
    };
    // x: the column marginal against the column centres; y: the row marginal.
    let px: Tensor<2> = p.clone().sum_dim(1).reshape([b * k, w]);
    let py: Tensor<2> = p.sum_dim(2).reshape([b * k, h]);
    let x: Tensor<2> = (px * centres(w)).sum_dim(1).reshape([b, k]);
    let y: Tensor<2> = (py * centres(h)).sum_dim(1).reshape([b, k]);
    Tensor::cat(vec![x, y], 1)
}

/// The longest dot product the policy's matrix products take in one piece. The CPU backend's
/// matrix product (the `gemm` crate) sums a longer one in blocks whose length depends on the
/// product's shape (512 for one of at most 64 x 64 outputs, a length from the cache sizes
/// otherwise), and burn folds a batch into one product or not by its size, so a row's
/// result would depend on the batch it came in by the last bits, and an `argmax` between
/// two near-equal bins could flip: one episode alone and the same episode in a policy
/// server's batch would then act differently. Up to 512 it is one block whatever the rows.
/// The ViT's patch embedding is the one product of the `tiny` configuration past it (3 x 16
/// x 16 = 768 pixels a patch); the `paper` configuration's 768-wide layers are past it too,
/// inside burn's transformer blocks, where this split does not reach.
pub const MAX_DOT: usize = 512;

/// One layer of a Perceiver-Resampler.
#[derive(Module, Debug)]
pub struct ResamplerLayer {
    norm_x: LayerNorm,
    norm_l: LayerNorm,
    attn: MultiHeadAttention,
    attn_gate: Param<Tensor<1>>,
    norm_ff: LayerNorm,
    ff_in: Linear,
    ff_out: Linear,
    ff_gate: Param<Tensor<1>>,
}

impl ResamplerLayer {
    fn new(m: &ModelConfig, device: &Device) -> Self {
        let d = m.width;
        ResamplerLayer {
            norm_x: layer_norm(d, device),
            norm_l: layer_norm(d, device),
            attn: MultiHeadAttentionConfig::new(d, m.resampler_heads).with_dropout(0.0).init(device),
            // tanh(0.5) ~ 0.46: open enough that a small model learns from the first step.
            attn_gate: constant(0.5, device),
            norm_ff: layer_norm(d, device),
            ff_in: LinearConfig::new(d, d * m.mlp_ratio).init(device),
            ff_out: LinearConfig::new(d * m.mlp_ratio, d).init(device),
            ff_gate: constant(0.5, device),
        }
    }

    fn forward(&self, x: Tensor<3>, latents: Tensor<3>) -> Tensor<3> {
        let ln = fused::layer_norm(&self.norm_l, latents.clone());
        let kv = Tensor::cat(vec![fused::layer_norm(&self.norm_x, x), ln.clone()], 1);
        let a = attend(&self.attn, ln, kv);
        let latents = latents + a * self.attn_gate.val().tanh().unsqueeze::<3>();
        let f = dense(&self.ff_out, fused::gelu(dense(&self.ff_in, fused::layer_norm(&self.norm_ff, latents.clone()))));
        latents + f * self.ff_gate.val().tanh().unsqueeze::<3>()
    }
}

/// A Perceiver-Resampler: frames' tokens in, N latent tokens out.
#[derive(Module, Debug)]
pub struct Resampler {
    latents: Param<Tensor<2>>,
    time: Param<Tensor<2>>,
    layers: Vec<ResamplerLayer>,
    norm: LayerNorm,
}

impl Resampler {
    fn new(m: &ModelConfig, max_frames: usize, device: &Device) -> Self {
        Resampler {
            latents: normal([m.latents, m.width], device),
            time: normal([max_frames, m.width], device),
            layers: (0..m.resampler_layers).map(|_| ResamplerLayer::new(m, device)).collect(),
            norm: layer_norm(m.width, device),
        }
    }

    /// `[B, T, P, d]` -> `[B, N, d]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
        let [b, t, p, d] = x.dims();
        let time: Tensor<4> = self.time.val().narrow(0, 0, t).reshape([1, t, 1, d]);
        let x: Tensor<3> = (x + time).reshape([b, t * p, d]);
        let mut l = self.latents.val().unsqueeze::<3>().repeat_dim(0, b);
        for layer in &self.layers {
            l = layer.forward(x.clone(), l);
        }
        fused::layer_norm(&self.norm, l)
    }
}

/// The language baseline's encoder: word embeddings, positions, one transformer layer.
#[derive(Module, Debug)]
pub struct TextEncoder {
    embed: Embedding,
    pos: Param<Tensor<2>>,
    blocks: TransformerEncoder,
    norm: LayerNorm,
}

impl TextEncoder {
    fn new(m: &ModelConfig, vocabulary: usize, device: &Device) -> Self {
        TextEncoder {
            embed: EmbeddingConfig::new(vocabulary + 2, m.width).init(device),
            pos: normal([m.text_tokens, m.width], device),
            blocks: blocks(m.width, m.policy_heads, 1, m.mlp_ratio, device),
            norm: layer_norm(m.width, device),
        }
    }

    /// `[B, L]` word ids -> `[B, L, d]`.
    pub fn forward(&self, ids: Tensor<2, Int>) -> Tensor<3> {
        let x = self.embed.forward(ids) + self.pos.val().unsqueeze::<3>();
        fused::layer_norm(&self.norm, encode(&self.blocks, x))
    }
}

/// Logits of one forward pass.
#[derive(Debug, Clone)]
pub struct Logits {
    /// `[B, h, D, bins]`.
    pub action: Tensor<4>,
    /// `[B, h, 2]`: open, closed.
    pub gripper: Tensor<3>,
    /// `[B, h, 2]`: continue, terminate.
    pub terminate: Tensor<3>,
}

/// The policy transformer over `[z_c, z_r]` and its heads.
#[derive(Module, Debug)]
pub struct PolicyHead {
    kinds: Param<Tensor<2>>,
    readout: Param<Tensor<2>>,
    blocks: TransformerEncoder,
    norm: LayerNorm,
    action: Linear,
    gripper: Linear,
    terminate: Linear,
    dims: usize,
    bins: usize,
}

impl PolicyHead {
    fn new(m: &ModelConfig, dims: usize, bins: usize, device: &Device) -> Self {
        PolicyHead {
            kinds: normal([3, m.width], device),
            readout: normal([m.chunk, m.width], device),
            blocks: blocks(m.width, m.policy_heads, m.policy_layers, m.mlp_ratio, device),
            norm: layer_norm(m.width, device),
            action: LinearConfig::new(m.width, dims * bins).init(device),
            gripper: LinearConfig::new(m.width, 2).init(device),
            terminate: LinearConfig::new(m.width, 2).init(device),
            dims,
            bins,
        }
    }

    /// Conditioning tokens `[B, Nc, d]` and robot tokens `[B, N, d]` -> logits.
    pub fn forward(&self, z_c: Tensor<3>, z_r: Tensor<3>) -> Logits {
        let [b, _, _] = z_r.dims();
        let [h, _] = self.readout.dims();
        let k = self.kinds.val();
        let zc = z_c + k.clone().narrow(0, 0, 1).unsqueeze::<3>();
        let zr = z_r + k.clone().narrow(0, 1, 1).unsqueeze::<3>();
        let ro = (self.readout.val() + k.narrow(0, 2, 1)).unsqueeze::<3>().repeat_dim(0, b);
        let seq = Tensor::cat(vec![zc, zr, ro], 1);
        let s = seq.dims()[1];
        let out = fused::layer_norm(&self.norm, encode(&self.blocks, seq).narrow(1, s - h, h));
        Logits {
            action: dense(&self.action, out.clone()).reshape([b, h, self.dims, self.bins]),
            gripper: dense(&self.gripper, out.clone()),
            terminate: dense(&self.terminate, out),
        }
    }
}

/// Encoded conditioning of a batch: its tokens for the policy, and (for video) the first
/// frame's tokens for psi_g.
#[derive(Debug, Clone)]
pub struct Condition {
    /// `[B, Nc, d]`.
    pub z: Tensor<3>,
    /// `[B, P, d]` tokens of the first conditioning frame (video only).
    pub first: Option<Tensor<3>>,
}

impl Condition {
    /// Each of `group` consecutive samples given its episode's conditioning: `[E, ..]` ->
    /// `[E group, ..]`, episode-major.
    pub fn per_sample(self, group: usize) -> Condition {
        if group == 1 {
            return self;
        }
        let repeat = |x: Tensor<3>| {
            let [e, n, d] = x.dims();
            x.unsqueeze_dim::<4>(1).expand([e, group, n, d]).reshape([e * group, n, d])
        };
        Condition { z: repeat(self.z), first: self.first.map(repeat) }
    }
}

/// The policy pi(I_{t-k:t}, c): everything that runs at inference.
#[derive(Module, Debug)]
pub struct PolicyNet {
    chi: Vit,
    phi_g: Option<Resampler>,
    phi_r: Resampler,
    text: Option<TextEncoder>,
    head: PolicyHead,
}

/// Where the conditioning comes from.
#[derive(Debug, Clone)]
pub enum CondTensor {
    /// `[B, T, 3, H, W]` images (a video, or T = 1 for a goal image).
    Images(Tensor<5>),
    /// `[B, L]` word ids.
    Words(Tensor<2, Int>),
}

impl PolicyNet {
    /// A freshly initialised policy for `conditioning` over `dims` action dimensions of
    /// `bins` bins; `vocabulary` words for the language encoder.
    pub fn new(
        m: &ModelConfig,
        conditioning: Conditioning,
        dims: usize,
        bins: usize,
        vocabulary: usize,
        device: &Device,
    ) -> Self {
        let (phi_g, text) = match conditioning {
            Conditioning::Video => (Some(Resampler::new(m, m.video_frames, device)), None),
            Conditioning::Goal => (Some(Resampler::new(m, 1, device)), None),
            Conditioning::Language => (None, Some(TextEncoder::new(m, vocabulary, device))),
        };
        PolicyNet {
            chi: Vit::new(m, device),
            phi_g,
            phi_r: Resampler::new(m, m.history, device),
            text,
            head: PolicyHead::new(m, dims, bins, device),
        }
    }

    /// chi over every frame: `[B, T, 3, H, W]` -> `[B, T, P, d]`.
    pub fn encode_frames(&self, x: Tensor<5>) -> Tensor<4> {
        let [b, t, c, h, w] = x.dims();
        let tokens = self.chi.forward(x.reshape([b * t, c, h, w]));
        let [_, p, d] = tokens.dims();
        tokens.reshape([b, t, p, d])
    }

    /// Encodes the conditioning.
    pub fn condition(&self, c: CondTensor) -> Condition {
        match (c, &self.phi_g, &self.text) {
            (CondTensor::Images(x), Some(phi), _) => {
                let tokens = self.encode_frames(x);
                let [b, _, p, d] = tokens.dims();
                let first = tokens.clone().narrow(1, 0, 1).reshape([b, p, d]);
                Condition { z: phi.forward(tokens), first: Some(first) }
            }
            (CondTensor::Words(ids), _, Some(text)) => Condition { z: text.forward(ids), first: None },
            // The checkpoint's conditioning decides which input is built; a mismatch is a bug
            // of the caller, which `Policy` rules out.
            _ => panic!("conditioning input does not match the policy's conditioning"),
        }
    }

    /// Encodes the robot history `[B, k, 3, H, W]`: z_r, and the oldest frame's tokens.
    pub fn history(&self, x: Tensor<5>) -> (Tensor<3>, Tensor<3>) {
        self.episode_histories(x, 1)
    }

    /// Encodes episodes' robot frames `[E, k + G - 1, 3, H, W]` once each and gives each of an
    /// episode's `group` (G) consecutive samples its own k of them (sample `s` frames
    /// `s .. s + k`): z_r `[E G, N, d]`, and each sample's oldest frame's tokens `[E G, P, d]`.
    pub fn episode_histories(&self, x: Tensor<5>, group: usize) -> (Tensor<3>, Tensor<3>) {
        let tokens = self.encode_frames(x);
        let [e, frames, p, d] = tokens.dims();
        let k = frames + 1 - group;
        let tokens = if group == 1 {
            tokens
        } else {
            let windows = (0..group).map(|s| tokens.clone().narrow(1, s, k)).collect();
            Tensor::stack::<5>(windows, 1).reshape([e * group, k, p, d])
        };
        let oldest = tokens.clone().narrow(1, 0, 1).reshape([e * group, p, d]);
        (self.phi_r.forward(tokens), oldest)
    }

    /// Phi_r over robot frames' tokens `[B, k, P, d]` (from [`PolicyNet::encode_frames`]): z_r.
    pub fn resample_history(&self, tokens: Tensor<4>) -> Tensor<3> {
        self.phi_r.forward(tokens)
    }

    /// The action logits for a conditioning and a robot history.
    pub fn act(&self, cond: &Condition, z_r: Tensor<3>) -> Logits {
        self.head.forward(cond.z.clone(), z_r)
    }
}

/// Frequencies of the query-time features: `sin(pi/2 (k + 1) t)` for `k < TIME_BANDS`,
/// repeated over the width.
pub const TIME_BANDS: usize = 16;

/// `[B, Q, 1]` query times (0 the first frame, 1 the last) -> `[B, Q, width]` features
/// `sin(pi/2 (1 + i mod TIME_BANDS) t)`. Fixed, not learned, and zero at `t = 0`, so a head
/// whose queries are all on the first frame (the paper's) computes what it computed before
/// queries had times: the same parameters, drawn the same, and the same sums.
pub fn time_features(times: Tensor<3>, width: usize) -> Tensor<3> {
    let [b, q, _] = times.dims();
    let omega: Vec<f32> = (0..width).map(|i| std::f32::consts::FRAC_PI_2 * (1 + i % TIME_BANDS) as f32).collect();
    let omega: Tensor<3> = Tensor::from_data(TensorData::new(omega, [1, 1, width]), &times.device());
    (times.expand([b, q, width]) * omega.expand([b, q, width])).sin()
}

/// A track-prediction transformer psi.
#[derive(Module, Debug)]
pub struct TrackHead {
    embed: Linear,
    kinds: Param<Tensor<2>>,
    blocks: TransformerEncoder,
    norm: LayerNorm,
    out: Linear,
    frames: usize,
}

impl TrackHead {
    fn new(m: &ModelConfig, frames: usize, device: &Device) -> Self {
        TrackHead {
            embed: LinearConfig::new(2, m.width).init(device),
            kinds: normal([3, m.width], device),
            blocks: blocks(m.width, m.track_heads, m.track_layers, m.mlp_ratio, device),
            norm: layer_norm(m.width, device),
            out: LinearConfig::new(m.width, frames * 2).init(device),
            frames,
        }
    }

    /// Query points `[B, Q, 2]`, their times `[B, Q, 1]` (absent: all on the first frame),
    /// frame tokens `[B, P, d]`, latents `[B, N, d]` -> tracks `[B, Q, frames, 2]`.
    pub fn forward(&self, points: Tensor<3>, times: Option<Tensor<3>>, tokens: Tensor<3>, z: Tensor<3>) -> Tensor<4> {
        let [b, q, _] = points.dims();
        let k = self.kinds.val();
        let mut queries = dense(&self.embed, points.clone() - 0.5) + k.clone().narrow(0, 0, 1).unsqueeze::<3>();
        if let Some(t) = times {
            let width = queries.dims()[2];
            queries = queries + time_features(t, width);
        }
        let seq = Tensor::cat(
            vec![queries, tokens + k.clone().narrow(0, 1, 1).unsqueeze::<3>(), z + k.narrow(0, 2, 1).unsqueeze::<3>()],
            1,
        );
        let out = fused::layer_norm(&self.norm, encode(&self.blocks, seq).narrow(1, 0, q));
        let delta: Tensor<4> = dense(&self.out, out).reshape([b, q, self.frames, 2]);
        points.unsqueeze_dim::<4>(2) + delta
    }
}

/// psi_g and psi_r: trained with the policy, dropped at inference.
#[derive(Module, Debug)]
pub struct TrackHeads {
    /// Predicts tau_g over the sampled video frames.
    pub psi_g: TrackHead,
    /// Predicts tau_r over the history and the chunk.
    pub psi_r: TrackHead,
}

impl TrackHeads {
    /// Freshly initialised heads.
    pub fn new(m: &ModelConfig, device: &Device) -> Self {
        TrackHeads {
            psi_g: TrackHead::new(m, m.video_frames, device),
            psi_r: TrackHead::new(m, m.history + m.chunk, device),
        }
    }
}

/// What the optimizer updates: the policy and, with the track loss, the track heads.
#[derive(Module, Debug)]
pub struct Trainee {
    /// The policy.
    pub net: PolicyNet,
    /// The track heads (absent without the track loss).
    pub tracks: Option<TrackHeads>,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A map with one high peak puts its keypoint at that pixel's centre; a flat map, at
    /// the image's centre.
    #[test]
    fn a_keypoint_is_where_its_map_peaks() {
        let device = crate::train::train_device().expect("device");
        let (h, w) = (8, 16);
        let mut v = vec![0.0f32; 2 * h * w];
        v[3 * w + 12] = 40.0; // map 0: row 3, column 12
        let maps = Tensor::<4>::from_data(TensorData::new(v, [1, 2, h, w]), &device);
        let got: Vec<f32> = spatial_softmax(maps).into_data().try_to_vec::<f32>().expect("f32");
        let want = [(2.0 * 12.0 + 1.0) / 16.0 - 1.0, 0.0, (2.0 * 3.0 + 1.0) / 8.0 - 1.0, 0.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-4, "{got:?} against {want:?}");
        }
    }
}
