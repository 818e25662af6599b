//! The records the evaluating kinds write and the report reads: the `eval` and `chain`
//! formats, with what ends an episode and how a generated video went wrong. They are the
//! contract between the executors and every reader of their outputs (the report, the
//! dashboard), so they live here, with no simulator or trainer behind them.

use serde::{Deserialize, Serialize};

use crate::stage::{Level, MixtureComponent};

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// The success check passed.
    Success,
    /// The operator or policy asked to terminate.
    Terminated,
    /// The task's step limit was reached.
    StepLimit,
}

impl EndReason {
    /// Its name, as records spell it.
    pub fn as_str(self) -> &'static str {
        match self {
            EndReason::Success => "success",
            EndReason::Terminated => "terminated",
            EndReason::StepLimit => "step_limit",
        }
    }
}

/// How a generated video went wrong, if it did: the ground truth of failure analysis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Plausibility {
    /// The video shows the task done.
    Plausible,
    /// The hand acts on another object (or an empty spot).
    WrongObject,
    /// The motion stops partway and the hand freezes.
    StopsHalfway,
    /// The camera drifts during the video.
    CameraMoves,
    /// The manipulated object changes colour and size.
    Morphs,
}

impl Plausibility {
    /// The implausible kinds.
    pub const IMPLAUSIBLE: [Plausibility; 4] =
        [Plausibility::WrongObject, Plausibility::StopsHalfway, Plausibility::CameraMoves, Plausibility::Morphs];

    /// Whether the label says the video is usable.
    pub fn is_plausible(self) -> bool {
        self == Plausibility::Plausible
    }
}

/// Eval output format version: the `eval` kind's version in the task keys
/// ([`protocol::spec::KIND_VERSIONS`]), so that a change here reruns evaluations. 2: the
/// records carry `closest_cm`. 3: the same fields; the policy's actions no longer depend on
/// the batch an episode is computed in. 4: the records carry `end_cm`. 5: the same fields;
/// the generator's version 2 and OTG and MTG in unseen scenes. 6: the records carry
/// `grasped` and `new_words`. 7: `new_words` against the policy's training instructions (6's
/// were against its language encoder's vocabulary, which has every word of the suite). 8:
/// the suite's version 2 (half the scenes hold the target's twin); the records carry `twin`.
pub const EVAL_VERSION: u32 = 8;

/// One policy's episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The policy: its `train` stage's name.
    pub policy: String,
    /// Its variant (`gen2act`, `rt1`, ...).
    pub variant: String,
    /// Task.
    pub task: String,
    /// Level (MG, G, OTG, MTG).
    pub level: String,
    /// Scene seed.
    pub seed: u64,
    /// Whether the success check passed.
    pub success: bool,
    /// Control steps taken.
    pub steps: u32,
    /// Why it ended.
    pub reason: EndReason,
    /// Plausibility label of the episode's generated video.
    pub plausibility: Plausibility,
    /// Seconds of wall time of the rollout.
    pub wall_s: f64,
    /// Of which: physics and control (unstowing included).
    #[serde(default)]
    pub physics_s: f64,
    /// Rendering the observations.
    #[serde(default)]
    pub render_s: f64,
    /// Policy inference.
    #[serde(default)]
    pub inference_s: f64,
    /// Artifact id of the episode's animated preview (the generated human video beside the
    /// robot rollout), for the first `previews` episodes of a shard that the stage's
    /// `preview_levels` and `preview_outcome` admit.
    #[serde(default)]
    pub preview: Option<String>,
    /// BLAKE3 of the actions taken (their JSON): equal digests, equal rollouts.
    #[serde(default)]
    pub actions_digest: String,
    /// BLAKE3 of the generated video's frames (RGB, in order): every policy compared on a
    /// seed sees the same video.
    #[serde(default)]
    pub video_digest: String,
    /// The closest the grip centre came to the point where the task's motion starts (where
    /// the expert and the generated video's hand go first: `sim_workers::operator::start_point`),
    /// centimetres; None for tasks without one and in records from before version 2.
    /// Partial progress where success is rare: did the robot go where the video went?
    #[serde(default)]
    pub closest_cm: Option<f64>,
    /// Where the grip centre was when the episode ended, centimetres in the world frame (the
    /// table top at z = 0): where the policy thought the task was done, which with the task's
    /// target tells a miss in height from one along the camera's ray. None in records from
    /// before version 4.
    #[serde(default)]
    pub end_cm: Option<[f64; 3]>,
    /// Whether the robot got hold of what the task moves (lifted or pushed its object, moved
    /// its fixture), at any time: splits a failure into a failed grasp and a failure after
    /// the grasp. None for tasks that move nothing and in records from before version 6.
    #[serde(default)]
    pub grasped: Option<bool>,
    /// The words of the episode's instruction that no training instruction of the policy has
    /// (its dataset's demos of the sources it drew), in order: empty where every word was
    /// seen in training, so that a
    /// language-conditioned policy may get credit from words alone. Empty in records from
    /// before version 6.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub new_words: Vec<String>,
    /// Whether the scene held the target's twin (a second instance of its type in another
    /// colour, `sim_workers::suite::SceneDist::twins`): then only the instruction's colour,
    /// or the video's hand, said which of the two to act on. None for tasks without a free
    /// target and in records from before version 8.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub twin: Option<bool>,
}

