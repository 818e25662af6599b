//! Each kind's own parameters, with the values they name (levels, decodings, planners...).

use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize};

use super::{Rollouts, Video, View};

/// The generalization levels of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub enum Level {
    /// New configurations, lighting and background of seen tasks and objects.
    MG,
    /// New instances of seen object types.
    G,
    /// Object types absent from the robot data.
    OTG,
    /// Motion families absent from the robot data.
    MTG,
}

impl Level {
    /// Every level in the paper's column order.
    pub const ALL: [Level; 4] = [Level::MG, Level::G, Level::OTG, Level::MTG];

    /// The level's name.
    pub fn as_str(self) -> &'static str {
        match self {
            Level::MG => "MG",
            Level::G => "G",
            Level::OTG => "OTG",
            Level::MTG => "MTG",
        }
    }
}

impl std::fmt::Display for Level {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Which demonstrator records a `collect` stage's episodes (unset: the split's own).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Operator {
    /// The scripted expert.
    Expert,
    /// The noisy, corrective teleoperator.
    Teleop,
}

/// `collect`: robot episodes.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct CollectParams {
    /// `train`, `teleop` or a level's name.
    pub split: String,
    /// The split's tasks to record; none for all of them.
    pub tasks: Vec<String>,
    /// Episodes a task.
    pub episodes: u64,
    /// The first episode's seed.
    pub seed_start: u64,
    /// Who records them, when not the split's own demonstrator.
    pub operator: Option<Operator>,
    /// The images.
    #[serde(skip)]
    pub view: View,
}

impl Default for CollectParams {
    fn default() -> Self {
        CollectParams {
            split: "train".into(),
            tasks: Vec::new(),
            episodes: 4,
            seed_start: 0,
            operator: None,
            view: View::default(),
        }
    }
}

/// `generate`: a human video and point tracks an input episode.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct GenerateParams {
    /// Track queries a video.
    pub queries: u64,
    /// The share of queries on the task's objects.
    pub object_share: f64,
    /// The share of queries on the human hand (the built-in generator's segmentation).
    pub hand_share: f64,
    /// Mixed into every video's seed, for a second draw of the same episodes.
    pub seed_salt: u64,
    /// Human videos recorded apart from the robot's demos instead of generated from their
    /// first frames: for each demo, a person doing the same task on the same object in a
    /// scene of its own (the task drawn again in its split: another placement, other
    /// distractors and light), always plausible. The simulator's stand-in for the paired real
    /// videos of the Vid2Robot-style baseline; built-in generator only.
    pub recorded: bool,
    /// The share of the input episodes that get a video, spread evenly over them (1: every
    /// one): a smaller paired set, as recorded videos are fewer than generated ones.
    pub share: f64,
    /// The videos.
    #[serde(skip)]
    pub video: Video,
}

impl Default for GenerateParams {
    fn default() -> Self {
        GenerateParams {
            queries: 128,
            object_share: 0.5,
            hand_share: 0.0,
            seed_salt: 0,
            recorded: false,
            share: 1.0,
            video: Video::default(),
        }
    }
}

/// `dataset`: takes no parameters.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
pub struct DatasetParams {}

/// What gradient clipping bounds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClipScope {
    /// Each parameter tensor's gradient norm on its own.
    #[default]
    Tensor,
    /// The norm of every gradient together.
    Global,
}

impl ClipScope {
    /// Whether it is the default, per tensor.
    pub fn is_tensor(&self) -> bool {
        *self == ClipScope::Tensor
    }
}

/// One dataset of a co-training mixture: the demos whose source (operator) is `source`, drawn
/// with probability proportional to `weight`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixtureComponent {
    /// The demos' source label (`expert`, `teleop`, ...).
    pub source: String,
    /// Relative weight, positive.
    pub weight: f64,
}

