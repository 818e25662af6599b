//! Sizes and training settings as data: the named configurations (`tiny`, `paper`) are TOML
//! files compiled into the binary, and any other file of the same shape can be loaded.

use serde::{Deserialize, Serialize};

use crate::error::TrainError;

/// Model sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Images are resized to `image x image`.
    pub image: usize,
    /// ViT patch size; divides `image`.
    pub patch: usize,
    /// Token width everywhere.
    pub width: usize,
    /// ViT transformer layers.
    pub vit_layers: usize,
    /// ViT attention heads.
    pub vit_heads: usize,
    /// Feed-forward width as a multiple of `width`.
    pub mlp_ratio: usize,
    /// N: latent tokens out of each Perceiver-Resampler.
    pub latents: usize,
    /// Resampler layers (the paper uses 2).
    pub resampler_layers: usize,
    /// Resampler cross-attention heads.
    pub resampler_heads: usize,
    /// Policy transformer layers.
    pub policy_layers: usize,
    /// Policy transformer heads.
    pub policy_heads: usize,
    /// Track-prediction transformer layers (the paper: 6).
    pub track_layers: usize,
    /// Track-prediction transformer heads (the paper: 8).
    pub track_heads: usize,
    /// k: robot frames of history.
    pub history: usize,
    /// Frames sampled from the generated video, first and last included.
    pub video_frames: usize,
    /// h: actions predicted per step (an action chunk).
    pub chunk: usize,
    /// Query points per sample in the track loss.
    pub track_points: usize,
    /// Words of the instruction the language baseline reads.
    pub text_tokens: usize,
    /// K: spatial-softmax keypoints a frame (robomimic's visual encoder). A small network over
    /// each frame's 4x4-pixel cells ends in K feature maps; each map's softmax over its positions
    /// gives one expected image position, and the K positions, as one token, join the ViT's
    /// patch tokens before its transformer blocks. A patch token carries where in its patch
    /// the pixels are only through its linear embedding; a keypoint is a coordinate. 0 (the
    /// default) is off and is left out of the serialized configuration, so configurations
    /// made before it keep their digests.
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub keypoints: usize,
}

fn is_zero_u64(v: &u64) -> bool {
    *v == 0
}

fn is_zero_usize(v: &usize) -> bool {
    *v == 0
}

/// Optimisation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimizer steps.
    pub steps: u64,
    /// Samples per step.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warmup steps before the cosine decay.
    pub warmup: u64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Gradient clipping: the gradient is scaled to at most this L2 norm, each parameter
    /// tensor's on its own or all of them together as one vector (`clip_scope`); 0 clips
    /// nothing.
    pub clip_norm: f64,
    /// What `clip_norm` bounds: `tensor` (the default: each parameter tensor's gradient, burn's
    /// `GradientClipping::Norm`) or `global` (the norm of all gradients together, PyTorch's
    /// `clip_grad_norm_`, which keeps the update's direction). Left out of the serialized
    /// configuration at its default, so configurations made before it keep their digests.
    #[serde(default, skip_serializing_if = "ClipScope::is_tensor")]
    pub clip_scope: ClipScope,
    /// Weight of the track loss against the behaviour-cloning loss.
    pub track_weight: f64,
    /// Standard deviation, in bins, of the Gaussian soft targets of the action dimensions'
    /// cross-entropy: a prediction one bin off the demonstrated one then costs little, one
    /// far off a lot. 0 (the default) is the one-hot target of RT-1's loss.
    #[serde(default)]
    pub label_sigma: f64,
    /// A checkpoint every this many steps, and one at the end.
    pub checkpoint_every: u64,
    /// Seed of initialisation, sampling and augmentation.
    pub seed: u64,
    /// Random translation, pixels: each sample's frames moved by up to this many pixels in x
    /// and y, all frames of a stream by the same offset.
    pub augment_shift: usize,
    /// Whose offset `augment_shift` draws: `stream` (the default: the robot's frames and the
    /// video each their own, so a pixel of the video and the same pixel of the robot's frames
    /// may be up to twice the shift apart) or `shared` (one offset for both, as a camera moved
    /// between episodes would give: the video is generated from the robot camera's frame, so
    /// where the hand goes in it stays where the gripper must go in the robot's frames). The
    /// photometric jitter stays per stream. Left out of the serialized configuration at its
    /// default, so configurations made before it keep their digests.
    #[serde(default, skip_serializing_if = "ShiftScope::is_stream")]
    pub shift_scope: ShiftScope,
    /// Brightness jitter, as a share.
    pub brightness: f64,
    /// Contrast jitter, as a share: each stream's contrast is scaled by one factor in
    /// [1 - contrast, 1 + contrast], about each frame's mean luminance. 0 (the default) is off; like `saturation`
    /// and `color`, it is left out of the serialized configuration when off, so checkpoints
    /// and recipes made before it existed keep their digests.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub contrast: f64,
    /// Saturation jitter, as a share (the colours' distance from grey scaled as contrast is).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub saturation: f64,
    /// Colour-cast jitter, as a share: each channel's gain drawn apart in [1 - color, 1 + color].
    #[serde(default, skip_serializing_if = "is_zero")]
    pub color: f64,
    /// Batches built ahead of the optimizer.
    pub prefetch: usize,
    /// G: consecutive steps of one episode a batch takes together (it divides `batch`). The
    /// episode's images are encoded once for them: its video (as inference encodes it once
    /// an episode) and the `history + G - 1` robot frames their histories span, so a step
    /// encodes `(video_frames + history + G - 1) / G` frames a sample instead of
    /// `video_frames + history`. The price: the batch's samples come from `batch / G`
    /// episodes, augmented alike within one. 1 (the default) draws every sample on its own
    /// and is left out of the serialized configuration, so configurations made before it
    /// keep their digests.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub episode_samples: usize,
    /// The share of samples whose step is drawn from their demo's first `early_steps` steps
    /// instead of from all of them: the approach, where the object's place decides the
    /// action, is a tenth of a tabletop demo's steps, and drawn uniformly it is seen too
    /// rarely for any policy to fit it (docs/results/tabletop.md). 0 (the default) draws
    /// every step alike, as before, and is left out of the serialized configuration.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub early_share: f64,
    /// How many of each demo's first steps `early_share` draws from.
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub early_steps: usize,
    /// The optimizer step at which `early_share` stops: a curriculum, the first steps first
    /// (say `early_share = 1` until step 1000), then every step alike. 0 (the default) keeps
    /// the share for the whole run and is left out of the serialized configuration.
    #[serde(default, skip_serializing_if = "is_zero_u64")]
    pub early_until: u64,
}