/// What a policy was, for the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyInfo {
    /// Its `train` stage.
    pub policy: String,
    /// Variant.
    pub variant: String,
    /// Checkpoint artifact id.
    pub checkpoint: String,
    /// Configuration name.
    pub config: String,
    /// The dataset it was trained on.
    pub dataset: String,
    /// Its co-training mixture.
    pub mixture: Vec<MixtureComponent>,
    /// Training steps.
    pub steps: u64,
    /// The width, in bins, of its action dimensions' soft targets (0: one-hot).
    #[serde(default)]
    pub label_sigma: f64,
    /// Its training seed (`None` in records made before seeds were recorded).
    #[serde(default)]
    pub seed: Option<u64>,
    /// BLAKE3 of everything that trained it except the seed: variant, the whole
    /// configuration, dataset, mixture and steps done (see [`recipe_of`]). Policies with one
    /// recipe are runs of one experiment, which the report pools and pairs run by run. Empty
    /// in records made before recipes were recorded: such a policy is a recipe of its own.
    #[serde(default)]
    pub recipe: String,
    /// The training settings that differ from its named configuration's (the part of
    /// `config` before any `+`), as `section.field=value`, besides the steps, seed and
    /// action targets that have fields of their own: what tells two recipes of one
    /// configuration apart (see [`settings_of`]). Empty for a configuration from a file, and
    /// in records made before settings were recorded.
    #[serde(default)]
    pub settings: Vec<String>,
}

/// The output of one eval task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalShard {
    /// Format version.
    pub version: u32,
    /// `gen2act.eval`.
    pub format: String,
    /// The generator of the human videos, with its version.
    pub generator: String,
    /// The policies compared.
    pub policies: Vec<PolicyInfo>,
    /// One record per policy and episode.
    pub episodes: Vec<EpisodeRecord>,
    /// Where the task's own time went, seconds.
    #[serde(default)]
    pub task_timing: TaskTiming,
}

/// Where an eval task's time went, seconds (the rollouts' own split is in the records).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TaskTiming {
    /// The executor's whole run.
    pub run_s: f64,
    /// Fetching and loading the policies.
    pub loading_s: f64,
    /// Generating the human videos (first frames included).
    pub generation_s: f64,
}

/// The `eval` format name.
pub const EVAL_FORMAT: &str = "gen2act.eval";

/// What the records of a stage with `decode = "mean"` add to each policy's name
/// (`STAGE@mean`): a row of its own in the report, and a recipe of its own where the report
/// pools training runs, since the same checkpoint decoded otherwise is another policy.
pub const MEAN_SUFFIX: &str = "@mean";

/// Chain output format version: 2, step records carry `closest_cm`; 3, the same fields, the
/// actions batch-independent as `eval`'s 3; 4, step records carry `end_cm` (see
/// [`protocol::spec::KIND_VERSIONS`], which this must equal); 5, as `eval`'s 5; 6, step
/// records carry `grasped`; 7 and 8, as `eval`'s.
pub const CHAIN_VERSION: u32 = 8;
/// The `chain` format name.
pub const CHAIN_FORMAT: &str = "gen2act.chain";

/// One step of a chain episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// The step's task.
    pub task: String,
    /// Whether its success check passed.
    pub success: bool,
    /// Control steps taken.
    pub steps: u32,
    /// Why it ended.
    pub reason: EndReason,
    /// Plausibility of the step's generated video.
    pub plausibility: Plausibility,
    /// Seconds of wall time (video generation included).
    pub wall_s: f64,
    /// The closest the grip centre came to where the step's motion starts, cm (as an eval
    /// episode's [`EpisodeRecord::closest_cm`]); None in records before version 2.
    #[serde(default)]
    pub closest_cm: Option<f64>,
    /// Where the grip centre was when the step ended, cm (as an eval episode's
    /// [`EpisodeRecord::end_cm`]); None in records before version 4.
    #[serde(default)]
    pub end_cm: Option<[f64; 3]>,
    /// Whether the robot got hold of what the step moves ([`EpisodeRecord::grasped`]); None
    /// in records before version 6.
    #[serde(default)]
    pub grasped: Option<bool>,
}

/// One policy's run through one activity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainRecord {
    /// The policy: its `train` stage's name.
    pub policy: String,
    /// Its variant.
    pub variant: String,
    /// The activity.
    pub activity: String,
    /// Its level.
    pub level: String,
    /// Scene seed.
    pub seed: u64,
    /// The steps run, up to and including the first failure.
    pub steps: Vec<StepRecord>,
    /// How many steps succeeded in a row from the start.
    pub completed: u32,
    /// Artifact id of the animated preview (each step's video beside its rollout), if made.
    #[serde(default)]
    pub preview: Option<String>,
}

/// The output of one chain task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainShard {
    /// Format version.
    pub version: u32,
    /// `gen2act.chain`.
    pub format: String,
    /// The generator of the human videos, with its version.
    pub generator: String,
    /// Where the plans came from (`builtin`, or `chat:MODEL@URL`).
    pub planner: String,
    /// The activities as planned.
    pub activities: Vec<PlannedActivity>,
    /// The policies compared.
    pub policies: Vec<PolicyInfo>,
    /// One record per policy and episode.
    pub episodes: Vec<ChainRecord>,
}

/// An activity with its steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedActivity {
    /// Its name.
    pub name: String,
    /// What is asked, in words.
    pub description: String,
    /// The level its scenes are drawn from.
    pub level: Level,
    /// Task names, in order.
    pub steps: Vec<String>,
}