/// `train`: a named configuration (or a file) with settings overridden. Each override left
/// out keeps the configuration's value.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct TrainParams {
    /// `tiny`, `paper`, or a configuration file.
    pub config: String,
    /// The policy's conditioning: `gen2act`, `gen2act-notrack`, `rt1`, `rt1-gc`, ...
    pub variant: String,
    /// The dataset's splits to train on; unset: the configuration's.
    pub splits: Option<Vec<String>>,
    /// A co-training mixture by source; empty: every demo alike.
    pub mixture: Vec<MixtureComponent>,
    /// Any setting as `section.field=value`, applied before the named overrides.
    pub set: Vec<String>,
    /// Optimizer steps.
    pub steps: Option<u64>,
    /// Samples a step.
    pub batch: Option<u64>,
    /// Steps between checkpoints.
    pub checkpoint_every: Option<u64>,
    /// The training seed.
    pub seed: Option<u64>,
    /// Warm-up steps.
    pub warmup: Option<u64>,
    /// Pixels of random translation.
    pub augment_shift: Option<u64>,
    /// Learning rate.
    pub lr: Option<f64>,
    /// AdamW's weight decay.
    pub weight_decay: Option<f64>,
    /// Gradient clipping's bound; 0 for none.
    pub clip_norm: Option<f64>,
    /// What the bound bounds.
    pub clip_scope: Option<ClipScope>,
    /// Label smoothing over neighbouring bins.
    pub label_sigma: Option<f64>,
    /// The track loss's weight.
    pub track_weight: Option<f64>,
    /// Brightness jitter.
    pub brightness: Option<f64>,
    /// Contrast jitter.
    pub contrast: Option<f64>,
    /// Saturation jitter.
    pub saturation: Option<f64>,
    /// Colour jitter.
    pub color: Option<f64>,
}

impl Default for TrainParams {
    fn default() -> Self {
        TrainParams {
            config: "tiny".into(),
            variant: "gen2act".into(),
            splits: None,
            mixture: Vec::new(),
            set: Vec::new(),
            steps: None,
            batch: None,
            checkpoint_every: None,
            seed: None,
            warmup: None,
            augment_shift: None,
            lr: None,
            weight_decay: None,
            clip_norm: None,
            clip_scope: None,
            label_sigma: None,
            track_weight: None,
            brightness: None,
            contrast: None,
            saturation: None,
            color: None,
        }
    }
}

/// Which outcomes an eval stage previews: every episode (`"any"`: every policy of a shard on
/// the same episodes, side by side), or each policy's successes or failures alone.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PreviewOutcome {
    /// Every episode.
    #[default]
    Any,
    /// Successes only.
    Success,
    /// Failures only.
    Failure,
}

impl PreviewOutcome {
    /// Whether an episode with this outcome may be previewed.
    pub fn admits(self, success: bool) -> bool {
        match self {
            Self::Any => true,
            Self::Success => success,
            Self::Failure => !success,
        }
    }
}

/// Whether an eval stage keeps the policy's terminate predictions.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Terminate {
    /// An episode ends when the policy says it is done.
    #[default]
    Policy,
    /// The predictions are dropped (a diagnostic): episodes run to their step limit.
    Ignore,
}

/// How an action dimension's value is read from its bins' logits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Decode {
    /// The most likely bin's centre (RT-1's decoding, and the paper's).
    #[default]
    Mode,
    /// The bins' centres weighted by their probabilities (a diagnostic): what the
    /// distribution says beyond its peak, a height spread over the bins for example.
    Mean,
}

/// `eval`: rollouts of the input policies.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct EvalParams {
    /// The levels to evaluate at.
    pub levels: Vec<Level>,
    /// Their tasks to evaluate; none for all of them.
    pub tasks: Vec<String>,
    /// Episodes a task and level.
    pub episodes: u64,
    /// The first episode's seed.
    pub seed_start: u64,
    /// Previews a policy and shard.
    pub previews: u64,
    /// The levels whose episodes may be previewed; none for all.
    pub preview_levels: Vec<Level>,
    /// Which outcomes are previewed.
    pub preview_outcome: PreviewOutcome,
    /// Whether the policy's terminate predictions end episodes.
    pub terminate: Terminate,
    /// How actions are read from the policy's bins.
    pub decode: Decode,
    /// Its images, videos and policies' placement.
    #[serde(skip)]
    pub rollouts: Rollouts,
}