fn one() -> usize {
    1
}

fn is_one(v: &usize) -> bool {
    *v == 1
}

/// A whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainerConfig {
    /// Its name, recorded in checkpoints.
    pub name: String,
    /// Sizes.
    pub model: ModelConfig,
    /// Optimisation.
    pub train: TrainConfig,
}

pub use protocol::stage::ClipScope;

/// Whose translation `augment_shift` draws (`TrainConfig::shift_scope`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ShiftScope {
    /// The robot's frames and the conditioning images each their own offset.
    #[default]
    Stream,
    /// One offset for both.
    Shared,
}

impl ShiftScope {
    fn is_stream(&self) -> bool {
        *self == ShiftScope::Stream
    }
}

impl ModelConfig {
    /// P: the ViT's patches a frame.
    pub fn patches(&self) -> usize {
        (self.image / self.patch).pow(2)
    }

    /// The tokens chi gives a frame: its patches, and the keypoint token with keypoints.
    pub fn frame_tokens(&self) -> usize {
        self.patches() + usize::from(self.keypoints > 0)
    }

    /// The keypoint stem's layers over a frame, as `(cells, inputs a cell, outputs a cell)`
    /// each: none without keypoints. `model::Keypoints` is built from them, and the FLOP and
    /// memory estimates count them.
    pub fn keypoint_layers(&self) -> Vec<(usize, usize, usize)> {
        if self.keypoints == 0 {
            return Vec::new();
        }
        let (c, hidden) = (crate::model::KEYPOINT_CELL, crate::model::KEYPOINT_HIDDEN);
        let cells = (self.image / c).pow(2);
        vec![(cells, 3 * c * c, hidden), (cells, hidden, hidden), (cells, hidden, self.keypoints)]
    }

    /// Images of an episode's conditioning: the video's sampled frames, the goal image, or
    /// none (words).
    pub fn cond_frames(&self, conditioning: Conditioning) -> usize {
        match conditioning {
            Conditioning::Video => self.video_frames,
            Conditioning::Goal => 1,
            Conditioning::Language => 0,
        }
    }

    /// Frames the image encoder encodes a training sample when `group` consecutive samples
    /// share their episode's images (`train.episode_samples`): its conditioning and the
    /// `history + group - 1` robot frames, over `group`.
    pub fn frames_per_sample(&self, conditioning: Conditioning, group: usize) -> f64 {
        (self.cond_frames(conditioning) + self.history + group - 1) as f64 / group as f64
    }
}

