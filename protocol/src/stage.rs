//! Typed stage parameters: one [`Stage`] variant a kind, parsed with serde from a stage's
//! `params` table. A parameter its kind does not take, a value of the wrong type and a value
//! out of range are errors that name the stage and the parameter, and, where the text is at
//! hand (`PipelineSpec::parse`), the file, line and column; the worker that leases a task
//! parses its stage again ([`crate::StageSpec::parsed`]). A `quick` table of overrides
//! (`g2a run --quick`) is checked as the same kind's parameters.
//!
//! The stage's raw table stays in [`crate::StageSpec::params`]: its task keys hash the
//! parameters as written, so a default spelt out or left out gives another key, as before.

use std::ops::Range;

use serde::de::{DeserializeOwned, Error as _};
use serde::{Deserialize, Deserializer, Serialize};
use toml::Spanned;
use toml::de::{DeTable, DeValue, ValueDeserializer};

/// One stage's parameters, by kind.
#[derive(Debug, Clone, PartialEq)]
pub enum Stage {
    /// Robot episodes from the scripted expert or the teleoperator.
    Collect(CollectParams),
    /// Human videos and point tracks for the input episodes.
    Generate(GenerateParams),
    /// The generated pairs gathered into one dataset.
    Dataset(DatasetParams),
    /// A policy trained on a dataset.
    Train(TrainParams),
    /// Rollouts of the input policies by level.
    Eval(EvalParams),
    /// Long-horizon activities, planned and chained.
    Chain(ChainParams),
    /// Test kind: sleeps, then echoes.
    Sleep(SleepParams),
    /// Test kind: its task id and its inputs' hashes.
    Echo(EchoParams),
    /// Test kind: fails its first attempts.
    FailN(FailNParams),
    /// Test kind: hangs without heartbeats.
    Hang(HangParams),
    /// Test kind: kills its own process.
    Crash(CrashParams),
    /// Test kind: a large output.
    BigOutput(BigOutputParams),
    /// Test kind: counts with checkpoints, a stand-in for training.
    Count(CountParams),
}

/// Every kind, as a stage's `kind` names it.
pub const KINDS: &[&str] = &[
    "collect",
    "generate",
    "dataset",
    "train",
    "eval",
    "chain",
    "sleep",
    "echo",
    "fail_n",
    "hang",
    "crash",
    "big_output",
    "count",
];