impl Default for EvalParams {
    fn default() -> Self {
        EvalParams {
            levels: Level::ALL.to_vec(),
            tasks: Vec::new(),
            episodes: 4,
            seed_start: 1000,
            previews: 1,
            preview_levels: Vec::new(),
            preview_outcome: PreviewOutcome::Any,
            terminate: Terminate::Policy,
            decode: Decode::Mode,
            rollouts: Rollouts::default(),
        }
    }
}

/// An activity asked of a chain stage: a name from the suite's table, or a table of its own
/// (`{ name, description, level, steps? }`; without `steps` only the chat planner can plan
/// it).
#[derive(Debug, Clone, PartialEq)]
pub enum ActivityRequest {
    /// A name of the suite's `[activities]`.
    Named(String),
    /// An activity defined in the stage.
    Inline(InlineActivity),
}

/// An activity a chain stage defines.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InlineActivity {
    /// Its name.
    pub name: String,
    /// What is asked.
    pub description: String,
    /// The level.
    pub level: Level,
    /// The steps, if the stage gives them.
    #[serde(default)]
    pub steps: Option<Vec<String>>,
}

impl ActivityRequest {
    /// The request's name.
    pub fn name(&self) -> &str {
        match self {
            ActivityRequest::Named(n) => n,
            ActivityRequest::Inline(a) => &a.name,
        }
    }
}

impl<'de> Deserialize<'de> for ActivityRequest {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Ok(
            match str_or_table(
                d,
                "the name of one of the suite's activities or a { name, description, level, steps } table",
            )? {
                StrOrTable::Str(name) => ActivityRequest::Named(name),
                StrOrTable::Table(a) => ActivityRequest::Inline(a),
            },
        )
    }
}

/// The settings of a chat-completions planner.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChatPlanner {
    /// The API's base URL, for example `http://127.0.0.1:8000/v1` (`/chat/completions` is
    /// appended).
    pub url: String,
    /// The model name sent with each request.
    pub model: String,
    /// The name of an environment variable holding the API key (sent as a bearer token);
    /// the key itself never goes into a pipeline file.
    #[serde(default)]
    pub api_key_env: Option<String>,
    /// Seconds to wait for an answer.
    #[serde(default = "default_planner_timeout")]
    pub timeout_secs: u64,
}

fn default_planner_timeout() -> u64 {
    30
}

impl ChatPlanner {
    pub(crate) fn check(&self) -> Result<(), String> {
        if !(self.url.starts_with("http://") || self.url.starts_with("https://")) {
            return Err(format!("`planner.url` is `{}`; give an http:// or https:// base URL", self.url));
        }
        if self.timeout_secs == 0 {
            return Err("`planner.timeout_secs` must be at least 1".into());
        }
        Ok(())
    }
}

/// Which planner a chain stage uses: `"builtin"` (the suite's `[activities]` table) or a
/// table `{ url, model, api_key_env?, timeout_secs? }`, an OpenAI-compatible chat endpoint.
#[derive(Debug, Clone, Default, PartialEq)]
pub enum Planner {
    /// The suite's `[activities]` table.
    #[default]
    Builtin,
    /// An OpenAI-compatible chat endpoint.
    Chat(ChatPlanner),
}

impl<'de> Deserialize<'de> for Planner {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        match str_or_table(d, "\"builtin\" or { url = \"http://...\", model = \"...\" }")? {
            StrOrTable::Str(s) if s == "builtin" => Ok(Planner::Builtin),
            StrOrTable::Str(other) => Err(D::Error::custom(format!(
                "`planner` is `{other}`; use \"builtin\" or {{ url = \"http://...\", model = \"...\" }}"
            ))),
            StrOrTable::Table(chat) => Ok(Planner::Chat(chat)),
        }
    }
}