impl TrainConfig {
    /// How gradients are clipped: `None` when `clip_norm` is 0.
    pub fn clipping(&self) -> Option<ClipScope> {
        (self.clip_norm > 0.0).then_some(self.clip_scope)
    }
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

const TINY: &str = include_str!("../configs/tiny.toml");
const PAPER: &str = include_str!("../configs/paper.toml");

/// The names of the configurations compiled in.
pub const BUILTIN: &[&str] = &["tiny", "paper"];

impl TrainerConfig {
    /// A built-in configuration by name, or a TOML file by path.
    pub fn named_or_file(name_or_path: &str) -> Result<Self, TrainError> {
        match name_or_path {
            "tiny" => Self::parse(TINY, "built-in configuration `tiny`"),
            "paper" => Self::parse(PAPER, "built-in configuration `paper`"),
            path => {
                let text = std::fs::read_to_string(path).map_err(|e| TrainError::Config {
                    origin: path.to_string(),
                    message: format!("{e}; name a built-in configuration ({}) or a TOML file", BUILTIN.join(", ")),
                })?;
                Self::parse(&text, path)
            }
        }
    }

    /// Parses and checks a configuration; `origin` names it in errors (toml's messages carry
    /// the line and column).
    pub fn parse(text: &str, origin: &str) -> Result<Self, TrainError> {
        let cfg: TrainerConfig =
            toml::from_str(text).map_err(|e| TrainError::Config { origin: origin.into(), message: e.to_string() })?;
        cfg.validate().map_err(|message| TrainError::Config { origin: origin.into(), message })?;
        Ok(cfg)
    }