impl Stage {
    /// The kind's name.
    pub fn kind(&self) -> &'static str {
        match self {
            Stage::Collect(_) => "collect",
            Stage::Generate(_) => "generate",
            Stage::Dataset(_) => "dataset",
            Stage::Train(_) => "train",
            Stage::Eval(_) => "eval",
            Stage::Chain(_) => "chain",
            Stage::Sleep(_) => "sleep",
            Stage::Echo(_) => "echo",
            Stage::FailN(_) => "fail_n",
            Stage::Hang(_) => "hang",
            Stage::Crash(_) => "crash",
            Stage::BigOutput(_) => "big_output",
            Stage::Count(_) => "count",
        }
    }

    /// The parameters of a stage of `kind` from its table, as a worker has them.
    pub fn from_table(kind: &str, params: &toml::Table) -> Result<Stage, ParamError> {
        Self::parse(kind, &Input::Plain(toml::Value::Table(params.clone())))
    }

    /// The parameters of a stage of `kind` from the spanned value of its `params` (`None`
    /// when the stage has none), whose errors carry where in the text they are.
    pub fn from_spanned(kind: &str, params: Option<&Spanned<DeValue<'_>>>) -> Result<Stage, ParamError> {
        match params {
            Some(p) => Self::parse(kind, &Input::Spanned(p.clone())),
            None => Self::parse(kind, &Input::Plain(toml::Value::Table(toml::Table::new()))),
        }
    }

    /// The plain parameters, and those with the `quick` table applied, are each checked; the
    /// plain ones are returned.
    fn parse(kind: &str, input: &Input<'_>) -> Result<Stage, ParamError> {
        let (plain, quick) = input.split_quick()?;
        if let Some(quick) = quick {
            Self::parse_one(kind, &quick)?;
        }
        Self::parse_one(kind, &plain)
    }

    fn parse_one(kind: &str, p: &Input<'_>) -> Result<Stage, ParamError> {
        let with_view_video_placement = [fields::<View>(), fields::<Video>(), fields::<PlacementParams>()];
        Ok(match kind {
            "collect" => {
                let mut c: CollectParams = p.own(&[fields::<View>()])?;
                c.view = p.section()?;
                Stage::Collect(c)
            }
            "generate" => {
                let mut g: GenerateParams = p.own(&[fields::<Video>()])?;
                g.video = p.section()?;
                Stage::Generate(g)
            }
            "dataset" => Stage::Dataset(p.own(&[])?),
            "train" => Stage::Train(p.own(&[])?),
            "eval" => {
                let mut e: EvalParams = p.own(&with_view_video_placement)?;
                (e.view, e.video, e.placement) = (p.section()?, p.section()?, p.section()?);
                Stage::Eval(e)
            }
            "chain" => {
                let mut c: ChainParams = p.own(&with_view_video_placement)?;
                (c.view, c.video, c.placement) = (p.section()?, p.section()?, p.section()?);
                Stage::Chain(c)
            }
            "sleep" => Stage::Sleep(p.own(&[])?),
            "echo" => Stage::Echo(p.own(&[])?),
            "fail_n" => Stage::FailN(p.own(&[])?),
            "hang" => Stage::Hang(p.own(&[])?),
            "crash" => Stage::Crash(p.own(&[])?),
            "big_output" => Stage::BigOutput(p.own(&[])?),
            "count" => Stage::Count(p.own(&[])?),
            other => {
                return Err(ParamError {
                    message: format!(
                        "unknown kind `{other}`{}; the kinds are {}",
                        nearest(other, KINDS),
                        KINDS.join(", ")
                    ),
                    span: None,
                });
            }
        })
        .and_then(|stage| stage.check().map_err(|(field, message)| p.error_at(field, message)).map(|()| stage))
    }

    /// The checks of values that their types cannot make, naming the parameter.
    fn check(&self) -> Result<(), (&'static str, String)> {
        match self {
            Stage::Collect(p) => p.view.check(),
            Stage::Generate(p) => {
                p.video.check()?;
                share("object_share", p.object_share)?;
                share("hand_share", p.hand_share)?;
                if p.hand_share > 0.0 && p.video.generator != Generator::Sim {
                    return Err((
                        "hand_share",
                        format!(
                            "parameter `hand_share` is {}, but queries on the hand need the simulator's segmentation, which an external generator's videos do not have; set hand_share to 0 or use generator = \"sim\"",
                            p.hand_share
                        ),
                    ));
                }
                Ok(())
            }
            Stage::Eval(p) => {
                p.view.check()?;
                p.video.check()?;
                if let Some(l) = p.preview_levels.iter().find(|l| !p.levels.contains(l)) {
                    let levels: Vec<&str> = p.levels.iter().map(|l| l.as_str()).collect();
                    return Err((
                        "preview_levels",
                        format!("`preview_levels` lists `{l}`, which is not among its levels {levels:?}"),
                    ));
                }
                if p.decode != Decode::Mode && p.placement.placement != Placement::InProcess {
                    return Err(("decode", format!("`decode = \"mean\"`: {DECODE_ON_A_SERVER}")));
                }
                Ok(())
            }
            Stage::Chain(p) => {
                p.view.check()?;
                p.video.check()?;
                if let Planner::Chat(chat) = &p.planner {
                    chat.check().map_err(|e| ("planner", e))?;
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }
}

/// Why a stage with `decode = "mean"` cannot name a policy server.
pub const DECODE_ON_A_SERVER: &str =
    "a policy server answers with the most likely bins; drop `placement` or `decode` from the stage";

fn share(field: &'static str, value: f64) -> Result<(), (&'static str, String)> {
    if (0.0..=1.0).contains(&value) {
        Ok(())
    } else {
        Err((field, format!("parameter `{field}` is {value}; it is a share between 0 and 1")))
    }
}

/// A stage's parameters that cannot be used: what is wrong, and where in the text when known.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamError {
    /// What is wrong and how to fix it.
    pub message: String,
    /// The byte range in the spec's text, where known.
    pub span: Option<Range<usize>>,
}

impl From<toml::de::Error> for ParamError {
    fn from(e: toml::de::Error) -> Self {
        ParamError { message: e.message().trim().to_string(), span: e.span() }
    }
}

/// Where a stage's parameters come from: a spec's text (with spans) or a table.
enum Input<'i> {
    Spanned(Spanned<DeValue<'i>>),
    Plain(toml::Value),
}

impl<'i> Input<'i> {
    /// The parameters without their `quick` table, and with it applied (`None` without one).
    fn split_quick(&self) -> Result<(Input<'i>, Option<Input<'i>>), ParamError> {
        match self {
            Input::Plain(v) => {
                let mut plain = v.as_table().cloned().ok_or_else(|| not_a_table(None))?;
                let Some(quick) = plain.remove("quick") else {
                    return Ok((Input::Plain(toml::Value::Table(plain)), None));
                };
                let quick = quick.as_table().cloned().ok_or_else(|| quick_not_a_table(None))?;
                let mut with = plain.clone();
                with.extend(quick);
                Ok((Input::Plain(toml::Value::Table(plain)), Some(Input::Plain(toml::Value::Table(with)))))
            }
            Input::Spanned(v) => {
                let span = v.span();
                let mut plain = v.get_ref().as_table().cloned().ok_or_else(|| not_a_table(Some(span.clone())))?;
                let spanned = |t: DeTable<'i>| Input::Spanned(Spanned::new(span.clone(), DeValue::Table(t)));
                let Some(quick) = plain.remove("quick") else { return Ok((spanned(plain), None)) };
                let quick_table =
                    quick.get_ref().as_table().cloned().ok_or_else(|| quick_not_a_table(Some(quick.span())))?;
                let mut with = plain.clone();
                with.extend(quick_table);
                Ok((spanned(plain), Some(spanned(with))))
            }
        }
    }

    fn de<T: DeserializeOwned>(&self) -> Result<T, ParamError> {
        match self {
            Input::Plain(v) => T::deserialize(v.clone()).map_err(ParamError::from),
            Input::Spanned(v) => T::deserialize(ValueDeserializer::from(v.clone())).map_err(ParamError::from),
        }
    }

    /// A section of parameters that several kinds take (the images', the videos').
    fn section<T: DeserializeOwned>(&self) -> Result<T, ParamError> {
        self.de()
    }

    /// The kind's own parameters, after checking that every name is its own or one of
    /// `sections`' (with the nearest name it takes, when one is near).
    fn own<T: DeserializeOwned>(&self, sections: &[&'static [&'static str]]) -> Result<T, ParamError> {
        let mut known: Vec<&str> = fields::<T>().to_vec();
        sections.iter().for_each(|s| known.extend_from_slice(s));
        let unknown: Vec<(String, Option<Range<usize>>)> =
            self.keys().into_iter().filter(|(k, _)| !known.contains(&k.as_str())).collect();
        if let Some((_, span)) = unknown.first() {
            let takes =
                if known.is_empty() { "no parameters".to_string() } else { format!("parameters {}", known.join(", ")) };
            let names: Vec<String> = unknown.iter().map(|(k, _)| format!("`{k}`{}", nearest(k, &known))).collect();
            return Err(ParamError {
                message: format!(
                    "unknown parameter{} {}; it takes {takes}",
                    if unknown.len() == 1 { "" } else { "s" },
                    names.join(", ")
                ),
                span: span.clone(),
            });
        }
        self.de()
    }

    fn keys(&self) -> Vec<(String, Option<Range<usize>>)> {
        match self {
            Input::Plain(v) => v.as_table().map(|t| t.keys().map(|k| (k.clone(), None)).collect()).unwrap_or_default(),
            Input::Spanned(v) => v
                .get_ref()
                .as_table()
                .map(|t| t.keys().map(|k| (k.get_ref().to_string(), Some(k.span()))).collect())
                .unwrap_or_default(),
        }
    }

    /// An error about parameter `field`, at its value where the text is known.
    fn error_at(&self, field: &str, message: String) -> ParamError {
        let span = match self {
            Input::Plain(_) => None,
            Input::Spanned(v) => v.get_ref().as_table().and_then(|t| t.get(field)).map(|v| v.span()).or(Some(v.span())),
        };
        ParamError { message, span }
    }
}