/// A value written as a string or as a table.
enum StrOrTable<T> {
    Str(String),
    Table(T),
}

/// Reads a string or a table (deserialized as `T`, with its own errors and their places in
/// the text).
fn str_or_table<'de, D: Deserializer<'de>, T: Deserialize<'de>>(
    d: D,
    expected: &'static str,
) -> Result<StrOrTable<T>, D::Error> {
    struct V<T>(&'static str, std::marker::PhantomData<T>);
    impl<'de, T: Deserialize<'de>> serde::de::Visitor<'de> for V<T> {
        type Value = StrOrTable<T>;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str(self.0)
        }
        fn visit_str<E: serde::de::Error>(self, s: &str) -> Result<Self::Value, E> {
            Ok(StrOrTable::Str(s.to_string()))
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
            T::deserialize(serde::de::value::MapAccessDeserializer::new(map)).map(StrOrTable::Table)
        }
    }
    d.deserialize_any(V(expected, std::marker::PhantomData))
}

/// `chain`: long-horizon activities, each planned as a sequence of the suite's tasks.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct ChainParams {
    /// The activities; unset: every activity of the suite.
    pub activities: Option<Vec<ActivityRequest>>,
    /// Who plans them.
    pub planner: Planner,
    /// Chains an activity.
    pub episodes: u64,
    /// The first chain's seed.
    pub seed_start: u64,
    /// Previews a policy and shard.
    pub previews: u64,
    /// Its images, videos and policies' placement.
    #[serde(skip)]
    pub rollouts: Rollouts,
}

impl Default for ChainParams {
    fn default() -> Self {
        ChainParams {
            activities: None,
            planner: Planner::Builtin,
            episodes: 4,
            seed_start: 5000,
            previews: 1,
            rollouts: Rollouts::default(),
        }
    }
}

/// Declares a test kind's parameters, each with its default.
macro_rules! test_params {
    ($($(#[$doc:meta])* $name:ident { $($(#[$fdoc:meta])* $field:ident: $ty:ty = $default:expr),* $(,)? })*) => {$(
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Deserialize)]
        #[serde(default)]
        pub struct $name {
            $($(#[$fdoc])* pub $field: $ty,)*
        }
        impl Default for $name {
            fn default() -> Self {
                $name { $($field: $default,)* }
            }
        }
    )*};
}

test_params! {
    /// `sleep`: sleeps `ms` (reporting progress), then echoes.
    SleepParams {
        /// Milliseconds.
        ms: u64 = 100,
    }
    /// `echo`: outputs its task id and its inputs' hashes.
    EchoParams {
        /// Changes the stage's task keys and nothing else.
        salt: u64 = 0,
    }
    /// `fail_n`: fails its first `n` attempts, then echoes.
    FailNParams {
        /// Attempts that fail.
        n: u64 = 1,
        /// Whether its failures say the input is bad (which is not retried).
        bad_input: bool = false,
    }
    /// `hang`: hangs without progress for `secs`, then echoes.
    HangParams {
        /// Seconds.
        secs: u64 = 3600,
    }
    /// `crash`: kills its own process on its first `n` attempts (unset: every attempt).
    CrashParams {
        /// Attempts that crash.
        n: u64 = u64::MAX,
    }
    /// `big_output`: sleeps `ms` (reporting progress), then outputs `bytes` deterministic bytes.
    BigOutputParams {
        /// Bytes.
        bytes: u64 = 1 << 20,
        /// Milliseconds before the output.
        ms: u64 = 0,
    }
    /// `count`: counts to `steps`, `ms` a step, checkpointing every `every` steps.
    CountParams {
        /// Steps.
        steps: u64 = 20,
        /// Milliseconds a step.
        ms: u64 = 50,
        /// Steps between checkpoints.
        every: u64 = 5,
    }
}