    /// The configuration with one setting changed: `section.field=value` (`train.lr=3e-4`,
    /// `model.width=64`), the value in TOML syntax (a bare word is read as a string), and the
    /// result checked as a whole configuration is.
    pub fn with_setting(&self, setting: &str) -> Result<Self, TrainError> {
        let bad = |message: String| TrainError::Config { origin: format!("the setting `{setting}`"), message };
        let (key, text) = setting
            .split_once('=')
            .ok_or_else(|| bad("write it as section.field=value, for example train.lr=3e-4".into()))?;
        let (key, text) = (key.trim(), text.trim());
        let mut root = toml::Table::try_from(self).map_err(|e| bad(e.to_string()))?;
        let Some((section, field)) = key.split_once('.') else {
            let has = |s: &str| root.get(s).and_then(toml::Value::as_table).is_some_and(|t| t.contains_key(key));
            return Err(bad(match ["model", "train"].into_iter().find(|s| has(s)) {
                Some(s) => format!("`{key}` names no section; write {s}.{key}"),
                None => format!("`{key}` names no section, and neither model nor train has a field `{key}`"),
            }));
        };
        let value = toml::from_str::<toml::Table>(&format!("v = {text}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(text.into()));
        let table = root
            .get_mut(section)
            .and_then(toml::Value::as_table_mut)
            .ok_or_else(|| bad(format!("there is no section `{section}`; the sections are model and train")))?;
        table.insert(field.into(), value);
        let cfg: TrainerConfig =
            toml::Value::Table(root).try_into().map_err(|e: toml::de::Error| bad(e.to_string()))?;
        cfg.validate().map_err(bad)?;
        Ok(cfg)
    }

    /// Checks the sizes fit together.
    pub fn validate(&self) -> Result<(), String> {
        let m = &self.model;
        let t = &self.train;
        if m.patch == 0 || m.image == 0 || !m.image.is_multiple_of(m.patch) {
            return Err(format!("model.image ({}) must be a positive multiple of model.patch ({})", m.image, m.patch));
        }
        for (name, width, heads) in [
            ("vit_heads", m.width, m.vit_heads),
            ("resampler_heads", m.width, m.resampler_heads),
            ("policy_heads", m.width, m.policy_heads),
            ("track_heads", m.width, m.track_heads),
        ] {
            if heads == 0 || width % heads != 0 {
                return Err(format!("model.{name} ({heads}) must divide model.width ({width})"));
            }
        }
        let positive = [
            ("model.latents", m.latents),
            ("model.history", m.history),
            ("model.chunk", m.chunk),
            ("model.track_points", m.track_points),
            ("model.text_tokens", m.text_tokens),
            ("model.mlp_ratio", m.mlp_ratio),
            ("model.resampler_layers", m.resampler_layers),
            ("model.policy_layers", m.policy_layers),
            ("model.track_layers", m.track_layers),
            ("train.batch", t.batch),
            ("train.prefetch", t.prefetch),
            ("train.episode_samples", t.episode_samples),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(format!("{name} must be at least 1"));
        }
        if !(0.0..=1.0).contains(&t.early_share) {
            return Err(format!("train.early_share ({}) must be a share, from 0 to 1", t.early_share));
        }
        if t.early_until > 0 && t.early_share == 0.0 {
            return Err("train.early_until ends train.early_share, which is 0: set the share too".into());
        }
        if t.early_share > 0.0 && t.early_steps == 0 {
            return Err("train.early_share needs train.early_steps, the first steps it draws from (1 or more)".into());
        }
        if !t.batch.is_multiple_of(t.episode_samples) {
            return Err(format!(
                "train.episode_samples ({}) must divide train.batch ({}): a batch is whole episodes' samples",
                t.episode_samples, t.batch
            ));
        }
        let cell = crate::model::KEYPOINT_CELL;
        if m.keypoints > 0 && !m.image.is_multiple_of(cell) {
            return Err(format!(
                "model.image ({}) must be a multiple of {cell} with model.keypoints: the keypoint stem cuts frames into cells of {cell} pixels",
                m.image
            ));
        }
        if m.video_frames < 2 {
            return Err("model.video_frames must be at least 2 (the first and the last frame)".into());
        }
        if t.steps == 0 || t.checkpoint_every == 0 {
            return Err("train.steps and train.checkpoint_every must be at least 1".into());
        }
        let non_negative = |v: f64| v.is_finite() && v >= 0.0;
        if !(t.lr.is_finite() && t.lr > 0.0) {
            return Err("train.lr must be positive".into());
        }
        if !non_negative(t.clip_norm) {
            return Err(format!("train.clip_norm ({}) must be a norm, or 0 for no clipping", t.clip_norm));
        }
        for (name, share) in
            [("brightness", t.brightness), ("contrast", t.contrast), ("saturation", t.saturation), ("color", t.color)]
        {
            if !(0.0..1.0).contains(&share) {
                return Err(format!("train.{name} ({share}) must be in [0, 1): a share of the image's value"));
            }
        }
        if !non_negative(t.track_weight) || !non_negative(t.weight_decay) || !non_negative(t.label_sigma) {
            return Err("train.track_weight, train.weight_decay and train.label_sigma must be non-negative".into());
        }
        if t.augment_shift * 4 >= m.image {
            return Err(format!("train.augment_shift ({}) is too large for {}-pixel images", t.augment_shift, m.image));
        }
        Ok(())
    }

    /// A stable hash of the sizes (not of the training settings): two checkpoints with the same
    /// hash hold weights of the same shapes.
    pub fn model_hash(&self) -> String {
        let text = serde_json::to_string(&self.model).unwrap_or_default();
        format!("{:016x}", protocol::rng::fnv1a(text.as_bytes()))
    }
}

/// What the policy is conditioned on: the rows of the paper's Table 1 are these with the
/// track loss on or off, trained on the same data and steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Conditioning {
    /// The generated (or real) human video: Gen2Act and the Vid2Robot-style baseline.
    Video,
    /// The goal image, the last frame of the generated video: RT1-GC.
    Goal,
    /// The language instruction, through a small learned word encoder: RT1.
    Language,
}

/// A named policy variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Variant {
    /// Conditioning.
    pub conditioning: Conditioning,
    /// Whether the track-prediction heads and their loss are trained.
    pub track_loss: bool,
}

/// The variant names a stage can ask for.
pub const VARIANTS: &[&str] = &["gen2act", "gen2act-notrack", "rt1", "rt1-gc", "vid2robot"];

impl Variant {
    /// The variant called `name`. `vid2robot` is a video-conditioned policy without the
    /// track loss; what makes it the Vid2Robot-style baseline is its data, which the pipeline
    /// chooses: in the main job, human videos recorded apart from the robot's demos (a
    /// `generate` stage with `recorded = true`: a person doing the demo's task on the same
    /// object in a scene of its own, always plausible, never generated from the robot's first
    /// frame), for a share of the demos (`share`), the simulator's stand-in for paired real
    /// videos.
    pub fn named(name: &str) -> Result<Self, TrainError> {
        let (conditioning, track_loss) = match name {
            "gen2act" => (Conditioning::Video, true),
            "gen2act-notrack" | "vid2robot" => (Conditioning::Video, false),
            "rt1" => (Conditioning::Language, false),
            "rt1-gc" => (Conditioning::Goal, false),
            other => {
                return Err(TrainError::Config {
                    origin: "policy variant".into(),
                    message: format!("`{other}` is not a policy variant; use one of {}", VARIANTS.join(", ")),
                });
            }
        };
        Ok(Variant { conditioning, track_loss })
    }
}

pub use protocol::stage::MixtureComponent;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_setting_changes_one_field_and_bad_settings_are_named() {
        let tiny = TrainerConfig::named_or_file("tiny").expect("tiny");
        let c = tiny.with_setting("train.lr = 3e-4").expect("lr");
        assert_eq!(c.train.lr, 3e-4);
        let mut expected = tiny.clone();
        expected.train.lr = 3e-4;
        assert_eq!(c, expected, "nothing else changes");
        assert_eq!(tiny.with_setting("model.width=64").expect("width").model.width, 64);
        let err = |s: &str| tiny.with_setting(s).expect_err(s).to_string();
        assert!(err("train.lr").contains("section.field=value"), "{}", err("train.lr"));
        assert!(err("lr=1").contains("write train.lr"), "{}", err("lr=1"));
        assert!(err("speed=1").contains("neither model nor train"), "{}", err("speed=1"));
        assert!(err("optim.lr=1").contains("sections are model and train"), "{}", err("optim.lr=1"));
        assert!(err("train.lrr=1").contains("lrr"), "{}", err("train.lrr=1"));
        assert!(err("train.steps=many").contains("train.steps=many"), "{}", err("train.steps=many"));
        assert!(err("model.patch=7").contains("model.patch"), "{}", err("model.patch=7"));
        assert_eq!(tiny.with_setting("train.clip_norm=0").expect("no clipping").train.clip_norm, 0.0);
        assert!(err("train.clip_norm=-1").contains("0 for no clipping"), "{}", err("train.clip_norm=-1"));
        assert_eq!(tiny.with_setting("train.clip_scope=global").expect("global").train.clip_scope, ClipScope::Global);
        assert!(err("train.clip_scope=layer").contains("layer"), "{}", err("train.clip_scope=layer"));
        assert_eq!(
            tiny.with_setting("train.shift_scope=shared").expect("shared").train.shift_scope,
            ShiftScope::Shared
        );
        assert!(err("train.shift_scope=frame").contains("frame"), "{}", err("train.shift_scope=frame"));
    }