fn not_a_table(span: Option<Range<usize>>) -> ParamError {
    ParamError { message: "`params` must be a table".into(), span }
}

fn quick_not_a_table(span: Option<Range<usize>>) -> ParamError {
    ParamError { message: "`params.quick` must be a table of the stage's parameters".into(), span }
}

/// The field names serde's derive gives a struct: what its `Deserialize` reads, from the
/// derive itself, so no list of names is kept by hand.
fn fields<'de, T: Deserialize<'de>>() -> &'static [&'static str] {
    struct Probe<'a>(&'a mut &'static [&'static str]);
    impl<'de> Deserializer<'de> for Probe<'_> {
        type Error = serde::de::value::Error;
        fn deserialize_any<V: serde::de::Visitor<'de>>(self, _: V) -> Result<V::Value, Self::Error> {
            Err(Self::Error::custom("not a struct"))
        }
        fn deserialize_struct<V: serde::de::Visitor<'de>>(
            self,
            _: &'static str,
            fields: &'static [&'static str],
            _: V,
        ) -> Result<V::Value, Self::Error> {
            *self.0 = fields;
            Err(Self::Error::custom("probed"))
        }
        serde::forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf option unit
            unit_struct newtype_struct seq tuple tuple_struct map enum identifier ignored_any
        }
    }
    let mut names: &'static [&'static str] = &[];
    let _ = T::deserialize(Probe(&mut names));
    names
}

/// ` (did you mean `NAME`?)` for the known name nearest `name`, when one is near enough.
pub fn nearest(name: &str, known: &[&str]) -> String {
    known
        .iter()
        .map(|n| (edit_distance(name, n), *n))
        .filter(|(d, n)| *d <= 2.max(n.len() / 4) && *d < name.chars().count())
        .min()
        .map(|(_, n)| format!(" (did you mean `{n}`?)"))
        .unwrap_or_default()
}

/// Levenshtein distance over characters.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diag = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let next = (diag + usize::from(ca != *cb)).min(row[j] + 1).min(row[j + 1] + 1);
            diag = row[j + 1];
            row[j + 1] = next;
        }
    }
    row[b.len()]
}

/// The images a stage renders (`collect`, `eval`, `chain`; a `generate` stage renders its
/// videos as its input episodes were).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct View {
    /// Pixels a side of the square images, 1 to 2048.
    pub size: u32,
    /// Shadows in the human video and the robot's frames alike.
    pub shadows: bool,
}

impl Default for View {
    fn default() -> Self {
        View { size: 128, shadows: false }
    }
}

impl View {
    fn check(&self) -> Result<(), (&'static str, String)> {
        if (1..=2048).contains(&self.size) {
            Ok(())
        } else {
            Err(("size", "parameter `size` must be 1 to 2048 (pixels a side of the square images)".into()))
        }
    }
}

/// The human videos a stage generates (`generate`, `eval`, `chain`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct Video {
    /// Who generates them.
    pub generator: Generator,
    /// Seconds to wait for an external generator's video.
    pub generator_timeout_secs: u64,
    /// The share of implausible videos the built-in generator makes.
    pub implausible: f64,
    /// Frames a video.
    pub frames: u32,
    /// Their frame rate.
    pub fps: f64,
}

impl Default for Video {
    fn default() -> Self {
        Video { generator: Generator::Sim, generator_timeout_secs: 120, implausible: 0.0, frames: 32, fps: 8.0 }
    }
}

impl Video {
    fn check(&self) -> Result<(), (&'static str, String)> {
        share("implausible", self.implausible)
    }
}

/// A `generator` parameter: the built-in simulated human (`"sim"`), or an external generator
/// that answers over Zenoh (`"zenoh:NAME"`).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(try_from = "String")]
pub enum Generator {
    /// The built-in simulator.
    Sim,
    /// An external generator by name.
    Zenoh(String),
}

impl TryFrom<String> for Generator {
    type Error = String;
    fn try_from(value: String) -> Result<Self, String> {
        match value.as_str() {
            "sim" => Ok(Generator::Sim),
            other => match other.strip_prefix("zenoh:") {
                Some(name) if !name.is_empty() => Ok(Generator::Zenoh(name.to_string())),
                _ => Err(format!("`generator` is `{other}`; use \"sim\" or \"zenoh:NAME\" (an external generator)")),
            },
        }
    }
}

impl Generator {
    /// The external generator's name, `None` for the built-in one.
    pub fn external(&self) -> Option<&str> {
        match self {
            Generator::Sim => None,
            Generator::Zenoh(name) => Some(name),
        }
    }
}