    #[test]
    fn builtins_parse_and_differ_in_shape() {
        let tiny = TrainerConfig::named_or_file("tiny").expect("tiny");
        let paper = TrainerConfig::named_or_file("paper").expect("paper");
        assert_eq!(paper.model.image, 224);
        assert_eq!(paper.model.latents, 64);
        assert_eq!((paper.model.track_layers, paper.model.track_heads), (6, 8));
        assert_ne!(tiny.model_hash(), paper.model_hash());
    }

    #[test]
    fn errors_name_the_field_and_position() {
        let text = TINY.replace("width = 64", "widht = 64");
        let e = TrainerConfig::parse(&text, "x.toml").expect_err("unknown field").to_string();
        assert!(e.contains("x.toml") && e.contains("widht") && e.contains("line"), "{e}");
        let text = TINY.replace("patch = 16", "patch = 15");
        let e = TrainerConfig::parse(&text, "x.toml").expect_err("bad patch").to_string();
        assert!(e.contains("model.patch"), "{e}");
        assert!(Variant::named("rt2").expect_err("unknown").to_string().contains("gen2act"));
        let text = TINY.replace("brightness = 0.1", "brightness = 0.1\ncontrast = 1.5");
        let e = TrainerConfig::parse(&text, "x.toml").expect_err("contrast 1.5").to_string();
        assert!(e.contains("train.contrast (1.5)") && e.contains("[0, 1)"), "{e}");
    }

    #[test]
    fn colour_jitter_off_leaves_the_serialized_configuration_as_it_was() {
        // Checkpoints record the configuration and recipes hash it: a field added off must not
        // change either for a configuration that does not use it.
        let tiny = TrainerConfig::named_or_file("tiny").expect("tiny");
        let json = serde_json::to_string(&tiny.train).expect("json");
        for field in ["contrast", "saturation", "color", "clip_scope", "shift_scope"] {
            assert!(!json.contains(field), "{field} in {json}");
        }
        let back: TrainConfig = serde_json::from_str(&json).expect("reads back");
        assert_eq!(back, tiny.train);
        let mut on = tiny.train.clone();
        on.saturation = 0.3;
        let json = serde_json::to_string(&on).expect("json");
        assert!(json.contains("\"saturation\":0.3"), "{json}");
        assert_eq!(serde_json::from_str::<TrainConfig>(&json).expect("reads back"), on);
    }
}