/// Where a stage's policies run (`eval`, `chain`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default)]
pub struct PlacementParams {
    /// In the evaluating process, or on a policy server.
    pub placement: Placement,
    /// Seconds to wait for a policy server's answer; 0 for the client's default.
    pub policy_timeout_secs: u64,
}

impl Default for PlacementParams {
    fn default() -> Self {
        PlacementParams { placement: Placement::InProcess, policy_timeout_secs: 0 }
    }
}

/// A `placement` parameter: `"in-process"` or `"server:NAME"`, a worker with the `policy`
/// capability.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(try_from = "String")]
pub enum Placement {
    /// In the evaluating process.
    InProcess,
    /// On the named policy server.
    Server(String),
}

impl TryFrom<String> for Placement {
    type Error = String;
    fn try_from(value: String) -> Result<Self, String> {
        match value.as_str() {
            "in-process" => Ok(Placement::InProcess),
            other => match other.strip_prefix("server:") {
                Some(name) if !name.is_empty() => Ok(Placement::Server(name.to_string())),
                _ => Err(format!(
                    "`placement` is `{other}`; use \"in-process\" or \"server:NAME\" (a worker with the `policy` capability)"
                )),
            },
        }
    }
}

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
    /// The videos.
    #[serde(skip)]
    pub video: Video,
}

impl Default for GenerateParams {
    fn default() -> Self {
        GenerateParams { queries: 128, object_share: 0.5, hand_share: 0.0, seed_salt: 0, video: Video::default() }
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
    /// The images.
    #[serde(skip)]
    pub view: View,
    /// The videos.
    #[serde(skip)]
    pub video: Video,
    /// Where the policies run.
    #[serde(skip)]
    pub placement: PlacementParams,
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
            view: View::default(),
            video: Video::default(),
            placement: PlacementParams::default(),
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
    fn check(&self) -> Result<(), String> {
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
    /// The images.
    #[serde(skip)]
    pub view: View,
    /// The videos.
    #[serde(skip)]
    pub video: Video,
    /// Where the policies run.
    #[serde(skip)]
    pub placement: PlacementParams,
}

impl Default for ChainParams {
    fn default() -> Self {
        ChainParams {
            activities: None,
            planner: Planner::Builtin,
            episodes: 4,
            seed_start: 5000,
            previews: 1,
            view: View::default(),
            video: Video::default(),
            placement: PlacementParams::default(),
        }
    }
}

/// Declares a test kind's parameters: each a `u64` with its default.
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
    /// `big_output`: outputs `bytes` deterministic bytes.
    BigOutputParams {
        /// Bytes.
        bytes: u64 = 1 << 20,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::PipelineSpec;

    /// The error a one-stage pipeline of `kind` with `params` (TOML lines) gives, as `file:line:col: message`.
    fn error(kind: &str, params: &str) -> String {
        let text = format!("name = \"p\"\n[[stages]]\nname = \"s\"\nkind = \"{kind}\"\n[stages.params]\n{params}\n");
        PipelineSpec::parse(&text, "p.toml").expect_err("refused").to_string()
    }

    #[test]
    fn a_misspelt_or_unknown_parameter_names_file_line_column_and_the_nearest_name() {
        let e = error("train", "steps = 10\nconstrast = 0.4");
        assert!(
            e.starts_with("p.toml:7:1: stage `s` (train): unknown parameter `constrast` (did you mean `contrast`?)"),
            "{e}"
        );
        let e = error("eval", "episode = 4");
        assert!(
            e.starts_with("p.toml:6:1: stage `s` (eval): unknown parameter `episode` (did you mean `episodes`?)"),
            "{e}"
        );
        // A parameter of another kind is not one of this kind's.
        assert!(error("generate", "placement = \"in-process\"").contains("unknown parameter `placement`;"));
        assert!(error("dataset", "x = 1").ends_with("unknown parameter `x`; it takes no parameters"));
        // The quick table's names are the kind's too, at their own place.
        let e = error("train", "steps = 10\nquick = { stpes = 4 }");
        assert!(
            e.starts_with("p.toml:7:11: stage `s` (train): unknown parameter `stpes` (did you mean `steps`?)"),
            "{e}"
        );
        let e = PipelineSpec::parse("name = \"p\"\n[[stages]]\nname = \"s\"\nkind = \"colect\"\n", "p.toml")
            .expect_err("kind")
            .to_string();
        assert!(e.contains("unknown kind `colect` (did you mean `collect`?); the kinds are collect, generate"), "{e}");
    }

    #[test]
    fn a_value_of_the_wrong_type_or_out_of_range_is_named_where_it_is() {
        let e = error("eval", "episodes = \"four\"");
        assert!(e.starts_with("p.toml:6:12: stage `s` (eval): invalid type: string \"four\", expected u64"), "{e}");
        let e = error("eval", "terminate = \"never\"");
        assert!(e.contains("6:13: stage `s` (eval): unknown variant `never`, expected `policy` or `ignore`"), "{e}");
        let e = error("eval", "levels = [\"XG\"]");
        assert!(e.contains("unknown variant `XG`, expected one of `MG`, `G`, `OTG`, `MTG`"), "{e}");
        let e = error("collect", "episodes = 2\nsize = 4096");
        assert!(e.starts_with("p.toml:7:8: stage `s` (collect): parameter `size` must be 1 to 2048"), "{e}");
        let e = error("eval", "placement = \"gpu1\"");
        assert!(
            e.contains("p.toml:6:13: stage `s` (eval): `placement` is `gpu1`; use \"in-process\" or \"server:NAME\""),
            "{e}"
        );
        let e = error("chain", "planner = \"smart\"");
        assert!(e.contains("`planner` is `smart`; use \"builtin\""), "{e}");
        let e = error("chain", "planner = { url = \"127.0.0.1:8000\", model = \"m\" }");
        assert!(e.contains("`planner.url` is `127.0.0.1:8000`; give an http:// or https:// base URL"), "{e}");
        let e = error("eval", "levels = [\"G\"]\npreview_levels = [\"MTG\"]");
        assert!(
            e.contains("7:18: stage `s` (eval): `preview_levels` lists `MTG`, which is not among its levels [\"G\"]"),
            "{e}"
        );
        let e = error("eval", "decode = \"mean\"\nplacement = \"server:gpu-1\"");
        assert!(e.contains("`decode = \"mean\"`: a policy server answers with the most likely bins"), "{e}");
        let e = error("generate", "generator = \"zenoh:veo\"\nhand_share = 0.5");
        assert!(
            e.contains("parameter `hand_share` is 0.5, but queries on the hand need the simulator's segmentation"),
            "{e}"
        );
        assert!(
            error("generate", "hand_share = 1.5")
                .contains("parameter `hand_share` is 1.5; it is a share between 0 and 1")
        );
        assert!(
            error("eval", "tasks = \"push_block\"")
                .contains("invalid type: string \"push_block\", expected a sequence")
        );
    }

    #[test]
    fn a_stage_parses_with_its_defaults_and_from_a_plain_table_as_a_worker_has_it() {
        let table: toml::Table =
            toml::from_str("levels = [\"G\"]\nfps = 4\nplacement = \"server:gpu\"").expect("table");
        let Stage::Eval(e) = Stage::from_table("eval", &table).expect("eval") else { panic!("not eval") };
        assert_eq!(
            (e.levels, e.episodes, e.seed_start, e.video.fps, e.video.frames),
            (vec![Level::G], 4, 1000, 4.0, 32)
        );
        assert_eq!(e.placement.placement, Placement::Server("gpu".into()));
        let table: toml::Table = toml::from_str("episodes = 4\nsteps = 10").expect("table");
        let e = Stage::from_table("eval", &table).expect_err("steps is train's");
        assert_eq!(e.span, None);
        assert!(
            e.message.starts_with("unknown parameter `steps`; it takes parameters levels, tasks, episodes"),
            "{}",
            e.message
        );
        let table: toml::Table =
            toml::from_str("activities = [\"tidy_block\", { name = \"mine\", description = \"d\", level = \"G\" }]")
                .expect("table");
        let Stage::Chain(c) = Stage::from_table("chain", &table).expect("chain") else { panic!("not chain") };
        let names: Vec<&str> = c.activities.iter().flatten().map(ActivityRequest::name).collect();
        assert_eq!(names, ["tidy_block", "mine"]);
        assert_eq!(fields::<View>(), ["size", "shadows"]);
    }
}
